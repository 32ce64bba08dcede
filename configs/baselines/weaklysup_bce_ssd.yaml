# WeaklySup-BCE-SSD baseline (the paper's appendix TRE tables), cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_bce_ssd.yaml
# WeaklySup-BCE's settings plus an SSD image term on the windowed intensities; the same data, split,
# labels and reference as Ours. Its step budget is gnnreg/experiments/budgets/cpu/weaklysup_bce_ssd.yaml.
run_dir: runs/cpu/weaklysup_bce_ssd
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0.5, 1, 2]            # voxels; Hu et al.: 0..32 on finer grids
    smooth_before_warp: true             # see weaklysup_bce.yaml
    intensity_window: [0.25, 0.75]       # HU -250..1250; see voxelmorph_bce_ssd.yaml
    smoothness: bending
    lambda_smooth: 0.5
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. assume
    lr: 0.0003                           # DeepReg default 1e-5 (GPU, many epochs); raised for the cpu budget
    label_loss: bce
    image_loss: ssd
    lambda_label: 1.0
    lambda_image: 1.0
