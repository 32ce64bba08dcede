# VoxelMorph-BCE-SSD (the paper's main VoxelMorph row) baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/voxelmorph_bce_ssd.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15, measured on the demo's 24 phantoms (seed 0, 1 mm; 17 train / 2 val / 5 test vertebrae),
# cpu crop 56x56x32, one torch thread on a loaded 2-core machine, at a3d6784 + this change.
# Centre alignment: val Dice 64.3 %, TRE-reference 5.53 mm; test 61.7 %, 7.46 mm.
# Why it did not learn (as configured before: val/test Dice at centre alignment after 600 steps):
# 1. BCE of a warped *binary* mask: at the identity every warped value is exactly 0 or 1, where the
#    clamped BCE has zero derivative, so the label term gives the field no gradient at all at the
#    start, later only through the few fractional boundary voxels (weight 1/p up to 1e6). On one
#    training pair 60 steps moved Dice 58.6 -> 58.8 %; label loss stuck at 0.57. Fix (our departure:
#    VoxelMorph has no BCE term, DeepReg smooths *after* the warp): both masks Gaussian-smoothed at
#    label_scales *before* the warp (smooth_before_warp): same pair, 60 steps -> 89.3 %.
# 2. Per-image min/max intensity scaling: a crop's minimum is 0.0 with air or scanner padding in it
#    and 0.25 without, so the same tissue differs between reference and target (SSD 0.175 at the
#    identity on that pair): fixed intensity_window [0.25, 0.75] of the prepared [0, 1] (= HU -250..1250).
# 3. torch's default conv init (VoxelMorph's PyTorch port / MONAI) starves the first layers; the
#    original Keras VoxelMorph's he_normal (module default init: keras) took the pair to 86.6 % in 60
#    steps, torch's to 64.8 %.
# Tried on the full training set, 300 steps (val / test Dice %, TRE mm): scales [1,2,4] 71.2/72.7,
# 5.11/7.19; [2,4,8] 68.4/70.8, 5.69/6.51; lambda_image 10 67.5/68.2, 6.26/6.89; lr 3e-3 diverged
# at step ~180 (mask left the crop); integration_downsize 2 (VoxelMorph's int_downsize) 68.5/68.0,
# 4.85/6.28 at 0.70x the step time: kept.
# This config, 800 steps (540 s, loaded machine): val Dice 63.8 / 58.7 / 65.3 / 68.9 / 73.2 / 70.2 /
# 75.2 / 73.5 / 74.0 % at steps 84..764 (TRE 4.5-5.3 mm from step 339), flat from ~425, so the
# profile's 600 steps are kept. Test: step 425 Dice 74.7 %, TRE-reference 5.19 mm (-30 %); step 800
# 77.7 %, 5.64 mm (-24 %); TRE-pair 7.0 / 6.5 mm vs centre 5.06 mm (worse). Below the issue's bar
# (Dice >= 85 %) and TRE -30 % only at step 425: it learns now, but the curve is flat at ~74 % val
# from step ~425 (causes beyond 1-3 not found yet; two val vertebrae make single points noisy).
# As shipped (the profile's 600 steps, 521 s fit on the loaded machine, one thread, at 5dc823c): val
# Dice 58.4 / 70.3 / 71.1 %, TRE 6.90 / 5.75 / 4.83 mm at steps 169 / 339 / 509; test Dice 77.8 %
# (centre 61.7 %), TRE-reference 4.80 mm (-36 % vs 7.46 mm: the issue's TRE bar met, its Dice bar
# of 85 % not), TRE-pair 6.87 mm (centre 5.06 mm: worse).
# Second pass (issue 15, at 61df0a7): it underfit, not overfit -- train Dice ~ val Dice ~ 70 % at 300
# steps -- and most of what was missing is pose, as for Ours (issue 11). reg_aladin's affine alone
# (reference crop -> target crop, NiftyReg defaults, no network) gives test Dice 76.4 %, TRE-reference
# 3.66 mm (val 80.8 % / 3.11 mm) against centre alignment's 61.6 % / 7.29 mm. Hence pre_align: affine
# (the affine step VoxelMorph's and Hu et al.'s pipelines put before the network; the network sees the
# reference resampled through it). 300 steps each, test Dice / TRE-reference / TRE-pair (centre 5.06):
#   pre-alignment, integration_downsize 2, scales [1, 2, 4]:   80.2 % / 3.54 / 4.23 mm
#   + integration_downsize 1 (field on the 2 mm crop grid):     82.5 % / 3.10 / 3.92 mm
#   + label scales [0.5, 1, 2] instead (downsize 2):            80.7 % / 3.10 / 4.45 mm
#   reg_aladin -speeeeed (2.3 s instead of 8.5 s per pair):     78.8 % / 3.64 mm (affine alone 75.1 / 4.06)
# Both changes together (this config): val Dice 85.0 % at step 305 (table in
# configs/experiments/cpu/voxelmorph_bce_ssd.yaml), against 81.1 % for pre-alignment alone.
# As shipped (its 500-step cpu budget, `gnnreg experiment run voxelmorph_bce_ssd`, 2 threads, 15.5 min fit +
# evaluation at 8889ea7 on a 2.0 GHz 2-core Xeon): val Dice 85.3 % at step 458; test Dice 86.7 % (centre
# 61.7 %), TRE-reference 3.34 mm (-54 % vs 7.29 mm), TRE-pair 3.59 mm (centre 5.06 mm): both of the issue's
# bars met.
run_dir: runs/cpu/voxelmorph_bce_ssd
model:
  class_path: gnnreg.baselines.voxelmorph.VoxelMorphModule
  init_args:
    channels: [8, 16, 16, 16, 16, 16]    # cpu widths; paper (official): [16, 32, 32, 32, 32, 32]
    unet_out_channels: 16                # official: 32
    final_conv_channels: [8, 8]          # official: [16, 16]
    integration_steps: 7
    integration_downsize: 1              # VoxelMorph: int_downsize 2; at 2 mm a 4 mm field misses the processes (header)
    smoothness: gradient
    lambda_smooth: 0.01
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. (issue 15)
    lr: 0.001                            # VoxelMorph default 1e-4; 10x for the cpu budget
    label_loss: bce
    label_scales: [0.5, 1, 2]            # Gaussian sigmas (voxels), smoothed before the warp (header)
    smooth_before_warp: true
    intensity_window: [0.25, 0.75]       # HU -250..1250 (header); VoxelMorph: per-volume [0, 1]
    image_loss: ssd
    lambda_label: 1.0
    lambda_image: 1.0
