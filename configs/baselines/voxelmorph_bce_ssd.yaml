# VoxelMorph-BCE-SSD (the paper's main VoxelMorph row) baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_bce_ssd.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# As configured (lr 1e-3) one run diverged: from step 25 the warped reference mask left the crop
# (val Dice 0, TRE ~100 mm) and the BCE sat at 1.05-1.08, the value of an empty warped mask, where
# the clamped log has zero gradient. At VoxelMorph's lr 1e-4 it stays at centre alignment for 200
# steps (val Dice 59-63 %). Cause: BCE of a warped *binary* mask. Almost all of the loss comes from
# voxels whose warped value is exactly 0 or 1 (clamped: no gradient), the gradient from the few
# fractional boundary voxels (weight 1/p up to 1e6): at the start its first-layer gradients are 2e4x
# Dice's, and its direction w.r.t. a translation changes with a 1e-4-voxel change of the field.
# DeepReg's form log(p + 1e-7) gives NaN within 50 steps (bilinear p exceeds 1 by rounding); DeepReg's
# Gaussian-smoothed labels (scales 0,1,2,4,8) left it at 62.4 % after 100 steps; without the unsmoothed
# scale ([1,2,4,8], at 70c31f6, 56x56x32 crop) val Dice stayed 43-46 % (centre 41.3 %) to step 169,
# when the run was stopped for time; VoxelMorph-Dice was at 44-52 % then, so longer runs must decide.
# Not fixed yet.
run_dir: runs/cpu/voxelmorph_bce_ssd
model:
  class_path: gnnreg.baselines.voxelmorph.VoxelMorphModule
  init_args:
    channels: [8, 16, 16, 16, 16, 16]    # cpu widths; paper (official): [16, 32, 32, 32, 32, 32]
    unet_out_channels: 16                # official: 32
    final_conv_channels: [8, 8]          # official: [16, 16]
    integration_steps: 7
    smoothness: gradient
    lambda_smooth: 0.01
    lr: 0.001                            # VoxelMorph default 1e-4; 10x for the cpu budget
    label_loss: bce
    image_loss: ssd
    lambda_label: 1.0
    lambda_image: 1.0
