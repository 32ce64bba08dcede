# VoxelMorph-Dice-NCC's own budget in the cpu profile, merged after
# configs/baselines/voxelmorph_dice_ncc.yaml by `gnnreg experiment`: the profile's steps (its local NCC
# makes a step the dearest of the VoxelMorph variants), validated often enough for the convergence figure.
trainer:
  max_steps: 200
  check_val_every_n_epoch: 3
