"""Curvature-weighted Chamfer loss L_chamfer (appendix Eq. loss-chamfer) and the nearest-vertex
correspondences it shares with the inter-mesh normal loss.

Points are (V, 3) or, with a batch dimension, (B, V, 3); batched inputs must have the same
number of points in every sample (loop over samples otherwise, as :class:`CompositeLoss` does).
"""

from __future__ import annotations

import numpy as np
import torch

from gnnreg.mesh.kdtree import KDTree

#: Largest number of pairwise distances materialised at once by :func:`nearest_index`.
MAX_PAIRWISE = 20_000_000


def check_points(name: str, points: torch.Tensor) -> None:
    """Raise ValueError unless ``points`` is a floating (V, 3) or (B, V, 3) tensor with V > 0."""
    if not isinstance(points, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(points).__name__}")
    if points.ndim not in (2, 3) or points.shape[-1] != 3 or points.shape[-2] == 0:
        raise ValueError(f"{name}: expected shape (V, 3) or (B, V, 3) with V > 0, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {points.dtype}")


def check_point_pair(a_name: str, a: torch.Tensor, b_name: str, b: torch.Tensor) -> None:
    """Both point sets valid and equally batched (both unbatched or the same batch size)."""
    check_points(a_name, a)
    check_points(b_name, b)
    if a.ndim != b.ndim or (a.ndim == 3 and a.shape[0] != b.shape[0]):
        raise ValueError(
            f"{a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} must both be unbatched "
            "or have the same batch size"
        )


NEAREST_METHODS = ("auto", "kdtree", "cdist")


@torch.no_grad()
def nearest_index(
    query: torch.Tensor, ref: torch.Tensor, method: str = "auto", max_pairwise: int = MAX_PAIRWISE
) -> torch.Tensor:
    """Index (..., Q) of the nearest ``ref`` point for every ``query`` point (Euclidean, exact).

    ``method="cdist"``: brute force with ``torch.cdist`` + ``argmin``, chunked over query rows so
    that at most ``max_pairwise`` distances exist at once (the fast path on a GPU).
    ``method="kdtree"``: pykdtree's k-d tree (exact; the pose stage's, :data:`gnnreg.mesh.kdtree.KDTree`;
    on a CPU far faster than brute force, and faster than scipy's ``cKDTree`` with the same
    neighbours).
    ``"auto"`` picks the k-d tree for finite CPU
    tensors, else ``cdist`` (whose NaN distances then surface as a NaN loss, not an exception).
    No gradient: the arg-min is piecewise constant; losses recompute the distances to the
    selected points, so gradients flow through those.
    """
    if method not in NEAREST_METHODS:
        raise ValueError(f"method: expected one of {NEAREST_METHODS}, got {method!r}")
    q, r = query.detach(), ref.detach()
    on_cpu = q.device.type == "cpu" and r.device.type == "cpu"
    finite = bool(torch.isfinite(q).all()) and bool(torch.isfinite(r).all())
    if method == "kdtree" and not finite:
        raise ValueError("nearest_index: points contain NaN/inf; the k-d tree needs finite coordinates")
    if method == "kdtree" or (method == "auto" and on_cpu and finite):
        qs = q.reshape(-1, *q.shape[-2:]).cpu().double().numpy()
        rs = r.reshape(-1, *r.shape[-2:]).cpu().double().numpy()
        idx = np.stack([KDTree(rs[b]).query(qs[b], k=1)[1].astype(np.int64) for b in range(len(qs))])
        return torch.as_tensor(idx, dtype=torch.long, device=query.device).reshape(q.shape[:-1])
    batch = q.shape[0] if q.ndim == 3 else 1
    rows = max(1, max_pairwise // max(1, batch * r.shape[-2]))
    chunks = [torch.cdist(q[..., i : i + rows, :], r).argmin(dim=-1) for i in range(0, q.shape[-2], rows)]
    return torch.cat(chunks, dim=-1)


def nearest_neighbours(
    pred_verts: torch.Tensor, gt_verts: torch.Tensor, method: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-vertex correspondences in both directions, ``(gt_to_pred, pred_to_gt)``.

    ``gt_to_pred[..., u]`` is the index of v~ = argmin_v ||u - v||^2 in the predicted mesh and
    ``pred_to_gt[..., v]`` that of u~ = argmin_u ||v - u||^2 in the ground truth, as used by
    Eq. loss-chamfer and the inter-mesh normal distance.
    """
    check_point_pair("pred_verts", pred_verts, "gt_verts", gt_verts)
    return nearest_index(gt_verts, pred_verts, method), nearest_index(pred_verts, gt_verts, method)


def gather_points(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[..., index, :]`` per batch element: (…, N, C) gathered by (…, M) -> (…, M, C)."""
    return torch.gather(values, -2, index.unsqueeze(-1).expand(*index.shape, values.shape[-1]))


def curvature_weighted_chamfer(
    pred_verts: torch.Tensor,
    gt_verts: torch.Tensor,
    gt_weights: torch.Tensor,
    nearest: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Curvature-weighted Chamfer distance, appendix Eq. (loss-chamfer):

        L = 1/|V_gt| sum_u k(u) min_v ||u - v||^2  +  1/|V_p| sum_v k(u~) min_u ||v - u||^2,

    with u~ the ground-truth vertex nearest to v, so both directions weight a pair by the
    curvature of its ground-truth end.

    Args:
        pred_verts: predicted vertices (V, 3) or (B, V, 3); the loss is differentiable w.r.t. them.
        gt_verts: ground-truth vertices (U, 3) or (B, U, 3).
        gt_weights: k(u | k_max) = min(1 + mean_curvature(u), k_max) per ground-truth vertex,
            shape (U,) or (B, U), precomputed by the data layer. All ones gives the classical
            Chamfer distance (the paper's "Classical chamfer" ablation).
        nearest: optional ``(gt_to_pred, pred_to_gt)`` from :func:`nearest_neighbours`, to share
            the neighbour search with :func:`gnnreg.losses.normals.inter_normal_distance`.

    Returns the scalar loss, averaged over the batch.
    """
    check_point_pair("pred_verts", pred_verts, "gt_verts", gt_verts)
    if gt_weights.shape != gt_verts.shape[:-1]:
        raise ValueError(
            f"gt_weights: expected shape {tuple(gt_verts.shape[:-1])} (one weight per gt vertex), "
            f"got {tuple(gt_weights.shape)}"
        )
    gt_to_pred, pred_to_gt = nearest if nearest is not None else nearest_neighbours(pred_verts, gt_verts)
    weights = gt_weights.to(pred_verts.dtype)
    gt_term = weights * ((gt_verts - gather_points(pred_verts, gt_to_pred)) ** 2).sum(-1)
    pred_term = torch.gather(weights, -1, pred_to_gt) * ((pred_verts - gather_points(gt_verts, pred_to_gt)) ** 2).sum(
        -1
    )
    return gt_term.mean() + pred_term.mean()


def part_chamfer(
    pred_verts: torch.Tensor,
    pred_labels: torch.Tensor,
    gt_verts: torch.Tensor,
    gt_labels: torch.Tensor,
    gt_weights: torch.Tensor,
) -> torch.Tensor:
    """Part-aware Chamfer (our addition, not in the paper): the curvature-weighted
    Chamfer of Eq. (loss-chamfer) within each sub-region, averaged over the sub-regions present
    in both meshes,

        L_part = 1/|K| sum_k L_chamfer(V_p[l_p = k], V_gt[l_gt = k]),

    with ``pred_labels`` the reference mesh's per-vertex sub-region ids (they travel with the
    vertices) and ``gt_labels`` the target's (Sec. 3's ten categories). Plain Chamfer lets the
    vertices slide along the surface; this term pins each part of the reference to the same
    part of the target, which is what the registration targets (the parts' centroids) measure.

    Unbatched: ``pred_verts`` (V, 3), ``pred_labels`` (V,), ``gt_verts`` (U, 3), ``gt_labels``
    and ``gt_weights`` (U,). Labels <= 0 (unlabelled) are ignored.
    """
    check_points("pred_verts", pred_verts)
    check_points("gt_verts", gt_verts)
    if pred_verts.ndim != 2 or gt_verts.ndim != 2:
        raise ValueError("part_chamfer: expects unbatched (V, 3) and (U, 3) points")
    if pred_labels.shape != pred_verts.shape[:1] or gt_labels.shape != gt_verts.shape[:1]:
        raise ValueError(f"part_chamfer: one label per vertex expected, got {tuple(pred_labels.shape)} for "
                         f"{tuple(pred_verts.shape)} and {tuple(gt_labels.shape)} for {tuple(gt_verts.shape)}")
    pred_labels, gt_labels = pred_labels.to(pred_verts.device), gt_labels.to(gt_verts.device)
    shared = sorted(set(pred_labels[pred_labels > 0].tolist()) & set(gt_labels[gt_labels > 0].tolist()))
    if not shared:
        raise ValueError("part_chamfer: the two meshes share no sub-region label")
    # all parts at once: each point's nearest neighbour among the other mesh's points of its own part
    # (one search per direction instead of one per part), then the per-part means by scatter
    parts = torch.as_tensor(shared, dtype=pred_labels.dtype, device=pred_labels.device)
    p_keep, g_keep = torch.isin(pred_labels, parts), torch.isin(gt_labels, parts.to(gt_labels.device))
    pv, pl = pred_verts[p_keep], pred_labels[p_keep]
    gv, gl, gw = gt_verts[g_keep], gt_labels[g_keep].to(pl.device), gt_weights[g_keep].to(pred_verts.dtype)
    gt_to_pred, pred_to_gt = same_label_nearest(pv, pl, gv, gl)
    gt_sq = gw * ((gv - pv[gt_to_pred]) ** 2).sum(-1)
    pred_sq = gw[pred_to_gt] * ((pv - gv[pred_to_gt]) ** 2).sum(-1)
    k = len(shared)
    gi, pi = torch.searchsorted(parts, gl), torch.searchsorted(parts, pl)
    gt_mean = gt_sq.new_zeros(k).index_add(0, gi, gt_sq) / torch.bincount(gi, minlength=k).to(gt_sq.dtype)
    pred_mean = pred_sq.new_zeros(k).index_add(0, pi, pred_sq) / torch.bincount(pi, minlength=k).to(pred_sq.dtype)
    return (gt_mean + pred_mean).mean()


@torch.no_grad()
def same_label_nearest(a: torch.Tensor, a_labels: torch.Tensor, b: torch.Tensor, b_labels: torch.Tensor,
                       method: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """``(b_to_a, a_to_b)``: for every point of ``b`` (U, 3) the index of the nearest point of ``a``
    (V, 3) with the same label, and the reverse; every label must occur in both sets.

    :func:`nearest_index` (``method`` as there) on the points lifted to 4-D, (x, y, z, L * label) in
    float64, with L larger than the sets' whole extent: a point of another label is always farther
    than any of its own, so these are exactly the neighbours of a search per label."""
    both = torch.cat([a.detach(), b.detach()]).double()
    lift = 4.0 * (float((both.amax(dim=0) - both.amin(dim=0)).max()) + 1.0)
    qa = torch.cat([a.detach().double(), lift * a_labels.to(a.device).double()[:, None]], dim=1)
    qb = torch.cat([b.detach().double(), lift * b_labels.to(b.device).double()[:, None]], dim=1)
    return nearest_index(qb, qa, method), nearest_index(qa, qb, method)
