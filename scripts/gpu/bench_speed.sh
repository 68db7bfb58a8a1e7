# Issue 13 measurements on one GPU (after `. scripts/gpu/env.sh`); JSON under $OUT, tables on stdout.
# Each command has its own time limit so a slow one cannot take the rest of the call with it.
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | grep -v -i warn | tail -9; }
b 60 --scale gpu --rows focusgs,pixel_baseline --precision bf16 --repeats 5 --train-step --out $OUT/model_gpu_scale.json
b 200 --rows pixel_baseline,focusgs,omni_like --precision fp32,bf16 --repeats 5 --train-step --out $OUT/model_paper.json
b 60 --rows focusgs --precision bf16 --repeats 5 --set "pixel.attn_scopes=[joint,joint,joint,joint]" --tag joint \
  --out $OUT/model_scope_joint.json
b 60 --rows focusgs --precision bf16 --repeats 5 --set "pixel.attn_scopes=[view,view,view,view]" --tag view \
  --out $OUT/model_scope_view.json
b 80 --rows focusgs --precision bf16 --repeats 3 --train-step --set pixel.grad_checkpointing=true --tag gradckpt \
  --out $OUT/model_gradckpt.json
timeout 60 python3 scripts/gpu/profile_model.py --row focusgs --precision bf16 --out $OUT/profile_focusgs_bf16.txt \
  2>&1 | head -30
