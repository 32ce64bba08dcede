# WeaklySup-BCE's own budget in the cpu profile, merged after configs/baselines/weaklysup_bce.yaml by
# `gnnreg experiment`: twice the profile's steps (its validation curve flattens early; the tables are
# this budget's), validated often enough to draw the convergence figure.
trainer:
  max_steps: 400
  check_val_every_n_epoch: 3
