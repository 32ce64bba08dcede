# The paper's method (Table 3's eight rows start from it): no classical pose stage before the GNN,
# whatever the profile's default (configs/cpu.yaml turns the pose stage on; issue 11). The runner
# applies this file before each paper row's own override.
model:
  init_args:
    pose_init: none
