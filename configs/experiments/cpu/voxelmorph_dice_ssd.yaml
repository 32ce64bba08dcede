# VoxelMorph-Dice-SSD's own budget in the cpu profile (issue 15), merged after
# configs/baselines/voxelmorph_dice_ssd.yaml by `gnnreg experiment` / `make ablation-all`.
# Measured at 70c31f6 (56x56x32 crop, one torch thread, shared 2 cores at load ~10; 8 min fit + evaluation):
# val Dice = centre alignment (41.3 %) to step 67, then 48/46/61/62/71/74 % at steps 101-271, still rising,
# so 300 is a floor, not convergence (results/cpu/figures/convergence_voxelmorph_dice_ssd.png).
# With the pre-alignment (issue 15, second pass at 8889ea7): 80.8 % at step 33 -> 92.8 % at 271, val
# TRE-reference best at step 135 (2.88 mm): the figures above predate it.
trainer:
  max_steps: 300
  check_val_every_n_epoch: 2     # ~34 steps: the convergence figure's points
