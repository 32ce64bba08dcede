"""The ray-parity voxeliser against trimesh's exact point-in-mesh test and analytic volumes, and the
centre-alignment floor against a hand-computed translation."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from gnnreg.mesh import frames
from gnnreg.mesh.surface import mask_to_mesh
from gnnreg.mesh.voxelize import mesh_to_mask
from gnnreg.registration.identity import CentreAlignment


def test_matches_trimesh_contains_on_a_genus_one_mesh():
    torus = trimesh.creation.torus(major_radius=7.0, minor_radius=2.5, major_sections=48, minor_sections=24)
    torus.apply_transform(trimesh.transformations.rotation_matrix(0.6, [1, 0.3, 0]))
    torus.apply_translation([12.3, 11.7, 10.2])
    shape = (25, 24, 21)
    mask = mesh_to_mask(torus.vertices, torus.faces, shape)
    grid = np.indices(shape).reshape(3, -1).T.astype(float)
    truth = torus.contains(grid).reshape(shape)
    assert mask.sum() > 500
    assert np.count_nonzero(mask != truth) <= 2  # ties on the surface only


def test_marching_cubes_round_trip_and_half_voxel_vertices():
    # marching cubes puts vertices exactly on half-voxel positions: the jittered rays must not
    # double-count shared edges, so the voxelised surface gives back the original box exactly
    mask = np.zeros((20, 18, 16), bool)
    mask[4:15, 3:12, 5:11] = True
    mesh = mask_to_mesh(mask, smoothing_iterations=0)
    assert np.array_equal(mesh_to_mask(mesh.vertices, mesh.faces, mask.shape), mask)


def test_sphere_volume():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=9.0)
    sphere.apply_translation([15.0, 15.0, 15.0])
    mask = mesh_to_mask(sphere.vertices, sphere.faces, (30, 30, 30))
    # counting voxel centres of a 9-voxel-radius ball is accurate to a few per cent
    assert abs(mask.sum() - sphere.volume) / sphere.volume < 0.04


def test_centre_alignment_is_the_crop_centre_translation():
    crop, spacing = (8, 8, 6), 2.0
    ref_crop = np.eye(4)
    ref_crop[:3, :3] *= spacing
    ref_crop[:3, 3] = [-7.0, -7.0, -5.0]  # centre at world (0, 0, 0)
    target_crop = ref_crop.copy()
    target_crop[:3, 3] += [3.0, -4.0, 10.0]
    item = {"model_to_world": torch.as_tensor(target_crop @ np.linalg.inv(frames.model_frame(crop, spacing)))}
    box = trimesh.creation.box(extents=[6, 6, 4])
    method = CentreAlignment(box.vertices, box.faces, ref_crop, crop, spacing)
    ref_item = {"model_to_world": torch.as_tensor(ref_crop @ np.linalg.inv(frames.model_frame(crop, spacing)))}
    moved = method.pairwise(ref_item, item)(np.array([[1.0, 2.0, 3.0]]))
    assert np.allclose(moved.points, [[4.0, -2.0, 13.0]])
    r = method.reference_to_target(item)
    assert np.allclose(r.reference_vertices, box.vertices + [3.0, -4.0, 10.0])
    assert r.mask.sum() == 3 * 3 * 2  # the 6x6x4 mm box covers 3x3x2 voxel centres of the 2 mm grid
