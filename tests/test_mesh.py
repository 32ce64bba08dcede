"""Tests of the numpy/trimesh mesh layer: surfaces, curvature, decimation, PLY I/O and labels."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

from gnnreg import SUBREGIONS
from gnnreg.mesh import io as mesh_io
from gnnreg.mesh.curvature import curvature_weights, mean_curvature
from gnnreg.mesh.decimate import decimate
from gnnreg.mesh.frames import apply_affine
from gnnreg.mesh.io import SUBREGION_COLORS, UNLABELLED_COLOR, labels_to_colors, read_ply, write_ply
from gnnreg.mesh.labels import (
    PLANE_NAMES,
    labels_from_planes,
    read_planes,
    target_points,
    validate_planes,
    vertex_labels_from_volume,
    write_planes,
)
from gnnreg.mesh.surface import (
    check_closed_manifold,
    laplacian_smooth,
    largest_component,
    mask_to_mesh,
    smooth_reference,
    volume_and_centre,
)

ID = {name: i + 1 for i, name in enumerate(SUBREGIONS)}


def ball_mask(shape, center, radius):
    grid = np.indices(shape, dtype=np.float64)
    return sum((g - c) ** 2 for g, c in zip(grid, center, strict=True)) < radius**2


def outward_score(mesh):
    """Mean of dot(face normal, face centre - centroid), computed from the raw triangles."""
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.mean(np.sum(n * (tri.mean(1) - mesh.vertices.mean(0)), axis=1)))


def affine(linear, translation):
    a = np.eye(4)
    a[:3, :3] = linear
    a[:3, 3] = translation
    return a


SCALED = affine(np.diag([0.8, 1.5, 2.0]), [10.0, -20.0, 5.0])
MIRRORED = affine(np.diag([-1.0, -0.7, 1.2]) @ np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]]), [3.0, 4.0, -5.0])


# --- surface ------------------------------------------------------------------------------------


@pytest.mark.parametrize("aff", [None, np.eye(4), SCALED, MIRRORED], ids=["voxel", "identity", "scaled", "mirrored"])
def test_sphere_surface_closed_outward_and_volume(aff):
    mask = ball_mask((32, 32, 32), (15.5, 15.2, 16.1), 10.0)
    mesh = mask_to_mesh(mask, aff)
    det = 1.0 if aff is None else abs(np.linalg.det(aff[:3, :3]))
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert outward_score(mesh) > 0
    assert mesh.volume == pytest.approx(det * 4 / 3 * np.pi * 10.0**3, rel=0.02)


def test_mirrored_affine_has_negative_determinant():
    # guards the test above: MIRRORED must really flip orientation
    assert np.linalg.det(MIRRORED[:3, :3]) < 0


@pytest.mark.parametrize("aff", [None, SCALED, MIRRORED], ids=["voxel", "scaled", "mirrored"])
def test_box_surface_lands_on_voxel_half_planes_in_world(aff):
    mask = np.zeros((20, 24, 12), dtype=np.uint8)
    mask[4:14, 6:20, 3:9] = 1
    mesh = mask_to_mesh(mask, aff, smoothing_iterations=0)
    # marching cubes at 0.5 puts the boundary halfway between inside and outside voxel centres
    lo, hi = np.array([3.5, 5.5, 2.5]), np.array([13.5, 19.5, 8.5])
    corners = np.array([[(lo, hi)[b][d] for d, b in enumerate(bits)] for bits in np.ndindex(2, 2, 2)])
    expected = corners if aff is None else apply_affine(aff, corners)
    np.testing.assert_allclose(mesh.bounds, [expected.min(0), expected.max(0)], atol=1e-9)
    assert mesh.volume == pytest.approx(10 * 14 * 6 * (1.0 if aff is None else abs(np.linalg.det(aff))), rel=0.03)
    assert outward_score(mesh) > 0


def test_mask_touching_the_border_is_closed():
    mask = np.ones((6, 7, 8), dtype=bool)
    mesh = mask_to_mesh(mask, smoothing_iterations=0)
    check_closed_manifold(mesh, "full")
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -0.5, -0.5], [5.5, 6.5, 7.5]])


def test_empty_mask_error_names_the_mask():
    with pytest.raises(ValueError, match="L3.*empty"):
        mask_to_mesh(np.zeros((5, 5, 5)), name="L3")


def test_largest_component_is_kept():
    mask = ball_mask((40, 30, 30), (12, 15, 15), 8) | ball_mask((40, 30, 30), (32, 15, 15), 3)
    mesh = mask_to_mesh(mask)
    assert mesh.body_count == 1
    np.testing.assert_allclose(mesh.center_mass, [12, 15, 15], atol=0.05)
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 8**3, rel=0.03)


def test_check_closed_manifold_names_each_problem():
    good = trimesh.creation.icosphere(2)
    check_closed_manifold(good, "ok")
    opened = trimesh.Trimesh(good.vertices, good.faces[1:], process=False)
    with pytest.raises(ValueError, match="holey.*not watertight"):
        check_closed_manifold(opened, "holey")
    faces = good.faces.copy()
    faces[0] = faces[0, ::-1]
    with pytest.raises(ValueError, match="mixed.*winding"):
        check_closed_manifold(trimesh.Trimesh(good.vertices, faces, process=False), "mixed")
    with pytest.raises(ValueError, match="inside-out.*inward"):
        check_closed_manifold(trimesh.Trimesh(good.vertices, good.faces[:, ::-1], process=False), "inside-out")
    faces = good.faces.copy()
    faces[0, 1] = faces[0, 0]
    with pytest.raises(ValueError, match="flat.*degenerate"):
        check_closed_manifold(trimesh.Trimesh(good.vertices, faces, process=False), "flat")


def test_smooth_reference_removes_staircase_without_shrinking():
    mask = ball_mask((32, 32, 32), (15.5, 15.2, 16.1), 10.0)
    raw = mask_to_mesh(mask, smoothing_iterations=0)
    before = raw.vertices.copy()
    smooth = smooth_reference(raw, 100)
    np.testing.assert_array_equal(raw.vertices, before)  # a copy is smoothed
    r_raw = np.linalg.norm(raw.vertices - raw.center_mass, axis=1)
    r_smooth = np.linalg.norm(smooth.vertices - smooth.center_mass, axis=1)
    assert r_smooth.std() < 0.5 * r_raw.std()
    assert r_smooth.mean() == pytest.approx(10.0, rel=0.01)
    check_closed_manifold(smooth, "smoothed reference")


def test_smooth_reference_keeps_thin_process_and_body_size():
    mask = np.zeros((40, 40, 60), dtype=bool)
    mask[8:32, 8:32, 8:30] = True  # "body"
    mask[18:22, 18:22, 30:52] = True  # thin "process", 4 x 4 voxels
    raw = mask_to_mesh(mask, smoothing_iterations=0)
    smooth = smooth_reference(raw, 100)
    np.testing.assert_allclose(smooth.bounds, raw.bounds, atol=1.0)
    assert smooth.volume == pytest.approx(raw.volume, rel=0.03)


# --- curvature ----------------------------------------------------------------------------------


@pytest.mark.parametrize("radius", [5.0, 20.0])
def test_mean_curvature_of_sphere_is_one_over_radius(radius):
    sphere = trimesh.creation.icosphere(4, radius=radius)
    kappa = mean_curvature(sphere)
    np.testing.assert_allclose(kappa * radius, 1.0, rtol=0.1)
    inverted = trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False)
    np.testing.assert_allclose(mean_curvature(inverted) * radius, -1.0, rtol=0.1)


def test_mean_curvature_scales_as_inverse_length_and_vanishes_on_flat_faces():
    box = trimesh.creation.box(extents=(4.0, 4.0, 4.0)).subdivide().subdivide().subdivide()
    kappa = mean_curvature(box)
    centre_of_faces = np.sum(np.abs(box.vertices) < 1.0, axis=1) == 2  # far from every edge of the cube
    assert centre_of_faces.sum() > 20
    np.testing.assert_allclose(kappa[centre_of_faces], 0.0, atol=1e-12)
    big = trimesh.Trimesh(box.vertices * 3.0, box.faces, process=False)
    np.testing.assert_allclose(mean_curvature(big), kappa / 3.0, rtol=1e-9, atol=1e-12)


def test_curvature_weights_hand_values():
    kappa = np.array([-3.0, -0.5, 0.0, 0.5, 10.0])
    np.testing.assert_allclose(curvature_weights(kappa, 5.0), [4.0, 1.5, 1.0, 1.5, 5.0])
    with pytest.raises(ValueError, match="kappa_max"):
        curvature_weights(kappa, 0.5)


# --- decimation ---------------------------------------------------------------------------------


@pytest.mark.parametrize("genus", [0, 1])
def test_decimate_hits_vertex_count_and_stays_closed(genus):
    if genus == 0:
        mesh = mask_to_mesh(ball_mask((32, 32, 32), (15.5, 15.5, 15.5), 11.0))
    else:
        mesh = trimesh.creation.torus(major_radius=10.0, minor_radius=4.0, major_sections=64, minor_sections=32)
    target = 700
    out = decimate(mesh, target)
    assert abs(len(out.vertices) - target) <= 0.05 * target
    check_closed_manifold(out, "decimated")
    assert out.euler_number == mesh.euler_number
    assert out.volume == pytest.approx(mesh.volume, rel=0.03)


def test_decimate_reports_a_broken_result(monkeypatch):
    sphere = trimesh.creation.icosphere(3)
    holey = trimesh.Trimesh(sphere.vertices, sphere.faces[1:], process=False)
    monkeypatch.setattr(trimesh.Trimesh, "simplify_quadric_decimation", lambda self, face_count: holey)
    with pytest.raises(ValueError, match="L4: could not decimate.*not watertight"):
        decimate(sphere, 100, name="L4")


def test_decimate_rejects_upsampling():
    with pytest.raises(ValueError, match="target_vertices"):
        decimate(trimesh.creation.icosphere(2), 10_000)


# --- PLY I/O ------------------------------------------------------------------------------------


def test_ply_round_trip_with_labels_colours_and_extras(tmp_path):
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(2)
    verts = sphere.vertices * 37.3 + rng.normal(size=sphere.vertices.shape)
    labels = rng.integers(0, 11, len(verts))
    curv = rng.normal(size=len(verts)).astype(np.float32)
    flag = rng.integers(-5, 5, len(verts)).astype(np.int16)
    path = tmp_path / "reference.ply"
    write_ply(path, verts, sphere.faces, labels=labels, colors=labels_to_colors(labels),
              extra={"curvature": curv, "flag": flag})  # fmt: skip
    assert os.listdir(tmp_path) == ["reference.ply"]  # no temp file left behind
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")

    back = read_ply(path)
    np.testing.assert_array_equal(back["verts"], verts)
    np.testing.assert_array_equal(back["faces"], sphere.faces)
    np.testing.assert_array_equal(back["labels"], labels)
    np.testing.assert_array_equal(back["colors"], labels_to_colors(labels))
    assert back["curvature"].dtype == np.float32 and back["flag"].dtype == np.int16
    np.testing.assert_array_equal(back["curvature"], curv)
    np.testing.assert_array_equal(back["flag"], flag)

    loaded = trimesh.load(path, process=False)
    np.testing.assert_allclose(loaded.vertices, verts, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(loaded.faces, sphere.faces)
    np.testing.assert_array_equal(loaded.visual.vertex_colors[:, :3], labels_to_colors(labels))


def test_read_ply_reads_trimesh_export(tmp_path):
    sphere = trimesh.creation.icosphere(1)
    path = tmp_path / "t.ply"
    path.write_bytes(sphere.export(file_type="ply"))
    back = read_ply(path)
    np.testing.assert_allclose(back["verts"], sphere.vertices, atol=1e-6)  # trimesh writes float32
    np.testing.assert_array_equal(back["faces"], sphere.faces)


def test_ply_write_is_atomic_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "m.ply"
    sphere = trimesh.creation.icosphere(1)
    write_ply(path, sphere.vertices, sphere.faces)
    before = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(mesh_io.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_ply(path, sphere.vertices * 2, sphere.faces)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.ply"]


def test_ply_bad_input_errors(tmp_path):
    sphere = trimesh.creation.icosphere(1)
    with pytest.raises(ValueError, match="labels"):
        write_ply(tmp_path / "a.ply", sphere.vertices, sphere.faces, labels=np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match="face indices"):
        write_ply(tmp_path / "a.ply", sphere.vertices, sphere.faces + 1000)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(ValueError, match="bad.ply.*binary_little_endian"):
        read_ply(bad)


def test_subregion_palette():
    assert SUBREGION_COLORS.shape == (10, 3)
    assert len({tuple(c) for c in SUBREGION_COLORS} | {tuple(UNLABELLED_COLOR)}) == 11
    np.testing.assert_array_equal(labels_to_colors(np.array([0, 1, 10])),
                                  [UNLABELLED_COLOR, SUBREGION_COLORS[0], SUBREGION_COLORS[9]])  # fmt: skip
    with pytest.raises(ValueError, match="0..10"):
        labels_to_colors(np.array([11]))


# --- labels -------------------------------------------------------------------------------------


def test_vertex_labels_from_two_label_box():
    volume = np.zeros((22, 16, 14), dtype=np.int16)
    volume[4:10, 3:13, 2:11] = 1
    volume[10:16, 3:13, 2:11] = 2
    mesh = mask_to_mesh(volume > 0, smoothing_iterations=0)
    labels = vertex_labels_from_volume(mesh.vertices, volume)
    # the boundary between the labels lies between voxel centres i = 9 and i = 10
    np.testing.assert_array_equal(labels, np.where(mesh.vertices[:, 0] < 9.5, 1, 2))
    with pytest.raises(ValueError, match="outside"):
        vertex_labels_from_volume(mesh.vertices + 30.0, volume)
    with pytest.raises(ValueError, match="no labelled"):
        vertex_labels_from_volume(mesh.vertices, np.zeros_like(volume))


def test_vertex_labels_clamped_beyond_the_volume():
    # a surface cut by the volume's boundary and smoothed may bulge out by more than a voxel:
    # clamped, a vertex far past the high-i face takes the label of the border voxel it faces
    volume = np.zeros((12, 10, 10), dtype=np.int16)
    volume[2:6, 2:8, 2:8] = 1
    volume[6:12, 2:8, 2:8] = 2
    verts = np.array([[14.0, 5.0, 5.0], [-3.0, 5.0, 5.0], [8.0, 5.0, 5.0]])
    with pytest.raises(ValueError, match="outside"):
        vertex_labels_from_volume(verts, volume)
    np.testing.assert_array_equal(vertex_labels_from_volume(verts, volume, clamp=True), [2, 1, 2])


def test_target_points_are_category_centroids():
    verts = np.array([[0, 0, 0], [2, 0, 0], [0, 4, 0], [1, 1, 1], [3, 3, 3], [9, 9, 9.0]])
    labels = np.array([1, 1, 1, 2, 2, 0])
    targets = target_points(verts, labels, names=("A", "B"))
    np.testing.assert_allclose(targets["A"], [2 / 3, 4 / 3, 0])
    np.testing.assert_allclose(targets["B"], [2, 2, 2])
    with pytest.raises(ValueError, match="'C'"):
        target_points(verts, labels, names=("A", "B", "C"))


PLANES = {
    "body_posterior": ([0, 10, 0], [0, 1, 0]),
    "midsagittal": ([0, 0, 0], [1, 0, 0]),
    "pedicle_posterior_right": ([0, 0, 0], [0, 1, 0]),
    "pedicle_posterior_left": ([0, 0, 0], [0, 1, 0]),
    "tp_medial_right": ([25, 0, 0], [1, 0, 0]),
    "tp_medial_left": ([-25, 0, 0], [-1, 0, 0]),
    "ap_medial_right": ([12, 0, 0], [1, 0, 0]),
    "ap_medial_left": ([-12, 0, 0], [-1, 0, 0]),
    "sp_anterior": ([0, -20, 0], [0, -1, 0]),
}
# right-side boxes (x range, y range); the left ones mirror x
BOXES = {"VB": ((-15, 15), (11, 40)), "SP": ((-5, 5), (-40, -21)), "RP": ((5, 20), (1, 9)),
         "RTP": ((26, 45), (-15, 5)), "RAP": ((13, 24), (-19, -1)), "RL": ((1, 11), (-19, -1))}  # fmt: skip


def synthetic_vertebra(rng, n=40):
    points, truth = [], []
    for name, ((x0, x1), (y0, y1)) in BOXES.items():
        sides = [(name, 1.0)] if name in ("VB", "SP") else [(name, 1.0), ("L" + name[1:], -1.0)]
        for label, sign in sides:
            p = rng.uniform([x0, y0, -10], [x1, y1, 10], size=(n, 3))
            p[:, 0] *= sign
            points.append(p)
            truth.append(np.full(n, ID[label]))
    return np.concatenate(points), np.concatenate(truth)


def planes_dict(transform=lambda p: p, rotate=lambda n: n):
    return {k: {"point": transform(np.array(p, float)), "normal": rotate(np.array(n, float))}
            for k, (p, n) in PLANES.items()}  # fmt: skip


def test_labels_from_planes_on_synthetic_vertebra():
    rng = np.random.default_rng(1)
    points, truth = synthetic_vertebra(rng)
    assert set(truth) == set(range(1, 11))
    np.testing.assert_array_equal(labels_from_planes(points, planes_dict()), truth)

    # a rigid motion of points and planes together changes no label
    angle = np.deg2rad(20)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    shift = np.array([5.0, -3.0, 40.0])
    moved = planes_dict(lambda p: rot @ p + shift, lambda n: 2.5 * (rot @ n))  # un-normalised normals
    np.testing.assert_array_equal(labels_from_planes(points @ rot.T + shift, moved), truth)


def test_planes_file_round_trip_and_validation(tmp_path):
    path = tmp_path / "L1_planes.json"
    scaled = planes_dict(rotate=lambda n: 3.0 * n)
    write_planes(path, scaled)
    assert os.listdir(tmp_path) == ["L1_planes.json"]
    back = read_planes(path)
    assert tuple(back) == PLANE_NAMES
    for name, (point, normal) in PLANES.items():
        np.testing.assert_allclose(back[name]["point"], point)
        np.testing.assert_allclose(back[name]["normal"], normal)  # unit-normalised

    missing = dict(scaled)
    del missing["sp_anterior"]
    with pytest.raises(ValueError, match="planes.json.*missing planes \\['sp_anterior'\\]"):
        write_planes(path, missing)
    flipped = planes_dict()
    flipped["tp_medial_left"]["normal"] = -flipped["tp_medial_left"]["normal"]
    with pytest.raises(ValueError, match="'tp_medial_left'.*-x"):
        validate_planes(flipped)
    zero = planes_dict()
    zero["midsagittal"]["normal"] = np.zeros(3)
    with pytest.raises(ValueError, match="'midsagittal' has a zero normal"):
        validate_planes(zero)
    path.write_text('{"format": "other", "planes": {}}')
    with pytest.raises(ValueError, match="L1_planes.json.*format"):
        read_planes(path)


def test_laplacian_smooth_is_trimeshs_volume_constrained_filter():
    """The faster smoothing of every mask surface equals ``trimesh.smoothing.filter_laplacian``
    (same operator, steps and volume rescaling) to rounding, on a closed surface and on a noisy
    mask's open, many-component one (the pose stage's predicted masks); the volume and centre of
    mass match trimesh's mass properties."""
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(3)
    mask = ball_mask((30, 26, 22), (14.0, 12.5, 10.0), 8.0) | (rng.random((30, 26, 22)) < 0.02)
    verts, faces, _, _ = marching_cubes(np.pad(mask, 1).astype(np.float32), level=0.5)
    noisy = trimesh.Trimesh(verts * np.array([1.0, 0.8, 1.3]), faces[:, ::-1], process=False)
    for mesh in (largest_component(noisy), noisy):
        expected = mesh.copy()
        trimesh.smoothing.filter_laplacian(expected, lamb=0.5, iterations=7, volume_constraint=True)
        got = laplacian_smooth(mesh, 0.5, 7)
        np.testing.assert_array_equal(got.faces, mesh.faces)
        np.testing.assert_allclose(got.vertices, expected.vertices, rtol=0, atol=1e-10)
        assert np.abs(got.vertices - mesh.vertices).max() > 0.1  # it did smooth
    closed = largest_component(noisy)
    volume, centre = volume_and_centre(closed.vertices, closed.faces)
    assert volume == pytest.approx(closed.volume, rel=1e-12)
    np.testing.assert_allclose(centre, closed.center_mass, atol=1e-9)
