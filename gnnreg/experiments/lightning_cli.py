"""LightningCLI for gnnreg: ``fit``/``validate``/``test``/``predict`` with ``--config`` files.

Beyond Lightning's own arguments there are three: ``--run_dir`` (the run folder: resolved config,
``run_info.json``, ``checkpoints/last.ckpt`` and the best one, ``metrics.csv`` and the wandb run;
Lightning's ``--trainer.default_root_dir`` names it too, see :meth:`GNNRegCLI.resolve_run_dir`),
``--wandb`` (log to wandb too; offline unless the user sets ``WANDB_MODE=online``) and
``--wandb_project``. The data spacing is linked into the model (``model.init_args.spacing_mm``),
so a model can never be built for another resolution than its data.

Checkpoints are written by :class:`gnnreg.checkpoint_io.SafeCheckpointIO` (atomic, fsynced, the replaced one
kept as ``last.prev.ckpt``), and ``--ckpt_path`` is checked before anything reads it: a fit resumes from
the newest readable checkpoint, an unreadable one is one warning or one error line.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.cli import LightningCLI, SaveConfigCallback
from lightning.pytorch.loggers import CSVLogger

from gnnreg.machine import command_line, machine, now

PACKAGES = ("torch", "lightning", "torch-geometric", "trimesh", "numpy", "scipy", "scikit-image",
            "nibabel", "SimpleITK", "monai", "wandb", "niftyreg")


def run_info(seed) -> dict:
    """Provenance of a run: git commit (and whether the tree was dirty), versions, seed, and when, on
    what machine and by which command it ran (:mod:`gnnreg.machine`)."""
    root = Path(__file__).resolve().parents[2]

    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                                  timeout=10).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            return None

    versions = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return {"git_commit": git("rev-parse", "HEAD"), "git_dirty": bool(git("status", "--porcelain")),
            "python": platform.python_version(), "packages": versions, "seed": seed,
            "date": now(), "machine": machine(), "command": command_line()}


class RunInfo(Callback):
    """Writes ``run_info.json`` into the run folder when a run starts."""

    def __init__(self, run_dir: Path, seed):
        self.run_dir, self.seed = Path(run_dir), seed

    def setup(self, trainer, pl_module, stage):
        if trainer.is_global_zero:
            from gnnreg.atomic import atomic_write

            self.run_dir.mkdir(parents=True, exist_ok=True)
            with atomic_write(self.run_dir / "run_info.json") as tmp:
                tmp.write_text(json.dumps(run_info(self.seed) | {"stage": stage}, indent=2))


class AtomicSaveConfig(SaveConfigCallback):
    """Lightning's ``config.yaml`` in the run folder, written atomically (:func:`gnnreg.atomic.atomic_write`)
    as every file gnnreg writes: a full disk leaves the config of the previous run intact."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs | {"save_to_log_dir": False})

    def save_config(self, trainer, pl_module, stage) -> None:  # called on the global-zero process only
        from gnnreg.atomic import atomic_write

        with atomic_write(Path(trainer.default_root_dir) / self.config_filename) as tmp:
            self.parser.save(self.config, str(tmp), skip_none=False, overwrite=True, multifile=self.multifile)


DEFAULT_RUN_DIR = "runs/default"


class GNNRegCLI(LightningCLI):
    def add_arguments_to_parser(self, parser):
        parser.add_argument("--run_dir", type=str, default=None,
                            help=f"the run folder (default: --trainer.default_root_dir, else {DEFAULT_RUN_DIR})")
        parser.add_argument("--wandb", type=bool, default=True, help="also log to wandb (offline by default)")
        parser.add_argument("--wandb_project", type=str, default="gnnreg")
        parser.add_argument("--base", type=str | list[str] | None, default=None,
                            help="in a config file: the config(s) it extends, read before it (gnnreg.config_files)")
        parser.add_argument("--checkpoint_every_n_steps", type=int, default=50,
                            help="write checkpoints/last.ckpt every this many training steps (resume point)")
        parser.link_arguments("data.init_args.spacing", "model.init_args.spacing_mm")

    def parse_arguments(self, parser, args) -> None:
        from gnnreg.config_files import expand_config_args

        typed = sys.argv[1:] if args is None else args
        if args is None:  # LightningCLI reads sys.argv (and Lightning's launcher re-runs it)
            sys.argv = [sys.argv[0], *expand_config_args(sys.argv[1:])]
        elif isinstance(args, list | tuple):
            args = expand_config_args([str(a) for a in args])
        self._run_dir_typed = isinstance(typed, list | tuple) and any(
            str(a) == "--run_dir" or str(a).startswith("--run_dir=") for a in typed)
        super().parse_arguments(parser, args)

    def before_instantiate_classes(self) -> None:
        self.resolve_run_dir()
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        cfg["base"] = None  # the bases are read; the saved config is complete without them

    def resolve_run_dir(self) -> None:
        """One run folder for gnnreg and Lightning. ``--trainer.default_root_dir DIR`` makes DIR the run
        folder (over a config file's ``run_dir``) unless ``--run_dir`` is typed too with another
        folder, which is refused with one line (exit 2); without either, ``runs/default``."""
        sub = self.config.get("subcommand")
        cfg = self.config[sub] if sub else self.config
        run_dir, root = cfg.get("run_dir"), cfg["trainer"].get("default_root_dir")
        if root is not None and run_dir is not None and self._run_dir_typed and Path(root) != Path(run_dir):
            print(f"error: --trainer.default_root_dir {root} and --run_dir {run_dir} differ: gnnreg writes a run "
                  "to --run_dir (give only one of them)", file=sys.stderr)
            raise SystemExit(2)
        if root is not None and not self._run_dir_typed:
            run_dir = str(root)
        cfg["run_dir"] = run_dir or DEFAULT_RUN_DIR

    def instantiate_trainer(self, **kwargs):
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        run_dir = Path(cfg["run_dir"])
        monitor = "val/tre_reference"
        callbacks = [
            # the resume point: last.ckpt every n steps and at the end
            ModelCheckpoint(dirpath=run_dir / "checkpoints", save_last=True, save_top_k=0,
                            every_n_train_steps=max(1, int(cfg["checkpoint_every_n_steps"]))),
            # the best model on the validation split
            ModelCheckpoint(dirpath=run_dir / "checkpoints", filename="best-{step}", monitor=monitor,
                            mode="min", save_top_k=1),
            RunInfo(run_dir, cfg.get("seed_everything")),
        ]
        loggers = [CSVLogger(save_dir=str(run_dir), name="", version="")]
        if cfg["wandb"]:
            from lightning.pytorch.loggers import WandbLogger

            os.environ.setdefault("WANDB_MODE", "offline")
            os.environ.setdefault("WANDB_SILENT", "true")
            loggers.append(WandbLogger(save_dir=str(run_dir), project=cfg["wandb_project"],
                                       name=run_dir.name, config=_plain(cfg)))
        from gnnreg.progress import LineProgress, interactive, quiet_lightning

        quiet_lightning()
        if not interactive():  # a log file: lines, not carriage-return updates
            kwargs["enable_progress_bar"] = False
            callbacks.append(LineProgress())
        trainer_cfg = self._get(self.config_init, "trainer", default={})
        kwargs["default_root_dir"] = str(run_dir)
        if trainer_cfg.get("logger") in (None, True):
            kwargs["logger"] = loggers
        configured = trainer_cfg.get("callbacks") or []
        configured = [configured] if isinstance(configured, Callback) else list(configured)
        kwargs["callbacks"] = configured + callbacks
        kwargs["plugins"] = _with_safe_checkpoint_io(trainer_cfg.get("plugins"))
        trainer = super().instantiate_trainer(**kwargs)
        torch_settings()
        return trainer

    def _parse_ckpt_path(self) -> None:
        """Check ``--ckpt_path`` before Lightning reads the checkpoint's hyperparameters from it."""
        sub = self.config.get("subcommand")
        if sub:
            self.resolve_run_dir()
            self._ckpt_path = self.check_ckpt_path(self.config[sub], resume=sub == "fit")
        super()._parse_ckpt_path()

    def _use_checked_ckpt_path(self) -> None:
        self.config_init[self.subcommand]["ckpt_path"] = self._ckpt_path

    before_fit = before_validate = before_test = before_predict = _use_checked_ckpt_path

    @staticmethod
    def check_ckpt_path(cfg, resume: bool) -> str | None:
        """The ``ckpt_path`` to run with. ``--ckpt_path last`` or a file: a fit resumes from the newest
        readable checkpoint (:func:`gnnreg.checkpoint_io.resume_checkpoint`: an unreadable one is passed
        over with one warning; a file passed over is replaced in ``cfg`` too); validate/test/predict refuse
        an unreadable one. No readable one: a :class:`~gnnreg.checkpoint_io.CheckpointError` (``gnnreg``
        prints it as one line, exit 2)."""
        from gnnreg.checkpoint_io import read_checkpoint, resume_checkpoint

        ckpt = cfg.get("ckpt_path")
        if ckpt is None or ckpt in ("best", "hpc", "registry") or "://" in str(ckpt):
            return ckpt
        folder = Path(cfg["run_dir"]) / "checkpoints"
        if not resume:
            read_checkpoint(folder / "last.ckpt" if ckpt == "last" else ckpt)
            return ckpt
        found = resume_checkpoint(ckpt, folder)
        if ckpt != "last" and found is not None:
            cfg["ckpt_path"] = str(found)
        return None if found is None else str(found)


def _with_safe_checkpoint_io(plugins) -> list:
    """The Trainer's plugins with :class:`gnnreg.checkpoint_io.SafeCheckpointIO` unless one of them is a
    ``CheckpointIO`` already."""
    from lightning.fabric.plugins import CheckpointIO

    from gnnreg.checkpoint_io import SafeCheckpointIO

    plugins = [] if plugins is None else [plugins] if not isinstance(plugins, list | tuple) else list(plugins)
    return plugins if any(isinstance(p, CheckpointIO) for p in plugins) else [*plugins, SafeCheckpointIO()]


def torch_settings() -> None:
    """Torch settings of every fit, applied after the Trainer set its deterministic mode:
    that mode also makes torch fill every new tensor with NaN (to expose reads of uninitialised
    memory, which no op here makes), a cost on every training step."""
    torch.utils.deterministic.fill_uninitialized_memory = False


def _plain(cfg) -> dict:
    try:
        return json.loads(json.dumps(cfg.as_dict(), default=str))
    except (TypeError, ValueError, AttributeError):
        return {}


def run_lightning_cli(args: list[str]) -> GNNRegCLI:
    if list(args) == sys.argv[1:]:
        args = None  # LightningCLI reads sys.argv itself (and warns when given both)
    return GNNRegCLI(
        L.LightningModule, L.LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
        args=args, save_config_callback=AtomicSaveConfig, save_config_kwargs={"overwrite": True},
        auto_configure_optimizers=False,
    )
