# VoxelMorph-Dice-NCC baseline (the paper's appendix TRE tables), cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_dice_ncc.yaml
# VoxelMorph-Dice's settings plus a local NCC image term; the same data, split, labels and reference as
# Ours. Its step budget is gnnreg/experiments/budgets/cpu/voxelmorph_dice_ncc.yaml.
run_dir: runs/cpu/voxelmorph_dice_ncc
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
    intensity_window: [0.25, 0.75]       # HU -250..1250; VoxelMorph: per-volume [0, 1]
    label_loss: dice
    image_loss: ncc
    lambda_label: 1.0
    lambda_image: 1.0
    ncc_window: 9
