# CPU profile: 2 mm, 56 x 56 x 32 crops (the largest lumbar vertebra plus the crop's random offset
# on every side), small networks and the paper's schedules compressed in time (same arctan shapes),
# so that a 2-core machine trains it in minutes. Its method is ours: the classical pose stage, the
# part-aware Chamfer, the reference's own crop for its landmarks and a smoothing thin-plate Phi
# (configs/ablations/paper_method.yaml turns them back to the paper's).
base: base.yaml
run_dir: runs/cpu
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 600
  log_every_n_steps: 10
  enable_model_summary: false
  deterministic: true
model:
  init_args:
    network:
      init_args:
        encoder_channels: [8, 16, 32]
        gnn_hidden: 32
        gnn_layers_per_step: 2
        steps: 3
        alphas: [-4.0, -2.0, 0.0, 2.0, 4.0]
        unet_memory_format: channels_last   # faster for this U-Net's sizes on a CPU
    loss:
      init_args:
        lambda_part: 3.0
        delay_schedule: {kind: delay, center: 60, scale: 1}
        seg_schedule: {kind: decay, center: 400, scale: 40}
        edge_schedule: {kind: decay, center: 400, scale: 40}
    pose_stage:
      init_args:
        mode: affine
        target: gt   # training-time ICP target: the ground-truth surface (or: predicted)
    # image only, the final mesh fitted onto the U-Net's mask (gnnreg.model.surface_fit) by up to
    # trim_mm, where the U-Net reaches a part the GNN's mesh falls short of; the mask first grown
    # into its connected voxels above probability grow_to, as a phantom-trained U-Net is unsure of
    # a real vertebra's thin processes (chosen on the validation split and the real CTs)
    predicted_fit:
      init_args:
        iterations: 5
        trim_mm: 10.0
        grow_to: 0.3
    phi:
      init_args:
        kind: thin_plate
        smoothing: 3.0             # per vertex pair (gnnreg.registration.thin_plate); chosen on the validation split
        tangential_weight: 0.03    # the pairs trusted across the surface more than along it (sliding)
        centres: 200               # the spline's kernel on farthest-point vertices
        inverse_consistent: true   # the mean of the spline there and the inverse of the one back
    optimisation:
      init_args:
        lr_cnn: 0.001
        lr_gnn: 0.0005
    reference_landmarks: image
data:
  init_args:
    cache_dir: .cache/gnnreg
    spacing: 2.0
    crop_size: [56, 56, 32]
    margin: 2
    reference_vertices: 1500
    split: {train: 0.7, val: 0.1, test: 0.2}
    # scans that stop short of the vertebra (data_modules.field_of_view): a third of the training
    # crops cut left-right or where the scan's range ends above or below (chosen on the validation
    # split's cut targets and the real CTs)
    fov_cut: {probability: 0.3, cranio_caudal: 0.5}
    num_workers: 0
