# Extra Table 3 row "Ours + global" (ours, not in the paper): a global similarity transform
# (rotation, isotropic scale, translation) predicted from pooled CNN features is applied to the
# reference mesh before the GNN steps, and training crops are randomly rotated and scaled so that
# the global stage sees poses beyond the data's own. Similarity rather than affine: it matches what
# the augmentation varies and has no shear to overfit. Kept as a negative result beside the
# classical pose stage (ours_pose.yaml): the head sees only the globally average-pooled bottleneck,
# and pooling throws most of the pose away (docs/ holds the measurements).
model:
  init_args:
    network:
      init_args:
        global_pose: similarity
data:
  init_args:
    augment_rotation_deg: 10.0
    augment_scale: 0.05
