# WeaklySup-Dice baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_dice.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# Measured at 70c31f6 (56x56x32 crop), 170 steps: no plateau but unstable at lr 1e-3 (100x DeepReg's
# 1e-5): val Dice 54 / 4 / 64 / 57 / 47 % at steps 33-169 (centre 41.3 %), TRE-reference 18 mm at the
# collapse; test Dice 41.7 % vs centre 54.0 %, TRE-reference 8.66 mm vs 6.80 mm. Needs a lower lr and a
# longer budget; the shared 200-step budget is kept until that is measured.
# Issue 15, at d602e94 on the demo's phantoms (56x56x32 crop; centre alignment val 64.3 % / 5.53 mm,
# test 61.6 % / 7.46 mm): lr 3e-4 and the fixed intensity window (see voxelmorph_bce_ssd.yaml),
# DeepReg's label loss unchanged (multi-scale Dice, smoothed after the warp). 150 steps (3.1 s/step on
# the loaded machine, 470 s), steps 50/100/150: val Dice 66.0 / 67.0 / 69.2 %, TRE 5.74 / 5.39 /
# 5.78 mm; test 67.0 / 70.6 / 71.2 %, TRE 6.44 / 5.87 / 7.14 mm. Stable (no collapse as at 1e-3)
# and rising, but slow: below the issue's bar (Dice >= 85 %) at any budget measured so far.
# Issue 15, fourth pass: label scales [0, 1, 2] instead of [0, 1, 2, 4, 8] (the BCE variants' finding: Gaussians
# up to 8 voxels barely charge a boundary a voxel off) and 400 steps. Measured in the make ablation-all re-run
# (fitted at b8a4b4d, 2-core AMD EPYC, 6.4 min alone): validation Dice 82.0 / 81.0 / 81.9 / 85.0 / 85.1 / 85.7 / 85.4 %
# at steps 50 / 101 / 152 / 203 / 254 / 305 / 356 (TRE-reference 3.0 / 3.4 / 3.3 / 2.7 / 2.7 / 2.7 / 2.9 mm): steady
# and still rising at lr 3e-4. The last checkpoint (step 400, what `gnnreg experiment` evaluates) gives test Dice 87.4 %
# (the issue's 85 % bar met; 83.1 % with [0, 1, 2, 4, 8] at 200 steps), TRE-reference 2.90 mm (-60 % vs 7.29),
# TRE-pair 3.00 mm (centre 5.06).
run_dir: runs/cpu/weaklysup_dice
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0, 1, 2]              # voxels at 2 mm; Hu et al.: 0..32 at ~0.5-0.8 mm (see weaklysup_bce.yaml)
    smoothness: bending
    lambda_smooth: 0.5
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. (issue 15)
    lr: 0.0003                           # DeepReg default 1e-5 (GPU, many epochs); 1e-3 collapsed (header)
    intensity_window: [0.25, 0.75]       # HU -250..1250; per-image min/max differs with air in the crop
    label_loss: dice
    image_loss: none
    lambda_label: 1.0
