# Extra Table 3 row "Ours + pose + part" (ours, not in the paper; the cpu profile's default): the
# pose stage of ours_pose.yaml plus the part-aware Chamfer (gnnreg.losses.chamfer.part_chamfer): the
# curvature-weighted Chamfer within each of the ten sub-regions, so each part of the reference lands
# on the same part of the target instead of sliding along the surface. Needs per-vertex sub-region
# labels in training.
# Validation (9 held-out L3 phantoms of seed 7 + the training reference case, 30 pairs; trained on
# the demo's 24 phantoms, 600 cpu steps, seed 0; TRE-reference / TRE-pair mm):
#   lambda_part 1: 2.11 / 2.20; 3: 2.08 / 1.99 (chosen); 10: 2.95 / 3.94 (one vertebra at 8.8 mm).
#   Affine ICP on that model's U-Net masks 2.66 / 2.35, on the label masks 2.63 / 2.27; centre
#   alignment 7.84 / 5.44. lambda_part 3 at 1200 steps (schedules stretched x2): 2.07 / 2.18, no gain.
# The reference's points ride on the network's own deformation of the reference image
# (reference_landmarks: image, the profile's default): TRE-reference 2.08 -> 1.91 mm for the chosen
# model (pairs unchanged); 2.03 -> 1.81 mm with the reference's own target points (8da1271).
model:
  init_args:
    pose_init: affine
    pose_target: gt
    lambda_part: 3.0
