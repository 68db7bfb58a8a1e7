# Mask variant: a random 2D mask with the manifold's density, lifted like the manifold.
model:
  query_source: random_mask
