"""Process-wide settings for CPU throughput, applied by the ``gnnreg`` / ``lightning`` commands.

A 3-D U-Net allocates and frees tensors of hundreds of megabytes on every forward pass (at the
paper profile a full-resolution 16-channel map of 192 x 192 x 128 voxels, in float32).
glibc's malloc serves every block above its mmap threshold with a fresh ``mmap`` and hands it back
to the kernel on ``free``, so each pass faults in and zeroes those pages again, and a paper-size
forward on a small CPU spends most of its time in the kernel (``benchmarks/model_speed.py``).
Keeping freed memory in the process lets the next pass reuse pages that are already mapped.
"""

from __future__ import annotations

import ctypes
import os

# mallopt(3) parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

#: set to "system" to keep the C library's own malloc settings
ENV = "GNNREG_MALLOC"


def glibc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc (the one with ``mallopt``'s parameters above):
    the symbols already loaded into this process, so no library search at start-up."""
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    # glibc names its version; musl or macOS's libc has no gnu_get_libc_version
    return libc if hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallopt") else None


def retain_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the kernel.

    Large blocks come from the heap instead of separate ``mmap`` calls (``M_MMAP_MAX = 0``) and the
    heap is never trimmed (``M_TRIM_THRESHOLD`` at its maximum), so the resident memory stays at
    the process's high-water mark (somewhat above what glibc's defaults keep) and a
    repeated allocation of the same size costs no page faults. Returns whether the settings were
    applied: ``False`` without glibc (macOS, musl) or when ``GNNREG_MALLOC=system``.
    """
    if os.environ.get(ENV, "").strip().lower() == "system":
        return False
    libc = glibc()
    if libc is None:
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
