# WeaklySup-BCE-SSD baseline, cpu profile:
#   gnnreg fit --config configs/cpu.yaml --config configs/baselines/weaklysup_bce_ssd.yaml
# moving = the reference crop, fixed = each training crop; same data, split, labels and reference.
# Issue 15 diagnosis, measured on 24 phantoms (seed 0, 1 mm) at 88a985f, cpu crop 48x48x32, one
# torch thread; centre alignment: val Dice 61.8 %, TRE-reference 8.67 mm (2 vertebrae).
# Not measured on its own: WeaklySup-BCE's findings apply (zero-initialised heads, BCE at scale 0).
# Issue 15 (527d47e): WeaklySup-BCE's settings (labels smoothed before the warp at [1, 2, 4, 8], a
# fixed intensity window, which the SSD term needs: per-image min/max made the reference's and a
# target's tissue values differ, SSD 0.175 at the identity on one VoxelMorph pair); not trained here.
# With reg_aladin pre-alignment (issue 15, second pass; the profile's 200 steps, at 8889ea7, 2 threads, 15.9 min
# fit + evaluation): val Dice 80.6 % at step 169; test Dice 82.6 % (centre 61.7 %; the issue's 85 % bar not
# met: label scales [1, 2, 4, 8] not re-tuned as VoxelMorph-BCE-SSD's were), TRE-reference 2.80 mm (-62 % vs
# 7.29), TRE-pair 3.07 mm (centre 5.06).
# Label scales [0.5, 1, 2] instead of [1, 2, 4, 8] (see weaklysup_bce.yaml) and 400 steps (issue 15, third pass, at
# 0a07a98 on a 2-core AMD EPYC, fit 19 min partly beside evaluations): validation Dice 33.6 / 83.0 / 65.0 / 81.7 /
# 81.5 / 82.3 / 82.4 % at steps 50 / 101 / 152 / 203 / 254 / 305 / 356 (unsteady at lr 1e-3: the SSD term's first
# steps throw the field off, then it recovers); the last checkpoint (step 400, what `gnnreg experiment` evaluates)
# gave test Dice 85.6 % (80.9 % with [1, 2, 4, 8] at 200 steps), TRE-reference 2.55 mm (-65 % vs 7.29), TRE-pair
# 3.43 mm (centre 5.06). Re-run in the make ablation-all re-run (fitted at b8a4b4d, another 2-core AMD EPYC, 6 min
# alone): validation 70.4 / 83.1 / 81.3 / 82.6 / 84.6 / 65.0 / 85.2 % at steps 50 ... 356 (unsteady), test Dice
# 83.0 %, TRE-reference 3.06 mm, TRE-pair 2.90 mm: the run depends on the machine's CPU kernels by +-2.5 % Dice.
# Hence lr 3e-4, as the other two WeaklySup variants (issue 15, fourth pass, same run): validation 82.0 / 67.2 /
# 82.9 / 82.0 / 83.1 / 83.2 / 83.4 % (steadier over the second half: mean 82.9 % over the last four against 79.4 %),
# test Dice 84.4 % (the issue's 85 % bar missed by 0.6 %), TRE-reference 2.48 mm (-66 %), TRE-pair 3.38 mm. The SSD
# term is its only difference from WeaklySup-BCE (85.3 %, no dips): its first steps throw the field off (the dips at
# steps 50-101 at either lr); its weight was not re-tuned (no time).
run_dir: runs/cpu/weaklysup_bce_ssd
model:
  class_path: gnnreg.baselines.weaklysup.WeaklySupModule
  init_args:
    num_channel_initial: 8               # cpu width; DeepReg/paper scale: 32
    extract_levels: [0, 1, 2, 3]
    label_scales: [0.5, 1, 2]            # voxels at 2 mm; Hu et al.: 0..32 at ~0.5-0.8 mm (header)
    smooth_before_warp: true             # see weaklysup_bce.yaml
    intensity_window: [0.25, 0.75]       # HU -250..1250; see voxelmorph_bce_ssd.yaml
    smoothness: bending
    lambda_smooth: 0.5
    pre_align: affine                    # reg_aladin (NiftyReg defaults) first, as VoxelMorph/Hu et al. (issue 15)
    lr: 0.0003                           # DeepReg default 1e-5 (GPU, many epochs); raised for the cpu budget (header)
    label_loss: bce
    image_loss: ssd
    lambda_label: 1.0
    lambda_image: 1.0
