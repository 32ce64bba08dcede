# VoxelMorph-Dice-SSD's own budget in the cpu profile, merged after
# configs/baselines/voxelmorph_dice_ssd.yaml by `gnnreg experiment`: chosen from its validation curve,
# validated often enough to draw the convergence figure.
trainer:
  max_steps: 300
  check_val_every_n_epoch: 2
