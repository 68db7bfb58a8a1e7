# The benchmark call (after `. scripts/gpu/env.sh` and `. scripts/gpu/gsplat.sh`): CUDA kernel tests (falling
# back to .device/prekern if they fail), gsplat parity, rasterizer vs gsplat, the paper rows' stage table in
# bf16 and fp32 and a bf16 train step. Each command has its own time limit (~7 min in all).
bash scripts/gpu/cuda_tests.sh 240
[ -f /tmp/kernels_failed ] && . scripts/gpu/env.sh
q() { grep -v -i warn | tail -"$1"; }
timeout 60 python3 -m pytest -q -s -p no:cacheprovider tests/ops/test_gsplat_parity.py 2>&1 | q 8
timeout 80 python3 -m focusgs_warp.cli bench raster --out $OUT/raster.json 2>&1 | q 8
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | q 9; }
b 240 --rows pixel_baseline,focusgs,omni_like --precision bf16,fp32 --repeats 5 --out $OUT/model_paper.json
b 70 --rows focusgs --precision bf16 --repeats 3 --train-step --out $OUT/model_paper_train_bf16.json
