# Extra Table 3 row "Ours + pose init" (ours, not in the paper; gnnreg.model.pose_stage): the
# reference mesh is fitted by trimmed ICP (rigid -> similarity -> affine) to the ground-truth surface
# in training and to the U-Net's mask at inference, then the unchanged GNN deforms the posed mesh.
# The correspondence is the composed map v -> A v + d(v). The paper's loss (no part-aware Chamfer).
model:
  init_args:
    pose_init: affine
    pose_target: gt
    lambda_part: 0.0
    reference_landmarks: mesh
    interpolator: piecewise_linear
    interpolator_smoothing: 0.0
    interpolator_tangential_weight: 1.0
    interpolator_centres: 0
    interpolator_inverse_consistent: false
