# WeaklySup-BCE (the paper's main WeaklySup row) baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_bce.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# At step 50 still at centre alignment (val Dice 61.9 %, TRE 9.17 mm): the zero-initialised output
# heads (our departure from MONAI/DeepReg's kaiming_uniform, for an identity start) give every other
# layer exactly zero gradient at step 1 and tiny ones after. With the reference kaiming_uniform init
# training starts from a random field and was worse than centre alignment at steps 25/50 (val Dice
# 44 % / 39 %). The unsmoothed scale 0 of its BCE has VoxelMorph-BCE-SSD's defect. Not fixed yet.
run_dir: runs/cpu/weaklysup_bce
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0, 1, 2, 4, 8]        # voxels at 2 mm (Hu et al.: 0..32 voxels at ~0.5-0.8 mm)
    smoothness: bending
    lambda_smooth: 0.5
    lr: 0.001                            # DeepReg default 1e-5 (GPU, many epochs); raised for the cpu budget
    label_loss: bce
    image_loss: none
    lambda_label: 1.0
