"""The phantoms' smooth non-rigid warp and its inverse.

A phantom vertebra's part primitives are evaluated at the warped local point
``w(q) = q + sum_m amp_m sin(k_m . q + phase_m)`` (:mod:`data_modules.phantoms`); a point ``x`` fixed
on the primitives (a landmark, :mod:`data_modules.phantom_landmarks`) therefore lies at the local
``q`` with ``w(q) = x``.
"""

from __future__ import annotations

import numpy as np


def warp(q: np.ndarray, modes: list[dict]) -> np.ndarray:
    """Smooth non-rigid warp ``q + sum_m amp_m sin(k_m . q + phase_m)`` of local points."""
    out = q.copy()
    for m in modes:
        out += np.sin(q @ np.asarray(m["k"], np.float32) + np.float32(m["phase"]))[:, None] * np.asarray(
            m["amp"], np.float32)
    return out


def unwarp(x: np.ndarray, modes: list[dict], tol: float = 1e-9, max_iter: int = 200) -> np.ndarray:
    """The local points ``q`` (N, 3) with ``warp(q) = x``, by fixed-point iteration (the warp moves a
    point by at most a few mm over tens of mm: a contraction), in float64; ``RuntimeError`` if it does
    not converge to ``tol`` mm."""
    x = np.asarray(x, np.float64)
    q = x.copy()
    for _ in range(max_iter):
        q_new = x - (warp(q, modes) - q)
        if np.abs(q_new - q).max() < tol:
            return q_new
        q = q_new
    raise RuntimeError("unwarp: the phantom warp could not be inverted (no convergence)")
