"""Checkpoints that survive a kill, a power cut or a full disk, and a resume that survives a damaged one.

Writing (:class:`SafeCheckpointIO`, the ``CheckpointIO`` of every Trainer gnnreg builds): the checkpoint
goes to a temporary name in its own folder (:func:`gnnreg.atomic.atomic_write`: flushed, fsynced, renamed,
folder fsynced), so the name ``last.ckpt`` only ever holds a complete file. Before a checkpoint replaces an
older one of the same name, the older one is kept as ``<stem>.prev.ckpt`` (``last.prev.ckpt``, a hard link
made only once the new file is complete): a ``last.ckpt`` damaged afterwards (a disk or a copy that
truncated it, a power cut that lost the unsynced tail of a file system without ordered writes) still
leaves one resume point, one checkpoint interval older.

Reading (:func:`read_checkpoint`, shared by ``fit``/``validate``/``test``, ``evaluate``, ``segment``,
``transfer`` and the experiment runner): a missing or unreadable file is a
:class:`CheckpointError` whose text is one line ``<file>: <problem>``. On resume
(:func:`resume_checkpoint`) an unreadable checkpoint is passed over with one warning naming it and why
(and moved aside to ``<name>.unreadable``), and the fit goes on from the newest readable one in the same
folder: the named one, its kept previous one, then the others newest first.
"""

from __future__ import annotations

import errno
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lightning.fabric.plugins import TorchCheckpointIO

from data_modules.errors import DataError
from gnnreg.atomic import atomic_write, fsync_dir

__all__ = ["CheckpointError", "SafeCheckpointIO", "previous_path", "read_checkpoint", "resume_checkpoint"]


class CheckpointError(DataError):
    """A checkpoint that is missing or cannot be read; ``str()`` is ``<file>: <problem>``."""


def previous_path(path: str | Path) -> Path:
    """Where the checkpoint that ``path`` replaced is kept: ``last.ckpt`` -> ``last.prev.ckpt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


class SafeCheckpointIO(TorchCheckpointIO):
    """Lightning's ``TorchCheckpointIO`` with an atomic, fsynced write that keeps the replaced checkpoint
    (module docstring). A full disk ends the run with a :class:`data_modules.errors.DiskFull` naming the
    checkpoint; the checkpoints written before stay as they were."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        import torch

        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        path = Path(path)
        keep = previous_path(path)
        with atomic_write(path, before_replace=lambda: _keep(path, keep)) as tmp:
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)

    def remove_checkpoint(self, path) -> None:
        super().remove_checkpoint(path)
        keep = previous_path(path)
        if keep.is_file():
            keep.unlink()


def _keep(path: Path, keep: Path) -> None:
    """Hard-link the complete checkpoint at ``path`` (if any) as ``keep``, atomically replacing the older
    kept one (a copy where the file system has no hard links)."""
    if not path.is_file():
        return
    with atomic_write(keep) as tmp:
        try:
            os.link(path, tmp)
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise
            import shutil

            shutil.copyfile(path, tmp)
    fsync_dir(path.parent)


def _why(exc: BaseException) -> str:
    """A one-line reason: torch's first sentence (its corrupt-zip text runs to several)."""
    text = " ".join(str(exc).split())
    first = text.split(". ")[0].rstrip(".")
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict at ``path`` (on the CPU); a missing or unreadable file raises
    :class:`CheckpointError` (a truncated or corrupt file is named, with why, in one line)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 -- torch raises many types for a truncated or corrupt file
        size = path.stat().st_size
        raise CheckpointError(path, f"not a readable checkpoint ({size} bytes; truncated or corrupt: "
                                    f"{_why(exc)})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(path, f"not a checkpoint (holds a {type(ckpt).__name__}, not a dict)")
    return ckpt


def _candidates(named: Path | None, folder: Path) -> list[Path]:
    """``named``, its kept previous one, then every other checkpoint in ``folder`` newest first."""
    first = [] if named is None else [named, previous_path(named)]
    rest = [p for p in folder.glob("*.ckpt") if not p.name.startswith(".") and p not in first] \
        if folder.is_dir() else []
    rest.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    return [p for p in first if p.is_file()] + rest


def _remove_partial_writes(folder: Path) -> None:
    """Delete the temporary files of checkpoint writes a kill interrupted (they never became a checkpoint)."""
    for tmp in folder.glob(".*.tmp.ckpt") if folder.is_dir() else []:
        if re.fullmatch(r"\..+\.[0-9a-f]{8}\.tmp\.ckpt", tmp.name):
            tmp.unlink(missing_ok=True)


def _newest_last(folder: Path) -> Path:
    """``last.ckpt``, or the newest ``last-v<k>.ckpt`` where Lightning versioned it (as its own
    ``--ckpt_path last`` picks)."""
    lasts = [p for p in folder.glob("last*.ckpt") if re.fullmatch(r"last(-v?\d+)?\.ckpt", p.name)]
    return max(lasts, key=lambda p: p.stat().st_mtime) if lasts else folder / "last.ckpt"


def resume_checkpoint(ckpt_path: str | Path, folder: str | Path,
                      warn: Callable[[str], None] | None = None) -> Path | None:
    """The checkpoint a fit resumes from, for ``--ckpt_path`` ``ckpt_path`` (``"last"``: ``folder/last.ckpt``
    or its newest version; or a file): the first readable one of :func:`_candidates`, once the partial
    files of writes a kill interrupted are removed. Unreadable ones passed over get one
    warning line (``warn``, default: stderr) naming them, why, and which file and global step the fit goes
    on from. None: ``"last"`` and no checkpoint at all (a fresh start). No readable one: a
    :class:`CheckpointError` naming the requested file."""
    warn = warn or (lambda msg: print(msg, file=sys.stderr, flush=True))
    folder = Path(folder)
    _remove_partial_writes(folder)
    named = _newest_last(folder) if str(ckpt_path) == "last" else Path(ckpt_path)
    candidates = _candidates(named, named.parent if str(ckpt_path) != "last" else folder)
    if not candidates:
        if str(ckpt_path) == "last":
            return None
        raise CheckpointError(named, "checkpoint not found")
    bad: list[CheckpointError] = []
    for path in candidates:
        try:
            step = read_checkpoint(path).get("global_step")
        except CheckpointError as exc:
            bad.append(exc)
            continue
        if bad:  # moved aside, so that the next save does not keep a damaged file as the previous one
            for exc in bad:
                os.replace(exc.path, exc.path.with_name(exc.path.name + ".unreadable"))
            moved = ", ".join(f"{e.path.name}.unreadable" for e in bad)
            warn(f"warning: {'; '.join(map(str, bad))} (moved to {moved}); resuming from {path} "
                 f"(global step {step})")
        return path
    also = f" (nor is any other checkpoint in {named.parent}: {', '.join(str(e.path.name) for e in bad[1:])})" \
        if len(bad) > 1 else ""
    first = bad[0]
    raise CheckpointError(first.path, first.problem + also)
