# (d) FocusGS: the queries come from the depth-gradient ambiguity manifold, lifted to ray segments. All of it is
# the defaults (query_source manifold, completion on, ambiguity localization as the paper), so nothing changes.
