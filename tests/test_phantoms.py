"""Lumbar CT phantoms: determinism, anatomy, neighbours, intensities, orientation, dataset files."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest
import trimesh
from scipy import ndimage
from skimage.measure import euler_number, marching_cubes

from data_modules.datasets.folder import read_folder_dataset
from data_modules.phantoms import FOV_MM, MARGIN_MM, case_seed, make_phantom, write_phantom_dataset
from gnnreg import SUBREGIONS

ID = {name: i + 1 for i, name in enumerate(SUBREGIONS)}


@pytest.fixture(scope="module", params=[0, 1])
def case(request):
    return make_phantom(request.param, 2.0)


def _world(case, mask):
    ijk = np.argwhere(mask).astype(float)
    return ijk @ case.affine[:3, :3].T + case.affine[:3, 3]


def _centroids(case):
    return {name: _world(case, case.subregions == i).mean(0) for name, i in ID.items()}


def _local(case, mask):
    """Voxels of ``mask`` in the vertebra's anatomical frame (inverse of the recorded pose)."""
    rot = np.asarray(case.params["pose"]["l3_rotation"])
    return (_world(case, mask) - np.asarray(case.params["pose"]["l3_origin"])) @ rot


def test_same_seed_same_arrays_different_seed_differs():
    a, b, c = make_phantom(5, 3.0), make_phantom(5, 3.0), make_phantom(6, 3.0)
    for x, y in ((a.image, b.image), (a.labels, b.labels), (a.subregions, b.subregions), (a.affine, b.affine)):
        assert x.tobytes() == y.tobytes()
    assert json.dumps(a.params) == json.dumps(b.params)  # params are JSON-serialisable and stable
    assert a.image.shape == c.image.shape
    assert not np.array_equal(a.image, c.image)
    assert not np.array_equal(a.labels, c.labels)
    assert a.image.dtype == np.int16 and a.labels.dtype == np.uint8 and a.subregions.dtype == np.uint8


def test_subregions_partition_one_connected_l3(case):
    l3 = case.labels == 22
    assert set(np.unique(case.subregions)) == set(range(11))
    assert np.array_equal(case.subregions > 0, l3)  # the ten parts are exactly the L3 mask
    assert ndimage.label(l3)[1] == 1  # face-connected: one solid


def test_canal_is_a_hole(case):
    padded = np.pad(case.labels == 22, 1)
    # Euler characteristic = components - tunnels + cavities: a ring has <= 0 and no cavity
    assert euler_number(padded, connectivity=1) <= 0
    assert ndimage.label(~padded)[1] == 1
    verts, faces, _, _ = marching_cubes(padded.astype(np.float32), 0.5)
    mesh = trimesh.Trimesh(verts, faces)
    assert mesh.is_watertight and mesh.euler_number <= 0  # closed surface of genus >= 1
    # the canal axis (local x = 0, y = canal centre) is background through the vertebra's height
    canal = case.params["L3"]["shape"]["canal"]
    rot = np.asarray(case.params["pose"]["l3_rotation"])
    axis = np.array([[0.0, canal["y"], z] for z in np.linspace(-8, 8, 9)])
    world = axis @ rot.T + np.asarray(case.params["pose"]["l3_origin"])
    ijk = np.rint((world - case.affine[:3, 3]) @ np.linalg.inv(case.affine[:3, :3]).T).astype(int)
    assert not case.labels[tuple(ijk.T)].any()


def test_sides_and_anteroposterior_order_in_world(case):
    c = _centroids(case)
    for right, left in (("RTP", "LTP"), ("RL", "LL"), ("RAP", "LAP"), ("RP", "LP")):
        assert c[right][0] > c[left][0] + 10, (right, left)
    ys = {n: v[1] for n, v in c.items()}
    assert min(ys, key=ys.get) == "SP"
    assert max(ys, key=ys.get) == "VB"
    assert c["SP"][2] < c["VB"][2]  # the spinous process points a little inferiorly


def test_sizes_in_lumbar_range(case):
    vb = _local(case, case.subregions == ID["VB"])
    width, depth, height = vb.max(0) - vb.min(0) + 2.0  # + one voxel: extents of voxel centres
    assert 38 <= width <= 56 and 25 <= depth <= 40 and 19 <= height <= 32
    right, left = _local(case, case.subregions == ID["RTP"]), _local(case, case.subregions == ID["LTP"])
    span = right[:, 0].max() - left[:, 0].min()
    assert 65 <= span + 2.0 <= 95
    sp = _local(case, case.subregions == ID["SP"])
    assert 20 <= sp[:, 1].max() - sp[:, 1].min() <= 40
    assert 5 <= sp[:, 0].max() - sp[:, 0].min() + 2.0 <= 13  # about 8 mm thick


def test_neighbours_partial_and_l3_inside_with_margin(case):
    assert set(np.unique(case.labels)) == {0, 21, 22, 23}
    z = {lab: _world(case, case.labels == lab)[:, 2].mean() for lab in (21, 22, 23)}
    assert z[21] > z[22] > z[23]  # L2 above, L4 below
    border = np.ones(case.labels.shape, bool)
    border[1:-1, 1:-1, 1:-1] = False
    assert (case.labels[border] == 21).any() and (case.labels[border] == 23).any()
    l3 = _world(case, case.labels == 22)
    corners = _world(case, np.ones(case.labels.shape, bool))
    margin_lo, margin_hi = l3.min(0) - corners.min(0), corners.max(0) - l3.max(0)
    assert min(margin_lo.min(), margin_hi.min()) >= MARGIN_MM - 2.0  # up to one voxel of rounding
    extent = corners.max(0) - corners.min(0) + 2.0
    np.testing.assert_allclose(extent, FOV_MM, atol=2.0)


def test_intensities_cortex_cancellous_soft_tissue(case):
    img = case.image.astype(float)
    l3 = case.labels == 22
    shell = l3 & ~ndimage.binary_erosion(l3)
    inner = ndimage.binary_erosion(l3, iterations=3)
    dist = ndimage.distance_transform_edt(case.labels == 0) * 2.0
    soft = (dist > 6) & (dist < 14)
    cortex, cancellous, tissue = np.median(img[shell]), np.median(img[inner]), np.median(img[soft])
    assert cortex > cancellous + 100 > tissue + 150
    assert 120 <= cancellous <= 330 and -20 <= tissue <= 110
    assert np.median(img[:4, :4, :]) < -50  # fat in the corners of the field of view
    assert np.isfinite(img).all() and 15 <= np.std(img[:4, :4, :]) <= 50  # CT-like noise


@pytest.mark.parametrize(("orientation", "oblique", "spacing"), [("PIR", 0.0, 3.0), ("LPS", 0.0, 3.0),
                                                                  ("RAS", 10.0, 2.0)])
def test_orientation_keeps_world_positions(orientation, oblique, spacing):
    ras = make_phantom(3, spacing)
    other = make_phantom(3, spacing, orientation=orientation, oblique_deg=oblique)
    assert nib.aff2axcodes(other.affine) == tuple(orientation)
    if oblique:
        cosines = other.affine[:3, :3] / spacing
        angle = np.degrees(np.arccos(np.clip((np.trace(cosines) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(oblique, abs=1e-6)
    else:
        assert sorted(other.image.shape) == sorted(ras.image.shape)
        assert np.array_equal(np.sort(other.image.ravel()), np.sort(ras.image.ravel()))
    a, b = _centroids(ras), _centroids(other)
    for name in SUBREGIONS:
        assert np.linalg.norm(a[name] - b[name]) < spacing, name


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="orientation"):
        make_phantom(0, 3.0, orientation="RAX")
    with pytest.raises(ValueError, match="orientation"):
        make_phantom(0, 3.0, orientation="RRS")
    with pytest.raises(ValueError, match="spacing"):
        make_phantom(0, 0.0)
    with pytest.raises(ValueError, match="oblique_deg"):
        make_phantom(0, 3.0, oblique_deg=60)


def test_write_phantom_dataset_layout(tmp_path):
    out = tmp_path / "phantoms"
    names = write_phantom_dataset(out, 2, seed=4, spacing=3.0, orientation="PIR")
    assert names == ["phantom_000", "phantom_001"]
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["name"] == "gnnreg-phantoms"
    assert meta["labels"] == {"21": "L2", "22": "L3", "23": "L4"}
    assert meta["subregions"] == {str(i + 1): s for i, s in enumerate(SUBREGIONS)}
    assert meta["generator"]["seed"] == 4 and meta["generator"]["spacing"] == 3.0
    assert [p.name for p in tmp_path.iterdir()] == ["phantoms"]  # no temporary folder left
    for i, name in enumerate(names):
        expected = make_phantom(case_seed(4, i), 3.0, orientation="PIR")
        imgs = {sub: nib.load(out / sub / f"{name}.nii.gz") for sub in ("images", "labels", "subregions")}
        for sub, img in imgs.items():
            assert img.shape == expected.image.shape
            np.testing.assert_allclose(img.affine, expected.affine, atol=1e-5)
            assert int(img.header["qform_code"]) == 1 and int(img.header["sform_code"]) == 1
            assert nib.aff2axcodes(img.affine) == ("P", "I", "R"), sub
        assert imgs["images"].get_data_dtype() == np.int16
        assert imgs["labels"].get_data_dtype() == np.uint8
        assert np.array_equal(np.asanyarray(imgs["images"].dataobj), expected.image)
        assert np.array_equal(np.asanyarray(imgs["labels"].dataobj), expected.labels)
        assert np.array_equal(np.asanyarray(imgs["subregions"].dataobj), expected.subregions)
    records = read_folder_dataset(out)
    assert [r.case for r in records] == names and all(r.subregions is not None for r in records)


def test_write_phantom_dataset_refuses_non_empty_folder(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="busy"):
        write_phantom_dataset(out, 1, seed=0, spacing=3.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    with pytest.raises(ValueError, match="cases"):
        write_phantom_dataset(tmp_path / "new", 0, seed=0)
    assert not (tmp_path / "new").exists()
