# Table 3 row "Classical chamfer": kappa(. | kappa_max) = 1 in the curvature-weighted chamfer loss.
model:
  init_args:
    loss:
      init_args:
        use_curvature: false
