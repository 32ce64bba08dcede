# VoxelMorph-Dice-NCC baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_dice_ncc.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# Not measured on its own: the Dice label term of VoxelMorph-Dice (plateau of ~100 steps, see there)
# plus local NCC; the shared 200-step budget is kept until its curve is measured.
# Issue 15 (527d47e): VoxelMorph-Dice's settings (Keras he_normal init, the fixed intensity window,
# int_downsize 2); not trained here.
# With reg_aladin pre-alignment and integration_downsize 1 (issue 15, second pass; its 200-step budget, at
# 5026aa2+, 2 threads, 8.3 min fit + evaluation): val Dice 74.8 / 81.1 / 81.4 % at steps 50 / 101 / 152; test
# Dice 84.0 % (centre 61.7 %), TRE-reference 2.89 mm (-60 % vs 7.29), TRE-pair 3.38 mm (centre 5.06).
run_dir: runs/cpu/voxelmorph_dice_ncc
model:
  class_path: gnnreg.baselines.voxelmorph.VoxelMorphModule
  init_args:
    channels: [8, 16, 16, 16, 16, 16]    # cpu widths; paper (official): [16, 32, 32, 32, 32, 32]
    unet_out_channels: 16                # official: 32
    final_conv_channels: [8, 8]          # official: [16, 16]
    integration_steps: 7
    integration_downsize: 1              # VoxelMorph: int_downsize 2; at 2 mm a 4 mm field misses the processes (issue 15)
    smoothness: gradient
    lambda_smooth: 0.01
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. (issue 15)
    lr: 0.001                            # VoxelMorph default 1e-4; 10x for the cpu budget
    intensity_window: [0.25, 0.75]       # HU -250..1250; VoxelMorph: per-volume [0, 1] (issue 15)
    label_loss: dice
    image_loss: ncc
    lambda_label: 1.0
    lambda_image: 1.0
    ncc_window: 9
