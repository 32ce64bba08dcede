"""Atomic file output: write to a temporary sibling, flush it to the disk, then rename into place.

Nothing half-written is ever left under the final name, a failed write leaves no temp file, and the file
that was there before stays as it was until the new one is complete and on the disk (the temp file and
the folder are fsynced, so a power cut cannot leave an empty or truncated file under the final name).
A full disk (ENOSPC) ends in :class:`data_modules.errors.DiskFull`, a one-line
``<path>: no space left on device``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path


def _suffixes(path: Path) -> str:
    name = path.name
    for double in (".nii.gz", ".mrk.json", ".tar.gz"):
        if name.endswith(double):
            return double
    return path.suffix


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | Path) -> None:
    """Make a rename in folder ``path`` durable (a no-op where the file system cannot sync a folder)."""
    try:
        _fsync(Path(path))
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise
        # EINVAL/EBADF: a file system without folder fsync


def _is_disk_full(exc: BaseException) -> bool:
    from data_modules.errors import DiskFull  # here: data_modules imports this module

    return isinstance(exc, DiskFull) or (isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT))


def _disk_full(path: Path) -> Exception:
    from data_modules.errors import DiskFull

    return DiskFull(path, "no space left on device (nothing was written; free some space and run again)")


@contextlib.contextmanager
def atomic_write(path: str | Path, before_replace: Callable[[], None] | None = None) -> Iterator[Path]:
    """Yield a temporary path (same folder, same suffix) and move it to ``path`` on success, once it is
    fsynced (``before_replace`` runs just before the rename: the new file is complete by then)."""
    path = Path(path)
    suffix = _suffixes(path)
    stem = path.name[: len(path.name) - len(suffix)] if suffix else path.name
    tmp = path.with_name(f".{stem}.{uuid.uuid4().hex[:8]}.tmp{suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        if tmp.is_file():
            _fsync(tmp)
        if before_replace is not None:
            before_replace()
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except Exception as exc:
        if isinstance(exc, OSError) and _is_disk_full(exc):
            raise _disk_full(path) from None
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling folder and rename it to ``path`` on success.

    ``path`` must not exist or be an empty folder (it is then replaced). A full disk while the folder is
    being filled is a ``DiskFull`` naming ``path`` (the temporary folder is removed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            path.rmdir()
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except Exception as exc:
        if _is_disk_full(exc):  # also a file inside: the folder is what the user asked for
            raise _disk_full(path) from None
        raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
