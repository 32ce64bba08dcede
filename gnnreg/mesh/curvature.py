"""Discrete mean curvature and the curvature weights of the curvature-weighted Chamfer loss.

Paper appendix, Eq. for L_chamfer: each squared distance is weighted by
``kappa(v | kappa_max) = min(1 + kappa_bar(v), kappa_max)`` (Vox2Cortex, Bongratz et al. 2022) with
``kappa_bar`` the discrete mean curvature of Cohen-Steiner & Morvan (2003).

Units: curvature is an inverse length, so ``kappa_bar`` is in 1/mm for meshes in world mm and in
1/(model unit) for meshes in the model frame (:mod:`gnnreg.mesh.frames`); a model-frame value is the
mm value times ``half_extent_mm``. ``kappa_max`` only means something together with that frame.
"""

from __future__ import annotations

import numpy as np
import trimesh

#: Default ball radius, in mean edge lengths: a ball this size holds the vertex's 1- and 2-ring,
#: enough edges for a stable estimate on marching-cubes meshes.
DEFAULT_RADIUS_EDGES = 2.0


def mean_curvature(mesh: trimesh.Trimesh, radius: float | None = None) -> np.ndarray:
    """Signed per-vertex discrete mean curvature ``kappa_bar`` (V,), in 1/(mesh unit).

    Cohen-Steiner & Morvan (2003) define the mean curvature measure of a ball B as
    ``H(B) = 1/2 * sum_e beta(e) * |e ∩ B|`` over the mesh edges e, with beta(e) the signed angle
    between the normals of the two faces of e (positive where the surface is convex);
    ``trimesh.curvature.discrete_mean_curvature_measure`` computes exactly that. It integrates
    H = (k1 + k2) / 2 over the surface inside the ball, so dividing by the surface area in the ball,
    ``pi r^2`` for a small ball (exactly ``pi r^2`` on a sphere), gives the curvature itself.
    Sign: convex (outward-bulging) is positive, so a sphere of radius R with outward faces has
    ``kappa_bar = +1/R``.

    Args:
        mesh: closed mesh with outward faces.
        radius: ball radius in mesh units; default ``2 x`` the mean edge length.
    """
    if radius is None:
        radius = DEFAULT_RADIUS_EDGES * float(mesh.edges_unique_length.mean())
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius must be a positive finite length, got {radius}")
    measure = trimesh.curvature.discrete_mean_curvature_measure(mesh, mesh.vertices, radius)
    return measure / (np.pi * radius**2)


def curvature_weights(kappa_bar: np.ndarray, kappa_max: float) -> np.ndarray:
    """Chamfer weights ``min(1 + |kappa_bar|, kappa_max)`` (paper appendix, after Vox2Cortex).

    The paper writes ``1 + kappa_bar``; we use the magnitude ``|kappa_bar|``, as Vox2Cortex's own
    implementation does (its curvature is the norm of the cotangent-Laplacian mean-curvature
    vector, never negative). With the signed value, concave regions with ``kappa_bar < -1`` would
    get zero or negative weights and the loss would reward errors there; with the magnitude every
    weight lies in ``[1, kappa_max]`` and sharp convex and concave features (facet edges, the
    lamina/process junctions) are emphasised alike.
    """
    if not kappa_max >= 1.0:
        raise ValueError(f"kappa_max must be >= 1 (weights start at 1), got {kappa_max}")
    return np.minimum(1.0 + np.abs(np.asarray(kappa_bar, dtype=np.float64)), kappa_max)
