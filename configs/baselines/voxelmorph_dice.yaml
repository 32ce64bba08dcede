# VoxelMorph-Dice baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_dice.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# Learns after a plateau: val Dice equals centre alignment at steps 50 and 100, 66.6 % at 150. At the
# start the output convolution is N(0, 1e-5) (the official init) and the first layers' gradients are
# 1e-9..2e-8, at or below Adam's epsilon (1e-8), so only the output layer moves until it has grown;
# the shared 200-step budget ended as learning began. Budget: 400 steps in the cpu profile
# (configs/experiments/cpu/voxelmorph_dice.yaml), measured at 70c31f6 (56x56x32 crop): val Dice 41 %
# (centre 41.3 %) -> 78 % at step 373, still rising (~1.5 points per 34 steps), so not converged; test Dice 85.3 % vs centre 54.0 %, but TRE-reference 7.81 mm vs centre 6.80 mm:
# one whole-vertebra label constrains the surface only, and the field roughens (mean squared gradient
# 0.27-0.39 over the last 80 steps). 8.5 min fit + evaluation on the loaded machine, one thread.
# Issue 15, at 527d47e on the demo's phantoms (56x56x32 crop; centre alignment val 64.3 % / 5.53 mm,
# test 61.6 % / 7.46 mm): the plateau above came from torch's default conv init; the module now
# defaults to the original Keras VoxelMorph's he_normal (init: keras), and the per-image min/max
# scaling is replaced by a fixed window (see voxelmorph_bce_ssd.yaml). 300 steps, steps 50..300:
# with the window, full-resolution integration: val Dice 65.8 / 64.8 / 70.2 / 70.7 / 73.9 / 76.1 %,
# TRE 5.21 / 6.11 / 5.60 / 5.81 / 7.18 / 7.27 mm; test at 300: 77.4 %, 8.96 mm. With VoxelMorph's
# int_downsize 2 as well (this config): val 66.0 / 63.8 / 68.6 / 69.3 / 72.3 / 72.1 %, TRE 5.11 /
# 5.97 / 5.01 / 5.89 / 6.65 / 5.66 mm; test at 300: 73.6 %, 7.33 mm. No plateau now, and Dice beats
# centre alignment, but TRE-reference does not improve on it: the single whole-vertebra label
# fixes the surface only and the field roughens as it fits it (gradient smoothness 0.14-0.41 at
# step 300). Below the issue's bar (Dice >= 80 %, TRE -30 %) at this budget.
# With reg_aladin pre-alignment and integration_downsize 1 (issue 15, second pass; its 400-step budget, at
# 8889ea7, 2 threads beside the test suite, 30 min fit + evaluation): val Dice 80.8 % at step 33 -> 94.6 % at
# 373, val TRE-reference best at step 67 (2.76 mm) and 4.0-4.3 mm from step 237; test Dice 94.2 % (centre
# 61.7 %), TRE-reference 4.78 mm (-34 % vs 7.29; the affine alone gives 3.66), TRE-pair 3.59 mm (centre
# 5.06): a Dice-only field slides tissue inside the single whole-vertebra label.
run_dir: runs/cpu/voxelmorph_dice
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
    image_loss: none
    lambda_label: 1.0
