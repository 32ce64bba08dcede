# The paper's method (Table 3's eight rows start from it): no classical pose stage before the GNN
# and no part-aware Chamfer, the reference's points carried from the reference mesh and Sec. 2's
# piecewise linear Phi, whatever the profile's default (configs/cpu.yaml turns all four to ours; issue 11). The runner applies this file before each paper row's own override.
model:
  init_args:
    pose_init: none
    lambda_part: 0.0
    reference_landmarks: mesh
    interpolator: piecewise_linear
    interpolator_smoothing: 0.0
    interpolator_tangential_weight: 1.0
    interpolator_centres: 0
    interpolator_inverse_consistent: false
