# Smoke profile: the cpu profile shrunk to seconds (3 mm, 32x32x22 crops, tiny networks, 4 steps).
# Used by the test suite to exercise every config end to end; not for results.
seed_everything: 0
run_dir: runs/smoke
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 4
  check_val_every_n_epoch: 1
  log_every_n_steps: 1
  num_sanity_val_steps: 0
  enable_model_summary: false
  deterministic: true
model:
  class_path: gnnreg.lightning_module.GNNRegModule
  init_args:
    encoder_channels: [4, 8]
    gnn_hidden: 8
    gnn_layers_per_step: 1
    steps: 2
    alphas: [-3.0, 0.0, 3.0]   # mm along the vertex normal (Eq. 3)
    feature_levels: null
    global_pose: none
    pose_init: affine   # as the cpu profile (issue 11; 'none' = the paper's method)
    pose_target: gt     # training-time ICP target: the ground-truth surface (or: predicted)
    lambda_part: 3.0    # as the cpu profile
    reference_landmarks: image
    interpolator: thin_plate     # as the cpu profile
    interpolator_smoothing: 3.0
    interpolator_tangential_weight: 0.03
    interpolator_centres: 200
    interpolator_inverse_consistent: true
    unet_precision: auto
    unet_memory_format: channels_last
    lambda_seg: 1.0
    lambda_chamfer: 1.0
    lambda_norm_inter: 0.01
    lambda_norm_intra: 0.001
    lambda_edge: 5.0
    lambda_disp: 0.1
    delay_schedule: {kind: delay, center: 1, scale: 1}       # paper: 3000, 1
    seg_schedule: {kind: decay, center: 3, scale: 1}        # paper: 10000, 1000
    edge_schedule: {kind: decay, center: 3, scale: 1}       # paper: 10000, 1000
    use_curvature: true
    kappa_max: 5.0
    displacement_weighting: inverse_length
    disp_reg: true
    lr_cnn: 0.001
    lr_gnn: 0.0005
data:
  class_path: data_modules.VertebraDataModule
  init_args:
    root: data/phantoms
    cache_dir: .cache/gnnreg-smoke
    spacing: 3.0
    crop_size: [32, 32, 22]
    margin: 1
    crop_centre: bbox   # the vertebra's bounding-box centre (or: centroid)
    reference_choice: random   # 3 training vertebrae: the cpu profile's medoid search has little to choose from
    reference_vertices: 0   # no decimation: 3 mm surfaces are small already
    reference_smoothing: 30
    split: {train: 3, val: 1, test: 2}   # subject counts, normalised: 6 phantoms -> 3/1/2
    seed: 0
    batch_size: 1
    num_workers: 0
