# WeaklySup-BCE baseline (Hu et al.'s weakly-supervised registration, the paper's main WeaklySup
# row), cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_bce.yaml
# Moving = the reference crop, fixed = each training crop; the same data, split, labels and reference
# as Ours. Departures from DeepReg's defaults, for the cpu profile's coarse grid and short budget: a
# multi-scale BCE over small Gaussian label scales smoothed before the warp (scale 0 alone gives no
# gradient at the identity; large scales blur the boundary), a fixed intensity window, NiftyReg's
# affine pre-alignment and a higher learning rate. Its step budget is
# gnnreg/experiments/budgets/cpu/weaklysup_bce.yaml.
run_dir: runs/cpu/weaklysup_bce
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0.5, 1, 2]            # voxels; Hu et al.: 0..32 on finer grids (larger scales blur the boundary)
    smooth_before_warp: true             # scale 0, or smoothing after the warp, gives no gradient at the identity
    intensity_window: [0.25, 0.75]       # HU -250..1250; per-image min/max differs with air in the crop
    smoothness: bending
    lambda_smooth: 0.5
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. assume
    lr: 0.0003                           # DeepReg default 1e-5 (GPU, many epochs); raised for the cpu budget
    label_loss: bce
    image_loss: none
    lambda_label: 1.0
