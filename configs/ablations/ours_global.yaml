# Extra Table 3 row "Ours + global" (ours, not in the paper): a global similarity transform
# (rotation, isotropic scale, translation) predicted from pooled CNN features is applied to the
# reference mesh before the GNN steps, and training crops are randomly rotated (up to 10 degrees
# about each axis) and scaled (+-5 %) so that the global stage sees poses beyond the data's own
# (the phantoms vary by about +-12 degrees). Similarity rather than affine: it matches what the
# augmentation varies and has no shear to overfit.
model:
  init_args:
    global_pose: similarity
data:
  init_args:
    augment_rotation_deg: 10.0
    augment_scale: 0.05
