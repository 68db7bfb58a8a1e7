# Issue 13 measurements on one GPU (after `. scripts/gpu/env.sh`); JSON under $OUT, tables on stdout.
# Each command has its own time limit so a slow one cannot take the rest of the call with it (~5 min in all).
# fp32 rows of the paper presets and the SDPA probe (scripts/sdpa_probe.py) ran on 2026-12-15 and are not repeated;
# the U-Net probe is in first_call.sh, the gpu-scale steps in bench_call.sh.
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | grep -v -i warn | tail -16; }
b 130 --rows pixel_baseline,focusgs,omni_like --precision bf16 --repeats 5 --floor auto --out $OUT/model_paper.json
b 80 --rows focusgs --precision bf16 --repeats 3 --train-step --out $OUT/model_paper_train_bf16.json
# The queries stage with the earlier CDF draw, beside the race (the default) in model_paper.json.
b 40 --rows focusgs --precision bf16 --repeats 5 --set ambiguity.query_draw=cdf --out $OUT/model_paper_cdf.json
# Top CUDA kernels of one FocusGS reconstruction + render (where the completion stage spends its 45 ms).
timeout 60 python3 scripts/gpu/profile_model.py --row focusgs --precision bf16 --out $OUT/profile_focusgs_bf16.txt 2>&1 | grep -i -E "error|Self CUDA" | tail -3
