# Ablation "w/o C.A.": completion blocks without the multi-view deformable attention.
model:
  completion:
    use_cross_view: false
