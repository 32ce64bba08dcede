# Extra Table 3 row "Ours + global" (ours, not in the paper): a global similarity transform
# (rotation, isotropic scale, translation) predicted from pooled CNN features is applied to the
# reference mesh before the GNN steps, and training crops are randomly rotated (up to 10 degrees
# about each axis) and scaled (+-5 %) so that the global stage sees poses beyond the data's own
# (the phantoms vary by about +-12 degrees). Similarity rather than affine: it matches what the
# augmentation varies and has no shear to overfit.
# Retired in favour of the classical pose stage (ours_pose.yaml; issue 11), kept as the measured
# negative result. Why it fails: the head sees only the globally average-pooled bottleneck, and
# pooling throws the pose away. Measured with a trained cpu-profile U-Net on 10 phantom crops: a
# 12-degree rotation moves the pooled 32-channel vector by 0.045 (1.6 % of its norm), less than half
# of what separates two different vertebrae (0.098), while the unpooled bottleneck map changes by
# 43 %; a 15 % scale moves it by 0.12. The head has no rotation signal to regress, and Table 3
# (cpu, 200 steps) has it worse than Ours (5.01 / 5.79 vs 4.54 / 5.14 mm).
model:
  init_args:
    global_pose: similarity
data:
  init_args:
    augment_rotation_deg: 10.0
    augment_scale: 0.05
