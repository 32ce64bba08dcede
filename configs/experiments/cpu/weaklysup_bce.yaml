# weaklysup_bce's own budget in the cpu profile (issue 15), merged after configs/baselines/weaklysup_bce.yaml by
# `gnnreg experiment` / `make ablation-all`. WeaklySup's LocalNet costs ~3.6 s a step here (2.0 GHz 2-core
# Xeon, 2 threads: 2.4x VoxelMorph's), so the profile's 200 steps are kept; validation every 3 epochs
# (~51 steps) draws the convergence figure (results/cpu/figures/convergence_weaklysup_bce.png).
trainer:
  max_steps: 200
  check_val_every_n_epoch: 3
