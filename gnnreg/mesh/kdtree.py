"""The exact k-d tree the pose stage and the Chamfer losses query for closest points: pykdtree's
``KDTree``, loaded so that its OpenMP runtime cannot hang a forked process."""

from __future__ import annotations

import os


def _load_kdtree():
    """pykdtree's ``KDTree``. Its queries run in OpenMP. Once torch is loaded, they run in torch's
    OpenMP runtime (torch loads it globally first) and follow torch's thread count, which a
    DataLoader worker sets to 1. Loaded before torch, pykdtree uses a libgomp of its own, which
    reads ``OMP_NUM_THREADS`` once, when it loads; that is set to one thread here. A process
    forked from one whose OpenMP pool has run hangs in its next parallel region unless it runs one
    thread (seen here with torch's own convolutions as with the queries)."""
    saved = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        from pykdtree.kdtree import KDTree
    finally:
        if saved is None:
            del os.environ["OMP_NUM_THREADS"]
        else:
            os.environ["OMP_NUM_THREADS"] = saved
    return KDTree


KDTree = _load_kdtree()
