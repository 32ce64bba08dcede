# Table 3 row "Variable ref.": train with a reference drawn at random from the training vertebrae
# each step instead of the fixed reference; pairwise registration is then tested without the fixed
# reference (the source's own surface is deformed onto the target, gnnreg.registration.ours).
model:
  init_args:
    variable_reference: true
data:
  init_args:
    reference_pool: true   # build a reference-like mesh for every training vertebra
