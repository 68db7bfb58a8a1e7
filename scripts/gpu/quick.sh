# The shortest useful GPU call (after `. scripts/gpu/env.sh`): CUDA kernel tests, then the paper rows' stage table.
bash scripts/gpu/cuda_tests.sh 150
timeout 100 python3 -m focusgs_warp.cli bench model --rows pixel_baseline,focusgs,omni_like --precision bf16,fp32 \
  --repeats 3 --warmup 1 --out $OUT/model_paper.json 2>&1 | grep -v -i warn | tail -9
