# The paper's setting (FocusGS / Omni-Scene on nuScenes): 224x400, ResNet-50 + FPN 128 with DINO weights and
# frozen BN, the Omni-Scene U-Net (128, 256, 512, 512) with 8 heads and SR (8, 8, 4, 2), N_q = 60,000 in 4
# completion blocks of 128 channels, AdamW 1e-4 with backbone x0.1, 100k iterations at batch 4 = 2 per GPU on
# 2 GPUs. Most of that is the dataclass defaults (focusgs_warp/paper.py names the shared numbers); this file
# states the rest.
model:
  backbone:
    allow_random_init: false  # the DINO ResNet-50 file (model.backbone.weights_path) is part of the model
  pixel:
    # Attention per view at the two fine levels (as Omni-Scene's released processor does everywhere) and joint
    # over the views at the two coarse ones, where it is cheap (chosen from the cost arithmetic, not yet timed:
    # README, "Speed work").
    attn_scopes: [view, view, joint, joint]
  completion:
    attention:
      # The fused attention kernels (sampler and key points in Warp; the same sums as the torch path, tested
      # against it): completion 51.7 -> 35.7 ms at this preset (bf16, inference, H200, 2026-12-25) and the
      # gpu scale's train step 1.27x faster (docs/results/gpu_h200.md). This preset's train step with them is not
      # measured yet.
      sampler: warp
      key_points: warp
loss:
  lpips_required: true  # the paper's objective has LPIPS: missing VGG weights are an error, not a dropped term
trainer:
  max_steps: 100000
  batch_size: 2
  warmup_steps: 1000
  checkpoint_every: 5000
  preview_every: 1000
  # bfloat16 autocast of the networks: on an H200 the fp32 pixel branch took 880-940 ms and 36 GB (bf16: 53-57 ms,
  # 4.6 GB), and a gpu-scale FocusGS rendered within 43.9-47.9 dB of its fp32 renders (the 40 dB bar; 2026-12-15,
  # docs/results/gpu_h200.md). `focusgs eval` / `demo` run bf16 on CUDA and fp32 on CPU unless --precision says.
  precision: bf16
data:
  root: data/synthetic_224x400
  resolution: [224, 400]  # focusgs_warp.paper.RESOLUTION
