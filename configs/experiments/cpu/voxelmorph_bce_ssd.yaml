# VoxelMorph-BCE-SSD's own budget in the cpu profile (issue 15), merged after
# configs/baselines/voxelmorph_bce_ssd.yaml by `gnnreg experiment` / `make ablation-all`.
# Chosen from its validation curve with the reg_aladin pre-alignment, integration_downsize 1 and label
# scales [0.5, 1, 2] (measured on the demo's 24 phantoms, one torch thread beside a second run): val Dice
# 79.0 / 82.8 / 83.9 / 83.4 / 84.0 / 85.0 %, TRE-reference 3.27 / 3.09 / 2.99 / 2.91 / 2.77 / 2.84 mm at
# steps 50 / 101 / 152 / 203 / 254 / 305 (centre alignment 64.3 %, 5.33 mm), still rising slowly at 300,
# so 500 (results/cpu/figures/convergence_voxelmorph_bce_ssd.png).
trainer:
  max_steps: 500
  check_val_every_n_epoch: 3     # ~51 steps: the convergence figure's points
