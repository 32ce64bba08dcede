"""Run one named experiment (:mod:`gnnreg.experiments.registry`) for a profile and a seed: fit, then
evaluate, into ``<results>/<profile>/<name>/seed<k>/``.

The run folder is both the LightningCLI run folder (``config.yaml``, ``run_info.json``,
``checkpoints/last.ckpt``, ``metrics.csv``, ``wandb/``) and the evaluation's output (``metrics/*.csv``,
``tables/``, ``figures/``, ``meshes/``, ``evaluation_info.json``). Markers make a run restartable:

* ``DONE`` (JSON, written atomically and last): the run is finished and is skipped from then on;
* ``FIT_DONE``: training finished, only the evaluation is (re)done;
* ``checkpoints/*.ckpt`` without ``FIT_DONE``: a killed fit, resumed with ``--ckpt_path last``
  at the same step and schedule position (from the newest readable checkpoint, see
  :mod:`gnnreg.checkpoint_io`);
* ``CLAIM`` (:mod:`gnnreg.experiments.claim`): a runner is working on the run. Another runner skips it
  and comes back to it after its other runs (``all``), or waits for it (``run``), and takes over a claim
  whose runner is gone.

The fit is ``gnnreg fit --config configs/<profile>.yaml [--config <budgets>/<profile>.yaml]
--config <experiment overrides> [--config <budgets>/<profile>/<name>.yaml]
--seed_everything <k> --run_dir <folder> --data.root <root>``, run
through the LightningCLI class in this process (:func:`run_lightning`); the evaluation is what
``gnnreg evaluate --checkpoint <folder>/checkpoints/last.ckpt --config <folder>/config.yaml`` runs
(:func:`gnnreg.experiments.evaluate_checkpoints.run_evaluation`; the resolved config the fit saved, so evaluation
sees exactly the training's data settings), with the random test pairs drawn with seed 0 for every
run so that all methods and seeds see the same pairs.
The seed varies network initialisation and training order only; the data split and the reference
(``data.seed``) stay fixed so seeds can be pooled on one test set. NiftyReg rows have no fit:
``gnnreg evaluate --niftyreg ssd|nmi --config configs/<profile>.yaml``.

Data: ``data_root`` (default ``data/phantoms``, smoke: ``data/phantoms-smoke``, or
``$GNNREG_DATA_ROOT``) is generated with
:func:`data_modules.phantoms.write_phantom_dataset` when it does not exist, as the profile says
(cpu: 24 cases at 1 mm, seed 0 -- what ``make demo`` writes; smoke: 6 cases at 2 mm; the paper
profile expects real data and refuses). ``cache_dir`` (``$GNNREG_CACHE_DIR``) overrides the profile's
``data.cache_dir``; ``results`` (``$GNNREG_RESULTS``, default ``results``) is the results root.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from gnnreg.atomic import atomic_dir, atomic_write
from gnnreg.experiments.claim import DEFAULT_STALE_AFTER_S, Claim, RunClaimed, describe
from gnnreg.experiments.registry import ABLATIONS, BASELINES, Experiment, Profile, get, get_profile

__all__ = ["SIGTERM_STATUS", "RunInterrupted", "RunSettings", "add_location_arguments", "ensure_data",
           "evaluate_options", "fit_args", "planned_runs", "run_all", "run_experiment", "run_folder", "run_lightning",
           "run_or_wait"]

DONE, FIT_DONE = "DONE", "FIT_DONE"


@dataclass
class RunSettings:
    """Where runs read data and write results, resolved from arguments, then the environment
    (``GNNREG_DATA_ROOT``, ``GNNREG_CACHE_DIR``, ``GNNREG_RESULTS``), then the defaults."""

    profile: str = "cpu"
    data_root: Path | None = None
    cache_dir: Path | None = None
    results: Path | None = None
    wandb: bool = True
    n_pairs: int | None = None   #: default: the profile's (paper: 100)
    claim_stale_after: float = DEFAULT_STALE_AFTER_S  #: seconds without heartbeat before a claim is taken over
    log: Callable[[str], None] = field(default=lambda msg: print(msg, flush=True))

    def __post_init__(self):
        env = os.environ
        self.spec: Profile = get_profile(self.profile)
        self.data_root = Path(self.data_root or env.get("GNNREG_DATA_ROOT") or self.spec.data_root)
        cache = self.cache_dir or env.get("GNNREG_CACHE_DIR")
        self.cache_dir = Path(cache) if cache else None
        self.results = Path(self.results or env.get("GNNREG_RESULTS") or "results")
        if self.n_pairs is None:
            self.n_pairs = self.spec.n_pairs

    def data_args(self) -> list[str]:
        args = ["--data.root", str(self.data_root)]
        return args + (["--data.cache_dir", str(self.cache_dir)] if self.cache_dir else [])


def add_location_arguments(parser) -> None:
    """``--data-root``, ``--cache-dir``, ``--results`` (each defaulting to its environment variable)."""
    parser.add_argument("--data-root", type=Path, default=None,
                        help="data root (default: $GNNREG_DATA_ROOT or data/phantoms; phantoms written if missing)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="sample cache (default: $GNNREG_CACHE_DIR or the profile's data.cache_dir)")
    parser.add_argument("--results", type=Path, default=None,
                        help="results root (default: $GNNREG_RESULTS or results)")
    parser.add_argument("--claim-stale-after", type=float, default=DEFAULT_STALE_AFTER_S, metavar="SECONDS",
                        help="take over a run folder's claim after this long without its runner's heartbeat "
                             f"(default: {DEFAULT_STALE_AFTER_S:g})")


def run_folder(settings: RunSettings, name: str, seed: int) -> Path:
    return settings.results / settings.profile / name / f"seed{seed}"


def ensure_data(settings: RunSettings) -> None:
    """Generate the profile's phantom data set at ``settings.data_root`` if the folder is missing
    (written into a temporary sibling and renamed, so a killed run leaves no half data set)."""
    root = settings.data_root
    if root.exists():
        return
    spec = settings.spec.phantoms
    if spec is None:
        raise FileNotFoundError(f"{root}: data root not found; the {settings.profile} profile expects real "
                                "data (see configs/data/) and generates no phantoms")
    from data_modules.phantoms import write_phantom_dataset

    cases, spacing = spec
    settings.log(f"[data] {root} missing: writing {cases} phantom cases at {spacing} mm (seed 0)")
    try:
        with atomic_dir(root) as tmp:
            write_phantom_dataset(tmp, cases, 0, spacing)
    except OSError:
        if not (root / "dataset.json").is_file():  # another runner finished it first: fine
            raise


def fit_args(exp: Experiment, settings: RunSettings, seed: int, folder: Path, resume: bool) -> list[str]:
    """The ``gnnreg fit`` argument list of one run (the configs in merge order, then overrides)."""
    configs = settings.spec.run_configs(exp)
    for path in configs:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: config of experiment {exp.name!r} not found")
    args = ["fit"] + [a for c in configs for a in ("--config", str(c))]
    args += ["--seed_everything", str(seed), "--run_dir", str(folder), *settings.data_args(),
             "--wandb", str(settings.wandb).lower(), "--trainer.enable_progress_bar", "false"]
    return args + (["--ckpt_path", "last"] if resume else [])


def evaluate_options(exp: Experiment, settings: RunSettings, folder: Path) -> dict:
    """The :func:`gnnreg.experiments.evaluate_checkpoints.run_evaluation` arguments of one run (the options of
    ``gnnreg evaluate``)."""
    common = {"out": folder, "n_pairs": settings.n_pairs, "seed": 0}
    if exp.niftyreg is not None:
        return {"config": settings.spec.config, "niftyreg": [exp.niftyreg], **common,
                "data_overrides": settings.data_args()}
    # the fit's resolved config already holds the data root and cache; no reference pool at test time
    return {"config": folder / "config.yaml", "checkpoints": [folder / "checkpoints" / "last.ckpt"],
            "names": [exp.label], **common, "data_overrides": ["--data.reference_pool", "false"]}


#: exit status of a command stopped by SIGTERM (128 + 15, as a shell reports it)
SIGTERM_STATUS = 143


class RunInterrupted(RuntimeError):
    """A fit stopped by SIGTERM: its folder holds the last periodic checkpoint to resume from."""


def run_lightning(args: list[str]) -> None:
    """``gnnreg fit|validate|test|predict ...`` through :class:`gnnreg.experiments.lightning_cli.GNNRegCLI` in this
    process. Raises :class:`RunInterrupted` when SIGTERM stopped it (Lightning itself ends the loop
    with a SystemExit of status 0) and lets LightningCLI's SystemExit on bad arguments through."""
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    from gnnreg.experiments.lightning_cli import run_lightning_cli

    # sys.argv as if `gnnreg <args>` had been typed: LightningCLI reads it, and Lightning's DDP
    # launcher re-runs it in its child processes
    saved, sys.argv = sys.argv, [sys.argv[0], *args]
    try:
        run_lightning_cli(list(args))
    except SIGTERMException:
        raise RunInterrupted(f"gnnreg {args[0]} was stopped by SIGTERM: gnnreg {' '.join(args)}") from None
    finally:
        sys.argv = saved


def _cli(args: list[str]) -> None:
    """Run a ``gnnreg fit ...`` command line in this process; a non-zero status raises."""
    try:
        run_lightning(args)
    except SystemExit as exc:  # LightningCLI/argparse exit on bad arguments
        rc = exc.code if isinstance(exc.code, int) else 2
        if rc:
            raise RuntimeError(f"gnnreg {args[0]} exited with status {rc}: gnnreg {' '.join(args)}") from None


def _evaluate(options: dict) -> None:
    """:func:`gnnreg.experiments.evaluate_checkpoints.run_evaluation`, printing what ``gnnreg evaluate`` prints;
    bad input (an unreadable checkpoint included) raises its one-line error."""
    from gnnreg.experiments.evaluate_checkpoints import print_report, run_evaluation

    print_report(run_evaluation(**options), options["out"])


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _mark(path: Path, payload: dict) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, default=str))


def run_experiment(name: str, seed: int, settings: RunSettings) -> str:
    """Fit and evaluate one experiment for one seed; returns ``"skipped"`` (DONE already there) or
    ``"done"``. Raises :class:`~gnnreg.experiments.claim.RunClaimed` when another runner holds the
    folder, and on failure (the folder keeps what is needed to resume)."""
    folder = run_folder(settings, name, seed)
    tag = f"{settings.profile}/{name}/seed{seed}"
    if (folder / DONE).is_file():
        settings.log(f"[skip] {tag} ({DONE} exists)")
        return "skipped"
    ensure_data(settings)
    with Claim.acquire(folder, settings.claim_stale_after, warn=settings.log):
        if (folder / DONE).is_file():  # finished by the runner that held it a moment ago
            settings.log(f"[skip] {tag} ({DONE} exists)")
            return "skipped"
        _fit_and_evaluate(name, seed, settings, folder, tag)
    settings.log(f"[done] {tag}")
    return "done"


def run_or_wait(name: str, seed: int, settings: RunSettings) -> str:
    """:func:`run_experiment`, waiting while another runner holds the run (said once), then running it
    or skipping it when that runner finished it."""
    said = False
    while True:
        try:
            return run_experiment(name, seed, settings)
        except RunClaimed as exc:
            if not said:
                settings.log(f"[claimed] {settings.profile}/{name}/seed{seed} by {describe(exc.holder)}: waiting "
                             f"for it (taken over after {settings.claim_stale_after:g} s without heartbeat)")
                said = True
            time.sleep(min(5.0, max(0.05, settings.claim_stale_after / 10)))


def _has_checkpoint(folder: Path) -> bool:
    return any(not p.name.startswith(".") for p in (folder / "checkpoints").glob("*.ckpt"))


def _fit_and_evaluate(name: str, seed: int, settings: RunSettings, folder: Path, tag: str) -> None:
    exp = get(name)
    timings = {}
    if exp.trains and not (folder / FIT_DONE).is_file():
        resume = _has_checkpoint(folder)
        settings.log(f"[{'resume' if resume else 'fit'}] {tag}")
        t0 = time.perf_counter()
        _cli(fit_args(exp, settings, seed, folder, resume))
        timings["fit_seconds"] = round(time.perf_counter() - t0, 1)
        _mark(folder / FIT_DONE, {"seconds": timings["fit_seconds"], "resumed": resume})
    if exp.niftyreg is not None:
        from gnnreg.baselines.niftyreg import find_binaries

        find_binaries()  # NiftyRegNotFound names what is missing
    settings.log(f"[evaluate] {tag}")
    t0 = time.perf_counter()
    _evaluate(evaluate_options(exp, settings, folder))
    timings["evaluate_seconds"] = round(time.perf_counter() - t0, 1)
    fit_info, eval_info = _json(folder / "run_info.json"), _json(folder / "evaluation_info.json")
    _mark(folder / DONE, {
        "experiment": name, "label": exp.label, "group": exp.group, "profile": settings.profile, "seed": seed,
        "configs": [str(p) for p in settings.spec.run_configs(exp)] if exp.trains
        else [str(settings.spec.config)],
        "data_root": str(settings.data_root), "n_pairs": settings.n_pairs,
        "fit_git_commit": fit_info.get("git_commit"), "fit_git_dirty": fit_info.get("git_dirty"),
        "evaluate_git_commit": eval_info.get("git_commit"), "evaluate_git_dirty": eval_info.get("git_dirty"),
        "packages": eval_info.get("packages"),
        "fit_seconds": timings.get("fit_seconds", _json(folder / FIT_DONE).get("seconds")),
        "evaluate_seconds": timings["evaluate_seconds"],
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    })


def planned_runs(seeds: Sequence[int], only: Sequence[str] | None = None,
                 baseline_seeds: int | None = None) -> list[tuple[str, int]]:
    """(name, seed) of ``all``: every ablation and baseline (or ``only`` these) for every seed,
    the learning baselines for the first ``baseline_seeds`` seeds only (None: all), seed-independent
    experiments (NiftyReg) for the first seed only."""
    names = list(only) if only else [e.name for e in ABLATIONS + BASELINES]
    runs = []
    for name in names:
        exp = get(name)
        n = None if exp.group == "ablation" else baseline_seeds
        runs += [(name, s) for s in (list(seeds)[:n] if exp.seeded else list(seeds)[:1])]
    return runs


def run_all(settings: RunSettings, seeds: Sequence[int] = (0, 1), only: Sequence[str] | None = None) -> dict:
    """Run every planned experiment in order, continuing past failures but stopping at a SIGTERM
    (that run is ``"interrupted"``, the later ones are not attempted). A run another runner holds is
    skipped, and come back to after the others (:func:`run_or_wait`). Returns
    ``{"<name>/seed<k>": "done" | "skipped" | "failed" | "unavailable" | "interrupted"}`` ("unavailable": the NiftyReg
    binaries are not installed -- ``make install-baselines``)."""
    from data_modules.errors import DataError
    from gnnreg.baselines.niftyreg import NiftyRegNotFound

    if not seeds:
        raise ValueError("--seeds: give at least one seed")
    status = {}
    queue = [(run, False) for run in planned_runs(seeds, only, settings.spec.baseline_seeds)]
    for (name, seed), wait in queue:  # a run another runner holds goes to the end, to be waited for there
        key = f"{name}/seed{seed}"
        try:
            status[key] = (run_or_wait if wait else run_experiment)(name, seed, settings)
        except RunClaimed as exc:
            settings.log(f"[claimed] {settings.profile}/{key} by {describe(exc.holder)}: coming back to it at the end")
            queue.append(((name, seed), True))
        except NiftyRegNotFound as exc:
            settings.log(f"[unavailable] {key}: {exc}")
            status[key] = "unavailable"
        except RunInterrupted as exc:  # the user or a scheduler wants everything stopped, not the next run
            settings.log(f"[interrupted] {key}: {exc}; re-run the same command to resume")
            status[key] = "interrupted"
            break
        except (DataError, FileNotFoundError) as exc:  # bad input: its one line, no traceback
            settings.log(f"[failed] {key}: error: {exc}")
            status[key] = "failed"
        except Exception:  # noqa: BLE001 -- one failed run must not stop the others
            settings.log(f"[failed] {key}:\n{traceback.format_exc()}")
            status[key] = "failed"
    counts = {s: sum(v == s for v in status.values())
              for s in ("done", "skipped", "failed", "unavailable", "interrupted")}
    settings.log("[all] " + ", ".join(f"{k}: {v}" for k, v in counts.items()))
    sys.stdout.flush()
    return status
