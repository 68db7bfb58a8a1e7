# (b) + depth init: G_base at the (residual-corrected) pseudo depth; no completion.
model:
  completion: null
