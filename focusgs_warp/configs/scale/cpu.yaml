# CPU training from scratch: 112x200, ResNet-18 + FPN 64 with trainable BN, a light U-Net (C = 32, widths
# (32, 48, 64), attention on the two coarse levels), 64-channel completion. N_q keeps the paper's queries per
# pixel: 60,000 * (112*200)/(224*400) = 15,000 (computed from data.resolution: presets.scaled_queries).
model:
  backbone:
    name: resnet18
    fpn_channels: 64
    frozen_bn: false
  pixel:
    in_channels: 64
    channels: 32
    unet_channels: [32, 48, 64]
    attn_sr_ratios: [0, 4, 2]
    num_heads: 2
    norm_groups: 8
  completion:
    embed_dims: 64
    attention:
      embed_dims: 64
      num_learnable: 2
      residual: add
trainer:
  max_steps: 2000
  checkpoint_every: 250
  preview_every: 250
data:
  root: data/synthetic_112x200
  resolution: [112, 200]
