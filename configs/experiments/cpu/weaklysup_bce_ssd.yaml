# weaklysup_bce_ssd's own budget in the cpu profile (issue 15), merged after configs/baselines/weaklysup_bce_ssd.yaml by
# `gnnreg experiment` / `make ablation-all`. 400 steps with label scales [0.5, 1, 2] (issue 15, third pass: 200
# steps with [1, 2, 4, 8] stayed under 85 % Dice; see the baseline's header; the validation Dice is flat at
# 82-83 % from step 152), 6 min alone on a 2-core AMD EPYC (~0.9 s a step, 2 threads; LocalNet's full-resolution
# 7^3 kernels: see weaklysup_bce.yaml); validation every 3 epochs
# (~51 steps) draws the convergence figure (results/cpu/figures/convergence_weaklysup_bce_ssd.png).
trainer:
  max_steps: 400
  check_val_every_n_epoch: 3
