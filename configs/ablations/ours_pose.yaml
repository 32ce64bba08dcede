# Extra Table 3 row "Ours + pose init" (ours, not in the paper; gnnreg.model.pose_stage), applied
# after paper_method.yaml: the reference mesh is fitted by trimmed ICP (rigid -> similarity ->
# affine) to the ground-truth surface in training and to the U-Net's mask at inference, then the
# unchanged GNN deforms the posed mesh. The correspondence is the composed map v -> A v + d(v).
model:
  init_args:
    pose_stage:
      class_path: gnnreg.model.pose_stage.PoseStage
      init_args:
        mode: affine
        target: gt
