# The paper's method (Table 3's eight rows start from it): no classical pose stage before the GNN
# and no part-aware Chamfer, whatever the profile's default (configs/cpu.yaml turns both on; issue
# 11). The runner applies this file before each paper row's own override.
model:
  init_args:
    pose_init: none
    lambda_part: 0.0
