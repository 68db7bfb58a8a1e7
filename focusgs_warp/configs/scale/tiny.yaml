# The demo checkpoint's scale (focusgs_warp/assets/demo.pt, docs/demo_checkpoint.md): 56x100, a 0.3 M-parameter
# CNN trunk (TinyTrunk, trainable BN) + FPN 32, the cpu scale's light U-Net, 32-channel completion and
# N_q = 3,750 (the paper's queries per pixel). lr 1e-3, because these runs train from scratch for minutes (README).
model:
  backbone:
    name: tiny
    fpn_channels: 32
    frozen_bn: false
  pixel:
    in_channels: 32
    channels: 32
    unet_channels: [32, 48, 64]
    attn_sr_ratios: [0, 4, 2]
    num_heads: 2
    norm_groups: 8
  completion:
    embed_dims: 32
    attention:
      embed_dims: 32
      num_learnable: 2
      residual: add
trainer:
  max_steps: 600
  warmup_steps: 50
  lr: 0.001
  checkpoint_every: 100
  preview_every: 100
  log_every: 10
data:
  root: data/demo
  resolution: [56, 100]
