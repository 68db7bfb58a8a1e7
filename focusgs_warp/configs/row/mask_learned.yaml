# Mask variant: a small head on the pixel features predicts the mask, trained towards the oracle error mask
# (its loss weight: loss.learned_mask_weight).
model:
  query_source: learned
