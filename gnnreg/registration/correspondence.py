"""Point correspondences from predicted vertex displacements (paper, Section 2).

The network deforms one fixed reference mesh onto every image, so vertex ``i`` of every deformed
mesh is the same anatomical point. That gives three sets of paired points ``R^{a,b}`` which the
piecewise linear interpolator Phi (:mod:`gnnreg.registration.interpolator`) turns into a map:

* reference -> target: ``R^{ref,tgt} = {(v_ref, v_ref + d_p)}``;
* pairwise through the reference: ``v_t1 = v_ref + d_t1`` and
  ``v_t2 = v_t1 - d_t1 + d_t2``, ``R^{t1,t2} = {(v_t1, v_t2)}``;
* direct pairwise (the paper's "without the intermediate reference" experiment, Sec. 4.3): t1's own
  mesh is deformed onto t2, ``R^{t1,t2} = {(v, v')}``.

Every array is in world millimetres; converting from the model frame is the caller's job
(:mod:`gnnreg.mesh.frames`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_points", "direct_pairwise", "pairwise_through_reference", "reference_to_target"]


def as_points(points, name: str, n: int | None = None) -> np.ndarray:
    """``points`` as a float64 (N, 3) array of finite values; ``ValueError`` naming ``name`` if not.

    ``n`` (optional) is the required number of points."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} points (one per reference vertex), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr


def reference_to_target(ref_verts, displacements) -> tuple[np.ndarray, np.ndarray]:
    """``R^{ref,tgt}_p``: pairs ``(v_ref, v_ref + d_p)`` (Sec. 2, first paragraph).

    Returns ``(src, dst)``, both (N, 3)."""
    src = as_points(ref_verts, "ref_verts")
    d = as_points(displacements, "displacements", n=len(src))
    return src.copy(), src + d


def pairwise_through_reference(ref_verts, d_t1, d_t2) -> tuple[np.ndarray, np.ndarray]:
    """``R^{t1,t2}_p`` through the reference (Sec. 2, second paragraph).

    ``v_t1 = v_ref + d_t1`` and ``v_t2 = v_t1 - d_t1 + d_t2`` (which equals ``v_ref + d_t2``):
    each reference vertex, as predicted in image t1, is paired with itself as predicted in t2.
    Returns ``(src, dst) = (v_t1, v_t2)``, both (N, 3)."""
    v_ref = as_points(ref_verts, "ref_verts")
    d1 = as_points(d_t1, "d_t1", n=len(v_ref))
    d2 = as_points(d_t2, "d_t2", n=len(v_ref))
    v_t1 = v_ref + d1
    return v_t1, v_t1 - d1 + d2


def direct_pairwise(mesh_t1_verts, mesh_t1_deformed_onto_t2) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(v, v')`` without the intermediate reference (Sec. 4.3): ``mesh_t1_verts`` is t1's
    own mesh used as the network's reference and ``mesh_t1_deformed_onto_t2`` its deformation
    onto image t2 (same vertex order). Returns ``(src, dst)``, both (N, 3)."""
    src = as_points(mesh_t1_verts, "mesh_t1_verts")
    dst = as_points(mesh_t1_deformed_onto_t2, "mesh_t1_deformed_onto_t2", n=len(src))
    return src.copy(), dst.copy()
