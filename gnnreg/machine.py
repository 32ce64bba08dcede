"""What a run was computed on and how it was started, for its provenance record.

Timings and even trained weights depend on the CPU (its vector extensions pick the kernels: a
bfloat16 path is native only with AVX512-BF16 or AMX), so every run folder records the machine
beside the git commit, and the results documents print it.
"""

from __future__ import annotations

import os
import platform
import shlex
import sys
from datetime import UTC, datetime
from pathlib import Path

__all__ = ["VECTOR_FLAGS", "command_line", "machine", "now"]

#: The CPU flags that decide which kernels torch and oneDNN run, in the order they are printed.
VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def _cpuinfo(path: Path) -> tuple[str | None, set[str]]:
    """The first ``model name`` and ``flags`` of a ``/proc/cpuinfo``-style file."""
    model, flags = None, set()
    try:
        text = path.read_text()
    except OSError:
        return None, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, flags


def machine(cpuinfo: str | Path = "/proc/cpuinfo") -> dict:
    """The CPU model, the cores this process may use, the vector flags of :data:`VECTOR_FLAGS` the
    CPU has, the OS, and the GPU when torch is already loaded and sees one."""
    model, flags = _cpuinfo(Path(cpuinfo))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count()
    info = {"cpu": model or platform.processor() or platform.machine(), "cores": cores,
            "vector_flags": [f for f in VECTOR_FLAGS if f in flags], "os": platform.platform(terse=True)}
    torch = sys.modules.get("torch")  # never imported here only to ask
    if torch is not None and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


#: the ``gnnreg`` command being run (set by :func:`gnnreg.cli.main`, which may be called in-process)
_invocation: list[str] | None = None


def set_invocation(argv: list[str]) -> None:
    """Record the command :func:`command_line` names (the program and its arguments)."""
    global _invocation
    _invocation = list(argv)


def command_line(argv: list[str] | None = None) -> str:
    """The command as typed, the program by its name (``gnnreg demo ...``), quoted for a shell:
    ``argv``, else the ``gnnreg`` command being run, else the process's own arguments."""
    argv = list((_invocation if _invocation is not None else sys.argv) if argv is None else argv)
    if not argv:
        return ""
    return shlex.join([Path(argv[0]).name, *argv[1:]])


def now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return datetime.now(UTC).isoformat(timespec="seconds")
