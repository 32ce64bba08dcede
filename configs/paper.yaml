# Paper profile (Li et al., MIDL 2023, Sec. 3-4): 0.5 mm, 128x192x192 crops (128 along S), a
# 5-level U-Net and a 3-layer GNN per deformation step, the paper's schedules and learning rates,
# one GPU. Differs from configs/cpu.yaml only in values (tests/test_datamodules.py checks the keys).
# Precision: Lightning's default, 32-bit ("32-true"); cpu.yaml has no precision key, so none here.
# Data: the folder format below; for the paper's three datasets add (or use alone with
# `gnnreg prepare`) configs/data/paper_mixed.yaml, whose data section replaces this one.
seed_everything: 0
run_dir: runs/paper
trainer:
  accelerator: auto
  devices: auto
  max_steps: 40000
  check_val_every_n_epoch: 10
  log_every_n_steps: 50
  num_sanity_val_steps: 0
  enable_model_summary: true
  deterministic: false
model:
  class_path: gnnreg.lightning_module.GNNRegModule
  init_args:
    encoder_channels: [16, 32, 64, 128, 256]
    gnn_hidden: 64
    gnn_layers_per_step: 3
    steps: 4
    alphas: [-2.0, -1.0, 0.0, 1.0, 2.0]   # mm along the vertex normal (Eq. 3)
    feature_levels: null
    global_pose: none
    pose_init: none   # the paper's method; 'affine' adds the classical ICP pose stage (issue 11)
    pose_target: gt     # training-time ICP target: the ground-truth surface (or: predicted)
    lambda_part: 0.0    # the paper's loss; the cpu default's part-aware Chamfer is 3.0 (issue 11)
    reference_landmarks: mesh    # the paper's (v_ref, v_ref + d); the cpu default uses image
    interpolator: piecewise_linear   # the paper's Phi (Sec. 2); the cpu default: thin_plate
    interpolator_smoothing: 0.0
    interpolator_tangential_weight: 1.0
    interpolator_centres: 0
    interpolator_inverse_consistent: false
    unet_precision: auto   # bfloat16 U-Net where the hardware does it natively (issue 13; 32 = float32)
    unet_memory_format: contiguous   # channels_last slowed this size's CPU forward (issue 13)
    lambda_seg: 1.0
    lambda_chamfer: 1.0
    lambda_norm_inter: 0.01
    lambda_norm_intra: 0.001
    lambda_edge: 5.0
    lambda_disp: 0.1
    delay_schedule: {kind: delay, center: 3000, scale: 1}
    seg_schedule: {kind: decay, center: 10000, scale: 1000}
    edge_schedule: {kind: decay, center: 10000, scale: 1000}
    use_curvature: true
    kappa_max: 5.0
    displacement_weighting: inverse_length
    disp_reg: true
    lr_cnn: 0.0001
    lr_gnn: 0.00005
data:
  class_path: data_modules.VertebraDataModule
  init_args:
    root: data/phantoms
    cache_dir: .cache/gnnreg-paper
    spacing: 0.5
    crop_size: [192, 192, 128]   # (R, A, S) voxels: the paper's 128 x 192 x 192, 128 along S
    margin: 8
    crop_centre: bbox   # the vertebra's bounding-box centre (or: centroid)
    reference_choice: medoid   # the paper: "one training vertebra", which one unsaid (or: random)
    reference_vertices: 6000
    reference_smoothing: 30
    split: {train: 24, val: 0, test: 11}   # subjects (normalised): the paper's 24 / 11, no val set
    seed: 0
    batch_size: 1
    num_workers: 4
