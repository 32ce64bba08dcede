# VoxelMorph-Dice's own budget in the cpu profile, merged after configs/baselines/voxelmorph_dice.yaml
# by `gnnreg experiment` (by hand: add --config gnnreg/experiments/budgets/cpu/voxelmorph_dice.yaml):
# chosen from its validation curve, validated often enough to draw the convergence figure.
trainer:
  max_steps: 400
  check_val_every_n_epoch: 2
