"""Fitting the deformed reference onto a mask's surface at inference (our addition): a given
mask's (the module's ``surface_fit``) or, image only, the U-Net's own (``predicted_fit``).

With a given vertebra mask the network's mesh is a prior, not the answer: the mask's own
surface is known. :class:`SurfaceFit` moves the network's vertices ``V0`` onto it by a
non-rigid ICP with a Laplacian stiffness (Amberg et al. 2007; Sorkine et al. 2004): with the
closest points fixed, each iteration solves the linear least squares

    min_V  sum_i w_i |v_i - c_i|^2  +  (V / P) sum_t u_t |v_j(t) - t|^2  +  lambda |L V - L V0|^2

for the mesh -> surface pairs (vertex ``v_i``, its closest surface point ``c_i``), the surface ->
mesh pairs (surface point ``t``, its closest vertex ``v_j(t)``) and the graph Laplacian ``L`` of
the reference mesh, so the fitted mesh keeps the network's local shape (and so its vertices'
identity, the correspondence) while its surface becomes the mask's. ``lambda`` steps down
``stiffness``. A pair counts only when its two normals agree (no snapping onto the far side of a
thin process) and its surface point lies within ``trim_mm`` of the network's own vertex, so the fit
corrects the network by at most about that much: a mask error farther than that from the network's
mesh is left to the network, a closer one is followed (the fit trusts the mask). Vertices where the
mask is unknown (outside the scan) are moved by the Laplacian term alone, so the reference
completes what the scan cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import factorized

from gnnreg.mesh.kdtree import KDTree

__all__ = ["SurfaceFit", "graph_laplacian", "vertex_normals_np"]


def graph_laplacian(edges: np.ndarray, n: int) -> sp.csr_matrix:
    """The uniform graph Laplacian ``L = I - D^-1 A`` (n x n) of undirected ``edges`` (E, 2)."""
    e = np.asarray(edges, np.int64)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    adj = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    adj.data[:] = 1.0  # an edge listed twice counts once
    degree = np.asarray(adj.sum(axis=1)).ravel()
    inv = sp.diags(1.0 / np.maximum(degree, 1.0))
    return (sp.identity(n, format="csr") - inv @ adj).tocsr()


def vertex_normals_np(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of a mesh with outward (counter-clockwise) faces."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for c in range(3):
        np.add.at(vn, f[:, c], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


@dataclass
class SurfaceFit:
    """The inference-time fit of the deformed reference onto a given mask's surface.

    Args:
        iterations: closest-point iterations per stiffness step; 0 turns the fit off.
        stiffness: the Laplacian weights ``lambda``, from stiff to supple.
        trim_mm: pairs whose surface point lies farther than this from the network's own vertex are
            left out (a gross error of the mask, or of the mesh).
        normal_agreement: least cosine between the two normals of a pair.
        grow_to: for the fit onto the U-Net's own mask (the module's ``predicted_fit``), that mask
            grown into its connected voxels above this probability first
            (:func:`gnnreg.model.pose_stage.grown_mask`; 0.5: not grown). A given mask is not grown.
    """

    iterations: int = 0
    stiffness: tuple[float, ...] = (10.0, 3.0, 1.0)
    trim_mm: float = 6.0
    normal_agreement: float = 0.0
    grow_to: float = 0.5

    def __post_init__(self):
        from gnnreg.model.pose_stage import check_grow_to

        self.grow_to = check_grow_to(self.grow_to)
        self.stiffness = tuple(float(s) for s in self.stiffness)
        if self.iterations < 0 or any(s <= 0 for s in self.stiffness) or self.trim_mm <= 0:
            raise ValueError(f"SurfaceFit: iterations >= 0, stiffness > 0 and trim_mm > 0, got {self}")

    @property
    def enabled(self) -> bool:
        return self.iterations > 0 and len(self.stiffness) > 0

    def __call__(self, verts: np.ndarray, faces: np.ndarray, edges: np.ndarray, surface: np.ndarray,
                 surface_normals: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
        """The fitted vertices (V, 3) of the mesh ``verts`` (V, 3), ``faces`` (F, 3), ``edges``
        (E, 2), onto the surface points ``surface`` (P, 3) with their outward normals; ``known``
        (V,) bool: the vertices the surface may pull (default all). Same frame (mm) throughout."""
        v0 = np.asarray(verts, np.float64)
        if not self.enabled or len(surface) < 8:
            return v0.copy()
        n = len(v0)
        known = np.ones(n, bool) if known is None else np.asarray(known, bool)
        lap = graph_laplacian(edges, n)
        ltl = (lap.T @ lap).tocsr()
        rest = ltl @ v0
        surface = np.ascontiguousarray(surface, np.float64)
        tree = KDTree(surface)
        balance = n / len(surface)
        v = v0.copy()
        for lam in self.stiffness:
            for _ in range(self.iterations):
                normals = vertex_normals_np(v, faces)
                _, idx = tree.query(np.ascontiguousarray(v), k=1)
                agree = np.einsum("ij,ij->i", normals, surface_normals[idx]) > self.normal_agreement
                # a pair counts within trim_mm of the network's own vertex, not of the moving one,
                # so that the fit corrects the network by at most that much
                near = np.linalg.norm(surface[idx] - v0, axis=1) < self.trim_mm
                w = (known & near & agree).astype(np.float64)
                _, j = KDTree(np.ascontiguousarray(v)).query(surface, k=1)
                u = ((np.linalg.norm(surface - v0[j], axis=1) < self.trim_mm) & known[j]
                     & (np.einsum("ij,ij->i", normals[j], surface_normals) > self.normal_agreement)) * balance
                diag = w + np.bincount(j, weights=u, minlength=n)
                rhs = w[:, None] * surface[idx] + np.stack(
                    [np.bincount(j, weights=u * surface[:, c], minlength=n) for c in range(3)], axis=1)
                solve = factorized((sp.diags(diag + 1e-8) + lam * ltl).tocsc())
                v = np.stack([solve(rhs[:, c] + lam * rest[:, c]) for c in range(3)], axis=1)
        return v
