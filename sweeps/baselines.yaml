# wandb sweep over the appendix TRE tables' baselines (grid, one run per variant, seed 0; add seeds
# to `seed.values` for more). NiftyReg rows train nothing: the run only evaluates reg_f3d (needs
# `make install-baselines`). Usage and environment as in sweeps/ablations.yaml.
program: gnnreg/cli/experiments.py
method: grid
metric:
  name: tre_reference
  goal: minimize
command:
  - ${env}
  - ${interpreter}
  - -m
  - gnnreg.cli.experiments
  - sweep-agent
  - ${args}
parameters:
  name:
    values: [weaklysup_bce, weaklysup_dice, weaklysup_bce_ssd, voxelmorph_bce_ssd, voxelmorph_dice,
             voxelmorph_dice_ssd, voxelmorph_dice_ncc, niftyreg_ssd, niftyreg_nmi]
  seed:
    values: [0]
