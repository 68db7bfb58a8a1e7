# What every row at every scale changes from the dataclass defaults (each module's config, beside its code).
# Layers, each on top of the one before: dataclass defaults <- base.yaml <- scale/<scale>.yaml <- row/<row>.yaml
# <- `focusgs train --config FILE` <- key.path=value overrides (focusgs_warp/presets.py; docs/architecture.md).
model:
  pixel:
    # Every depth-init row predicts a bounded residual on the pseudo depth, so the base's own depth (not the raw
    # pseudo depth) places G_base and feeds the ambiguity mask, as the paper computes O_d on the predicted depth.
    depth_residual: true
