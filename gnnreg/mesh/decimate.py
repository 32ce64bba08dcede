"""Quadric-error decimation of a closed mesh to a target vertex count (Garland & Heckbert 1997,
through trimesh's wrapper of the ``fast-simplification`` package)."""

from __future__ import annotations

import trimesh

from gnnreg.mesh.surface import check_closed_manifold

#: Attempts before giving up; each one corrects the face target by the vertex-count error.
MAX_ATTEMPTS = 6


def decimate(
    mesh: trimesh.Trimesh, target_vertices: int, *, tolerance: float = 0.05, name: str = "mesh"
) -> trimesh.Trimesh:
    """Decimate a closed outward ``mesh`` to about ``target_vertices`` vertices.

    A closed triangle mesh with Euler characteristic chi = V - E + F has E = 3F/2, hence
    F = 2 (V - chi); decimation keeps the topology, so the face target is ``2 (target - chi)``.
    The result must be a closed, winding-consistent, outward manifold with a vertex count within
    ``tolerance`` (relative) of the target; otherwise the face target is corrected by the observed
    error (or nudged, when the result is not manifold) and decimation retried. Raises
    ``ValueError`` naming ``name`` when no attempt succeeds.
    """
    check_closed_manifold(mesh, name)
    n_verts = len(mesh.vertices)
    if not 4 <= target_vertices < n_verts:
        raise ValueError(
            f"{name}: target_vertices must lie in [4, {n_verts}) (the mesh has {n_verts} vertices), "
            f"got {target_vertices}"
        )
    chi = int(mesh.euler_number)
    face_count = 2 * (target_vertices - chi)
    problems = []
    for attempt in range(MAX_ATTEMPTS):
        out = mesh.simplify_quadric_decimation(face_count=max(face_count, 4))
        try:
            check_closed_manifold(out, f"{name} decimated to {face_count} faces")
        except ValueError as err:
            problems.append(str(err))
            face_count += 2 * (attempt + 1) * (-1) ** attempt
            continue
        error = len(out.vertices) / target_vertices - 1.0
        if abs(error) <= tolerance:
            return out
        problems.append(f"{len(out.vertices)} vertices from a target of {face_count} faces")
        face_count = round(face_count * target_vertices / len(out.vertices))
    raise ValueError(
        f"{name}: could not decimate to {target_vertices} vertices (±{tolerance:.0%}) as a closed "
        f"outward manifold in {MAX_ATTEMPTS} attempts: " + "; ".join(problems)
    )
