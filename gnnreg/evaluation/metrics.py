"""Evaluation metrics of the paper's Sec. 4: TRE, Dice, Hausdorff distance (HD, HD95), ASSD.

Two families share one convention for HD and ASSD:

* **voxel masks** (:func:`dice`, :func:`hausdorff`, :func:`assd`) take boolean arrays of one shape
  and the voxel ``spacing`` in mm per array axis. The *surface* of a mask is the set of its voxels
  with at least one 6-connected neighbour outside the mask (the mask minus its erosion by the
  cross-shaped structuring element; beyond the array border counts as outside), and distances are
  Euclidean between surface-voxel centres in mm (the definition MONAI's ``get_mask_edges`` uses).
* **point sets** (:func:`point_set_hausdorff`, :func:`point_set_assd`) take (N, 3) vertex arrays in
  mm, e.g. the paper's Table 2 HD between predicted and ground-truth sub-region vertex sets.

For surfaces A and B with directed distances ``d(a, B) = min_b |a - b|``:
``HD = max(max_a d(a, B), max_b d(b, A))``; with ``percentile=q`` (HD95: ``q=95``) each directed
maximum is replaced by the q-th percentile (numpy's linear interpolation), as MONAI does;
``ASSD = (sum_a d(a, B) + sum_b d(b, A)) / (|A| + |B|)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from gnnreg import SUBREGIONS
from gnnreg.registration.correspondence import as_points

__all__ = [
    "assd",
    "dice",
    "hausdorff",
    "mask_surface",
    "point_set_assd",
    "point_set_hausdorff",
    "subregion_hausdorff",
    "tre",
]


def tre(pred_points: Mapping[str, Sequence[float]], true_points: Mapping[str, Sequence[float]]) -> dict:
    """Target registration error per target: ``|p_pred - p_true|`` (mm), keyed and ordered as
    ``true_points``. Both mappings must hold the same names."""
    only_pred, only_true = set(pred_points) - set(true_points), set(true_points) - set(pred_points)
    if only_pred or only_true:
        raise ValueError(
            "pred_points and true_points name different targets: "
            f"only predicted {sorted(only_pred)}, only true {sorted(only_true)}"
        )
    out = {}
    for name, true in true_points.items():
        p, t = np.asarray(pred_points[name], dtype=float), np.asarray(true, dtype=float)
        if p.shape != (3,) or t.shape != (3,):
            raise ValueError(f"target {name!r}: expected xyz of shape (3,), got {p.shape} and {t.shape}")
        out[name] = float(np.linalg.norm(p - t))
    return out


# --- voxel masks ------------------------------------------------------------------------------


def _masks(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a).astype(bool), np.asarray(b).astype(bool)
    if a.shape != b.shape:
        raise ValueError(f"masks a and b differ in shape: {a.shape} vs {b.shape}")
    return a, b


def _spacing(spacing, ndim: int) -> np.ndarray:
    s = np.asarray(spacing, dtype=float)
    if s.ndim == 0:
        s = np.full(ndim, float(s))
    if s.shape != (ndim,) or not np.all(s > 0):
        raise ValueError(f"spacing: expected {ndim} positive voxel sizes (mm), got {spacing!r}")
    return s


def dice(a, b) -> float:
    """Dice overlap ``2 |A & B| / (|A| + |B|)`` in [0, 1]; raises if both masks are empty."""
    a, b = _masks(a, b)
    total = int(a.sum()) + int(b.sum())
    if total == 0:
        raise ValueError("dice: both masks are empty")
    return 2.0 * float(np.logical_and(a, b).sum()) / total


def mask_surface(mask: np.ndarray) -> np.ndarray:
    """Surface voxels: mask voxels with a 6-connected neighbour outside the mask (or the array)."""
    mask = np.asarray(mask, dtype=bool)
    structure = ndimage.generate_binary_structure(mask.ndim, 1)
    return mask & ~ndimage.binary_erosion(mask, structure=structure, border_value=0)


def _directed_surface_distances(a, b, spacing) -> tuple[np.ndarray, np.ndarray]:
    a, b = _masks(a, b)
    for name, m in (("a", a), ("b", b)):
        if not m.any():
            raise ValueError(f"mask {name} is empty: surface distances are undefined")
    s = _spacing(spacing, a.ndim)
    sa, sb = mask_surface(a), mask_surface(b)
    d_ab = ndimage.distance_transform_edt(~sb, sampling=s)[sa]
    d_ba = ndimage.distance_transform_edt(~sa, sampling=s)[sb]
    return d_ab, d_ba


def _hd(d_ab: np.ndarray, d_ba: np.ndarray, percentile: float | None) -> float:
    if percentile is None:
        return float(max(d_ab.max(), d_ba.max()))
    if not 0 <= percentile <= 100:
        raise ValueError(f"percentile: must lie in [0, 100], got {percentile}")
    return float(max(np.percentile(d_ab, percentile), np.percentile(d_ba, percentile)))


def _assd(d_ab: np.ndarray, d_ba: np.ndarray) -> float:
    return float((d_ab.sum() + d_ba.sum()) / (d_ab.size + d_ba.size))


def hausdorff(a, b, spacing, percentile: float | None = None) -> float:
    """Symmetric Hausdorff distance (mm) between the surfaces of masks ``a`` and ``b``;
    ``percentile=95`` gives HD95 (see the module docstring)."""
    return _hd(*_directed_surface_distances(a, b, spacing), percentile)


def assd(a, b, spacing) -> float:
    """Average symmetric surface distance (mm) between the surfaces of masks ``a`` and ``b``."""
    return _assd(*_directed_surface_distances(a, b, spacing))


# --- point sets -------------------------------------------------------------------------------


def _directed_point_distances(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = as_points(a, "a"), as_points(b, "b")
    for name, p in (("a", a), ("b", b)):
        if len(p) == 0:
            raise ValueError(f"point set {name} is empty: distances are undefined")
    return cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]


def point_set_hausdorff(a, b, percentile: float | None = None) -> float:
    """Symmetric Hausdorff distance between point sets (N, 3) and (M, 3); ``percentile`` as in
    :func:`hausdorff`."""
    return _hd(*_directed_point_distances(a, b), percentile)


def point_set_assd(a, b) -> float:
    """Average symmetric distance between point sets (N, 3) and (M, 3)."""
    return _assd(*_directed_point_distances(a, b))


def subregion_hausdorff(
    pred_verts,
    pred_labels,
    gt_verts,
    gt_labels,
    names: Sequence[str] = SUBREGIONS,
    percentile: float | None = None,
) -> dict[str, float]:
    """Per-sub-region HD (Table 2) between predicted and ground-truth vertex sets.

    ``pred_labels`` / ``gt_labels`` hold one integer label per vertex; the vertices of ``names[i]``
    carry label ``i + 1`` (the package's ids 1..10 in :data:`gnnreg.SUBREGIONS` order)."""
    pred_verts, gt_verts = as_points(pred_verts, "pred_verts"), as_points(gt_verts, "gt_verts")
    pred_labels, gt_labels = np.asarray(pred_labels), np.asarray(gt_labels)
    for name, verts, labels in (("pred_labels", pred_verts, pred_labels), ("gt_labels", gt_verts, gt_labels)):
        if labels.shape != (len(verts),):
            raise ValueError(f"{name}: expected one label per vertex ({len(verts)},), got {labels.shape}")
    out = {}
    for i, name in enumerate(names, start=1):
        p, g = pred_verts[pred_labels == i], gt_verts[gt_labels == i]
        if len(p) == 0 or len(g) == 0:
            side = "pred_labels" if len(p) == 0 else "gt_labels"
            raise ValueError(f"sub-region {name!r} (label {i}) has no vertices in {side}")
        out[name] = point_set_hausdorff(p, g, percentile)
    return out
