"""Lumbar CT phantoms: determinism, anatomy, neighbours, intensities, orientation, dataset files."""

from __future__ import annotations

import csv
import json

import nibabel as nib
import numpy as np
import pytest
import trimesh
from scipy import ndimage
from skimage.measure import euler_number, marching_cubes

from data_modules.datasets.folder import read_folder_dataset
from data_modules.phantoms import (
    FOV_MM,
    LUMBAR_MORPHOMETRY,
    MARGIN_MM,
    SP_SCALE,
    SUBJECT_SCALE,
    TP_SCALE,
    case_seed,
    make_phantom,
    vertebra_sizes,
    write_phantom_dataset,
)
from data_modules.phantoms.case import _sample_scene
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
    rot = np.asarray(case.params["pose"]["central_rotation"])
    return (_world(case, mask) - np.asarray(case.params["pose"]["central_origin"])) @ rot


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
    canal = case.params["central"]["shape"]["canal"]
    rot = np.asarray(case.params["pose"]["central_rotation"])
    axis = np.array([[0.0, canal["y"], z] for z in np.linspace(-8, 8, 9)])
    world = axis @ rot.T + np.asarray(case.params["pose"]["central_origin"])
    ijk = np.rint((world - case.affine[:3, 3]) @ np.linalg.inv(case.affine[:3, :3]).T).astype(int)
    assert not case.labels[tuple(ijk.T)].any()


def test_sides_and_anteroposterior_order_in_world(case):
    c = _centroids(case)
    for right, left in (("RTP", "LTP"), ("RL", "LL"), ("RAP", "LAP"), ("RP", "LP")):
        assert c[right][0] > c[left][0] + 10, (right, left)
    ys = {n: v[1] for n, v in c.items()}
    assert min(ys, key=ys.get) == "SP"
    assert max(ys, key=ys.get) == "VB"
    sp = _local(case, case.subregions == ID["SP"])  # it points inferiorly as it goes back:
    tip, root = sp[sp[:, 1] < np.quantile(sp[:, 1], 0.2)], sp[sp[:, 1] > np.quantile(sp[:, 1], 0.8)]
    assert tip[:, 2].mean() < root[:, 2].mean()


def test_sizes_follow_the_morphometry(case):
    """The body, transverse-process span and spinous process measured on the voxels match the
    sampled morphometry (published level means times the subject's scale)."""
    m = case.params["central"]["shape"]["morphometry"]
    extra = {"tp_span": TP_SCALE, "sp_length": SP_SCALE}
    for key, mean in LUMBAR_MORPHOMETRY["L3"].items():
        low, high = extra.get(key, (1.0, 1.0))
        assert mean * SUBJECT_SCALE[0] * low * 0.85 <= m[key] <= mean * SUBJECT_SCALE[1] * high * 1.15, key
    vb = _local(case, case.subregions == ID["VB"])
    width, depth, height = vb.max(0) - vb.min(0) + 2.0  # + one voxel: extents of voxel centres
    assert width == pytest.approx(m["body_width"], abs=4.5)
    assert depth == pytest.approx(m["body_depth"], abs=4.5)
    assert height == pytest.approx(m["body_height"], abs=4.5)
    right, left = _local(case, case.subregions == ID["RTP"]), _local(case, case.subregions == ID["LTP"])
    assert right[:, 0].max() - left[:, 0].min() + 2.0 == pytest.approx(m["tp_span"], abs=6.0)
    sp = _local(case, case.subregions == ID["SP"])
    assert 4 <= sp[:, 0].max() - sp[:, 0].min() + 2.0 <= 13  # about 7 mm thick


def test_sizes_cover_the_real_lumbar_range():
    """Whole-vertebra extents over ten seeds span the range measured on the real CTs
    (TotalSegmentator L1-L5, TPTBox L3: 72-99 x 78-93 x 42-54 mm, spinous tip 47-61 mm behind the
    centroid, transverse tips up to 54 mm beside it), large vertebrae included, and are logged."""
    sizes = [make_phantom(seed, 3.0).params["sizes"] for seed in range(10)]
    get = {k: np.array([s[k] for s in sizes]) for k in sizes[0]}
    lr, ap, si = get["width_lr"], get["depth_ap"], get["height_si"]
    assert lr.min() <= 78 and lr.max() >= 95  # small to large (>= 95 mm transverse span)
    assert 70 <= lr.min() and lr.max() <= 106
    assert ap.min() <= 82 and ap.max() >= 90 and 74 <= ap.min() and ap.max() <= 100
    assert si.min() <= 45 and si.max() >= 52 and 39 <= si.min() and si.max() <= 60
    assert 44 <= get["sp_tip_posterior"].min() and get["sp_tip_posterior"].max() <= 64
    assert get["sp_tip_posterior"].max() >= 55
    assert 35 <= get["tp_tip_lateral"].min() and get["tp_tip_lateral"].max() <= 56
    # the measured width is the sampled transverse span (plus rotation and rounding)
    np.testing.assert_allclose(lr, get["morphometry_tp_span"], atol=9.0)


def test_vertebra_sizes_of_a_known_box():
    mask = np.zeros((20, 30, 10), bool)
    mask[2:12, 5:25, 3:8] = True  # 10 x 20 x 5 voxels
    affine = np.diag([2.0, 1.0, 3.0, 1.0])
    s = vertebra_sizes(mask, affine)
    assert (s["width_lr"], s["depth_ap"], s["height_si"]) == (20.0, 20.0, 15.0)
    assert s["sp_tip_posterior"] == pytest.approx(9.5) and s["tp_tip_lateral"] == pytest.approx(9.0)
    lps = vertebra_sizes(mask[::-1], np.diag([-2.0, 1.0, 3.0, 1.0]))  # same box, flipped axis
    assert lps["width_lr"] == 20.0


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
    assert cortex > cancellous + 75 and cancellous > tissue
    assert 20 <= cancellous <= 330 and -130 <= tissue <= 80
    assert np.isfinite(img).all() and img.min() >= -2048 and img.max() <= 3071


@pytest.fixture(scope="module")
def fine():
    return make_phantom(5, 1.0)


def test_thin_bright_cortex_over_textured_cancellous_bone(fine):
    """Real CT shows vertebral bodies as a ~1 mm bright shell over darker, textured cancellous
    bone: the brightest layer of the body is its outer millimetre, 3-4 mm deep the HU are back at
    the interior's, and the interior varies more than the fluid in the canal (texture + noise
    against noise alone)."""
    img = fine.image.astype(float)
    vb = fine.subregions == ID["VB"]
    depth = ndimage.distance_transform_edt(vb)  # mm at 1 mm spacing
    layers = [np.median(img[(depth > a) & (depth <= a + 1)]) for a in range(6)]
    interior = np.median(img[depth > 6])
    # a real CT's rim can be as faint (docs/notes/2026-12-22-surface-fit.md); the phantoms' cortex
    # reaches down to such a one (data_modules.phantoms.case.CORTICAL_HU)
    assert int(np.argmax(layers)) == 0 and layers[0] > interior + 100
    assert abs(layers[3] - interior) < 0.25 * (layers[0] - interior)  # the shell is thin
    canal = fine.params["central"]["shape"]["canal"]
    q = _local(fine, np.ones(fine.image.shape, bool)).reshape(*fine.image.shape, 3)
    height = fine.params["central"]["shape"]["body"]["height"]
    csf = ((q[..., 0] / canal["half_width"]) ** 2 + ((q[..., 1] - canal["y"]) / canal["half_depth"]) ** 2 < 0.35) \
        & (np.abs(q[..., 2]) < height / 3) & (fine.labels == 0)
    assert csf.sum() > 1000
    assert np.std(img[depth > 6]) > 1.3 * np.std(img[csf])


def test_scanner_appearance_varies_between_cases():
    cases = [make_phantom(seed, 3.0) for seed in range(6)]
    scanners = [c.params["scanner"] for c in cases]
    for sc in scanners:
        assert 0.5 <= sc["acquisition_mm"][0] <= 1.5 and 0.5 <= sc["acquisition_mm"][2] <= 3.0
        assert sc["slice_thickness_mm"] >= sc["acquisition_mm"][2]
        assert 0.9 <= sc["scale"] <= 1.1 and -30 <= sc["offset"] <= 30
    padded = [bool((c.image[:2, :2] <= -1024).all()) for c in cases]  # circular FOV: padded corners
    assert any(padded) and not all(padded)
    noise = []
    for c in cases:  # robust high-pass amplitude in soft tissue away from bone and padding
        img = c.image.astype(float)
        away = (ndimage.distance_transform_edt(c.labels == 0) * 3.0 > 12) & (img > -900)
        noise.append(np.median(np.abs(img - ndimage.uniform_filter(img, 3))[away]))
    assert max(noise) > 2 * min(noise)  # noise levels differ
    # disc spaces from narrow (endplates almost in contact) to healthy: the sampled scenes of 40 seeds
    gaps = [_sample_scene(np.random.default_rng(seed))["discs"][n]["height"] - 2.0 for seed in range(40)
            for n in ("above", "below")]
    assert 2.5 <= min(gaps) < 4.0 and 10.0 < max(gaps) <= 12.0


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


@pytest.mark.parametrize("workers", [1, 2])  # in this process, and in two spawned worker processes
def test_write_phantom_dataset_layout(tmp_path, workers):
    out = tmp_path / "phantoms"
    names = write_phantom_dataset(out, 2, seed=4, spacing=3.0, orientation="PIR", workers=workers)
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
    with open(out / "sizes.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["case"] for r in rows] == names
    for row, name in zip(rows, names, strict=True):
        expected = make_phantom(case_seed(4, names.index(name)), 3.0, orientation="PIR").params["sizes"]
        assert {k: float(v) for k, v in row.items() if k != "case"} == expected
        assert 60 <= expected["width_lr"] <= 110
    assert set(json.loads((out / "params.json").read_text())) == set(names)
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
    with pytest.raises(ValueError, match="spacing"):  # raised in a worker, nothing half-written left
        write_phantom_dataset(tmp_path / "bad", 2, seed=0, spacing=0.0, workers=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]


@pytest.mark.parametrize("level, labels", [("L1", (19, 20, 21)), ("L3", (21, 22, 23)), ("L5", (23, 24, 26))])
def test_central_level_sets_labels_shape_and_keeps_the_draws(level, labels):
    case = make_phantom(3, 3.0, level=level)
    assert case.params["levels"]["central"] == level
    assert tuple(int(v) for v in np.unique(case.labels) if v) == labels
    central = case.labels == labels[1]
    assert np.array_equal(case.subregions > 0, central)  # the sub-regions partition the central vertebra only
    scale = case.params["subject_scale"]
    m = case.params["central"]["shape"]["morphometry"]
    for key in ("body_width", "pedicle_width", "canal_width"):  # the level's morphometry, jittered by <= 15 %
        assert abs(m[key] / (LUMBAR_MORPHOMETRY[level][key] * scale) - 1) <= 0.15
    # the level changes the morphometry the draws scale, not the draws: subject, pose, scanner alike
    l3 = make_phantom(3, 3.0)
    assert case.params["subject_scale"] == l3.params["subject_scale"]
    assert case.params["pose"]["rotation_deg"] == l3.params["pose"]["rotation_deg"]
    assert case.params["scanner"] == l3.params["scanner"]


def test_dataset_levels_take_turns_and_name_every_label(tmp_path):
    out = tmp_path / "mixed"
    names = write_phantom_dataset(out, 3, seed=2, spacing=4.0, levels=["L1", "L5"], workers=1)
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["generator"]["case_levels"] == dict(zip(names, ["L1", "L5", "L1"], strict=True))
    assert meta["labels"] == {"19": "T12", "20": "L1", "21": "L2", "23": "L4", "24": "L5", "26": "S1"}
    records = read_folder_dataset(out)
    for record, level in zip(records, ["L1", "L5", "L1"], strict=True):
        labels = np.asanyarray(nib.load(record.labels).dataobj)
        assert record.label_names[int(labels[np.asanyarray(nib.load(record.subregions).dataobj) > 0][0])] == level
    with pytest.raises(ValueError, match="L6"):
        write_phantom_dataset(tmp_path / "bad", 1, seed=0, levels=["L6"])
    with pytest.raises(ValueError, match="at least one"):
        write_phantom_dataset(tmp_path / "bad", 1, seed=0, levels=[])
    assert not (tmp_path / "bad").exists()


def test_phantom_command_levels(tmp_path, capsys):
    from gnnreg.cli import main

    out = str(tmp_path / "ds")
    assert main(["phantom", "--out", out, "--cases", "2", "--spacing", "4", "--levels", "L2", "L4"]) == 0
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert meta["generator"]["case_levels"] == {"phantom_000": "L2", "phantom_001": "L4"}
    with pytest.raises(SystemExit):
        main(["phantom", "--out", str(tmp_path / "bad"), "--levels", "S1"])
    assert "invalid choice: 'S1'" in capsys.readouterr().err and not (tmp_path / "bad").exists()
