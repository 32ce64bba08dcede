#!/usr/bin/env bash
# One-shot check of a profile on a GPU machine: a short fit and evaluation of the paper profile,
# with only what `make install` installs (NiftyReg is not, so it is left out), one table at the end.
#
#   benchmarks/gpu_check.sh                                          # cuda, paper profile, 100 steps
#   benchmarks/gpu_check.sh --device cpu --profile smoke --steps 10  # the local dry run
#
# Options: --device cuda|cpu, --profile NAME (configs/NAME.yaml), --steps N (training steps),
# --cases N (phantom cases; the last 2 subjects are the test split), --out DIR (default
# runs/gpu_check/PROFILE; reused phantoms and cache are kept, the fit starts afresh).
#
# Steps: phantoms (1 mm) -> prepare at the profile's spacing -> `gnnreg fit` for --steps steps ->
# model_speed.py (forward time and peak memory, a training step) -> `gnnreg evaluate` of the
# trained model on the 2 test subjects -> registration_speed.py (Ours, VoxelMorph, Affine ICP).
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=cuda PROFILE=paper STEPS=100 CASES=4 OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE=$2; shift 2 ;;
    --profile) PROFILE=$2; shift 2 ;;
    --steps) STEPS=$2; shift 2 ;;
    --cases) CASES=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "error: gpu_check.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
CONFIG=configs/$PROFILE.yaml
[ -f "$CONFIG" ] || { echo "error: $CONFIG: no such profile" >&2; exit 2; }
[ "$CASES" -ge 3 ] || { echo "error: gpu_check.sh: --cases must be at least 3 (2 test subjects)" >&2; exit 2; }
OUT=${OUT:-runs/gpu_check/$PROFILE}
ACCEL=gpu
[ "$DEVICE" = cpu ] && ACCEL=cpu
make install >/dev/null
PY=.venv/bin/python
GNNREG=.venv/bin/gnnreg
export WANDB_MODE=offline
mkdir -p "$OUT"
DATA=(--data.root "$OUT/phantoms" --data.cache_dir "$OUT/cache" --data.num_workers 0
      --data.split "{train: $((CASES - 2)), val: 0, test: 2}")
t0=$(date +%s)
stamp() { echo "==> $1 ($(($(date +%s) - t0)) s)"; }

stamp "phantoms"
[ -f "$OUT/phantoms/dataset.json" ] || $GNNREG phantom --out "$OUT/phantoms" --cases "$CASES" --spacing 1.0
stamp "prepare"
$GNNREG prepare --config "$CONFIG" "${DATA[@]}" >"$OUT/prepare.log" 2>&1 || { tail -30 "$OUT/prepare.log" >&2; exit 1; }
stamp "fit, $STEPS steps"
rm -rf "$OUT/fit"
fit_start=$(date +%s)
$GNNREG fit --config "$CONFIG" "${DATA[@]}" --run_dir "$OUT/fit" --wandb false --trainer.max_steps "$STEPS" \
  --trainer.accelerator "$ACCEL" --trainer.devices 1 --trainer.check_val_every_n_epoch 100000 \
  --trainer.enable_progress_bar false >"$OUT/fit.log" 2>&1 || { tail -30 "$OUT/fit.log" >&2; exit 1; }
fit_s=$(($(date +%s) - fit_start))
stamp "model_speed"
$PY benchmarks/model_speed.py --profiles "$PROFILE" --device "$DEVICE" --paper-train --fit-steps 0 \
  --json "$OUT/model_speed.json" >"$OUT/model_speed.log"
stamp "evaluate"
$GNNREG evaluate --checkpoint "$OUT/fit/checkpoints/last.ckpt" --config "$CONFIG" "${DATA[@]}" \
  --out "$OUT/evaluation" --n-pairs 2 --centre-alignment >"$OUT/evaluate.log" 2>&1 \
  || { tail -30 "$OUT/evaluate.log" >&2; exit 1; }
stamp "registration speed"
$PY benchmarks/registration_speed.py --data "$OUT/phantoms" --profile "$PROFILE" --cache-dir "$OUT/cache" \
  --device "$DEVICE" --n 2 --skip-niftyreg --json "$OUT/registration_speed.json" >"$OUT/registration_speed.log"
stamp "done"

$PY - "$OUT" "$PROFILE" "$DEVICE" "$STEPS" "$fit_s" "$(($(date +%s) - t0))" <<'EOF'
import csv, json, sys
from pathlib import Path

out, profile, device, steps, fit_s, total_s = sys.argv[1:]
speed = json.loads((Path(out) / "model_speed.json").read_text())["after"][profile]
reg = json.loads((Path(out) / "registration_speed.json").read_text())
summary = list(csv.DictReader(open(Path(out) / "evaluation" / "metrics" / "summary.csv")))
rows = [("device", device), ("profile / crop / spacing (mm)", f"{profile} / {speed['crop']} / {speed['spacing_mm']}"),
        ("reference vertices / parameters", f"{speed['vertices']} / {speed['params']}"),
        (f"gnnreg fit, {steps} steps, wall incl. start-up (s)", f"{float(fit_s):.1f}"),
        ("forward (s) / peak memory (GiB)", f"{speed['forward_s']:.3f} / {speed['forward_peak_GiB']:.2f}"),
        ("training step (s) / peak memory (GiB)", f"{speed.get('train_step_s', float('nan')):.3f} / "
                                                  f"{speed.get('peak_GiB', float('nan')):.2f}")]
for r in summary:
    cells = [f"{k} {float(v):.3f}" for k, v in r.items() if k != "method" and v not in ("", None)
             and k.split("_")[0] in ("tre", "dice", "assd", "n")][:6]
    rows.append((f"evaluation: {r['method']}", ", ".join(cells)))
for r in reg["rows"]:
    pairs = ", ".join(f"{k.removeprefix('all_pairs_')} {v:.2f} s" for k, v in r.items() if k.startswith("all_pairs"))
    rows.append((f"registration: {r['method']}", f"{r['time_per_pair_s']:.3f} s/pair, all pairs {pairs}"))
rows.append(("pose stage per vertebra (median, s)", f"{reg['pose_stage_median_s']:.3f}"))
rows.append(("whole check (s)", total_s))
print(f"\n| {profile} profile on {device} | value |\n|---|---|")
for k, v in rows:
    print(f"| {k} | {v} |")
EOF
