"""The paper's piecewise linear interpolator ``Phi(R^{a,b}, p)`` (Sec. 2).

``Phi`` carries any point ``p`` of image a into image b using the paired points
``R^{a,b} = {(src_i, dst_i)}``: the source points are tetrahedralised (Delaunay) and the
displacement ``dst - src`` is interpolated linearly inside each tetrahedron with barycentric
coordinates, ``Phi(p) = p + sum_j lambda_j(p) (dst_j - src_j)``. The map is continuous, exact at
the source points, and reproduces any affine map exactly inside the convex hull.

Outside the convex hull of the source points barycentric interpolation is undefined. There the
displacement is the inverse-distance-weighted mean of the displacements of the ``k`` nearest source
points, ``d(p) = sum_i w_i d_i / sum_i w_i`` with ``w_i = 1 / |p - src_i|^power`` (the exact
displacement of a source point if ``p`` coincides with one), and the point is flagged in
:attr:`TransferResult.outside_hull`.

Performance: the first query makes scipy compute a barycentric transform for every tetrahedron
with one small LAPACK call each. Multithreaded OpenBLAS makes that many times slower on a busy
machine than ``OPENBLAS_NUM_THREADS=1``; set it
(or limit threads with threadpoolctl) in evaluation processes. Later queries take milliseconds, so
maps that share their source points share one :func:`triangulate` (``triangulation=``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree
from threadpoolctl import threadpool_limits

from gnnreg.registration.correspondence import as_points

__all__ = ["DegenerateCorrespondenceError", "PiecewiseLinearInterpolator", "TransferResult", "triangulate"]


class DegenerateCorrespondenceError(ValueError):
    """The source points span no volume (fewer than 4 points, or all coplanar/collinear)."""


class TransferResult(NamedTuple):
    """Transferred points (M, 3) and, per point, whether it lay outside the source hull (M,)."""

    points: np.ndarray
    outside_hull: np.ndarray


class PiecewiseLinearInterpolator:
    """``Phi(R^{a,b}, .)`` built from paired ``src`` (N, 3) and ``dst`` (N, 3) points (world mm).

    Parameters
    ----------
    src, dst:
        Corresponding points, row ``i`` of ``src`` maps to row ``i`` of ``dst``.
    k:
        Number of nearest source points used by the outside-hull fallback (capped at N).
    power:
        Inverse-distance exponent of the fallback.

    Calling the interpolator on points (M, 3) (or one point (3,)) returns a
    :class:`TransferResult`; a single point gives arrays of shape (1, 3) and (1,).
    Duplicate source points are merged by Qhull (one of them is used).
    """

    def __init__(self, src, dst, *, k: int = 8, power: float = 2.0, triangulation: Delaunay | None = None):
        self.src = as_points(src, "src")
        self.dst = as_points(dst, "dst", n=len(self.src))
        if k < 1:
            raise ValueError(f"k: must be at least 1, got {k}")
        if power <= 0:
            raise ValueError(f"power: must be positive, got {power}")
        self.k = min(int(k), len(self.src))
        self.power = float(power)
        self.displacements = self.dst - self.src
        if triangulation is None:
            self.tri = triangulate(self.src)
        elif triangulation.points.shape != self.src.shape or not np.array_equal(triangulation.points, self.src):
            raise ValueError("triangulation: it is not the Delaunay tetrahedralisation of these src points")
        else:
            self.tri = triangulation
        self._tree: cKDTree | None = None

    def __call__(self, points) -> TransferResult:
        pts = np.asarray(points, dtype=np.float64)
        pts = as_points(pts.reshape(1, 3) if pts.shape == (3,) else pts, "points")
        corners, lam, inside = self.barycentric_weights(pts)
        outside = ~inside
        disp = np.empty_like(pts)
        if inside.any():
            disp[inside] = np.einsum("mj,mjc->mc", lam[inside], self.displacements[corners[inside]])
        if outside.any():
            disp[outside] = self._inverse_distance(pts[outside])
        return TransferResult(pts + disp, outside)

    def barycentric_weights(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(corners, lam, inside)``: for each point (M, 3) the four source-point indices of its
        tetrahedron (M, 4), its barycentric coordinates there (M, 4) and whether it lies inside
        the hull (M,); rows of points outside are zero. Inside the hull
        ``Phi(p) = sum_j lam_j dst[corners_j]``, linear in ``dst``: a loss on carried points is
        differentiable in the destination points (the training-time landmark term)."""
        pts = as_points(np.asarray(points, dtype=np.float64).reshape(-1, 3), "points")
        # scipy's per-tetrahedron barycentric transforms (computed on the first query) are tiny
        # LAPACK solves, which multithreaded OpenBLAS slows down many times on a busy machine, so
        # BLAS runs on one thread for the query
        with threadpool_limits(limits=1, user_api="blas"):
            simplex = self.tri.find_simplex(pts)
            inside = simplex >= 0
            corners = np.zeros((len(pts), 4), dtype=np.int64)
            lam = np.zeros((len(pts), 4))
            if inside.any():
                corners[inside], lam[inside] = self._lambdas(pts[inside], simplex[inside])
        return corners, lam, inside

    def _lambdas(self, pts: np.ndarray, simplex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corner indices and barycentric coordinates in the containing tetrahedra.

        ``transform[s]`` holds ``T^{-1}`` (3x3) and the reference vertex ``r``:
        ``lambda_{0..2} = T^{-1} (p - r)``, ``lambda_3 = 1 - sum``."""
        t = self.tri.transform[simplex]
        lam3 = np.einsum("mij,mj->mi", t[:, :3, :], pts - t[:, 3, :])
        return self.tri.simplices[simplex], np.concatenate([lam3, 1.0 - lam3.sum(axis=1, keepdims=True)], axis=1)

    def _inverse_distance(self, pts: np.ndarray) -> np.ndarray:
        """Fallback outside the hull: IDW of the ``k`` nearest source displacements."""
        if self._tree is None:
            self._tree = cKDTree(self.src)
        dist, idx = self._tree.query(pts, k=self.k)
        dist = dist.reshape(len(pts), self.k)
        idx = idx.reshape(len(pts), self.k)
        out = np.empty_like(pts)
        hit = dist[:, 0] == 0.0
        out[hit] = self.displacements[idx[hit, 0]]
        miss = ~hit
        w = 1.0 / dist[miss] ** self.power
        out[miss] = np.einsum("mk,mkc->mc", w, self.displacements[idx[miss]]) / w.sum(axis=1)[:, None]
        return out


def triangulate(src) -> Delaunay:
    """The Delaunay tetrahedralisation of source points (N, 3), to share between interpolators
    with the same source (``triangulation=``): every map out of one deformed mesh, or out of the
    reference, tetrahedralises the same points, and after the first query the triangulation also
    holds scipy's per-tetrahedron barycentric transforms (most of a query's cost, see above)."""
    src = as_points(src, "src")
    _check_spans_volume(src)
    try:
        return Delaunay(src)
    except QhullError as err:
        raise DegenerateCorrespondenceError(f"src: Delaunay tetrahedralisation failed: {err}") from err


def _check_spans_volume(src: np.ndarray) -> None:
    if len(src) < 4:
        raise DegenerateCorrespondenceError(f"src: need at least 4 points to tetrahedralise, got {len(src)}")
    centred = src - src.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[2] <= 1e-9 * max(sv[0], 1e-300):
        raise DegenerateCorrespondenceError(
            "src: points are coplanar or collinear (singular values "
            f"{sv[0]:.3g}, {sv[1]:.3g}, {sv[2]:.3g}); a volume tetrahedralisation needs 3-D spread"
        )
