"""Which ``Phi`` carries points over a correspondence: the paper's piecewise linear interpolator
(Sec. 2) or the smoothing thin-plate spline (:mod:`gnnreg.registration.thin_plate`).

A model's choice is its ``interpolator`` / ``interpolator_smoothing`` / ``interpolator_tangential_weight`` /
``interpolator_centres`` / ``interpolator_inverse_consistent`` hyperparameters (stored in the checkpoint, so
``evaluate``, ``transfer`` and the training's validation TRE use the same ``Phi``);
:meth:`Phi.basis` is the part that depends on the source points alone (the Delaunay
tetrahedralisation, or the factorised spline system), to share between all maps out of one source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gnnreg.mesh.topology import vertex_normals
from gnnreg.registration.interpolator import PiecewiseLinearInterpolator, triangulate
from gnnreg.registration.thin_plate import InverseConsistentTransfer, ThinPlateBasis

INTERPOLATORS = ("piecewise_linear", "thin_plate")

__all__ = ["INTERPOLATORS", "BasisCache", "Phi"]


@dataclass(frozen=True)
class Phi:
    """``kind``: ``"piecewise_linear"`` (the paper's) or ``"thin_plate"``; ``smoothing``: the
    thin-plate spline's smoothing per vertex pair (mm^2, :mod:`gnnreg.registration.thin_plate`;
    must be 0 for the piecewise linear one, which interpolates)."""

    kind: str = "piecewise_linear"
    smoothing: float = 0.0
    #: the thin-plate spline's weight of each vertex pair's tangential misfit (1: isotropic; < 1: the
    #: pairs are trusted across the surface more than along it, :mod:`gnnreg.registration.thin_plate`)
    tangential_weight: float = 1.0
    #: how many source points carry the spline's kernel (0: all; farthest-point samples otherwise)
    centres: int = 0
    #: carry points by the mean of the spline src -> dst and the inverse of the spline dst -> src
    #: (:class:`gnnreg.registration.thin_plate.InverseConsistentTransfer`)
    inverse_consistent: bool = False

    def __post_init__(self):
        if self.kind not in INTERPOLATORS:
            raise ValueError(f"interpolator: expected one of {INTERPOLATORS}, got {self.kind!r}")
        if not np.isfinite(self.smoothing) or self.smoothing < 0:
            raise ValueError(f"interpolator_smoothing: must be finite and >= 0, got {self.smoothing}")
        if self.kind == "piecewise_linear" and self.smoothing != 0:
            raise ValueError("interpolator_smoothing: the piecewise linear interpolator interpolates exactly; "
                             f"a smoothing of {self.smoothing} needs interpolator 'thin_plate'")
        if not 0.0 < self.tangential_weight <= 1.0:
            raise ValueError(f"interpolator_tangential_weight: must lie in (0, 1], got {self.tangential_weight}")
        if self.centres < 0:
            raise ValueError(f"interpolator_centres: must be >= 0, got {self.centres}")
        thin_plate_only = self.tangential_weight != 1.0 or self.centres or self.inverse_consistent
        if self.kind == "piecewise_linear" and thin_plate_only:
            raise ValueError("interpolator_tangential_weight / interpolator_centres / interpolator_inverse_consistent: "
                             "options of the 'thin_plate' interpolator, not of the piecewise linear one")

    @property
    def needs_normals(self) -> bool:
        """Whether :meth:`basis` needs the source mesh's faces (for its vertex normals)."""
        return self.tangential_weight < 1.0

    def basis(self, src, faces=None):
        """What every map out of the source points ``src`` (N, 3) shares; ``faces`` (F, 3) of the
        mesh they are the vertices of, needed when :attr:`needs_normals`."""
        if self.kind == "piecewise_linear":
            return triangulate(src)
        normals = None
        if self.needs_normals:
            if faces is None:
                raise ValueError("interpolator_tangential_weight < 1 needs the source mesh's faces (its normals)")
            normals = vertex_normals(torch.as_tensor(np.asarray(src, np.float64)),
                                     torch.as_tensor(np.asarray(faces, np.int64))).numpy()
        return ThinPlateBasis(src, self.smoothing, normals=normals, tangential_weight=self.tangential_weight,
                              centres=self.centres)

    def __call__(self, src, dst, basis=None, faces=None, dst_basis=None):
        """``Phi`` from ``src`` to ``dst`` (both (N, 3), world mm), with ``basis`` from
        :meth:`basis` of the same ``src`` (computed here when None, with ``faces``) and, when
        :attr:`inverse_consistent`, ``dst_basis`` the same of ``dst``."""
        if self.kind == "piecewise_linear":
            return PiecewiseLinearInterpolator(src, dst, triangulation=basis)
        forward = self._checked(src, basis, faces).fit(dst)
        if not self.inverse_consistent:
            return forward
        return InverseConsistentTransfer(forward, self._checked(dst, dst_basis, faces).fit(src))

    def _checked(self, src, basis, faces):
        if basis is None:
            return self.basis(src, faces)
        if (not np.array_equal(basis.src, src) or basis.smoothing != self.smoothing
                or basis.tangential_weight != self.tangential_weight or basis.requested_centres != self.centres):
            raise ValueError("basis: it is not the thin-plate system of these src points at this smoothing, "
                             "tangential weight and centre count")
        return basis


class BasisCache:
    """:meth:`Phi.basis` of fixed source meshes (a model's reference), computed once per
    (source, Phi): every map out of that source shares it."""

    def __init__(self):
        self._bases: dict[tuple, object] = {}

    def __call__(self, phi: Phi, key, src, faces=None):
        """The basis of ``src`` (N, 3) under ``phi``; ``key`` names the source (the same key must
        mean the same points)."""
        if (key, phi) not in self._bases:
            self._bases[key, phi] = phi.basis(src, faces)
        return self._bases[key, phi]
