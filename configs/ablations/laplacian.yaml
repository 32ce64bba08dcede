# Table 3 row "Laplacian": uniform neighbour weights w(v, v_nbr) = 1 / N(v) in the displacement
# regulariser (a Laplacian smoothing of the predicted displacements) instead of inverse edge lengths.
model:
  init_args:
    loss:
      init_args:
        displacement_weighting: uniform
