# VoxelMorph-Dice-SSD baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_dice_ssd.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# The Dice label term of VoxelMorph-Dice (plateau of ~100 steps, see there) plus SSD, which does not
# hold it back: budget 300 steps (configs/experiments/cpu/voxelmorph_dice_ssd.yaml), measured at 70c31f6
# (56x56x32 crop): val Dice 41 % -> 74 % at step 271, still rising; test Dice 83.9 % vs centre 54.0 %,
# TRE-reference 7.88 mm vs centre 6.80 mm (worse, as VoxelMorph-Dice).
# Issue 15, at 527d47e on the demo's phantoms (56x56x32 crop; centre alignment val 64.3 % / 5.53 mm,
# test 61.6 % / 7.46 mm), this config (Keras he_normal init, fixed intensity window, int_downsize 2),
# 300 steps, steps 50..300: val Dice 63.8 / 66.9 / 67.4 / 68.6 / 71.7 / 70.9 %, TRE 5.68 / 4.92 /
# 5.37 / 6.38 / 6.71 / 5.67 mm; test 64.7 / 65.9 / 67.3 / 69.9 / 72.5 / 73.7 %, TRE 7.61 / 6.78 /
# 7.17 / 7.78 / 10.64 / 6.89 mm. As VoxelMorph-Dice: Dice rises, TRE-reference stays at centre
# alignment's (SSD does not hold the interior); below the issue's bar at this budget.
# With reg_aladin pre-alignment and integration_downsize 1 (issue 15, second pass; its 300-step budget, at
# 8889ea7, 2 threads, 11 min fit + evaluation): val Dice 80.8 % at step 33 -> 92.8 % at 271, val
# TRE-reference best at step 135 (2.88 mm), 3.97 mm at 271; test Dice 91.8 % (centre 61.7 %), TRE-reference
# 4.07 mm (-44 % vs 7.29), TRE-pair 3.13 mm (centre 5.06).
run_dir: runs/cpu/voxelmorph_dice_ssd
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
    image_loss: ssd
    lambda_label: 1.0
    lambda_image: 1.0
