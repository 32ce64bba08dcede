# VoxelMorph-Dice's own budget in the cpu profile (issue 15), merged after configs/baselines/voxelmorph_dice.yaml
# by `gnnreg experiment` / `make ablation-all` (by hand: add --config configs/experiments/cpu/voxelmorph_dice.yaml).
# Chosen from its validation curve (results/cpu/figures/convergence_voxelmorph_dice.png): identity for ~100
# steps, then rising; measured at 70c31f6 (56x56x32 crop) val Dice 41 % -> 78 % at step 373, still rising, so
# 400 is a floor, not convergence. 8.5 min fit + evaluation, one torch thread, on the shared 2 cores at load ~10.
# With the pre-alignment (issue 15, second pass at 8889ea7) the curve starts at 80.8 % (step 33) and reaches
# 94.6 % at step 373, while val TRE-reference worsens from 2.76 mm (step 67) to 4.0 mm: the figures above predate it.
trainer:
  max_steps: 400
  check_val_every_n_epoch: 2     # ~34 steps: the convergence figure's points
