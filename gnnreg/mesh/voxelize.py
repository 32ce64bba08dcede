"""Closed mesh -> voxel mask (which voxel centres lie inside the surface).

Ray parity along the array's last axis: every column (i, j) is a ray; each triangle it crosses
flips inside/outside. The rays are moved by a tiny irrational offset so they never pass exactly
through a vertex or edge (marching-cubes vertices sit on half-voxel positions). Fully vectorised,
so a 48x48x32 crop takes milliseconds where ``trimesh.Trimesh.contains`` (ray tests without
embree) takes most of a minute here.
"""

from __future__ import annotations

import numpy as np

_JITTER = (1.234567e-4, 2.718281e-4)


def mesh_to_mask(verts_voxel: np.ndarray, faces: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Boolean mask of ``shape`` whose ``True`` voxels have centres inside the closed mesh
    (vertices given in voxel coordinates of that grid)."""
    tri = np.asarray(verts_voxel, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
    shape = tuple(int(s) for s in shape)
    lo = np.ceil(tri[:, :, :2].min(axis=1) - np.asarray(_JITTER)).astype(np.int64)
    hi = np.floor(tri[:, :, :2].max(axis=1) - np.asarray(_JITTER)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, np.asarray(shape[:2]) - 1)
    n_i = np.clip(hi[:, 0] - lo[:, 0] + 1, 0, None)
    n_j = np.clip(hi[:, 1] - lo[:, 1] + 1, 0, None)
    n = n_i * n_j
    face = np.repeat(np.arange(len(tri)), n)
    if face.size == 0:
        return np.zeros(shape, dtype=bool)
    local = np.arange(face.size) - np.repeat(np.cumsum(n) - n, n)
    i = lo[face, 0] + local // n_j[face]
    j = lo[face, 1] + local % n_j[face]
    px, py = i + _JITTER[0], j + _JITTER[1]
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    # 2-D barycentric coordinates of the ray's foot point in the triangle's (i, j) projection
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    w1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / det
    w2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    w0 = 1.0 - w1 - w2
    hit = ok & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    z = w0 * a[:, 2] + w1 * b[:, 2] + w2 * c[:, 2]
    i, j, z = i[hit], j[hit], z[hit]
    # a crossing at depth z flips every voxel centre k > z
    k = np.clip(np.floor(z).astype(np.int64) + 1, 0, shape[2])
    flips = np.zeros((shape[0], shape[1], shape[2] + 1), dtype=np.int32)
    np.add.at(flips, (i, j, k), 1)
    return (np.cumsum(flips, axis=2)[:, :, : shape[2]] % 2) == 1
