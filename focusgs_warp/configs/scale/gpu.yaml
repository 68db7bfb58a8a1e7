# One row trained inside one GPU call (scripts/gpu_train.py; README, "The gpu scale"): 112x200, ResNet-18 +
# FPN 64 (random init, trainable BN), a (64, 128, 192) U-Net with attention at every level (per view at full
# resolution), 64-channel completion with the fused attention kernels (sampler and key points in Warp: completion
# 1.31x and the FocusGS train step 1.27x faster than the torch path, H200, bf16, 2026-12-21), N_q = 15,000, bf16,
# lr 5e-4 for a schedule of a few thousand steps.
# L1 only: the GPU machines have no VGG weights, so LPIPS is switched off here, not dropped. The streets are
# rendered on the GPU while training (data.kind online).
model:
  backbone:
    name: resnet18
    fpn_channels: 64
    frozen_bn: false
  pixel:
    in_channels: 64
    channels: 64
    unet_channels: [64, 128, 192]
    attn_sr_ratios: [4, 4, 2]
    attn_scopes: [view, joint, joint]
    num_heads: 4
    norm_groups: 16
  completion:
    embed_dims: 64
    attention:
      embed_dims: 64
      num_learnable: 2
      residual: add
      sampler: warp
      key_points: warp
loss:
  lambda_lpips: 0.0
  lambda_comp_lpips: 0.0
trainer:
  max_steps: 3000
  batch_size: 2
  warmup_steps: 200
  lr: 0.0005
  checkpoint_every: 500
  log_every: 25
  precision: bf16
data:
  root: data/online_scenes
  kind: online
  resolution: [112, 200]
  online:
    train_scenes: 32
    test_bins_per_scene: 4
