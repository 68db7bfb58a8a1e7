# The Omni-like comparison row: a dense triplane volume branch instead of targeted completion. At the paper scale
# it is Omni-Scene's 224x400 volume (the VolumeBranchConfig defaults: 192 x 192 x 16 cells, 128 channels).
model:
  completion: null
  volume: {}

# The volume at the smaller scales (the one row whose change depends on the scale): the same 100 x 100 x 15 m
# range with fewer x/y cells, so that the paper's ratio of Gaussians, FocusGS / Omni-like = 597,600 / 2,307,072
# = 0.26, holds at every scale. pixel_feature_channels is each scale's pixel.unet_channels[0].
at_scale:
  gpu:
    model:
      volume:
        grid: [96, 96, 16]
        channels: 64
        num_heads: 4
        ffn_dims: 128
        pos_dims: [24, 24, 16]
        pixel_feature_channels: 64
  cpu:
    model:
      volume:
        grid: [96, 96, 16]
        channels: 64
        num_heads: 4
        ffn_dims: 128
        pos_dims: [24, 24, 16]
        pixel_feature_channels: 32
  tiny:
    model:
      volume:
        grid: [48, 48, 16]
        channels: 32
        num_heads: 2
        ffn_dims: 64
        pos_dims: [12, 12, 8]
        pixel_feature_channels: 32
