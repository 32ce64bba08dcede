# VoxelMorph-BCE-SSD's own budget in the cpu profile, merged after
# configs/baselines/voxelmorph_bce_ssd.yaml by `gnnreg experiment`: chosen from its validation curve
# (still rising slowly at the profile's budget), validated often enough to draw the convergence figure.
trainer:
  max_steps: 500
  check_val_every_n_epoch: 3
