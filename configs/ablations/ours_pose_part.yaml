# Extra Table 3 row "Ours + pose + part" (ours, not in the paper; the cpu profile's default): the
# pose stage of ours_pose.yaml plus the part-aware Chamfer (gnnreg.losses.chamfer.part_chamfer): the
# curvature-weighted Chamfer within each of the ten sub-regions, so each part of the reference lands
# on the same part of the target instead of sliding along the surface. Needs per-vertex sub-region
# labels in training. Its weight was chosen on the validation split; the reference's points ride on
# the network's own deformation of the reference image (the profile's reference_landmarks: image).
model:
  init_args:
    pose_stage:
      class_path: gnnreg.model.pose_stage.PoseStage
      init_args:
        mode: affine
        target: gt
    loss:
      init_args:
        lambda_part: 3.0
