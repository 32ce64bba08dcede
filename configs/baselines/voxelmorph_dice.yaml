# VoxelMorph-Dice baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_dice.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
run_dir: runs/cpu/voxelmorph_dice
trainer:
  max_steps: 400                 # this variant's budget (overrides configs/experiments/cpu.yaml's 200)
  check_val_every_n_epoch: 2     # ~34 steps: the convergence figure's points
model:
  class_path: gnnreg.baselines.voxelmorph.VoxelMorphModule
  init_args:
    channels: [8, 16, 16, 16, 16, 16]    # cpu widths; paper (official): [16, 32, 32, 32, 32, 32]
    unet_out_channels: 16                # official: 32
    final_conv_channels: [8, 8]          # official: [16, 16]
    integration_steps: 7
    smoothness: gradient
    lambda_smooth: 0.01
    lr: 0.001
    label_loss: dice
    image_loss: none
    lambda_label: 1.0
