# Extra Table 3 row "Ours + pose + part" (ours, not in the paper): the pose stage of ours_pose.yaml
# plus the part-aware Chamfer (gnnreg.losses.chamfer.part_chamfer): the curvature-weighted Chamfer
# within each of the ten sub-regions, so each part of the reference lands on the same part of the
# target instead of sliding along the surface. Needs per-vertex sub-region labels in training.
# Validation (10 held-out phantoms of seed 7, 9 test L3s, 30 pairs; 600 cpu steps; TRE-ref / TRE-pair):
#   ours_pose 2.26 / 2.25 mm, lambda_part 1.0: 2.08 / 2.19 mm.
model:
  init_args:
    pose_init: affine
    pose_target: gt
    lambda_part: 1.0
