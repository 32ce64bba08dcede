# Table 3 row "Constant lambda_vox": the voxel segmentation loss weight is a constant instead of the
# decaying arctan schedule. The constant is 1.0, the schedule's amplitude (its value before it
# decays, 0.5 - arctan(-inf)/pi = 1): the segmentation term simply never fades. Unlike the schedule's
# mean over a run, 1.0 does not depend on the profile's run length, so one file serves every profile.
model:
  init_args:
    loss:
      init_args:
        seg_schedule: 1.0
