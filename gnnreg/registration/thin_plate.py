"""A smoothing thin-plate spline ``Phi`` over the vertex pairs (our alternative to Sec. 2's
piecewise linear interpolator; not in the paper).

The paper's ``Phi`` (:class:`gnnreg.registration.interpolator.PiecewiseLinearInterpolator`) is exact
at every vertex pair, so each pair's error (a vertex that slid along the surface) enters the
carried points unfiltered: an interior point such as a sub-region centroid is interpolated from the
four corners of its Delaunay tetrahedron, often vertices of distant parts. This one fits the
displacement ``d_i = dst_i - src_i`` with a polyharmonic spline that trades exactness for
smoothness,

    f = argmin  1/N sum_i |f(src_i) - d_i|^2  +  s * ||f||_K^2,
    f(p) = sum_i w_i phi(|p - src_i|) + c_0 + C p,       phi(r) = r^2 log r,

with the affine part ``(c_0, C)`` free (not penalised), so any affine map of the source points is
reproduced exactly, at every smoothing. Its solution is the linear system

    [K + N s I   P] [w]   [d]
    [P^T         0] [c] = [0],        K_ij = phi(|src_i - src_j|),  P_i = (1, src_i),

(``scipy.interpolate.RBFInterpolator`` with ``kernel="thin_plate_spline"``, ``degree=1`` and
``smoothing = N s`` solves the same one; ``tests/test_thin_plate.py`` checks the two agree). ``s``
(``smoothing``: the weight of the spline's norm against the *mean* squared misfit in mm^2) is per vertex
pair, so the same value smooths a 1.5k-vertex mesh and a 6k-vertex mesh of the same vertebra alike;
``s = 0`` interpolates.

**Trusting the normals** (``tangential_weight`` w_t < 1, with the source's vertex ``normals``; our
variant). A vertex pair's displacement is reliable across the surface and not along it: the mesh
losses fit the surface, but a vertex can slide along it unseen (on held-out phantoms, projecting the
deformed meshes onto the true surfaces removes only a small part of their landmark TRE-pair: the rest
is sliding). So each pair's misfit is weighted ``r^T W_i r`` with ``W_i = n_i n_i^T + w_t (I - n_i n_i^T)``:
the normal part in full, the tangential part by w_t, and where the vertices slide the spline's
smoothness decides (the sign of ``n_i`` does not matter). The three coordinates then couple, so the
spline's kernel sits on ``centres`` source points (farthest-point samples; 0: all of them) and is fitted
by least squares,

    min_x  1/N sum_i (A_i x - d_i)^T W_i (A_i x - d_i)  +  s sum_c w_c^T K_cc w_c,

(``A_i``: the kernel at the centres and the affine part at ``src_i``; ``w_c``: coordinate c's kernel
weights), whose normal equations depend on the source points and normals only: factorised once per
source too. With w_t = 1 and every point a centre it is the system above (tests), and any affine map
is still reproduced exactly.

The matrix depends on the source points only, so :class:`ThinPlateBasis` factorises it once and every
map out of the same source (all N pairs of one deformed mesh, or all targets of the reference) is
one triangular solve. Points outside the source's convex hull are extrapolated by the spline (it
tends to its affine part) and flagged in :attr:`TransferResult.outside_hull`, as Sec. 2's ``Phi``
flags its fallback.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lu_factor, lu_solve
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import cdist

from gnnreg.registration.correspondence import as_points
from gnnreg.registration.interpolator import DegenerateCorrespondenceError, TransferResult

__all__ = ["InverseConsistentTransfer", "ThinPlateBasis", "ThinPlateInterpolator"]


def _kernel(r: np.ndarray) -> np.ndarray:
    """``phi(r) = r^2 log r`` with ``phi(0) = 0``."""
    out = np.zeros_like(r)
    pos = r > 0
    out[pos] = r[pos] ** 2 * np.log(r[pos])
    return out


def farthest_points(points: np.ndarray, m: int) -> np.ndarray:
    """Indices of ``m`` of ``points`` (N, 3) spread by farthest-point sampling from point 0
    (deterministic)."""
    idx = np.zeros(m, dtype=np.int64)
    dist = np.linalg.norm(points - points[0], axis=1)
    for k in range(1, m):
        idx[k] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[idx[k]], axis=1))
    return idx


class ThinPlateBasis:
    """The factorised system of one source point set (N, 3) at one ``smoothing`` (see the module
    docstring); :meth:`fit` gives the interpolator for a set of destination points.
    ``tangential_weight`` < 1 (with the source's unit ``normals``, (N, 3)) or ``centres`` > 0 gives
    the least-squares spline of the module docstring's second part."""

    def __init__(self, src, smoothing: float, *, normals=None, tangential_weight: float = 1.0, centres: int = 0):
        self.src = as_points(src, "src")
        if not np.isfinite(smoothing) or smoothing < 0:
            raise ValueError(f"smoothing: must be finite and >= 0, got {smoothing}")
        if not 0.0 < tangential_weight <= 1.0:
            raise ValueError(f"tangential_weight: must lie in (0, 1], got {tangential_weight}")
        n = len(self.src)
        if n < 4:
            raise DegenerateCorrespondenceError(f"src: need at least 4 points, got {n}")
        self.smoothing = float(smoothing)
        self.tangential_weight = float(tangential_weight)
        self.requested_centres = int(centres)
        self.least_squares = tangential_weight < 1.0 or centres > 0
        if not self.least_squares and self.smoothing == 0 and len(np.unique(self.src, axis=0)) < n:
            raise DegenerateCorrespondenceError("src: repeated points cannot be interpolated exactly (smoothing 0); "
                                                "give a positive smoothing")
        # the affine part in centred, scaled coordinates: the same span, a better-conditioned system
        self.shift = self.src.mean(axis=0)
        self.scale = float(np.abs(self.src - self.shift).max()) or 1.0
        poly = self._poly(self.src)
        if np.linalg.matrix_rank(poly) < 4:
            raise DegenerateCorrespondenceError("src: the points are coplanar or collinear (they span no volume)")
        if self.least_squares:
            self._least_squares_system(normals, int(centres))
        else:
            self.centres = self.src
            system = np.zeros((n + 4, n + 4))
            system[:n, :n] = _kernel(cdist(self.src, self.src))
            system[np.arange(n), np.arange(n)] += n * self.smoothing
            system[:n, n:] = poly
            system[n:, :n] = poly.T
            self._lu = lu_factor(system, check_finite=False)
        try:
            self._hull = ConvexHull(self.src).equations
        except QhullError as err:  # pragma: no cover - rank-4 points always have a hull
            raise DegenerateCorrespondenceError(f"src: no convex hull ({err})") from err

    def _least_squares_system(self, normals, centres: int) -> None:
        n = len(self.src)
        if self.tangential_weight < 1.0:
            if normals is None:
                raise ValueError("tangential_weight < 1 needs the source's vertex normals")
            normals = as_points(normals, "normals", n=n)
            normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        m = n if centres <= 0 or centres >= n else centres
        self.centres = self.src if m == n else self.src[farthest_points(self.src, m)]
        self._design = np.concatenate([_kernel(cdist(self.src, self.centres)), self._poly(self.src)], axis=1)
        k = self._design.shape[1]
        # W_i = w_t I + (1 - w_t) n_i n_i^T, per coordinate pair (a, c)
        eye = np.eye(3)
        self._weights = self.tangential_weight * np.broadcast_to(eye, (n, 3, 3)).copy()
        if self.tangential_weight < 1.0:
            self._weights += (1.0 - self.tangential_weight) * normals[:, :, None] * normals[:, None, :]
        system = np.zeros((3 * k, 3 * k))
        for a in range(3):
            for c in range(a, 3):
                block = (self._design * self._weights[:, a, c, None]).T @ self._design / n
                system[a * k:(a + 1) * k, c * k:(c + 1) * k] = block
                system[c * k:(c + 1) * k, a * k:(a + 1) * k] = block.T
        bending = _kernel(cdist(self.centres, self.centres))
        for a in range(3):
            system[a * k:a * k + m, a * k:a * k + m] += self.smoothing * bending
        self._lu = lu_factor(system, check_finite=False)

    def _poly(self, points: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ones((len(points), 1)), (points - self.shift) / self.scale], axis=1)

    def fit(self, dst) -> ThinPlateInterpolator:
        """``Phi`` from this basis's source points to ``dst`` (N, 3)."""
        dst = as_points(dst, "dst", n=len(self.src))
        d = dst - self.src
        if self.least_squares:
            rhs = (self._design.T @ np.einsum("iac,ic->ia", self._weights, d) / len(self.src)).T.reshape(-1)
            coef = lu_solve(self._lu, rhs, check_finite=False).reshape(3, -1).T
            m = len(self.centres)
            return ThinPlateInterpolator(self, dst, coef[:m], coef[m:])
        rhs = np.zeros((len(self.src) + 4, 3))
        rhs[: len(self.src)] = d
        coef = lu_solve(self._lu, rhs, check_finite=False)
        return ThinPlateInterpolator(self, dst, coef[: len(self.src)], coef[len(self.src):])

    def outside(self, points: np.ndarray) -> np.ndarray:
        """Whether each point (M, 3) lies outside the source's convex hull."""
        return (points @ self._hull[:, :3].T + self._hull[:, 3]).max(axis=1) > 1e-9


class ThinPlateInterpolator:
    """The smoothing thin-plate ``Phi`` of one vertex-pair set: call it on points (M, 3) (or one
    point (3,)) for a :class:`TransferResult`. Build it with :meth:`ThinPlateBasis.fit`, or
    directly from ``src``, ``dst`` and ``smoothing``."""

    def __init__(self, basis: ThinPlateBasis, dst: np.ndarray, weights: np.ndarray, affine: np.ndarray):
        self.basis = basis
        self.src = basis.src
        self.dst = dst
        self.weights = weights      # (M, 3) kernel weights w at the basis's centres
        self.affine = affine        # (4, 3) the affine part's coefficients in the basis's coordinates

    @classmethod
    def from_pairs(cls, src, dst, smoothing: float) -> ThinPlateInterpolator:
        return ThinPlateBasis(src, smoothing).fit(dst)

    def displacement(self, points: np.ndarray) -> np.ndarray:
        """``f(p)`` (M, 3) at points (M, 3)."""
        return _kernel(cdist(points, self.basis.centres)) @ self.weights + self.basis._poly(points) @ self.affine

    def __call__(self, points) -> TransferResult:
        pts = np.asarray(points, dtype=np.float64)
        pts = as_points(pts.reshape(1, 3) if pts.shape == (3,) else pts, "points")
        return TransferResult(pts + self.displacement(pts), self.basis.outside(pts))

    def inverse(self, points, start=None, tol: float = 1e-4, max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
        """The points ``q`` (M, 3) this map carries onto ``points`` (``q + f(q) = p``), by Newton
        steps with the affine part's Jacobian (exact for an affine map; the rest of ``f`` is smooth
        and small), from ``start`` (default ``points``). Returns ``(q, converged)``, ``converged``
        (M,) whether ``|q + f(q) - p| <= tol`` mm."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        step = np.linalg.inv(np.eye(3) + self.affine[1:].T / self.basis.scale)
        q = p.copy() if start is None else np.asarray(start, dtype=np.float64).reshape(-1, 3).copy()
        for _ in range(max_iter):
            residual = q + self.displacement(q) - p
            if np.abs(residual).max() <= tol:
                break
            q -= residual @ step.T
        residual = np.linalg.norm(q + self.displacement(q) - p, axis=1)
        return q, residual <= tol


class InverseConsistentTransfer:
    """The mean of two estimates of one map A -> B (our addition): ``forward`` (the spline fitted
    from A's points to B's) and the inverse of ``backward`` (the spline from B's points to A's).
    Each is fitted with its own source's normals and smoothing, and each carries part of the
    vertex pairs' error in its own way; their mean is closer to the true map than either (on the
    validation split, for TRE-pair, TRE-reference and the landmarks alike).
    Points whose inverse does not converge keep the forward estimate (``inverse_failed``)."""

    def __init__(self, forward: ThinPlateInterpolator, backward: ThinPlateInterpolator):
        self.forward, self.backward = forward, backward
        self.inverse_failed = np.zeros(0, dtype=bool)

    def __call__(self, points) -> TransferResult:
        ahead = self.forward(points)
        back, converged = self.backward.inverse(np.asarray(points, np.float64).reshape(-1, 3), start=ahead.points)
        self.inverse_failed = ~converged
        moved = np.where(converged[:, None], 0.5 * (ahead.points + back), ahead.points)
        return TransferResult(moved, ahead.outside_hull)
