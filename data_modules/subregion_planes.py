"""Automatic proposal of the nine sub-region cutting planes of one vertebra.

The paper (Sec. 3) divides every mesh into 10 categories "based on 9 boundary planes selected
manually". :func:`propose_planes` proposes those planes (the ``gnnreg-planes/1`` set of
:mod:`gnnreg.mesh.labels`) from a single-vertebra mask, for a person to review
(``gnnreg subregions propose``) or to use directly.

Steps (all lengths in mm, on the mask resampled to a RAS-aligned grid of ``grid_mm``):

1. **Body.** Morphological opening of the mask with a ball of ``BODY_OPENING_FRACTION`` times the largest
   inscribed radius (erosion = distance-transform threshold, dilation = distance to the eroded
   core): the thin posterior elements vanish, the thick body stays (largest component).
2. **Canal.** The vertebral foramen is the enclosed background of the axial (world z) slices:
   slice-wise hole filling minus the mask, largest component (fallback: the holes of the mask's
   axial projection).
3. **Frame.** superior ``s`` = world +z; anterior ``a`` = the body centroid minus the canal
   centroid, in the axial plane; right ``r = a x s`` (RAS+: +x is patient right, so ``r`` has
   positive x for any axial rotation below 90 degrees). Origin ``o`` = the canal centroid.
   Local coordinates ``u = (p - o).r`` (lateral), ``v = (p - o).a`` (anterior), ``w`` (superior).
4. **Planes** (normals along ``+-r`` or ``+-a``, so they follow the vertebra's axial rotation):

   * ``midsagittal`` through the centre of the canal's lateral extent, normal ``r``;
   * ``body_posterior`` at the posterior wall of the body, which is the canal's anterior wall
     (its mid band's anterior extent), normal ``a``;
   * ``pedicle_posterior_<side>``: the pedicles are the bridges lateral of the canal between
     the body and the arch; the laminae close the canal behind them, so the cut is half a
     lamina thickness anterior of the canal's posterior edge on that side, normal ``a``;
   * ``tp_medial_<side>``: the transverse processes are the most lateral parts, thin in the
     superior-inferior direction; going outwards from the canal edge, the cut is where the
     height (``w`` extent) of the posterior elements drops below the midpoint between the
     articular pillar's height and the transverse process's, normal ``+-r``;
   * ``ap_medial_<side>``: the articular processes project superiorly and inferiorly at the
     arch's lateral margin, over the pedicles; the cut is at the canal's lateral edge on that
     side, normal ``+-r``;
   * ``sp_anterior``: the spinous process is the most posterior midline part, behind the
     laminae's junction: the cut is ``SP_OFFSET_MM`` posterior of the canal, normal ``-a``.

Then :func:`gnnreg.mesh.labels.labels_from_planes` labels any vertex set; :func:`agreement`
compares labels with reference ones (per-category recall and overall accuracy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from data_modules.io import Volume
from data_modules.preprocess import resample_to_grid
from gnnreg import SUBREGIONS
from gnnreg.mesh import frames
from gnnreg.mesh.labels import PLANE_NAMES, labels_from_planes, validate_planes

#: robust extent of the canal: this percentile and its complement of its voxels' coordinates
CANAL_PERCENTILE = 5.0
#: the pedicle-lamina junction lies this far anterior of the canal's posterior edge (the laminae
#: close the canal behind the pedicles; this is half a lumbar lamina's thickness)
LAMINA_HALF_THICKNESS_MM = 3.0
#: the spinous process starts this far posterior of the canal's posterior edge: the laminae run
#: posteriorly and medially to their junction (chosen by the sub-region agreement with the
#: phantoms' labels and a real CT's, benchmarks/subregion_agreement.py)
SP_OFFSET_MM = 10.0
#: opening radius of the body, as a fraction of the mask's largest inscribed radius
BODY_OPENING_FRACTION = 0.45


@dataclass(frozen=True)
class VertebraFrame:
    """Anatomical frame of one vertebra (world RAS mm): origin and unit right / anterior /
    superior axes (right-handed: ``right = anterior x superior``)."""

    origin: np.ndarray
    right: np.ndarray
    anterior: np.ndarray
    superior: np.ndarray

    def local(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) local ``(u, v, w)`` = (right, anterior, superior) mm."""
        rel = np.asarray(points, np.float64) - self.origin
        return np.stack([rel @ self.right, rel @ self.anterior, rel @ self.superior], axis=1)

    def world(self, local: np.ndarray) -> np.ndarray:
        local = np.asarray(local, np.float64)
        return self.origin + local[..., :1] * self.right + local[..., 1:2] * self.anterior \
            + local[..., 2:3] * self.superior


def _largest_component(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    return lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)


def canonical_mask(mask: np.ndarray, affine: np.ndarray, grid_mm: float,
                   name: str = "mask") -> tuple[np.ndarray, np.ndarray]:
    """The mask resampled (linear, > 0.5) to a RAS-aligned ``grid_mm`` grid around it, with a
    3-voxel empty border; returns ``(mask, grid_to_world)``."""
    mask = np.asarray(mask) != 0
    if mask.ndim != 3:
        raise ValueError(f"{name}: expected a 3-D mask, got shape {mask.shape}")
    if not mask.any():
        raise ValueError(f"{name}: mask is empty (no non-zero voxel)")
    affine = np.asarray(affine, np.float64)
    if affine.shape != (4, 4) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise ValueError(f"{name}: affine must be a non-singular 4x4 matrix")
    idx = np.argwhere(mask)
    corners = np.array(np.meshgrid(*[[lo - 0.5, hi + 0.5] for lo, hi in zip(idx.min(0), idx.max(0), strict=True)],
                                   indexing="ij")).reshape(3, -1).T
    world = frames.apply_affine(affine, corners)
    lo, hi = world.min(0) - 3 * grid_mm, world.max(0) + 3 * grid_mm
    shape = tuple(int(s) for s in np.ceil((hi - lo) / grid_mm).astype(int) + 1)
    grid = np.diag([grid_mm, grid_mm, grid_mm, 1.0])
    grid[:3, 3] = lo
    resampled = resample_to_grid(Volume(mask.astype(np.float32), affine), grid, shape, order=1) > 0.5
    if not resampled.any():
        raise ValueError(f"{name}: mask vanishes when resampled to {grid_mm} mm")
    return resampled, grid


def vertebral_body(mask: np.ndarray, grid_mm: float) -> np.ndarray:
    """Opening of ``mask`` with a ball of ``BODY_OPENING_FRACTION`` x its largest inscribed
    radius (via two Euclidean distance transforms), largest component: the vertebral body."""
    depth = ndimage.distance_transform_edt(mask) * grid_mm
    radius = BODY_OPENING_FRACTION * float(depth.max())
    core = depth > radius
    opened = (ndimage.distance_transform_edt(~core) * grid_mm <= radius) & mask
    return _largest_component(opened)


def vertebral_canal(mask: np.ndarray) -> np.ndarray:
    """Enclosed background of the axial slices (grid axis 2 = world z), largest component;
    falls back to the holes of the axial projection when no slice encloses one."""
    holes = np.zeros_like(mask)
    for k in range(mask.shape[2]):
        if mask[:, :, k].any():
            holes[:, :, k] = ndimage.binary_fill_holes(mask[:, :, k]) & ~mask[:, :, k]
    if holes.any():
        return _largest_component(holes)
    projection = mask.any(axis=2)
    flat = ndimage.binary_fill_holes(projection) & ~projection
    if not flat.any():
        return holes
    zs = np.flatnonzero(mask.any(axis=(0, 1)))
    holes[:, :, zs[0]:zs[-1] + 1] = _largest_component(flat)[:, :, None]
    return holes


def _extent_profile(key: np.ndarray, values: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Per bin of ``key``: the number of distinct integer ``values`` (an extent in grid steps)."""
    which = np.digitize(key, bins) - 1
    ok = (which >= 0) & (which < len(bins) - 1)
    out = np.zeros(len(bins) - 1)
    pairs = np.unique(np.stack([which[ok], values[ok]], 1), axis=0)
    np.add.at(out, pairs[:, 0], 1)
    return out


def _tp_root(u_side: np.ndarray, w_steps: np.ndarray, edge: float, grid_mm: float) -> float:
    """Lateral distance (>= 0, from the midline) where the transverse process begins on one side:
    outwards from the canal ``edge``, the first bin whose height (w extent) falls below the
    midpoint between the pillar's (largest height near the canal) and the process's (median
    height over the outer half of the side)."""
    outer = float(u_side.max()) if len(u_side) else edge
    if outer <= edge + 2 * grid_mm:
        return max(edge, outer - grid_mm)
    bins = np.arange(edge, outer + grid_mm, grid_mm)
    height = _extent_profile(u_side, w_steps, bins)
    pillar = height[: max(1, len(height) // 2)].max()
    process = np.median(height[len(height) // 2:])
    threshold = 0.5 * (pillar + process)
    start = int(np.argmax(height[: max(1, len(height) // 2)]))
    below = np.flatnonzero(height[start:] < threshold)
    return float(bins[start + below[0]]) if len(below) else float(bins[-2])


def propose_planes(mask: np.ndarray, affine: np.ndarray, name: str = "mask", *,
                   grid_mm: float = 1.0) -> dict[str, dict[str, np.ndarray]]:
    """The nine cutting planes (``{name: {"point", "normal"}}``, world RAS mm, validated as
    :func:`gnnreg.mesh.labels.validate_planes`) proposed from one vertebra's ``mask`` (3-D,
    non-zero = bone) with its voxel -> world ``affine`` (method in the module docstring).
    Raises ValueError naming ``name`` when the mask has no body or no enclosed canal."""
    planes, _ = _propose(mask, affine, name, grid_mm)
    return planes


def vertebra_frame(mask: np.ndarray, affine: np.ndarray, name: str = "mask", *,
                   grid_mm: float = 1.0) -> VertebraFrame:
    """The anatomical frame :func:`propose_planes` builds (module docstring, step 3)."""
    return _propose(mask, affine, name, grid_mm)[1]


def _propose(mask, affine, name, grid_mm):
    grid_mask, grid = canonical_mask(mask, affine, grid_mm, name)
    body = vertebral_body(grid_mask, grid_mm)
    canal = vertebral_canal(grid_mask)
    if not canal.any():
        raise ValueError(f"{name}: no vertebral canal found (no enclosed background in the axial "
                         "slices): is this one whole vertebra with its arch?")
    body_c = frames.apply_affine(grid, np.argwhere(body).mean(0))
    canal_c = frames.apply_affine(grid, np.argwhere(canal).mean(0))
    superior = np.array([0.0, 0.0, 1.0])
    anterior = (body_c - canal_c) * [1.0, 1.0, 0.0]
    if np.linalg.norm(anterior) < grid_mm:
        raise ValueError(f"{name}: the vertebral body and canal centroids coincide; cannot tell "
                         "anterior from posterior")
    anterior /= np.linalg.norm(anterior)
    frame = VertebraFrame(canal_c, np.cross(anterior, superior), anterior, superior)

    pts = frame.local(frames.apply_affine(grid, np.argwhere(grid_mask)))
    canal_uvw = frame.local(frames.apply_affine(grid, np.argwhere(canal)))
    u, v, w = pts.T
    w_steps = np.rint(w / grid_mm).astype(np.int64)
    lo, hi = np.percentile(canal_uvw[:, 0], [CANAL_PERCENTILE, 100 - CANAL_PERCENTILE])
    centre_u, half_width = 0.5 * (lo + hi), 0.5 * (hi - lo)
    mid_band = np.abs(canal_uvw[:, 0] - centre_u) < 0.5 * half_width
    wall = float(np.percentile(canal_uvw[mid_band, 1], 100 - CANAL_PERCENTILE))
    posterior_elements = v < wall
    def plane(local_point, normal) -> dict[str, np.ndarray]:
        return {"point": frame.world(np.asarray(local_point, np.float64)),
                "normal": np.asarray(normal, np.float64)}

    r, a = frame.right, frame.anterior
    planes = {"body_posterior": plane([centre_u, wall, 0.0], a),
              "midsagittal": plane([centre_u, 0.0, 0.0], r)}
    for side, sign in (("right", 1.0), ("left", -1.0)):
        lateral = sign * (u - centre_u)
        in_side = lateral > 0
        canal_side = sign * (canal_uvw[:, 0] - centre_u) > 0
        back = float(np.percentile(canal_uvw[canal_side if canal_side.any() else slice(None), 1], CANAL_PERCENTILE))
        sel = posterior_elements & in_side
        root = _tp_root(lateral[sel], w_steps[sel], half_width, grid_mm)
        junction = back + LAMINA_HALF_THICKNESS_MM
        planes[f"pedicle_posterior_{side}"] = plane([centre_u + sign * half_width, junction, 0.0], a)
        planes[f"tp_medial_{side}"] = plane([centre_u + sign * root, 0.0, 0.0], sign * r)
        planes[f"ap_medial_{side}"] = plane([centre_u + sign * half_width, 0.0, 0.0], sign * r)
    back = float(np.percentile(canal_uvw[:, 1], CANAL_PERCENTILE))
    planes["sp_anterior"] = plane([centre_u, back - SP_OFFSET_MM, 0.0], -a)
    return validate_planes(planes, name), frame


def propose_labels(mask: np.ndarray, affine: np.ndarray, verts_world: np.ndarray, name: str = "mask",
                   **kwargs) -> np.ndarray:
    """Sub-region ids 1..10 of ``verts_world`` (V, 3) from the proposed planes."""
    return labels_from_planes(verts_world, propose_planes(mask, affine, name, **kwargs))


def agreement(pred_labels: np.ndarray, true_labels: np.ndarray) -> dict:
    """Per-vertex agreement of proposed with reference labels (ids 1..10; 0 = unlabelled
    reference vertices are ignored): ``{"overall": accuracy, "recall": {name: recall of the
    true category}, "count": {name: true vertex count}, "n": vertices compared}``; a category
    without true vertices has recall NaN."""
    pred = np.asarray(pred_labels)
    true = np.asarray(true_labels)
    if pred.shape != true.shape or pred.ndim != 1:
        raise ValueError(f"pred_labels and true_labels must be 1-D of the same length, got "
                         f"{pred.shape} and {true.shape}")
    keep = true != 0
    pred, true = pred[keep], true[keep]
    if not len(true):
        raise ValueError("true_labels has no labelled (non-zero) vertex")
    recall, count = {}, {}
    for i, cat in enumerate(SUBREGIONS):
        sel = true == i + 1
        count[cat] = int(sel.sum())
        recall[cat] = float(np.mean(pred[sel] == i + 1)) if sel.any() else float("nan")
    return {"overall": float(np.mean(pred == true)), "recall": recall, "count": count, "n": int(len(true))}


__all__ = ["PLANE_NAMES", "VertebraFrame", "agreement", "propose_labels", "propose_planes", "vertebra_frame"]
