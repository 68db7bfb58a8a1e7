# (a) The pixel baseline: the pixel branch predicts depth itself (d = depth_near + depth_scale * softplus(x)),
# no pseudo-depth input, no completion.
model:
  pixel:
    use_depth_init: false
    depth_residual: false  # base.yaml's residual corrects the pseudo depth, which this row does not read
  completion: null
