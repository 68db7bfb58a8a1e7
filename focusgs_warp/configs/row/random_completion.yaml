# (c) + random structure completion: the N_q queries are uniform in ambiguity.volume_range.
model:
  query_source: random_volume
