# The settings every profile shares, at the paper's values (Li et al., MIDL 2023, Sec. 3-4): the
# paper's method (no pose stage, the paper's loss and Sec. 2's piecewise linear Phi), its network,
# schedules and learning rates. A profile (cpu.yaml, smoke.yaml, paper.yaml) names this file as its
# `base` and changes only what differs. Each model part is a class_path/init_args object; a key left
# out keeps the class's default (docs/configuration.md).
seed_everything: 0
run_dir: runs/default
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
    network:
      class_path: gnnreg.model.CNNGNN
      init_args:
        encoder_channels: [16, 32, 64, 128, 256]
        gnn_hidden: 64
        gnn_layers_per_step: 3
        steps: 4
        alphas: [-2.0, -1.0, 0.0, 1.0, 2.0]   # mm along the vertex normal (Eq. 3)
        feature_levels: null
        global_pose: none
        unet_precision: auto   # bfloat16 U-Net where the hardware computes it natively (32: float32)
        unet_memory_format: contiguous
    loss:
      class_path: gnnreg.losses.CompositeLoss
      init_args:
        lambda_seg: 1.0
        lambda_chamfer: 1.0
        lambda_norm_inter: 0.01
        lambda_norm_intra: 0.001
        lambda_edge: 5.0
        lambda_disp: 0.1
        lambda_part: 0.0     # the part-aware Chamfer (ours; needs sub-region maps)
        delay_schedule: {kind: delay, center: 3000, scale: 1}
        seg_schedule: {kind: decay, center: 10000, scale: 1000}
        edge_schedule: {kind: decay, center: 10000, scale: 1000}
        use_curvature: true
        kappa_max: 5.0
        displacement_weighting: inverse_length
        disp_reg: true
    pose_stage:
      class_path: gnnreg.model.pose_stage.PoseStage
      init_args:
        mode: none   # the paper's method; rigid / similarity / affine: the classical ICP pose stage (ours)
    phi:
      class_path: gnnreg.registration.phi.Phi
      init_args:
        kind: piecewise_linear   # Sec. 2's interpolator
    optimisation:
      class_path: gnnreg.optimisation.Optimisation
      init_args:
        lr_cnn: 0.0001
        lr_gnn: 0.00005
    reference_landmarks: mesh   # the paper's pairs (v_ref, v_ref + d); image: the reference's own crop (ours)
data:
  class_path: data_modules.VertebraDataModule
  init_args:
    root: data/phantoms
    cache_dir: .cache/gnnreg-paper
    spacing: 0.5
    crop_size: [192, 192, 128]   # (R, A, S) voxels: the paper's 128 x 192 x 192, 128 along S
    margin: 8
    crop_centre: bbox   # the vertebra's bounding-box centre (or: centroid)
    reference_choice: medoid   # the training vertebra the others differ least from after an affine fit (or: random)
    reference_vertices: 6000
    reference_smoothing: 30
    # the phantoms' neighbours above and below are partial stand-ins cut by the image border, not
    # training vertebrae: skip every cut vertebra here (a real dataset's config keeps them)
    max_outside_fraction: 0.0
    split: {train: 24, val: 0, test: 11}   # subjects (normalised): the paper's 24 / 11, no validation set
    seed: 0
    batch_size: 1
    num_workers: 4
