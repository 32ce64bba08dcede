"""``gnnreg demo``: the main job on embedded data, end to end.

generate phantom CTs -> prepare -> train "Ours" three times: the paper's method (no pose stage), the
profile's default with the classical pose stage ("Ours + pose init"; "Ours + pose + part"
when the profile also turns the part-aware Chamfer on), and that default given the vertebra masks
too ("Ours + masks", ``configs/ablations/with_masks.yaml``: a row on each track) -> optionally
train one learning baseline
(``--baseline``) -> evaluate them, NiftyReg-SSD and -NMI (when the binaries are installed), Affine
ICP on the U-Net's masks and on the label masks, and the centre-alignment floor, on the same
held-out phantoms and pairs -> print the paper's tables and the paired t-tests of each Ours row
against every other row. Re-running resumes: finished trainings are not repeated
(``--ckpt_path last``) and existing phantoms are reused.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DESCRIPTION = "the main job on embedded data: phantoms -> prepare -> train -> evaluate -> tables"


#: the row label of the demo's mask-conditioned model (configs/ablations/with_masks.yaml)
MASK_LABEL = "Ours + masks"


def _step(msg: str) -> float:
    print(f"\n==> {msg}", flush=True)
    return time.perf_counter()


def _fit(config_args: list[str], data: list[str], run_dir: Path, extra: list[str]) -> Path:
    from gnnreg.experiments.runs import run_lightning

    args = ["fit", *config_args, *data, "--run_dir", str(run_dir), *extra]
    if (run_dir / "checkpoints" / "last.ckpt").is_file():
        args += ["--ckpt_path", "last"]  # resume, or return at once when it had finished
    run_lightning(args)
    return run_dir / "checkpoints" / "last.ckpt"


def _default_label(config: Path) -> str | None:
    """The Table 3 label of the profile's own default, or None when that is the paper's method."""
    from gnnreg.config_files import merged_config

    model = merged_config(config)["model"]["init_args"]
    pose = ((model.get("pose_stage") or {}).get("init_args") or {}).get("mode", "none")
    if pose == "none":
        return None
    part = ((model.get("loss") or {}).get("init_args") or {}).get("lambda_part", 0.0)
    return "Ours + pose + part" if float(part) > 0 else "Ours + pose init"


def cmd_demo(argv: list[str]) -> int:
    from data_modules.phantoms import write_phantom_dataset
    from gnnreg.cli.data import cmd_prepare
    from gnnreg.experiments.evaluate_checkpoints import print_report, run_evaluation

    p = argparse.ArgumentParser(prog="gnnreg demo", description=DESCRIPTION)
    p.add_argument("--profile", default="cpu", help="configs/<profile>.yaml (cpu, paper, smoke)")
    p.add_argument("--data", type=Path, default=Path("data/phantoms"), help="phantom folder (made if missing)")
    p.add_argument("--cases", type=int, default=24)
    p.add_argument("--spacing", type=float, default=1.0, help="phantom voxel size (mm)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--baseline", default="none",
                   help="also train and evaluate a learning baseline, configs/baselines/<name>.yaml (e.g. "
                        "voxelmorph_bce_ssd: reg_aladin pre-alignment of every crop, then the profile's steps; "
                        "an estimated ~25 min more on 2 cores), or 'none' (default: the 15-minute demo; "
                        "every learning baseline, at its own budget, is in `make ablation-all`)")
    p.add_argument("--baseline-steps", type=int, default=None, help="override the baseline's max_steps")
    p.add_argument("--n-pairs", type=int, default=100)
    p.add_argument("--no-masks", action="store_true",
                   help="leave out the mask-conditioned model (and so the given-masks track)")
    args, extra = p.parse_known_args(argv)
    t0 = time.perf_counter()
    config = ROOT / "configs" / f"{args.profile}.yaml"
    if not config.is_file():
        raise FileNotFoundError(f"{config}: no such profile")
    data = ["--data.root", str(args.data)]
    if not (args.data / "dataset.json").is_file():
        t = _step(f"generating {args.cases} phantom CTs at {args.spacing} mm in {args.data}")
        write_phantom_dataset(args.data, args.cases, seed=0, spacing=args.spacing, progress=True)
        print(f"    {time.perf_counter() - t:.0f} s")
    t = _step("preparing vertebrae (crops, meshes, sub-regions, reference mesh)")
    cmd_prepare(["--config", str(config), *data])
    print(f"    {time.perf_counter() - t:.0f} s")
    paper = ROOT / "configs" / "ablations" / "paper_method.yaml"
    masks = ROOT / "configs" / "ablations" / "with_masks.yaml"
    checkpoints, names = [], []
    default = _default_label(config)
    # the mask-conditioned model (the profile's method given the vertebra masks too) gives the
    # given-masks track its Ours row; its image-only row sits beside the others
    for label, configs, run in (("Ours", [config, paper], "ours"), (default, [config], "ours_pose"),
                                (None if args.no_masks else MASK_LABEL, [config, masks], "ours_masks")):
        if label is None:
            continue  # a profile without the pose stage: its default is the paper's method
        t = _step(f"training {label} ({args.profile} profile)")
        checkpoints.append(_fit([a for c in configs for a in ("--config", str(c))], data, args.out / run,
                                ["--trainer.enable_progress_bar", "true", *extra]))
        names.append(label)
        print(f"    {time.perf_counter() - t:.0f} s")
    if args.baseline != "none":
        from gnnreg.experiments.registry import get as experiment

        label = experiment(args.baseline).label
        t = _step(f"training the {label} baseline")
        steps = ["--trainer.max_steps", str(args.baseline_steps)] if args.baseline_steps else []
        baseline_config = ROOT / "configs" / "baselines" / f"{args.baseline}.yaml"
        ckpt = _fit(["--config", str(config), "--config", str(baseline_config)], data, args.out / args.baseline, steps)
        checkpoints.append(ckpt)
        names.append(label)
        print(f"    {time.perf_counter() - t:.0f} s")
    niftyreg = []
    try:
        from gnnreg.baselines.niftyreg import find_binaries

        find_binaries()
        niftyreg = ["ssd", "nmi"]
    except Exception as exc:  # noqa: BLE001 -- NiftyReg is optional: say why it is skipped
        print(f"    NiftyReg skipped: {str(exc).splitlines()[0]}")
    t = _step("evaluating on the held-out phantoms (reference->target and pairwise TRE, Dice/HD/ASSD)")
    rep = run_evaluation(config, args.out / "evaluation", checkpoints=checkpoints, names=names, niftyreg=niftyreg,
                         niftyreg_threads=min(4, os.cpu_count() or 1),
                         affine_icp=["unet", "gt"], centre_alignment=True, n_pairs=args.n_pairs,
                         data_overrides=data)
    print_report(rep, args.out / "evaluation")
    print(f"    {time.perf_counter() - t:.0f} s")
    from gnnreg.cli.qc_example import write_example

    t = _step("a QC page of one transfer (gnnreg transfer --qc)")
    page = write_example(checkpoints[names.index(default)] if default in names else checkpoints[0], args.data,
                         args.out / "transfer")
    print(f"    {page} ({time.perf_counter() - t:.0f} s)")
    print(f"\ndemo finished in {(time.perf_counter() - t0) / 60:.1f} min; results in {args.out}/evaluation/")
    return 0
