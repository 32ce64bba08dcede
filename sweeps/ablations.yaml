# wandb sweep over Table 3: every ablation row x seeds 0 and 1 (a grid).
#   wandb sweep sweeps/ablations.yaml        # prints the sweep id
#   wandb agent <entity>/<project>/<id>      # run from the repository root with the venv active
# Each run is `gnnreg experiment sweep-agent --name=<name> --seed=<seed>` (python -m gnnreg.cli.experiments
# is the same program, not depending on which `gnnreg` is on PATH): it fits and evaluates into
# results/<profile>/<name>/seed<k>/ exactly as `make ablation-all` does, skipping finished runs.
# Profile, data and results locations come from the environment: GNNREG_PROFILE (default cpu),
# GNNREG_DATA_ROOT, GNNREG_CACHE_DIR, GNNREG_RESULTS. Then `gnnreg experiment aggregate --profile P`.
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
    values: [ours, variable_ref, no_normal_features, constant_lambda_vox, classical_chamfer, laplacian,
             no_disp_reg, constant_lambda_edge, ours_global, ours_pose, ours_pose_part]
  seed:
    values: [0, 1]
