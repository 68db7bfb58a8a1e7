# Ablation "w/o S.A.": completion blocks without the self-context sparse convolution.
model:
  completion:
    use_self_context: false
