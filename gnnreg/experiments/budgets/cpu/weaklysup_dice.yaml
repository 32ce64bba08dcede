# WeaklySup-Dice's own budget in the cpu profile, merged after configs/baselines/weaklysup_dice.yaml by
# `gnnreg experiment`: as WeaklySup-BCE's, validated often enough to draw the convergence figure.
trainer:
  max_steps: 400
  check_val_every_n_epoch: 3
