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
run_dir: runs/cpu/voxelmorph_dice
model:
  class_path: gnnreg.baselines.voxelmorph.VoxelMorphModule
  init_args:
    channels: [8, 16, 16, 16, 16, 16]    # cpu widths; paper (official): [16, 32, 32, 32, 32, 32]
    unet_out_channels: 16                # official: 32
    final_conv_channels: [8, 8]          # official: [16, 16]
    integration_steps: 7
    smoothness: gradient
    lambda_smooth: 0.01
    lr: 0.001                            # VoxelMorph default 1e-4; 10x for the cpu budget
    label_loss: dice
    image_loss: none
    lambda_label: 1.0
