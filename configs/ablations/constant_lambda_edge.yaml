# Table 3 row "Constant lambda_edge": the edge length loss weight is a constant instead of the decaying
# arctan schedule; 1.0, the schedule's amplitude, as in constant_lambda_vox.yaml (profile-independent).
model:
  init_args:
    loss:
      init_args:
        edge_schedule: 1.0
