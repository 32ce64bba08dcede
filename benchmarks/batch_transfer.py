"""One plan onto many CTs, timed: one source onto ``--targets`` phantom targets as one
``gnnreg transfer`` command, against separate ``gnnreg transfer`` calls (``--separate`` of them
measured, their mean extrapolated to every target), every ordered pair of ``--pairs`` CTs as one
``gnnreg correspond`` command, and NiftyReg ``reg_f3d`` (SSD) per pair on the same vertebra crops
the network sees (``--niftyreg`` pairs measured).

    python benchmarks/batch_transfer.py [--checkpoint CKPT] [--targets 100] [--pairs 50]

Every command runs as a fresh process (start-up included) with the inference cache off, so each
CT's inference is paid; wall times are of the whole command. The phantoms (2 mm) are written once
into ``--work`` and reused. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _gnnreg(*args: str) -> float:
    """Wall seconds of one ``gnnreg`` command (a fresh process); raises on a non-zero status."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WANDB_MODE": "offline"}
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "gnnreg.cli", *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"gnnreg {' '.join(args[:3])} ... exited {res.returncode}: {res.stderr[-1500:]}")
    return wall


def _centroids(root: Path, name: str, out: Path) -> Path:
    from data_modules.io import load_volume
    from gnnreg import SUBREGIONS
    from gnnreg.mesh import frames
    from gnnreg.registration.points_io import PointSet, write_points

    sub = load_volume(root / "subregions" / f"{name}.nii.gz", labels=True)
    pts = np.stack([frames.apply_affine(sub.affine, np.argwhere(sub.array == i + 1).mean(axis=0)) for i in range(10)])
    write_points(out, PointSet(list(SUBREGIONS), pts))
    return out


def _niftyreg_pairs(checkpoint: Path, root: Path, names: list[str], work: Path) -> list[float]:
    """Seconds of reg_f3d (SSD, one thread) + its point transfer per pair, on the network's crops."""
    from data_modules.io import load_volume, save_nifti
    from gnnreg.baselines import niftyreg as nr
    from gnnreg.registration.inference import load_model, prepare_crop, vertebra_centre

    model = load_model(checkpoint)
    crops = {}
    for name in names:
        image = load_volume(root / "images" / f"{name}.nii.gz")
        centre = vertebra_centre(load_volume(root / "labels" / f"{name}.nii.gz", labels=True), "L3", "verse",
                                 model.config.crop_centre)
        crop, affine = prepare_crop(image, centre, model.config)
        crops[name] = work / f"crop_{name}.nii.gz"
        save_nifti(crop.astype(np.float32), affine, crops[name])
    times = []
    for a, b in zip(names[:-1], names[1:], strict=True):
        t0 = time.perf_counter()
        result = nr.register_f3d(crops[a], crops[b], work / f"nr_{a}_{b}", similarity="ssd", threads=1)
        field = nr.DeformationField.load(result.deformation)
        field.sample(field.clamp(np.zeros((10, 3))), outside="nan")  # the points' carry, near the crop centre
        times.append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped model")
    p.add_argument("--targets", type=int, default=100, help="targets of the one-source run")
    p.add_argument("--pairs", type=int, default=50, help="CTs of the all-ordered-pairs run (0: skip)")
    p.add_argument("--separate", type=int, default=3, help="separate transfer calls measured")
    p.add_argument("--niftyreg", type=int, default=3, help="NiftyReg pairs measured (0: skip)")
    p.add_argument("--work", type=Path, default=Path("runs/bench_batch"))
    args = p.parse_args(argv)
    from data_modules.phantoms import write_phantom_dataset
    from gnnreg.models import resolve_checkpoint

    checkpoint = resolve_checkpoint(args.checkpoint).resolve()
    n = max(args.targets + 1, args.pairs, args.niftyreg + 1)
    root = (args.work / f"phantoms_{n}").resolve()
    if not (root / "dataset.json").is_file():
        t0 = time.perf_counter()
        write_phantom_dataset(root, n, seed=7, spacing=2.0, progress=True)
        print(f"wrote {n} phantoms in {time.perf_counter() - t0:.0f} s")
    names = [f"phantom_{i:03d}" for i in range(n)]
    points = _centroids(root, names[0], args.work / "source_points.csv")
    source = ["--source", str(root / "images" / f"{names[0]}.nii.gz"), "--source-labels",
              str(root / "labels" / f"{names[0]}.nii.gz"), "--source-vertebra", "L3"]
    common = ["--checkpoint", str(checkpoint), "--no-cache", "--points", str(points)]
    rows = []
    targets = args.work / "targets.csv"
    targets.write_text("image,labels,vertebra\n" + "".join(
        f"{root / 'images' / t}.nii.gz,{root / 'labels' / t}.nii.gz,L3\n" for t in names[1:args.targets + 1]))
    wall = _gnnreg("transfer", *common, *source, "--target", str(targets), "--out", str(args.work / "one_to_many"))
    rows.append((f"one source -> {args.targets} targets, one command", wall, wall / args.targets, "measured"))
    sep = [_gnnreg("transfer", *common, *source, "--target", str(root / "images" / f"{t}.nii.gz"), "--target-labels",
                   str(root / "labels" / f"{t}.nii.gz"), "--target-vertebra", "L3",
                   "--out", str(args.work / f"separate_{t}.csv")) for t in names[1:args.separate + 1]]
    per = float(np.mean(sep))
    rows.append((f"one source -> {args.targets} targets, separate transfer calls", per * args.targets, per,
                 f"{args.separate} calls measured ({', '.join(f'{s:.1f}' for s in sep)} s), x {args.targets}"))
    if args.pairs >= 2:
        pts = args.work / "points"
        pts.mkdir(parents=True, exist_ok=True)
        for name in names[:args.pairs]:
            _centroids(root, name, pts / f"{name}.csv")
        listing = args.work / "pairs.csv"
        listing.write_text("image,labels,vertebra\n" + "".join(
            f"{root / 'images' / t}.nii.gz,{root / 'labels' / t}.nii.gz,L3\n" for t in names[:args.pairs]))
        n_pairs = args.pairs * (args.pairs - 1)
        wall = _gnnreg("correspond", "--checkpoint", str(checkpoint), "--no-cache", "--images", str(listing),
                       "--points", str(pts), "--out", str(args.work / "pairs"))
        rows.append((f"all {n_pairs} ordered pairs of {args.pairs}, one command", wall, wall / n_pairs, "measured"))
        rows.append((f"all {n_pairs} ordered pairs of {args.pairs}, separate transfer calls", per * n_pairs, per,
                     "extrapolated from the separate calls"))
    if args.niftyreg:
        try:
            nr_times = _niftyreg_pairs(checkpoint, root, names[:args.niftyreg + 1], args.work)
            nr = float(np.mean(nr_times))
            rows.append((f"NiftyReg reg_f3d SSD x {args.targets} pairs (1 thread, network crops)", nr * args.targets,
                         nr, f"{len(nr_times)} pairs measured ({', '.join(f'{s:.1f}' for s in nr_times)} s)"))
        except Exception as exc:  # noqa: BLE001 -- NiftyReg is optional: say why it is missing
            print(f"NiftyReg skipped: {str(exc).splitlines()[0]}")
    print(f"\n{checkpoint}; {os.cpu_count()} CPU(s)\n")
    print("| run | wall (s) | per target / pair (s) | how |\n|---|---|---|---|")
    for name, wall, each, how in rows:
        print(f"| {name} | {wall:.1f} | {each:.2f} | {how} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
