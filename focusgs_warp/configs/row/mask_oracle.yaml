# Mask variant: the top-error pixels of the base render against the input images (ambiguity.oracle_top_fraction).
model:
  query_source: oracle
