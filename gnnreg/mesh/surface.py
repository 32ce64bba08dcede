"""Surface meshes from binary masks, their smoothing, and the closed-manifold check.

The paper (Sec. 3, "Data sets") builds every ground-truth mesh with marching cubes
(Lorensen & Cline 1987) on the segmentation label "followed by a Laplacian smoothing filter with
the trimesh Python library", and the reference mesh with a stronger smoothing "to remove the
unsmooth and personalized details". Meshes follow the convention of :mod:`gnnreg.mesh.topology`:
one closed, winding-consistent surface whose faces are counter-clockwise seen from outside
(outward normals, positive enclosed volume).
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from gnnreg.mesh.frames import apply_affine

#: Faces with an area below this fraction of the mean face area count as degenerate.
DEGENERATE_AREA_FRACTION = 1e-10

#: Taubin's lambda|mu filter (Taubin 1995) with pass-band k_PB = 1/lambda - 1/mu = 0.077, inside
#: the recommended (0, 0.1) range: it smooths without the shrinkage of plain Laplacian smoothing.
TAUBIN_LAMBDA = 0.5
TAUBIN_MU = 0.52


def mask_to_mesh(
    mask: np.ndarray,
    affine: np.ndarray | None = None,
    *,
    smoothing_iterations: int = 10,
    smoothing_lambda: float = 0.5,
    name: str = "mask",
    check: bool = True,
) -> trimesh.Trimesh:
    """Closed outward surface of a binary ``mask`` (the paper's ground-truth meshes).

    Marching cubes (scikit-image, level 0.5) runs on the mask padded by one voxel so that objects
    touching the array border are closed too; the padding offset is removed again. Only the
    largest connected component (most faces) is kept, which also drops the inner surfaces of
    cavities. Smoothing is trimesh's explicit Laplacian filter with its volume constraint on
    (:func:`laplacian_smooth`): after every iteration the mesh is rescaled about its centre of
    mass to the initial volume, so smoothing the marching-cubes staircase does not shrink the object.
    Uniform Laplacian smoothing and the volume rescaling both commute with affine maps, so
    smoothing in voxel space and then mapping equals mapping and then smoothing.

    Args:
        mask: 3-D array; non-zero voxels are inside.
        affine: 4x4 voxel -> world (mm) affine. ``None`` keeps vertices in voxel (i, j, k)
            coordinates. A negative determinant (e.g. an LPS-style flip) mirrors the surface, and
            the faces are flipped once more so that they stay outward in world space.
        smoothing_iterations: Laplacian iterations (0 disables smoothing).
        smoothing_lambda: diffusion step of each iteration, in (0, 1].
        name: what the mask is, for error messages.
        check: require a closed manifold (:func:`check_closed_manifold`). Off where only points
            and normals are needed (a network's noisy mask, whose marching-cubes surface may have
            an edge shared by four faces where two voxels touch along an edge).
    """
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise ValueError(f"{name}: expected a 3-D mask, got shape {mask.shape}")
    inside = mask != 0
    if not inside.any():
        raise ValueError(f"{name}: mask is empty (no non-zero voxel), cannot build a surface")
    if smoothing_iterations < 0:
        raise ValueError(f"{name}: smoothing_iterations must be >= 0, got {smoothing_iterations}")
    if not 0.0 < smoothing_lambda <= 1.0:
        raise ValueError(f"{name}: smoothing_lambda must lie in (0, 1], got {smoothing_lambda}")

    padded = np.pad(inside, 1).astype(np.float32)
    verts, faces, _, _ = marching_cubes(padded, level=0.5)
    verts = verts.astype(np.float64) - 1.0
    # scikit-image orients its triangles inward: reverse the winding to point outward.
    mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=False)
    mesh = largest_component(mesh)
    if smoothing_iterations:
        mesh = laplacian_smooth(mesh, smoothing_lambda, smoothing_iterations)

    if affine is not None:
        mesh = transform_mesh(mesh, affine, name=name)
    if check:
        check_closed_manifold(mesh, name)
    return mesh


def volume_and_centre(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, np.ndarray]:
    """Enclosed volume and centre of mass of a closed, outward surface (vertices (N, 3), faces
    (F, 3)): the divergence theorem as a sum of signed tetrahedra from the origin,
    ``V = sum_f v0 . (v1 x v2) / 6`` and ``c = sum_f V_f (v0 + v1 + v2) / 4 / V``."""
    signed = _signed_tetrahedra(vertices, faces)
    volume = float(signed.sum())
    corners = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)].sum(axis=1)
    return volume, (signed @ corners) / (4.0 * volume)


def _signed_tetrahedra(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``v0 . (v1 x v2) / 6`` per face, on coordinate columns (faster than on (F, 3) rows)."""
    x, y, z = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).T)
    a, b, c = np.ascontiguousarray(np.asarray(faces).T)
    return (x[a] * (y[b] * z[c] - z[b] * y[c]) + y[a] * (z[b] * x[c] - x[b] * z[c])
            + z[a] * (x[b] * y[c] - y[b] * x[c])) / 6.0


def laplacian_smooth(mesh: trimesh.Trimesh, lamb: float, iterations: int) -> trimesh.Trimesh:
    """``trimesh.smoothing.filter_laplacian(mesh, lamb, iterations, volume_constraint=True)``
    (explicit, equal weights: ``v += lamb (L v - v)``, then a rescaling about the initial centre of
    mass back to the initial volume), as a new mesh. The same operator (trimesh's
    ``laplacian_calculation``) and the same steps; the volume comes from :func:`volume_and_centre`
    instead of trimesh's full mass properties, which were two thirds of the filter's time (the
    pose stage smooths every predicted mask). Equal to trimesh's result to rounding (a test)."""
    faces = np.asarray(mesh.faces)
    operator = trimesh.smoothing.laplacian_calculation(mesh).tocsr()
    vertices = np.array(mesh.vertices, dtype=np.float64)
    volume, centre = volume_and_centre(vertices, faces)
    for _ in range(int(iterations)):
        vertices += lamb * (operator @ vertices - vertices)
        scale = (volume / float(_signed_tetrahedra(vertices, faces).sum())) ** (1.0 / 3.0)
        vertices = (vertices - centre) * scale + centre
    return trimesh.Trimesh(vertices, faces, process=False)


def transform_mesh(mesh: trimesh.Trimesh, affine: np.ndarray, *, name: str = "mesh") -> trimesh.Trimesh:
    """A copy of ``mesh`` with vertices mapped by the 4x4 ``affine``; faces are reversed when the
    affine mirrors space (negative determinant) so that outward faces stay outward."""
    affine = np.asarray(affine, dtype=np.float64)
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
        raise ValueError(f"{name}: affine must be a finite 4x4 matrix, got shape {affine.shape}")
    det = float(np.linalg.det(affine[:3, :3]))
    if abs(det) < 1e-12:
        raise ValueError(f"{name}: affine is singular (determinant {det:g})")
    faces = np.asarray(mesh.faces)
    if det < 0:
        faces = faces[:, ::-1]
    return trimesh.Trimesh(apply_affine(affine, mesh.vertices), faces, process=False)


def largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected component (through shared edges) with the most faces; unreferenced
    vertices are dropped and the vertex order otherwise kept."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    keep = labels == np.argmax(np.bincount(labels))
    faces = np.asarray(mesh.faces)[keep]
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return trimesh.Trimesh(np.asarray(mesh.vertices)[used], remap[faces], process=False)


def smooth_reference(mesh: trimesh.Trimesh, iterations: int = 100) -> trimesh.Trimesh:
    """Strong smoothing of the reference mesh (paper Sec. 3: removes "unsmooth and personalized
    details"); returns a smoothed copy.

    Taubin's lambda|mu filter (``trimesh.smoothing.filter_taubin``, lambda = 0.5, mu = 0.52) is a
    Laplacian low-pass filter whose alternating inflation step cancels the shrinkage of plain
    Laplacian smoothing. Many plain Laplacian iterations pull thin parts (spinous and transverse
    processes) into the body, and a global volume constraint then inflates the body to
    compensate; Taubin removes the voxel staircase and small bumps while the processes keep their
    length, so the vertebra stays recognisable. ``iterations`` counts single lambda or mu steps
    (trimesh's convention), so it is rounded up to an even number.
    """
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    out = mesh.copy()
    if iterations:
        trimesh.smoothing.filter_taubin(out, lamb=TAUBIN_LAMBDA, nu=TAUBIN_MU, iterations=iterations + iterations % 2)
    return out


def check_closed_manifold(mesh: trimesh.Trimesh, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``mesh`` is a non-empty closed manifold with
    consistent, outward winding and no degenerate faces."""
    faces = np.asarray(mesh.faces)
    if len(faces) == 0:
        raise ValueError(f"{name}: mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{name}: mesh has non-finite vertex coordinates")
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    areas = mesh.area_faces
    tiny = areas <= DEGENERATE_AREA_FRACTION * max(float(areas.mean()), np.finfo(float).tiny)
    if repeated.any() or tiny.any():
        raise ValueError(
            f"{name}: mesh has {int((repeated | tiny).sum())} degenerate faces (repeated vertex index or zero area)"
        )
    if not mesh.is_watertight:
        raise ValueError(f"{name}: mesh is not watertight (some edge is not shared by exactly two faces)")
    if not mesh.is_winding_consistent:
        raise ValueError(f"{name}: mesh winding is not consistent (neighbouring faces disagree)")
    volume = float(mesh.volume)
    if volume <= 0:
        raise ValueError(f"{name}: mesh faces point inward (enclosed volume {volume:g} <= 0)")
