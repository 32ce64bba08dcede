# VoxelMorph-BCE-SSD baseline (the paper's appendix TRE tables), cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_bce_ssd.yaml
# Moving = the reference crop, fixed = each training crop; the same data, split, labels and reference
# as Ours. Departures from VoxelMorph's defaults, each for the cpu profile's coarse 2 mm grid:
# the labels are smoothed by small Gaussians before the warp (a warped binary mask has no gradient at
# the identity; smoothing after the warp does not fix that), a fixed intensity window (a per-image
# min/max moves with the air in the crop), a full-resolution velocity field (a half-resolution one misses the
# processes) and NiftyReg's affine pre-alignment, as VoxelMorph and Hu et al. assume pre-aligned pairs.
# Its step budget is gnnreg/experiments/budgets/cpu/voxelmorph_bce_ssd.yaml.
run_dir: runs/cpu/voxelmorph_bce_ssd
model:
  class_path: gnnreg.baselines.voxelmorph.VoxelMorphModule
  init_args:
    channels: [8, 16, 16, 16, 16, 16]    # cpu widths; paper (official): [16, 32, 32, 32, 32, 32]
    unet_out_channels: 16                # official: 32
    final_conv_channels: [8, 8]          # official: [16, 16]
    integration_steps: 7
    integration_downsize: 1              # VoxelMorph: int_downsize 2; a half-resolution field misses the processes
    smoothness: gradient
    lambda_smooth: 0.01
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. assume
    lr: 0.001                            # VoxelMorph default 1e-4; 10x for the cpu budget
    label_loss: bce
    label_scales: [0.5, 1, 2]            # Gaussian sigmas (voxels), smoothed before the warp
    smooth_before_warp: true
    intensity_window: [0.25, 0.75]       # HU -250..1250; VoxelMorph: per-volume [0, 1]
    image_loss: ssd
    lambda_label: 1.0
    lambda_image: 1.0
