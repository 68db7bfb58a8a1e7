# The gpu scale's train step (112x200, batch 2, bf16) eager and with the U-Net under torch.compile, side by side in
# one call (after `. scripts/gpu/env.sh`; ~5 min): whether the training calls should compile. JSON under $OUT.
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | grep -v -i warn | tail -6; }
b 80 --scale gpu --rows pixel_baseline,focusgs --precision bf16 --repeats 10 --train-step \
  --out $OUT/model_gpu_scale.json
b 240 --scale gpu --rows pixel_baseline,focusgs --precision bf16 --repeats 10 --warmup 3 --train-step \
  --set pixel.compile=inductor --tag compile --out $OUT/model_gpu_scale_compile.json
