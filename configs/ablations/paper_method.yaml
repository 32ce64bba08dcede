# The paper's method, whatever the profile's default: its pose stage (none), its loss (no
# part-aware Chamfer), its Phi (Sec. 2's piecewise linear interpolator) and the reference's points
# carried from the reference mesh, and its training crops uncut by a field of view. Table 3's
# paper rows apply it before their own override.
# `phi: null` starts Phi afresh from its defaults, the paper's: a profile's thin-plate options
# would otherwise carry over into it. `predicted_fit: null` turns the profile's fit of the mesh
# onto the U-Net's mask off.
model:
  init_args:
    pose_stage:
      class_path: gnnreg.model.pose_stage.PoseStage
      init_args:
        mode: none
    loss:
      init_args:
        lambda_part: 0.0
    phi: null
    predicted_fit: null
    reference_landmarks: mesh
# and its training crops as the paper had them: no field-of-view cuts
data:
  init_args:
    fov_cut: null
