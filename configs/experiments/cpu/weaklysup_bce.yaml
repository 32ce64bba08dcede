# weaklysup_bce's own budget in the cpu profile (issue 15), merged after configs/baselines/weaklysup_bce.yaml by
# `gnnreg experiment` / `make ablation-all`. At the profile's 200 steps (measured at 8889ea7) it reached test
# Dice 82.2 %, under the issue's 85 % bar, with an unsteady validation Dice (71 / 81 / 74 % at steps 50 / 101 /
# 152); 400 steps tested whether the budget is what is missing, and it is not (at 79e64c1, AMD EPYC, 2 threads,
# partly beside other runs, fit 26 min): validation Dice 81.3 / 80.1 / 81.7 / 81.0 / 80.2 / 79.9 / 80.3 % at steps
# 50 / 101 / 152 / 203 / 254 / 305 / 356 (flat from step 50; TRE-reference 3.1-3.8 mm against centre alignment's
# 5.33), test Dice 83.2 %, TRE-reference 2.50 mm, TRE-pair 3.45 mm. Kept at 400 because the tables are that run's;
# 200 steps would reach the same plateau in half the time. With label scales [0.5, 1, 2] and lr 3e-4 (issue 15, fourth pass) the
# curve is as flat (test Dice 85.3 % at step 400, see the baseline's header); 400 steps are kept. A step costs ~3.6 s on a 2.0 GHz 2-core Xeon
# (2 threads, 2.4x VoxelMorph's): MONAI's LocalNet keeps DeepReg's 7^3 kernels in its full-resolution block,
# and their two 8 -> 8 convolutions alone take ~1.3 s of a 2.5 s one-thread forward + backward on an AMD EPYC.
# Validation every 3 epochs (~51 steps) draws the convergence figure
# (results/cpu/figures/convergence_weaklysup_bce.png).
trainer:
  max_steps: 400
  check_val_every_n_epoch: 3
