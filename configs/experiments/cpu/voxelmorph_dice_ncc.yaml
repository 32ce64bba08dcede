# VoxelMorph-Dice-NCC's own budget in the cpu profile (issue 15), merged after
# configs/baselines/voxelmorph_dice_ncc.yaml by `gnnreg experiment` / `make ablation-all`: the profile's 200
# steps (its local NCC makes a step the dearest of the VoxelMorph variants); validation every 3 epochs
# (~51 steps) draws the convergence figure (results/cpu/figures/convergence_voxelmorph_dice_ncc.png).
trainer:
  max_steps: 200
  check_val_every_n_epoch: 3
