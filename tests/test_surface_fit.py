"""The fit of the deformed reference onto a given mask's surface (gnnreg.model.surface_fit)."""

import numpy as np
import pytest
import trimesh

from gnnreg.model.surface_fit import SurfaceFit, graph_laplacian, vertex_normals_np


def _sphere(radius=10.0, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), np.asarray(m.edges_unique)


def test_laplacian_rows_sum_to_zero_and_normals_point_outward():
    verts, faces, edges = _sphere()
    lap = graph_laplacian(edges, len(verts))
    assert np.allclose(lap @ np.ones(len(verts)), 0.0)
    assert np.allclose(lap.diagonal(), 1.0)
    normals = vertex_normals_np(verts, faces)
    assert np.allclose(np.einsum("ij,ij->i", normals, verts / 10.0), 1.0, atol=1e-3)


def test_off_returns_the_mesh_unchanged():
    verts, faces, edges = _sphere()
    out = SurfaceFit(iterations=0)(verts, faces, edges, verts + 3.0, vertex_normals_np(verts, faces))
    assert np.array_equal(out, verts)


def test_stiff_fit_onto_a_shifted_copy_is_that_shift():
    """A stiff Laplacian leaves only its null space, the constants: the fit is a translation."""
    verts, faces, edges = _sphere()
    shift = np.array([1.5, -0.7, 0.4])
    out = SurfaceFit(iterations=10, stiffness=(1e4,))(verts, faces, edges, verts + shift,
                                                      vertex_normals_np(verts, faces))
    assert np.allclose(out - verts, shift, atol=0.02)


def test_supple_fit_reaches_an_ellipsoid_and_keeps_vertex_order():
    verts, faces, edges = _sphere(subdivisions=3)
    axes = np.array([13.0, 10.0, 8.0])
    dense = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    target = np.asarray(dense.vertices) * axes
    normals = vertex_normals_np(target, np.asarray(dense.faces))
    out = SurfaceFit(iterations=5, stiffness=(10.0, 1.0, 0.3))(verts, faces, edges, target, normals)
    residual = np.abs(np.linalg.norm(out / axes, axis=1) - 1.0) * axes.min()
    assert residual.max() < 0.5 and residual.mean() < 0.15
    before = np.abs(np.linalg.norm(verts / axes, axis=1) - 1.0) * axes.min()
    assert before.mean() > 0.5
    # vertex identity: each vertex stays in the direction it started in (no sliding or shuffling)
    cos = np.einsum("ij,ij->i", out / np.linalg.norm(out, axis=1, keepdims=True), verts / 10.0)
    assert cos.min() > 0.9


def test_unknown_vertices_follow_the_known_ones():
    """Where the mask is unknown (the scan cut the lowest cap) the surface does not pull: the mesh
    carries on, and the cap ends up closer to the hidden true surface than it started."""
    verts, faces, edges = _sphere()
    shift = np.array([0.0, 0.0, 3.0])
    known = verts[:, 2] > -6.0
    target = (verts + shift)[known]
    out = SurfaceFit(iterations=10, stiffness=(100.0, 30.0))(verts, faces, edges, target,
                                                            vertex_normals_np(verts, faces)[known], known)
    after = np.abs(np.linalg.norm(out - shift, axis=1) - 10.0)
    before = np.abs(np.linalg.norm(verts - shift, axis=1) - 10.0)
    assert after[known].mean() < 0.1
    assert after[~known].mean() < 0.4 * before[~known].mean()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="stiffness"):
        SurfaceFit(iterations=3, stiffness=(0.0,))


def test_the_fit_corrects_the_network_by_at_most_about_trim_mm():
    """Pairs count within trim_mm of the network's own vertices, so a mask 5 mm off (a gross
    error) cannot walk the mesh there pair by pair; with a trim beyond it the fit follows it."""
    verts, faces, edges = _sphere()
    shift = np.array([5.0, 0.0, 0.0])
    normals = vertex_normals_np(verts, faces)
    moved = {trim: (SurfaceFit(iterations=30, stiffness=(1e4,), trim_mm=trim)(verts, faces, edges, verts + shift,
                                                                             normals) - verts).mean(axis=0)
             for trim in (2.0, 8.0)}
    np.testing.assert_allclose(moved[8.0], shift, atol=0.05)
    assert moved[2.0][0] < 2.0, moved
