"""Classical pose of one surface onto another: trimmed, symmetric ICP, rigid -> similarity -> affine.

Not in the paper (our pose stage). Chamfer, normal and edge losses cannot see a surface
slide along itself, so a reference vertebra turned or scaled against its target is
matched by sliding vertices rather than by turning and scaling the mesh. This module finds that
global map first, by iterated closest points (Besl & McKay 1992) with a closed-form update per
iteration:

* rigid / similarity -- Umeyama (1991), weighted least squares rotation, scale and translation;
* affine -- ordinary least squares of ``y ~ A x + t``.

Correspondences are symmetric (every source point to its nearest target point and every target
point to its nearest moved source point), so the map cannot shrink the source into one part of the
target. The closest points come from pykdtree's k-d tree (:mod:`gnnreg.mesh.kdtree`: exact, as
scipy's ``cKDTree``, and faster; the queries are most of a fit). The worst ``trim`` fraction of each direction is
dropped (outlier blobs, a missing process). Several rotation starts about the centroid are tried
with a short rigid fit, and the one with the lowest trimmed Chamfer distance is refined (the others
too, best first, when its fit fails the checks below).

Every result is checked (:class:`PoseChecks`: residual, overlap, rotation, scale, anisotropy); a
stage that fails falls back to the previous one, down to centroid alignment, and says why.
Units are the caller's (the checks are in millimetres, so give points in mm).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from gnnreg.mesh.frames import apply_affine
from gnnreg.mesh.kdtree import KDTree

#: the pose stages in order; ``centroid`` is the translation between the two centroids
STAGES = ("centroid", "rigid", "similarity", "affine")
MODES = ("none", "rigid", "similarity", "affine")


def homogeneous(linear: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = linear
    m[:3, 3] = translation
    return m


def umeyama(x: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None, scaling: bool = True) -> np.ndarray:
    """The rotation R, scale s and translation t minimising sum_i w_i |s R x_i + t - y_i|^2
    (Umeyama 1991, Eq. 40-42), as a 4x4 matrix; ``scaling=False`` fixes s = 1 (rigid)."""
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    cov = (yc * w[:, None]).T @ xc
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    var_x = float(w @ (xc**2).sum(axis=1))
    scale = float(np.trace(np.diag(d) @ sign) / var_x) if scaling and var_x > 0 else 1.0
    return homogeneous(scale * rot, my - scale * rot @ mx)


def least_squares_affine(x: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The affine map (A, t) minimising sum_i w_i |A x_i + t - y_i|^2, as a 4x4 matrix."""
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = np.sqrt(w)[:, None]
    design = np.hstack([x, np.ones((len(x), 1))]) * sw
    sol, *_ = np.linalg.lstsq(design, y * sw, rcond=None)
    return homogeneous(sol[:3].T, sol[3])


def solve_increment(p: np.ndarray, y: np.ndarray, n: np.ndarray | None, stage: str,
                    point_weight: float = 0.01) -> np.ndarray:
    """One Gauss-Newton step of ICP: the map (4x4) of the given ``stage`` that moves the current
    points ``p`` towards their partners ``y``, minimising

        sum_i (n_i . (p_i' - y_i))^2 + point_weight * |p_i' - y_i|^2

    -- point-to-plane (Chen & Medioni 1992) with a point-to-point term that keeps sliding
    directions determined; without normals ``n`` it is point-to-point alone. ``affine`` solves
    p' = B p + b exactly (linear in B, b); ``rigid`` / ``similarity`` linearise
    p' = (1 + s) R(w) p + t about p's centroid and re-project the result onto the group
    (rotation exp([w]x), scale 1 + s). Point-to-point alone has the closed forms
    :func:`umeyama` and :func:`least_squares_affine`, used when ``n`` is None."""
    if n is None:
        return least_squares_affine(p, y) if stage == "affine" else umeyama(p, y, scaling=stage == "similarity")
    c = p.mean(axis=0)
    pc, resid = p - c, y - p  # B = I + dB: p' - p = J theta, J linear in theta; sum(pc) = 0
    # The normal equations H theta = g of the stacked system, summed in closed form (J is never
    # built): H = w^2 sum J_i^T J_i + sum a_i a_i^T, g = w^2 sum J_i^T r_i + sum a_i (n_i . r_i),
    # with a_i = J_i^T n_i the point-to-plane row. The centred pc make the cross terms with the
    # translation vanish.
    npc = int(len(p))
    w2 = float(point_weight)
    if stage == "affine":
        # theta = (rows of dB, b): J_i theta = dB pc_i + b
        plane = np.concatenate([(n[:, :, None] * pc[:, None, :]).reshape(npc, 9), n], axis=1)
        point = np.zeros((12, 12))
        g_point = np.zeros(12)
        m = pc.T @ pc
        for r in range(3):
            point[3 * r:3 * r + 3, 3 * r:3 * r + 3] = m
            point[9 + r, 9 + r] = npc
            g_point[3 * r:3 * r + 3] = pc.T @ resid[:, r]
        g_point[9:] = resid.sum(axis=0)
    else:
        # theta = (w, [s], t): J_i theta = w x pc_i (+ s pc_i) + t
        sim = stage == "similarity"
        cols = [_cross(pc, n)] + ([np.einsum("ni,ni->n", n, pc)[:, None]] if sim else []) + [n]
        plane = np.concatenate(cols, axis=1)
        k = plane.shape[1]
        point = np.zeros((k, k))
        g_point = np.zeros(k)
        sq = np.einsum("ni,ni->n", pc, pc)
        point[:3, :3] = sq.sum() * np.eye(3) - pc.T @ pc
        g_point[:3] = _cross(pc, resid).sum(axis=0)
        if sim:
            point[3, 3] = sq.sum()
            g_point[3] = np.einsum("ni,ni->", pc, resid)
        point[k - 3:, k - 3:] = npc * np.eye(3)
        g_point[k - 3:] = resid.sum(axis=0)
    b = np.einsum("ni,ni->n", n, resid)
    theta = np.linalg.solve(w2 * point + plane.T @ plane, w2 * g_point + plane.T @ b)
    if stage == "affine":
        linear, t = np.eye(3) + theta[:9].reshape(3, 3), theta[9:12]
    else:
        rot = Rotation.from_rotvec(theta[:3]).as_matrix()
        scale = 1.0 + theta[3] if stage == "similarity" else 1.0
        linear, t = scale * rot, theta[-3:]
    # p' = linear (p - c) + c + t
    return homogeneous(linear, c + t - linear @ c)


@dataclass(frozen=True)
class PoseChecks:
    """Plausibility of a fitted pose; a stage that fails one falls back to the previous stage.

    ``max_residual_mm``: the trimmed symmetric mean surface distance after the fit;
    ``min_overlap``: the symmetric overlap (:func:`surface_overlap`) at ``overlap_mm``;
    ``max_rotation_deg``: the rotation angle of the linear part's polar factor;
    ``scale_range``: the cube root of the determinant; ``max_anisotropy``: the ratio of the
    largest to the smallest singular value of the linear part.

    The defaults catch gross failures only: a fit that fails a check is replaced by a lower stage,
    down to centre alignment, and the GNN, trained on posed references, does worse from centre
    alignment than from an imperfect pose. Residual and overlap bounds tight enough to reject
    imperfect fits on poor masks (a real CT, surplus surface in a U-Net mask) made the pose worse,
    not better; the rotation, scale and anisotropy bounds are what keep an ICP off a wrong minimum.
    """

    max_residual_mm: float = 6.0
    min_overlap: float = 0.3
    overlap_mm: float = 3.0
    max_rotation_deg: float = 35.0
    scale_range: tuple[float, float] = (0.7, 1.45)
    max_anisotropy: float = 1.5

    def failures(self, affine: np.ndarray, residual: float, overlap: float) -> list[str]:
        linear = affine[:3, :3]
        sv = np.linalg.svd(linear, compute_uv=False)
        det = float(np.linalg.det(linear))
        out = []
        if residual > self.max_residual_mm:
            out.append(f"residual {residual:.2f} mm > {self.max_residual_mm}")
        if overlap < self.min_overlap:
            out.append(f"overlap {overlap:.2f} < {self.min_overlap}")
        if det <= 0:
            return [*out, "reflection"]
        u, _, vt = np.linalg.svd(linear)
        angle = float(np.rad2deg(Rotation.from_matrix(u @ vt).magnitude()))
        if angle > self.max_rotation_deg:
            out.append(f"rotation {angle:.1f} deg > {self.max_rotation_deg}")
        scale = det ** (1.0 / 3.0)
        if not self.scale_range[0] <= scale <= self.scale_range[1]:
            out.append(f"scale {scale:.2f} outside {tuple(self.scale_range)}")
        if sv[0] / sv[-1] > self.max_anisotropy:
            out.append(f"anisotropy {sv[0] / sv[-1]:.2f} > {self.max_anisotropy}")
        return out


@dataclass
class PoseFit:
    """The accepted pose (source -> target, 4x4), the stage it reached, its trimmed Chamfer
    distance and overlap, and why any later stage was rejected."""

    affine: np.ndarray
    stage: str
    residual: float
    overlap: float
    requested: str
    rejected: dict[str, str] = field(default_factory=dict)
    #: rank of the rotation start the fit came from (0: the best-scored start, see :func:`fit_pose`)
    start_rank: int = 0

    @property
    def fell_back(self) -> bool:
        return self.stage != self.requested

    def describe(self) -> str:
        text = f"pose {self.stage} (residual {self.residual:.2f} mm, overlap {self.overlap:.2f})"
        if self.start_rank:
            text += f" from rotation start {self.start_rank + 1} by score"
        if self.rejected:
            text += "; rejected " + "; ".join(f"{s}: {why}" for s, why in self.rejected.items())
        return text


def _sample(count: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``n`` of ``count`` items: all of them, or a seeded draw without replacement."""
    return np.arange(count) if count <= n else rng.choice(count, n, replace=False)


def _quantile(d: np.ndarray, q: float) -> float:
    """The order statistic at ``floor(q (n - 1))``: what ``d <= np.quantile(d, q)`` keeps (linear
    interpolation lies below the next order statistic), by a partial sort."""
    k = int(np.floor(q * (len(d) - 1)))
    return float(np.partition(d, k)[k])


def _kept(d: np.ndarray, trim: float) -> np.ndarray:
    """The closest-point distances ``d`` that the trimmed fit and its score keep (a boolean mask):
    all but the worst ``trim`` fraction."""
    return d <= _quantile(d, 1.0 - trim)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross without its axis handling)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _seen(moved: np.ndarray, known) -> np.ndarray:
    """Which moved source points the target could show (``known``: a callable on points, None: all).
    Where the scan ends, the target has no surface, so no source point there is paired forwards."""
    if known is None:
        return np.ones(len(moved), bool)
    seen = np.asarray(known(moved), bool)
    return seen if seen.sum() >= 4 else np.ones(len(moved), bool)


def _kept_seen(d_fwd: np.ndarray, seen: np.ndarray, trim: float) -> np.ndarray:
    """The forward pairs kept: trimmed among the source points the target could show."""
    keep = np.zeros(len(d_fwd), bool)
    keep[seen] = _kept(d_fwd[seen], trim)
    return keep


def _pairs(moved: np.ndarray, tgt: np.ndarray, tgt_normals, tgt_tree: KDTree, trim: float, known=None):
    """Symmetric trimmed closest-point pairs: (indices into the source, target points, target
    normals or None, trimmed Chamfer distance); forwards only from the source points ``known``
    says the target could show (:func:`_seen`)."""
    d_fwd, i_fwd = tgt_tree.query(moved)
    d_bwd, i_bwd = KDTree(moved).query(tgt)
    keep_f, keep_b = _kept_seen(d_fwd, _seen(moved, known), trim), _kept(d_bwd, trim)
    src_idx = np.concatenate([np.flatnonzero(keep_f), i_bwd[keep_b]])
    tgt_idx = np.concatenate([i_fwd[keep_f], np.flatnonzero(keep_b)])
    normals = None if tgt_normals is None else tgt_normals[tgt_idx]
    return src_idx, tgt[tgt_idx], normals, 0.5 * (d_fwd[keep_f].mean() + d_bwd[keep_b].mean())


def _icp(src, tgt, tgt_normals, tgt_tree, affine, stage, iterations, trim, tol=1e-4, known=None):
    prev = np.inf  # stops when the trimmed Chamfer distance changes by less than tol (relative)
    for _ in range(int(iterations)):
        moved = apply_affine(affine, src)
        idx, y, n, cost = _pairs(moved, tgt, tgt_normals, tgt_tree, trim, known)
        affine = solve_increment(moved[idx], y, n, stage) @ affine
        if stage != "affine":  # keep the composed map exactly in its group
            affine = _project(affine, stage)
        if abs(prev - cost) <= tol * max(cost, 1e-12):
            break
        prev = cost
    return affine


def _project(affine: np.ndarray, stage: str) -> np.ndarray:
    u, sv, vt = np.linalg.svd(affine[:3, :3])
    scale = float(np.exp(np.log(sv).mean())) if stage == "similarity" else 1.0
    return homogeneous(scale * u @ vt, affine[:3, 3])


def surface_overlap(d_fwd: np.ndarray, d_bwd: np.ndarray, overlap_mm: float) -> float:
    """The symmetric surface overlap of a fit: the mean of the fraction of moved source points
    within ``overlap_mm`` of the target (``d_fwd``: their closest-point distances) and the fraction
    of target points within ``overlap_mm`` of the moved source (``d_bwd``) -- symmetric as the
    ICP's correspondences and residual are, so neither surplus target surface (a U-Net mask that
    also holds pieces of the neighbouring vertebrae) nor a target missing a process alone reads
    as a failed fit."""
    return 0.5 * (float(np.mean(d_fwd <= overlap_mm)) + float(np.mean(d_bwd <= overlap_mm)))


def _score(src, tgt, tgt_tree, affine, trim, overlap_mm, known=None):
    moved = apply_affine(affine, src)
    d_fwd, _ = tgt_tree.query(moved)
    d_bwd, _ = KDTree(moved).query(tgt)
    seen = _seen(moved, known)
    residual = 0.5 * (d_fwd[_kept_seen(d_fwd, seen, trim)].mean() + d_bwd[_kept(d_bwd, trim)].mean())
    return float(residual), surface_overlap(d_fwd[seen], d_bwd, overlap_mm)


def rotation_starts(angle_deg: float) -> list[np.ndarray]:
    """The identity and rotations by +-``angle_deg`` about each axis (7 starts); [identity] at 0."""
    starts = [np.eye(3)]
    if angle_deg > 0:
        for axis in np.eye(3):
            for sign in (1.0, -1.0):
                starts.append(Rotation.from_rotvec(sign * np.deg2rad(angle_deg) * axis).as_matrix())
    return starts


def fit_pose(source: np.ndarray, target: np.ndarray, mode: str = "affine", *,
             target_normals: np.ndarray | None = None, trim: float = 0.1,
             iterations: Sequence[int] = (15, 15, 15), start_angle_deg: float = 15.0, start_iterations: int = 5,
             start_points: int = 600,
             max_points: int = 2000, icp_points: int | None = None, polish_iterations: int = 0,
             tol: float = 1e-4, checks: PoseChecks | None = None, seed: int = 0,
             source_known: Callable[[np.ndarray], np.ndarray] | None = None) -> PoseFit:
    """Fit ``source`` points (N, 3) onto ``target`` points (M, 3) (any order, any counts) by
    centroid alignment, then trimmed symmetric ICP through the stages up to ``mode``
    (``rigid`` | ``similarity`` | ``affine``; ``none`` returns the centroid translation).

    ``source_known``: for a target that a scan's field of view cuts, a callable that says which
    (moved) source points lie where the scan holds the target (``None``: everywhere). Only those
    are paired forwards and scored, and the centroid alignment uses their centroid, so the
    source's part beyond the scan's end does not pull the fit onto the visible part.

    ``iterations`` per stage (rigid, similarity, affine); ``start_angle_deg`` the rotation starts
    (:func:`rotation_starts`), each fitted rigidly for ``start_iterations`` on up to
    ``start_points`` points; ``max_points`` subsamples both sets (seeded): the points every fit is
    scored and checked on. The ICP iterations run on at most ``icp_points`` of those (``None``:
    all of them): the nearest-neighbour queries are most of the stage's time, and the scores stay
    on the denser sets because the overlap check counts points near the other surface's *points*,
    so it reads lower on a sparser set. With ``polish_iterations`` the requested stage then goes on
    for up to that many iterations on all the scored points (coarse to fine). ``tol``: a stage stops
    when its trimmed Chamfer distance changes by less than this fraction. With ``target_normals`` (M, 3) the updates are
    point-to-plane (:func:`solve_increment`), which converges where point-to-point locks onto the
    vertex sampling. Each stage starts from the previous one's fit; the highest stage
    whose fit passes ``checks`` (``None``: :class:`PoseChecks`' defaults) is returned, else
    centroid alignment.

    The stages run from the best-scored rotation start. Only when its ``mode`` fit fails the
    checks do they run from the other starts too, best-scored first, and the first ``mode`` fit
    that passes is taken. Failing that, the highest stage that passed from any start is taken,
    with the lowest residual among ties. The report names the start used, and what was rejected
    from the best one. A poor mask's surface (a real CT unlike the training data) can hold a
    wrong minimum that scores best after the short rigid fits. The chain from another start may
    then reach the right one, which a lower stage of the wrong chain does not (seen on a real L1).
    """
    if mode not in MODES:
        raise ValueError(f"pose mode: expected one of {MODES}, got {mode!r}")
    source = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    target = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if len(source) < 4 or len(target) < 4:
        raise ValueError(f"fit_pose: need at least 4 points each, got {len(source)} source and {len(target)} target")
    if not 0.0 <= trim < 0.5:
        raise ValueError(f"fit_pose: trim must lie in [0, 0.5), got {trim}")
    checks = checks or PoseChecks()
    rng = np.random.default_rng(seed)
    if target_normals is not None:
        target_normals = np.asarray(target_normals, dtype=np.float64).reshape(-1, 3)
        if len(target_normals) != len(target):
            raise ValueError(f"fit_pose: {len(target_normals)} target normals for {len(target)} target points")
    src = source[_sample(len(source), max_points, rng)]
    keep = _sample(len(target), max_points, rng)
    tgt = target[keep]
    tgt_n = None if target_normals is None else target_normals[keep]
    tgt_tree = KDTree(tgt)
    if icp_points is None or icp_points >= max(len(src), len(tgt)):
        fine_src, fine_tgt, fine_n, fine_tree = src, tgt, tgt_n, tgt_tree
    else:
        fine_src = src[_sample(len(src), icp_points, rng)]
        fine = _sample(len(tgt), icp_points, rng)
        fine_tgt, fine_n = tgt[fine], None if tgt_n is None else tgt_n[fine]
        fine_tree = KDTree(fine_tgt)
    known = source_known
    c_src, c_tgt = source[_seen(source, known)].mean(axis=0), target.mean(axis=0)
    centroid = homogeneous(np.eye(3), c_tgt - c_src)
    def centroid_fit(rejected: dict[str, str]) -> PoseFit:  # scored only when it is the answer
        residual, overlap = _score(src, tgt, tgt_tree, centroid, trim, checks.overlap_mm, known)
        return PoseFit(centroid, "centroid", residual, overlap, "centroid" if mode == "none" else mode, rejected)

    if mode == "none":
        return centroid_fit({})
    # rotation starts about the source centroid, each refined briefly, on a coarse subsample
    coarse_src = src[_sample(len(src), start_points, rng)]
    coarse = _sample(len(tgt), start_points, rng)
    coarse_tgt, coarse_n = tgt[coarse], None if tgt_n is None else tgt_n[coarse]
    coarse_tree = KDTree(coarse_tgt)
    candidates = []
    for rot in rotation_starts(start_angle_deg):
        start = homogeneous(rot, c_tgt - rot @ c_src)
        fitted = _icp(coarse_src, coarse_tgt, coarse_n, coarse_tree, start, "rigid", start_iterations, trim, tol,
                      known)
        candidates.append((_score(coarse_src, coarse_tgt, coarse_tree, fitted, trim, checks.overlap_mm, known)[0],
                           fitted))
    order = sorted(range(len(candidates)), key=lambda i: candidates[i][0])  # stable: ties keep start order

    def chain(affine: np.ndarray) -> list[tuple[str, np.ndarray]]:
        fits = []
        for stage, n_iter in zip(STAGES[1:], iterations, strict=True):
            affine = _icp(fine_src, fine_tgt, fine_n, fine_tree, affine, stage, n_iter, trim, tol, known)
            if stage == mode and polish_iterations and fine_src is not src:
                affine = _icp(src, tgt, tgt_n, tgt_tree, affine, stage, polish_iterations, trim, tol, known)
            fits.append((stage, affine))
            if stage == mode:
                break
        return fits

    best_rejected, fallback = {}, None
    for rank, i in enumerate(order):
        rejected = {}
        for stage, affine in reversed(chain(candidates[i][1])):  # the highest stage that passes
            residual, overlap = _score(src, tgt, tgt_tree, affine, trim, checks.overlap_mm, known)
            why = checks.failures(affine, residual, overlap)
            if not why:
                fit = PoseFit(affine, stage, residual, overlap, mode, best_rejected if rank else rejected, rank)
                if stage == mode:
                    return fit
                key = (STAGES.index(stage), -residual)
                if fallback is None or key > fallback[0]:
                    fallback = (key, fit)
                break
            rejected[stage] = ", ".join(why)
        if rank == 0:
            best_rejected = rejected
    return fallback[1] if fallback is not None else centroid_fit(best_rejected)
