"""One runner per run folder: a claim file that ``gnnreg experiment`` holds while it fits or evaluates.

``<run folder>/CLAIM`` is created atomically (``O_CREAT | O_EXCL``: of two runners only one can create
it) and holds JSON: ``host``, ``pid``, ``started`` and ``heartbeat`` (seconds since the epoch). A thread
of the holder rewrites ``heartbeat`` every ``stale_after / 4`` seconds (atomically: temp file and rename);
the claim is removed when the run ends, finished or failed.

A claim is *stale* -- its runner is gone -- when it names this host and a pid that no longer runs, or when
its heartbeat is older than ``stale_after`` seconds (``--claim-stale-after``; a runner on another host,
or one whose clock was stopped). A stale claim is taken over with a warning. Two runners that find the
same stale claim do not both take it: the taker first creates ``CLAIM.takeover`` exclusively.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from gnnreg.atomic import atomic_write

__all__ = ["CLAIM", "DEFAULT_STALE_AFTER_S", "Claim", "RunClaimed", "describe", "read_claim"]

CLAIM = "CLAIM"
#: seconds without a heartbeat after which a claim counts as abandoned (the heartbeat comes 4x as often)
DEFAULT_STALE_AFTER_S = 300.0


class RunClaimed(RuntimeError):
    """The run folder is claimed by another live runner; ``holder`` is its claim."""

    def __init__(self, folder: Path, holder: dict):
        self.folder, self.holder = folder, holder
        super().__init__(f"{folder}: claimed by {describe(holder)}")


def read_claim(folder: Path) -> dict | None:
    """The claim of a run folder, or None (none there; an unreadable one reads as ``{}``)."""
    try:
        return json.loads((Path(folder) / CLAIM).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}  # being written, or damaged: judged by its age below


def describe(claim: dict) -> str:
    """``host:pid since <start>, heartbeat <n> s ago``."""
    if not claim:
        return "an unreadable claim"
    age = time.time() - float(claim.get("heartbeat", 0))
    started = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(float(claim.get("started", 0))))
    return f"{claim.get('host')}:{claim.get('pid')} since {started}, heartbeat {age:.0f} s ago"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's live process
    return True


def stale_reason(claim: dict, path: Path, stale_after: float) -> str | None:
    """Why ``claim`` (read from ``path``) belongs to no live runner, or None when it may."""
    if claim.get("host") == socket.gethostname() and isinstance(claim.get("pid"), int) \
            and not _pid_alive(claim["pid"]):
        return f"its process {claim['pid']} on this host is gone"
    beat = float(claim["heartbeat"]) if "heartbeat" in claim else _mtime(path)
    if time.time() - beat > stale_after:
        return f"no heartbeat for {time.time() - beat:.0f} s (limit {stale_after:g} s)"
    return None


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return time.time()


@dataclass
class Claim:
    """The claim this runner holds on ``folder`` (:meth:`acquire`); a context manager that releases it."""

    folder: Path
    info: dict
    stale_after: float
    _stop: threading.Event | None = None
    _thread: threading.Thread | None = None

    @property
    def path(self) -> Path:
        return self.folder / CLAIM

    @classmethod
    def acquire(cls, folder: str | Path, stale_after: float = DEFAULT_STALE_AFTER_S,
                warn: Callable[[str], None] = print) -> Claim:
        """Claim ``folder``, taking over a stale claim with a warning (``warn``); raises
        :class:`RunClaimed` when a live runner holds it."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        now = time.time()
        info = {"host": socket.gethostname(), "pid": os.getpid(), "started": now, "heartbeat": now,
                "token": uuid.uuid4().hex}
        for _ in range(3):
            if _create(folder / CLAIM, info):
                claim = cls(folder, info, float(stale_after))
                claim._start_heartbeat()
                return claim
            held = read_claim(folder)
            if held is None:
                continue  # released meanwhile: try again
            why = stale_reason(held, folder / CLAIM, stale_after)
            if why is None:
                raise RunClaimed(folder, held)
            if _take_over(folder, held, stale_after):
                warn(f"warning: {folder}: taking over the claim of {describe(held)}: {why}")
        raise RunClaimed(folder, read_claim(folder) or {})

    def _start_heartbeat(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"claim-heartbeat {self.folder}", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(max(self.stale_after / 4, 0.05)):
            held = read_claim(self.folder)
            if not held or held.get("token") != self.info["token"]:
                return  # taken over (this runner was judged gone): the new holder's file is left alone
            self.info["heartbeat"] = time.time()
            with contextlib.suppress(OSError, ValueError):
                with atomic_write(self.path) as tmp:
                    tmp.write_text(json.dumps(self.info))

    def release(self) -> None:
        """Stop the heartbeat and remove the claim (if it is still this runner's)."""
        if self._stop is not None:
            self._stop.set()
            self._thread.join()
        held = read_claim(self.folder)
        if held and held.get("token") == self.info["token"]:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _create(path: Path, info: dict) -> bool:
    """Create ``path`` holding ``info`` if it does not exist (atomic: ``O_CREAT | O_EXCL``)."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(info))
        f.flush()
        os.fsync(f.fileno())
    return True


def _take_over(folder: Path, held: dict, stale_after: float) -> bool:
    """Remove the stale claim ``held`` unless another runner is taking it over (``CLAIM.takeover``, itself
    given up after ``stale_after``) or it changed meanwhile. True: this runner removed it."""
    lock = folder / f"{CLAIM}.takeover"
    if lock.exists() and time.time() - _mtime(lock) > stale_after:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
    if not _create(lock, {"host": socket.gethostname(), "pid": os.getpid()}):
        return False
    try:
        if read_claim(folder) != held:
            return False  # refreshed or replaced since it was judged stale
        with contextlib.suppress(FileNotFoundError):
            (folder / CLAIM).unlink()
        return True
    finally:
        lock.unlink()
