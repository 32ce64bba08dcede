# WeaklySup-BCE (the paper's main WeaklySup row) baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_bce.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# At step 50 still at centre alignment (val Dice 61.9 %, TRE 9.17 mm): the zero-initialised output
# heads (our departure from MONAI/DeepReg's kaiming_uniform, for an identity start) give every other
# layer exactly zero gradient at step 1 and tiny ones after. With the reference kaiming_uniform init
# training starts from a random field and was worse than centre alignment at steps 25/50 (val Dice
# 44 % / 39 %). The unsmoothed scale 0 of its BCE has VoxelMorph-BCE-SSD's defect (zero gradient at
# the identity; see configs/baselines/voxelmorph_bce_ssd.yaml and test_baselines.py).
# Issue 15, at 527d47e on the demo's phantoms (56x56x32 crop; centre alignment val 64.3 % / 5.53 mm,
# test 61.6 % / 7.46 mm, 4 training crops 56.3 % / 7.78 mm): VoxelMorph-BCE-SSD's fixes, our
# departure from DeepReg (which smooths both labels after the warp at scales 0..32): labels smoothed
# before the warp at [1, 2, 4, 8] (scale 0 dropped: no gradient) and a fixed intensity window.
# 200 steps (2.3 s/step on the loaded machine, 457 s), steps 50/100/150/200: val Dice 60.9 / 68.2 /
# 65.4 / 60.6 %, TRE 5.62 / 5.12 / 5.00 / 6.24 mm (no clear gain on the two val vertebrae); test
# 69.6 / 66.6 / 76.4 / 69.8 %, 5.59 / 6.49 / 4.17 / 4.81 mm; training crops 67.2 / 61.3 / 68.0 /
# 68.1 %, 5.42 / 7.53 / 4.77 / 4.51 mm. It learns (TRE below centre alignment on test and train
# from step 50) but is noisy at lr 1e-3 and far from the issue's 85 %; a longer budget and a lower
# lr were not tried (no time).
# With reg_aladin pre-alignment (issue 15, second pass; the profile's 200 steps, at 8889ea7, 2 threads beside
# the test suite, 28.6 min fit + evaluation, ~3.6 s a step alone): val Dice 71.4 / 80.9 / 74.3 % at steps
# 50 / 101 / 152 (unsteady at lr 1e-3); test Dice 82.2 % (centre 61.7 %; the issue's 85 % bar not met),
# TRE-reference 2.51 mm (-66 % vs 7.29), TRE-pair 2.93 mm (centre 5.06): the best TRE of the learning baselines.
# Twice the budget (400 steps, configs/experiments/cpu/weaklysup_bce.yaml, at 79e64c1 on an AMD EPYC) does not reach
# the bar either: validation Dice flat at 80-82 % from step 50, test Dice 83.2 %, TRE-reference 2.50 mm, TRE-pair 3.45.
# The plateau is not the budget but the label scales: a BCE averaged over Gaussians up to 8 voxels (16 mm) barely
# charges a boundary a voxel off. With VoxelMorph-BCE-SSD's [0.5, 1, 2] the same 200 steps give val Dice 74.3 / 80.8 /
# 84.1 % at steps 50 / 101 / 152, still rising, test Dice 84.0 %, TRE-reference 2.54 mm, TRE-pair 3.45 mm (one-off fit
# at 79e64c1). 400 steps with [0.5, 1, 2] at lr 1e-3 (at 0a07a98): val Dice 74.3 / 80.8 / 84.1 / 78.3 / 82.0 / 81.1 /
# 83.9 % at steps 50-356 (unsteady), test Dice 83.7 %, TRE-reference 2.54 mm, TRE-pair 3.30 mm. Hence lr 3e-4 with
# [0.5, 1, 2] (issue 15, fourth pass). Measured in the make ablation-all re-run (fitted at b8a4b4d, 2-core AMD EPYC,
# 400 steps, 48 min wall beside other runs): validation Dice 83.0 / 74.7 / 81.9 / 81.0 / 80.5 / 81.8 / 80.7 % at steps
# 50 / 101 / 152 / 203 / 254 / 305 / 356 (TRE-reference 2.7-4.9 mm): lr 3e-4 does not steady it, the curve is flat
# from step 50 as at 1e-3. The last checkpoint (step 400, what `gnnreg experiment` evaluates) gives test Dice 85.3 %
# (the issue's 85 % bar met, narrowly: 83.7 % at lr 1e-3), TRE-reference 2.35 mm (-68 % vs centre alignment's 7.29), TRE-pair 3.36 mm (5.06).
run_dir: runs/cpu/weaklysup_bce
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0.5, 1, 2]            # voxels at 2 mm; Hu et al.: 0..32 at ~0.5-0.8 mm (header: 4, 8 blur the boundary)
    smooth_before_warp: true             # header: scale 0 / smoothing after the warp give no gradient
    intensity_window: [0.25, 0.75]       # HU -250..1250; per-image min/max differs with air in the crop
    smoothness: bending
    lambda_smooth: 0.5
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. (issue 15)
    lr: 0.0003                           # DeepReg default 1e-5 (GPU, many epochs); raised for the cpu budget (header)
    label_loss: bce
    image_loss: none
    lambda_label: 1.0
