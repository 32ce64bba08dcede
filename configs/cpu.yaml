# CPU profile: 2 mm, 56x56x32 crops (112 x 112 x 64 mm: the largest real lumbar vertebra, 99 x 93 x
# 54 mm on the real CTs, plus the 2-voxel random offset on every side), small networks and the
# paper's schedules compressed in time (same arctan shapes, step constants /25), so a 2-core run of
# a few minutes trains. Differs from configs/paper.yaml only in values.
seed_everything: 0
run_dir: runs/cpu
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 600
  check_val_every_n_epoch: 10
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  enable_model_summary: false
  deterministic: true
model:
  class_path: gnnreg.lightning_module.GNNRegModule
  init_args:
    encoder_channels: [8, 16, 32]
    gnn_hidden: 32
    gnn_layers_per_step: 2
    steps: 3
    alphas: [-4.0, -2.0, 0.0, 2.0, 4.0]   # mm along the vertex normal (Eq. 3)
    feature_levels: null
    global_pose: none
    pose_init: affine   # classical ICP pose stage before the GNN (issue 11; 'none' = the paper's method)
    pose_target: gt     # training-time ICP target: the ground-truth surface (or: predicted)
    lambda_part: 3.0    # part-aware Chamfer (issue 11; needs sub-region maps; 0 = the paper's loss)
    reference_landmarks: image   # the reference's points ride on the network's deformation of its own image (mesh = the paper)
    interpolator: thin_plate     # Phi: a smoothing thin-plate spline over the vertex pairs (piecewise_linear = the paper's)
    interpolator_smoothing: 3.0  # per vertex pair (gnnreg.registration.thin_plate); chosen on the validation split
    interpolator_tangential_weight: 0.03  # the pairs trusted across the surface, not along it (sliding)
    interpolator_centres: 200    # the spline's kernel on 200 farthest-point vertices
    interpolator_inverse_consistent: true  # the mean of the spline there and the inverse of the one back
    unet_precision: auto   # bfloat16 U-Net where the CPU/GPU does it natively (issue 13; 32 = float32 everywhere)
    unet_memory_format: channels_last   # faster for this profile's U-Net on the CPU (issue 13; paper: contiguous)
    lambda_seg: 1.0
    lambda_chamfer: 1.0
    lambda_norm_inter: 0.01
    lambda_norm_intra: 0.001
    lambda_edge: 5.0
    lambda_disp: 0.1
    delay_schedule: {kind: delay, center: 60, scale: 1}      # paper: 3000, 1
    seg_schedule: {kind: decay, center: 400, scale: 40}      # paper: 10000, 1000
    edge_schedule: {kind: decay, center: 400, scale: 40}     # paper: 10000, 1000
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
    cache_dir: .cache/gnnreg
    spacing: 2.0
    crop_size: [56, 56, 32]
    margin: 2
    crop_centre: bbox   # the vertebra's bounding-box centre (or: centroid)
    reference_choice: medoid   # the training vertebra the others differ least from after an affine fit (or: random)
    reference_vertices: 1500
    reference_smoothing: 30
    split: {train: 0.7, val: 0.1, test: 0.2}
    seed: 0
    batch_size: 1
    num_workers: 0
