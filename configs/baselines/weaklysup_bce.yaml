# WeaklySup-BCE (the paper's main WeaklySup row) baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_bce.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
run_dir: runs/cpu/weaklysup_bce
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0, 1, 2, 4, 8]        # voxels at 2 mm (Hu et al.: 0..32 voxels at ~0.5-0.8 mm)
    smoothness: bending
    lambda_smooth: 0.5
    lr: 0.001
    label_loss: bce
    image_loss: none
    lambda_label: 1.0
