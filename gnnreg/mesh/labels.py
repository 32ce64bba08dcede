"""Per-vertex sub-region labels and the registration target points.

Paper Sec. 3: "all vertices of the mesh were divided into 10 categories based on 9 boundary planes
selected manually", and "a registration target point for each category ... by averaging the
coordinates of all vertices of this category". Ids are 1..10 in :data:`gnnreg.SUBREGIONS` order.

Planes file (JSON, world RAS mm; +x patient right, +y anterior, +z superior)::

    {"format": "gnnreg-planes/1", "frame": "world",
     "planes": {"body_posterior": {"point": [x, y, z], "normal": [nx, ny, nz]}, ...}}

with the nine planes of :data:`PLANE_NAMES`. The signed distance of v to a plane is
``s(v) = (v - point) . normal``; every normal points *towards* the region its plane cuts off, as
:data:`PLANE_DIRECTIONS` fixes (checked on reading), and :func:`labels_from_planes` applies this
decision tree, first match wins::

    s(body_posterior) > 0                        -> VB   (anterior of the pedicle roots)
    side = right if s(midsagittal) >= 0 else left
    s(tp_medial_<side>) > 0                      -> <side> TP  (lateral of the process roots)
    s(pedicle_posterior_<side>) > 0              -> <side> P   (between body and the arch)
    s(sp_anterior) > 0                           -> SP   (posterior of the laminae's junction)
    s(ap_medial_<side>) > 0                      -> <side> AP  (lateral of the lamina)
    otherwise                                    -> <side> L   (lamina)

The ninth plane is a second pedicle plane: one ``pedicle_posterior`` per side. Lumbar pedicles
converge anteriorly (roughly 10-20 degrees to the sagittal plane) and the vertebra is often
axially rotated, so one coronal cut cannot follow both pedicle/articular-process junctions; two
per-side cuts can.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt

from gnnreg import SUBREGIONS
from gnnreg.mesh.io import atomic_write_bytes

PLANES_FORMAT = "gnnreg-planes/1"

#: The nine boundary planes and, for each, the world axis (0 = x right, 1 = y anterior) and sign
#: its normal must point along: towards the region the plane cuts off.
PLANE_DIRECTIONS: dict[str, tuple[int, int]] = {
    "body_posterior": (1, +1),
    "midsagittal": (0, +1),
    "pedicle_posterior_right": (1, +1),
    "pedicle_posterior_left": (1, +1),
    "tp_medial_right": (0, +1),
    "tp_medial_left": (0, -1),
    "ap_medial_right": (0, +1),
    "ap_medial_left": (0, -1),
    "sp_anterior": (1, -1),
}
PLANE_NAMES: tuple[str, ...] = tuple(PLANE_DIRECTIONS)

_ID = {name: i + 1 for i, name in enumerate(SUBREGIONS)}


def vertex_labels_from_volume(verts_voxel: np.ndarray, label_volume: np.ndarray, *,
                              clamp: bool = False) -> np.ndarray:
    """Label of the nearest labelled (non-zero) voxel for each vertex (V,) int64.

    Vertices lie on the label's boundary, so their rounded voxel is either labelled itself or
    background next to it; the Euclidean distance transform's feature transform
    (``scipy.ndimage.distance_transform_edt(..., return_indices=True)``) gives, for every voxel,
    the nearest labelled voxel. ``verts_voxel`` are (i, j, k) voxel coordinates of the volume.

    A vertex up to one voxel outside the volume takes the label of the nearest border voxel; one
    farther out is an error (usually coordinates of another frame) unless ``clamp`` is set: a
    surface closed at the boundary of a crop that cuts the object, then smoothed, may bulge
    beyond it, and such a vertex is looked up at its nearest voxel inside the volume.
    """
    label_volume = np.asarray(label_volume)
    verts_voxel = np.asarray(verts_voxel, dtype=np.float64)
    if label_volume.ndim != 3:
        raise ValueError(f"label_volume must be 3-D, got shape {label_volume.shape}")
    if verts_voxel.ndim != 2 or verts_voxel.shape[1] != 3:
        raise ValueError(f"verts_voxel must have shape (V, 3), got {verts_voxel.shape}")
    labelled = label_volume != 0
    if not labelled.any():
        raise ValueError("label_volume has no labelled (non-zero) voxel")
    ijk = np.rint(verts_voxel).astype(np.int64)
    shape = np.array(label_volume.shape)
    outside = np.any((ijk < -1) | (ijk > shape), axis=1)
    if outside.any() and not clamp:
        raise ValueError(
            f"{int(outside.sum())} vertices lie more than one voxel outside the label volume "
            f"{tuple(shape)} (are they in voxel coordinates of this volume?)"
        )
    ijk = np.clip(ijk, 0, shape - 1)
    nearest = np.empty((3, *label_volume.shape), dtype=np.int32)
    distance_transform_edt(~labelled, return_distances=False, return_indices=True, indices=nearest)
    src = nearest[:, ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    return label_volume[src[0], src[1], src[2]].astype(np.int64)


def target_points(verts: np.ndarray, labels: np.ndarray, names: Sequence[str] = SUBREGIONS) -> dict[str, np.ndarray]:
    """Target point of each category: the mean of its vertices' coordinates (paper Sec. 3).

    ``names[i]`` is the category with label ``i + 1``. Raises ``ValueError`` naming any category
    without vertices.
    """
    verts = np.asarray(verts, dtype=np.float64)
    labels = np.asarray(labels)
    if verts.ndim != 2 or labels.shape != (len(verts),):
        raise ValueError(f"verts (V, 3) and labels (V,) disagree: {verts.shape} vs {labels.shape}")
    missing = [name for i, name in enumerate(names) if not np.any(labels == i + 1)]
    if missing:
        raise ValueError(f"no vertex carries the label of sub-region(s) {missing}")
    return {name: verts[labels == i + 1].mean(axis=0) for i, name in enumerate(names)}


def validate_planes(planes: Mapping, source: str = "planes") -> dict[str, dict[str, np.ndarray]]:
    """Check the nine planes and return them with float points and unit normals.

    Raises ``ValueError`` naming ``source`` and the missing, unknown or bad plane: each needs a
    finite 3-vector ``point`` and a non-zero ``normal`` pointing as :data:`PLANE_DIRECTIONS` says.
    """
    if not isinstance(planes, Mapping):
        raise ValueError(f"{source}: 'planes' must be a mapping of plane name -> plane")
    missing = [n for n in PLANE_NAMES if n not in planes]
    unknown = sorted(set(planes) - set(PLANE_NAMES))
    if missing or unknown:
        raise ValueError(f"{source}: missing planes {missing}, unknown planes {unknown}")
    out = {}
    for name in PLANE_NAMES:
        plane = planes[name]
        try:
            point = np.asarray(plane["point"], dtype=np.float64)
            normal = np.asarray(plane["normal"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source}: plane {name!r} needs numeric 'point' and 'normal' ({err})") from None
        if point.shape != (3,) or normal.shape != (3,) or not np.all(np.isfinite([*point, *normal])):
            raise ValueError(f"{source}: plane {name!r}: point and normal must be finite 3-vectors")
        length = np.linalg.norm(normal)
        if length < 1e-9:
            raise ValueError(f"{source}: plane {name!r} has a zero normal")
        normal = normal / length
        axis, sign = PLANE_DIRECTIONS[name]
        if sign * normal[axis] <= 0:
            raise ValueError(
                f"{source}: plane {name!r} normal {normal.round(3).tolist()} must point "
                f"{'+-'[sign < 0]}{'xyz'[axis]} (towards the region it cuts off)"
            )
        out[name] = {"point": point, "normal": normal}
    return out


def labels_from_planes(verts_world: np.ndarray, planes: Mapping) -> np.ndarray:
    """Sub-region ids 1..10 (V,) from the nine boundary planes (decision tree in the module
    docstring). ``verts_world`` are world RAS mm, the planes' frame."""
    planes = validate_planes(planes)
    verts = np.asarray(verts_world, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts_world must have shape (V, 3), got {verts.shape}")

    def positive(name: str) -> np.ndarray:
        return (verts - planes[name]["point"]) @ planes[name]["normal"] > 0

    right = (verts - planes["midsagittal"]["point"]) @ planes["midsagittal"]["normal"] >= 0
    labels = np.zeros(len(verts), dtype=np.int64)
    undecided = np.ones(len(verts), dtype=bool)

    def assign(region: np.ndarray, right_id: int, left_id: int) -> None:
        hit = undecided & region
        labels[hit] = np.where(right[hit], right_id, left_id)
        undecided[hit] = False

    def sided(stem: str) -> np.ndarray:
        return np.where(right, positive(f"{stem}_right"), positive(f"{stem}_left"))

    assign(positive("body_posterior"), _ID["VB"], _ID["VB"])
    assign(sided("tp_medial"), _ID["RTP"], _ID["LTP"])
    assign(sided("pedicle_posterior"), _ID["RP"], _ID["LP"])
    assign(positive("sp_anterior"), _ID["SP"], _ID["SP"])
    assign(sided("ap_medial"), _ID["RAP"], _ID["LAP"])
    assign(undecided, _ID["RL"], _ID["LL"])
    return labels


def read_planes(path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """Read and validate a planes JSON file (format in the module docstring)."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != PLANES_FORMAT:
        raise ValueError(f'{path}: expected "format": "{PLANES_FORMAT}"')
    if doc.get("frame") != "world":
        raise ValueError(f'{path}: expected "frame": "world" (RAS mm), got {doc.get("frame")!r}')
    return validate_planes(doc.get("planes"), str(path))


def write_planes(path: str | os.PathLike, planes: Mapping) -> None:
    """Validate ``planes`` and write them atomically as a planes JSON file (unit normals)."""
    planes = validate_planes(planes, str(path))
    doc = {
        "format": PLANES_FORMAT,
        "frame": "world",
        "planes": {name: {"point": p["point"].tolist(), "normal": p["normal"].tolist()} for name, p in planes.items()},
    }
    atomic_write_bytes(path, (json.dumps(doc, indent=2) + "\n").encode("utf-8"))
