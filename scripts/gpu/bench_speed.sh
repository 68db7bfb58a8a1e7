# Issue 13 measurements on one GPU (after `. scripts/gpu/env.sh`); JSON under $OUT, tables on stdout.
# Each command has its own time limit so a slow one cannot take the rest of the call with it (at most 590 s in
# all; the first two took 301 s together on an H200 on 2026-12-21).
# The eager bf16 stage table with Omni-like, the eager train step, the CDF draw and a profile ran on an H100 on
# 2026-12-21 (docs/results/gpu_h100_2026-12-21/); this call re-runs the eager rows as the baseline on the same card
# and measures them with the U-Net under torch.compile (model.pixel.compile=inductor), inference and the batch-2
# train step. The first calls of each shape compile (~40 s each on the H100), so the warm-ups are raised.
# The same at the gpu scale (what the training calls would gain): scripts/gpu/bench_compile_gpu_scale.sh.
b() { timeout "$1" python3 -m focusgs_warp.cli bench model "${@:2}" 2>&1 | grep -v -i warn | tail -6; }
b 150 --rows pixel_baseline,focusgs --precision bf16 --repeats 5 --train-step --out $OUT/model_paper.json
b 250 --rows pixel_baseline,focusgs --precision bf16 --repeats 5 --warmup 3 --train-step --set pixel.compile=inductor \
  --tag compile --out $OUT/model_paper_compile.json
# Since 2026-12-25 the paper preset runs the fused attention kernels (sampler=warp + key_points=warp: completion
# 51.7 -> 35.7 ms at this preset, H200, eager bf16 inference), so the two rows above have them; this one is the torch
# path under the same compiled U-Net, the baseline for the train step, which has not run with them at this preset.
b 190 --rows focusgs --precision bf16 --repeats 5 --warmup 3 --train-step --set pixel.compile=inductor \
  --set completion.attention.sampler=torch --set completion.attention.key_points=torch --tag compile_torch_attention \
  --out $OUT/model_paper_compile_torch_attention.json
