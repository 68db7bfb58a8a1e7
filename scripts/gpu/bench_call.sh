# The kernel call (after `. scripts/gpu/env.sh` and `. scripts/gpu/gsplat.sh`): CUDA kernel tests (falling back to
# .device/prekern only if one fails), gsplat parity, then the rasterizer against gsplat with both tile tests and
# the forward's stages. Each command has its own time limit (~8.5 min in all); the model benchmarks are
# scripts/gpu/bench_speed.sh, a call of their own.
bash scripts/gpu/cuda_tests.sh 240
[ -f /tmp/kernels_failed ] && . scripts/gpu/env.sh
q() { grep -v -i warn | tail -"$1"; }
timeout 60 python3 -m pytest -q -s -p no:cacheprovider tests/ops/test_gsplat_parity.py 2>&1 | q 8
timeout 100 python3 -m focusgs_warp.cli bench raster --tile-test ellipse,box --out $OUT/raster.json 2>&1 | q 10
# The fused attention kernels (the gpu scale's default, sampler=warp + key_points=warp) against the torch path:
# gpu-scale train steps.
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | q 5; }
b 60 --scale gpu --rows focusgs,pixel_baseline --precision bf16 --repeats 5 --train-step --out $OUT/model_gpu_scale.json
b 50 --scale gpu --rows focusgs --precision bf16 --repeats 5 --train-step --set completion.attention.sampler=torch \
  --set completion.attention.key_points=torch --tag torch_attention --out $OUT/model_gpu_scale_torch_attention.json
