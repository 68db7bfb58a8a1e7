# Mask variant: Canny edges of the input images (dilated like the manifold), lifted.
model:
  query_source: rgb_edge
