"""Which ``Phi`` carries points over a correspondence: the paper's piecewise linear interpolator
(Sec. 2) or the smoothing thin-plate spline (:mod:`gnnreg.registration.thin_plate`).

A model's choice is its ``interpolator`` / ``interpolator_smoothing`` hyperparameters (stored in the
checkpoint, so ``evaluate``, ``transfer`` and the training's validation TRE use the same ``Phi``);
:meth:`Phi.basis` is the part that depends on the source points alone (the Delaunay
tetrahedralisation, or the factorised spline system), to share between all maps out of one source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gnnreg.registration.interpolator import PiecewiseLinearInterpolator, triangulate
from gnnreg.registration.thin_plate import ThinPlateBasis

INTERPOLATORS = ("piecewise_linear", "thin_plate")

__all__ = ["INTERPOLATORS", "Phi"]


@dataclass(frozen=True)
class Phi:
    """``kind``: ``"piecewise_linear"`` (the paper's) or ``"thin_plate"``; ``smoothing``: the
    thin-plate spline's smoothing per vertex pair (mm^2, :mod:`gnnreg.registration.thin_plate`;
    must be 0 for the piecewise linear one, which interpolates)."""

    kind: str = "piecewise_linear"
    smoothing: float = 0.0

    def __post_init__(self):
        if self.kind not in INTERPOLATORS:
            raise ValueError(f"interpolator: expected one of {INTERPOLATORS}, got {self.kind!r}")
        if not np.isfinite(self.smoothing) or self.smoothing < 0:
            raise ValueError(f"interpolator_smoothing: must be finite and >= 0, got {self.smoothing}")
        if self.kind == "piecewise_linear" and self.smoothing != 0:
            raise ValueError("interpolator_smoothing: the piecewise linear interpolator interpolates exactly; "
                             f"a smoothing of {self.smoothing} needs interpolator 'thin_plate'")

    def basis(self, src):
        """What every map out of the source points ``src`` (N, 3) shares."""
        if self.kind == "piecewise_linear":
            return triangulate(src)
        return ThinPlateBasis(src, self.smoothing)

    def __call__(self, src, dst, basis=None):
        """``Phi`` from ``src`` to ``dst`` (both (N, 3), world mm), with ``basis`` from
        :meth:`basis` of the same ``src`` (computed here when None)."""
        if self.kind == "piecewise_linear":
            return PiecewiseLinearInterpolator(src, dst, triangulation=basis)
        if basis is None:
            basis = ThinPlateBasis(src, self.smoothing)
        elif not np.array_equal(basis.src, src) or basis.smoothing != self.smoothing:
            raise ValueError("basis: it is not the thin-plate system of these src points at this smoothing")
        return basis.fit(dst)
