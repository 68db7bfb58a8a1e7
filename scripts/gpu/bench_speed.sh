# Issue 13 measurements on one GPU (after `. scripts/gpu/env.sh`); JSON under $OUT, tables on stdout.
# Each command has its own time limit so a slow one cannot take the rest of the call with it (~9.5 min in all;
# the fp32 rows of the paper presets take ~1 s a reconstruction on an H200).
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | grep -v -i warn | tail -9; }
b 240 --rows pixel_baseline,focusgs,omni_like --precision bf16,fp32 --repeats 5 --out $OUT/model_paper.json
b 70 --rows focusgs --precision bf16 --repeats 3 --train-step --out $OUT/model_paper_train_bf16.json
timeout 100 python3 scripts/sdpa_probe.py --out $OUT/sdpa_probe.json 2>&1 | grep -v -i warn | tail -12
b 45 --rows focusgs --precision bf16 --repeats 5 --set "pixel.attn_scopes=[joint,joint,joint,joint]" --tag joint \
  --out $OUT/model_scope_joint.json
b 45 --scale gpu --rows focusgs,pixel_baseline --precision bf16 --repeats 5 --train-step --out $OUT/model_gpu_scale.json
b 45 --scale gpu --rows focusgs --precision bf16 --repeats 5 --train-step --set completion.attention.sampler=warp \
  --tag warp_sampler --out $OUT/model_gpu_scale_warp_sampler.json
