# Table 3 row "w/o norm. feat.": graph features only interpolated at the vertices, alpha = [0] in Eq. 3.
model:
  init_args:
    network:
      init_args:
        alphas: [0.0]
