"""``gnnreg model build``: rebuild the shipped model and write its card, from a fresh clone.

phantoms (generator version, seed, count, spacing) -> prepare -> fit the profile config at a fixed
seed -> strip the checkpoint to what inference needs -> evaluate it on the phantom test split (the
paper's evaluation, :func:`gnnreg.experiments.evaluate_checkpoints.run_evaluation`) and, when the real CTs are
present beside the clone, on them (``benchmarks/real_ct.py``, validation only) -> a small
reference case (:func:`gnnreg.models.reference_tre`) -> ``MODEL_CARD.md`` and ``card.json``,
written entirely from these results. The profile is a parameter (``--config``): a new default
profile is shipped by re-running the command.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from gnnreg.atomic import atomic_write
from gnnreg.models import (
    CARD_DATA,
    DEFAULT_CHECKPOINT,
    MODEL_CARD,
    MODELS,
    file_digest,
    reference_tre,
    strip_checkpoint,
)

ROOT = Path(__file__).resolve().parents[2]
REAL = ROOT.parent / "shared" / "data" / "real"
DESCRIPTION = "rebuild the shipped model (phantoms -> prepare -> fit -> strip -> evaluate) and write its card"
#: the reference case's phantom seeds and spacing (not in any training data set: those use seed * 1000 + i)
REFERENCE_SEEDS = (987_001, 987_002)
REFERENCE_SPACING = 2.0
#: the reference case's TRE is reproduced to this (mm): float32 and bfloat16 U-Nets differ slightly
REFERENCE_TOLERANCE_MM = 0.1
#: the phantom-split figures reported in the card (summary columns of the evaluation)
CARD_COLUMNS = ("tre_reference", "tre_pair", "landmarks_reference", "landmarks_pair", "Dice", "HD", "HD95", "ASSD",
                "dice_cnn")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gnnreg model build", description=DESCRIPTION)
    p.add_argument("--config", type=Path, action="append", default=None,
                   help="the profile to train (default configs/cpu.yaml); repeat it for a preset over the profile, "
                        "e.g. --config configs/cpu.yaml --config configs/ablations/with_masks.yaml")
    p.add_argument("--out", type=Path, default=DEFAULT_CHECKPOINT.parent,
                   help="folder of the shipped model (default: the package's gnnreg/models)")
    p.add_argument("--name", default=DEFAULT_CHECKPOINT.stem,
                   help="the checkpoint's name in --out, without .ckpt (default: default)")
    p.add_argument("--work", type=Path, default=Path("runs/model"), help="phantoms, cache, run and evaluation")
    p.add_argument("--cases", type=int, default=24, help="phantom cases (one subject each)")
    p.add_argument("--data-seed", type=int, default=0, help="the phantom generator's seed")
    p.add_argument("--spacing", type=float, default=1.0, help="phantom voxel size (mm)")
    p.add_argument("--seed", type=int, default=0, help="the training seed (seed_everything)")
    p.add_argument("--max-steps", type=int, default=None, help="override the profile's trainer.max_steps")
    p.add_argument("--n-pairs", type=int, default=100, help="random ordered test pairs for TRE-pair")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads of the training (default 1: the same arithmetic on every machine)")
    p.add_argument("--no-real", action="store_true", help="leave out the real-CT validation even when present")
    return p


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def _phantoms_of(folder: Path) -> tuple[dict, int] | None:
    """(generator version/seed/spacing, case count) of a finished phantom data set, else None."""
    try:
        meta = json.loads((folder / "dataset.json").read_text())
        gen = meta["generator"]
        return {"version": gen["version"], "seed": gen["seed"], "spacing": gen["spacing"]}, len(meta["cases"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _step(msg: str) -> float:
    print(f"\n==> {msg}", flush=True)
    return time.perf_counter()


def cmd_model(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: gnnreg model build [options]   (gnnreg model build --help)")
        return 0
    if argv[0] != "build":
        raise ValueError(f"gnnreg model: unknown action {argv[0]!r} (known: build)")
    return build(parser().parse_args(argv[1:]))


def build(args) -> int:
    import yaml

    from data_modules.phantoms import GENERATOR_VERSION, write_phantom_dataset
    from gnnreg.cli.data import cmd_prepare
    from gnnreg.experiments.evaluate_checkpoints import print_report, run_evaluation
    from gnnreg.experiments.runs import run_lightning

    configs = [c.resolve() for c in (args.config or [ROOT / "configs" / "cpu.yaml"])]
    for config in configs:
        if not config.is_file():
            raise FileNotFoundError(f"{config}: no such profile config")
    config_args = [a for c in configs for a in ("--config", str(c))]
    config = configs[0]
    work = args.work
    phantoms, cache, run = work / "phantoms", work / "cache", work / "run"
    data = ["--data.root", str(phantoms), "--data.cache_dir", str(cache)]
    t0 = time.perf_counter()
    import torch

    torch.set_num_threads(args.threads)  # the same arithmetic on any machine
    wanted = {"version": GENERATOR_VERSION, "seed": args.data_seed, "spacing": args.spacing}
    if _phantoms_of(phantoms) != (wanted, args.cases):  # the same seed writes the same files: reuse them
        if phantoms.exists():
            shutil.rmtree(phantoms)
        t = _step(f"generating {args.cases} phantom CTs (generator v{GENERATOR_VERSION}, seed {args.data_seed}, "
                  f"{args.spacing} mm) in {phantoms}")
        write_phantom_dataset(phantoms, args.cases, seed=args.data_seed, spacing=args.spacing, progress=True)
        print(f"    {time.perf_counter() - t:.0f} s")
    for stale in (run, work / "evaluation"):  # the cache is keyed by content: kept
        if stale.exists():
            shutil.rmtree(stale)
    t = _step("preparing")
    cmd_prepare([*config_args, *data])
    print(f"    {time.perf_counter() - t:.0f} s")
    t = _step(f"training {' + '.join(c.name for c in configs)} at seed {args.seed}")
    steps = [] if args.max_steps is None else ["--trainer.max_steps", str(args.max_steps)]
    run_lightning(["fit", *config_args, *data, "--run_dir", str(run), "--seed_everything", str(args.seed),
                   "--wandb", "false", *steps])
    train_s = time.perf_counter() - t
    print(f"    {train_s:.0f} s")
    run_config = yaml.safe_load((run / "config.yaml").read_text())
    run_info = json.loads((run / "run_info.json").read_text()) if (run / "run_info.json").is_file() else {}
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / f"{args.name}.ckpt"
    strip_checkpoint(run / "checkpoints" / "last.ckpt", ckpt)
    data_cfg = (run_config.get("data") or {}).get("init_args") or {}
    keep = {k: data_cfg[k] for k in ("spacing", "crop_size", "hu_window", "image_order", "margin", "crop_centre")
            if k in data_cfg}
    with atomic_write(out / "config.yaml") as tmp:
        tmp.write_text("# data settings of the shipped model's training run (read by gnnreg's inference)\n"
                       + yaml.safe_dump({"data": {"init_args": keep}}, sort_keys=False))
    t = _step("evaluating on the phantom test split")
    rep = run_evaluation(configs, work / "evaluation", checkpoints=[ckpt], names=["shipped"], n_pairs=args.n_pairs,
                         data_overrides=data)
    print_report(rep, work / "evaluation")
    table = rep["summary"].set_index("method")
    masks = "shipped (given masks)" in table.index  # a mask-conditioned model: its card gives that track's figures
    summary = table.loc["shipped (given masks)" if masks else "shipped"]
    phantom = {k: [round(float(summary[k]), 3), round(float(summary.get(f"{k}_std", float("nan"))), 3)]
               for k in CARD_COLUMNS if k in summary and summary[k] == summary[k]}
    info = work / "evaluation" / "evaluation_info.json"
    n_test = json.loads(info.read_text()).get("n_items") if info.is_file() else None
    real_text = None
    if REAL.is_dir() and not args.no_real:
        t = _step(f"validating on the real CTs in {REAL}")
        res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "real_ct.py"), str(ckpt), "--no-niftyreg"],
                             capture_output=True, text=True, cwd=ROOT)
        if res.returncode != 0:
            raise RuntimeError(f"benchmarks/real_ct.py failed: {res.stderr.strip().splitlines()[-1:]}")
        real_text = res.stdout.strip().replace(f"{ROOT}/", "")  # paths as a clone names them
        print(real_text)
    t = _step("the card's reference case")
    ref_folder = work / "reference_case"
    ref_folder.mkdir(parents=True, exist_ok=True)
    ref_tre = round(reference_tre(ckpt, REFERENCE_SEEDS, REFERENCE_SPACING, ref_folder, masks=masks), 2)
    print(f"    TRE {ref_tre:.2f} mm")
    card = {
        "checkpoint": str(ckpt.resolve().relative_to(MODELS)) if ckpt.resolve().is_relative_to(MODELS) else ckpt.name,
        "size_bytes": ckpt.stat().st_size, "sha256": file_digest(ckpt),
        "profile": " + ".join(str(c.relative_to(ROOT / "configs")) if c.is_relative_to(ROOT / "configs") else c.name
                              for c in configs),
        "profile_sha256": file_digest(config), "presets_sha256": [file_digest(c) for c in configs[1:]],
        "given_masks": masks,
        "training_data": {"generator": "data_modules.phantoms", "generator_version": GENERATOR_VERSION,
                          "seed": args.data_seed, "cases": args.cases, "spacing_mm": args.spacing},
        "training": {"seed": args.seed, "max_steps": int((run_config.get("trainer") or {}).get("max_steps") or 0),
                     "commit": run_info.get("git_commit") or _git("rev-parse", "HEAD"),
                     "dirty": bool(run_info.get("git_dirty", _git("status", "--porcelain", "--untracked-files=no"))),
                     "seconds": round(train_s), "torch_threads": args.threads},
        "phantom_test": {"n_pairs": args.n_pairs, **phantom},
        "real_validation": real_text,
        "reference_case": {"seeds": list(REFERENCE_SEEDS), "spacing_mm": REFERENCE_SPACING, "vertebra": "L3",
                           "given_masks": masks,
                           "tre_mm": ref_tre, "tolerance_mm": REFERENCE_TOLERANCE_MM},
    }
    with atomic_write(out / CARD_DATA.name) as tmp:
        tmp.write_text(json.dumps(card, indent=1) + "\n")
    with atomic_write(out / MODEL_CARD.name) as tmp:
        tmp.write_text(card_markdown(card, n_test))
    print(f"\nshipped model {ckpt} ({card['size_bytes'] / 1e6:.2f} MB), card {out / MODEL_CARD.name}; "
          f"{(time.perf_counter() - t0) / 60:.1f} min")
    return 0


def card_markdown(card: dict, n_test: int | None = None) -> str:
    """The model card (Markdown) from ``card.json``'s dict."""
    data, train, ph, ref = card["training_data"], card["training"], card["phantom_test"], card["reference_case"]
    names = {"tre_reference": "TRE reference -> target (mm, sub-region centroids)",
             "tre_pair": f"TRE pairwise (mm, {ph['n_pairs']} random ordered pairs)",
             "landmarks_reference": "TRE reference -> target at anatomical landmarks (mm)",
             "landmarks_pair": "TRE pairwise at anatomical landmarks (mm)",
             "Dice": "Dice of the deformed mesh", "HD": "Hausdorff distance (mm)", "HD95": "95th-percentile HD (mm)",
             "ASSD": "ASSD (mm)", "dice_cnn": "Dice of the U-Net's mask"}
    rows = "\n".join(f"| {names.get(k, k)} | {v[0]:.3f} | {v[1]:.3f} |" for k, v in ph.items() if k != "n_pairs")
    commit = train["commit"] or "unknown"
    masks = bool(card.get("given_masks"))
    lines = [
        "# Model card: gnnreg's shipped " + ("mask-conditioned model" if masks else "model"),
        "",
        "Written by `gnnreg model build` (`make model`); do not edit by hand.",
        "",
        f"- File: `gnnreg/models/{card['checkpoint']}`, {card['size_bytes'] / 1e6:.2f} MB "
        f"(weights, hyper-parameters and the reference mesh; no optimizer state), sha256 `{card['sha256'][:16]}...`",
        "- What it does: segments one lumbar vertebra in a CT crop (U-Net) and deforms the reference mesh onto it "
        "(GNN); the deformed meshes carry points between CTs (`gnnreg transfer`)."
        + (" It reads the vertebra's mask of a label map beside the CT and fits its mesh onto that mask; the "
           "commands use it when every CT of a job has a label map and no --checkpoint is given." if masks else ""),
        "",
        "## Training",
        "",
        f"- Data: {data['cases']} synthetic phantom CTs of `{data['generator']}`, generator version "
        f"{data['generator_version']}, seed {data['seed']}, {data['spacing_mm']} mm (`gnnreg phantom --cases "
        f"{data['cases']} --seed {data['seed']} --spacing {data['spacing_mm']}`); the configuration's split.",
        "- Profile: " + " over ".join(f"`configs/{c}`" for c in reversed(card["profile"].split(" + ")))
        + f" (sha256 of the profile `{card['profile_sha256'][:16]}...`), "
        f"{train['max_steps']} steps, seed {train['seed']}, {train.get('torch_threads', '?')} torch thread(s), "
        f"trained in {train['seconds']} s.",
        f"- Commit: `{commit}`" + (" (with uncommitted changes)" if train["dirty"] else ""),
        "",
        "## Figures on the phantom test split",
        "",
        ("" if n_test is None else f"{n_test} held-out vertebrae.") + (" With the label maps' masks given."
                                                                       if masks else ""),
        "",
        "| metric | mean | std |",
        "|---|---|---|",
        rows,
        "",
        "## Real CT validation",
        "",
    ]
    if card.get("real_validation"):
        lines += ["`benchmarks/real_ct.py` on the real lumbar CTs (validation only, never training; labels are "
                  "not manual ground truth):", "", card["real_validation"], ""]
    else:
        lines += ["Not run: the real CTs were not present when the card was written.", ""]
    lines += [
        "## Reference case (reproduced by the test suite)",
        "",
        f"The ten true sub-region centroids of the phantom of seed {ref['seeds'][0]} carried to the phantom of seed "
        f"{ref['seeds'][1]} ({ref['spacing_mm']} mm, {ref['vertebra']} located by its label"
        f"{' and its mask given' if ref.get('given_masks') else ''}): mean TRE "
        f"**{ref['tre_mm']:.2f} mm**, to be reproduced within {ref['tolerance_mm']} mm (a bfloat16 U-Net on CPUs "
        "that have it rounds differently from float32).",
        "",
        "## Known limits",
        "",
        "- Trained on synthetic phantoms only: its figures on real CTs are those of the validation above, not the "
        "phantom ones; check every transfer (`gnnreg transfer --qc DIR`).",
        "- One vertebra per crop, located by a label map or a given centre; the crop size bounds the vertebra it sees.",
        "- CPU profile: a small network at 2 mm, not the paper's size.",
    ]
    if masks:
        lines.append("- Made for label maps: without a mask (image only) it does worse than the default model, on the "
                     "phantoms and on real CT (the image-only rows above), so the commands use the default model then.")
        lines.append("- Its mesh is fitted onto the given mask (`surface_fit`), so it follows that mask's errors by up "
                     "to the fit's `trim_mm`; for a mask you trust less than the model, `--no-fit` keeps the "
                     "network's mesh.")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(cmd_model(sys.argv[1:]))
