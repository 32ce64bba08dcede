"""Preprocessing: resampling keeps world positions, meshes are closed and outward, target points
are the category centroids, crops and augmentation keep the mesh/world relation, splits keep
subjects apart, the cache never goes stale, and bad input fails clearly."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from data_modules.cache import SampleCache, case_key
from data_modules.dataset import crop_item
from data_modules.datasets.folder import read_folder_dataset
from data_modules.errors import DataError
from data_modules.io import Volume, save_nifti
from data_modules.preprocess import PreprocessConfig, crop_grid, prepare_case, resample_to_grid
from data_modules.splits import split_subjects
from gnnreg.mesh import frames
from tests.conftest import box_case, real_data

CFG = PreprocessConfig(spacing=2.0, crop_size=(24, 24, 20), margin=2, mesh_smoothing=5)


def _pir_affine(spacing=1.5, origin=(-78.0, -135.0, -34.2)):
    # array axes (P, I, R) like the TPTBox sample: i -> -y, j -> -z, k -> +x
    a = np.zeros((4, 4))
    a[0, 2] = spacing
    a[1, 0] = -spacing
    a[2, 1] = -spacing
    a[:3, 3] = origin
    a[3, 3] = 1
    return a


@pytest.mark.parametrize("affine", [np.diag([1.0, 1.0, 1.0, 1.0]), _pir_affine(),
                                    np.array([[0.9, 0.3, 0, 5], [-0.3, 0.9, 0, -7], [0, 0, 1.2, 3], [0, 0, 0, 1]])])
def test_resampling_keeps_world_positions(affine):
    rng = np.random.default_rng(0)
    src = np.zeros((60, 60, 60), np.float32)
    ijk = np.array([31, 27, 24])
    src[tuple(ijk)] = 1000.0
    world = frames.apply_affine(affine, ijk)
    center = world + rng.uniform(-3, 3, 3)  # the crop is centred near, not on, the point
    grid = crop_grid(center, (32, 32, 32), 0.5)
    out = resample_to_grid(Volume(src, affine), grid, (32, 32, 32), order=1)
    # the resampled peak's world position (intensity-weighted centre) is the point's, within half a voxel
    w = out / out.sum()
    peak_vox = np.array([np.sum(w * g) for g in np.indices(out.shape)])
    assert np.linalg.norm(frames.apply_affine(grid, peak_vox) - world) < 0.25


def test_box_mesh_targets_and_world_frame(tmp_path):
    affine = _pir_affine(spacing=2.0, origin=(10.0, 20.0, 30.0))
    root = box_case(tmp_path, affine)
    (rec,) = read_folder_dataset(root)
    (s,) = prepare_case(rec, CFG)
    mesh = trimesh.Trimesh(s.verts, s.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # outward: normals point away from the centroid on average
    assert np.mean(np.sum(s.normals * (s.verts - s.verts.mean(0)), axis=1)) > 0
    # the box spans voxels [12,28)x[10,30)x[8,22) of the source: its world bounding box
    corners = frames.apply_affine(affine, np.array([[11.5, 9.5, 7.5], [27.5, 29.5, 21.5]]))
    lo, hi = corners.min(0), corners.max(0)
    assert np.all(np.abs(s.verts.min(0) - lo) < 2.0) and np.all(np.abs(s.verts.max(0) - hi) < 2.0)
    # target points: centroids of each category's vertices, recomputed independently
    for name, sid in (("SP", 1), ("VB", 10)):
        assert np.allclose(s.targets[name], s.verts[s.subregion == sid].mean(0))
    # SP is the half with small source i; i maps to -y (posterior) in this PIR affine
    assert s.targets["SP"][1] > s.targets["VB"][1]


def test_crop_item_model_frame_round_trip(phantom_root):
    (rec, *_) = read_folder_dataset(phantom_root)
    (s,) = prepare_case(rec, PreprocessConfig(spacing=2.0, crop_size=(48, 48, 32), margin=2))
    crop = (48, 48, 32)
    rotate_scale = 1.1 * trimesh.transformations.rotation_matrix(0.2, [1, 1, 0])[:3, :3]
    for offset, augment in ((None, None), (np.array([2, -1, 1]), None), (np.array([1, 0, -2]), rotate_scale)):
        item = crop_item(s, crop, 2.0, offset=offset, augment=augment)
        assert item["image"].shape == (1, *crop)
        m2w = item["model_to_world"].numpy()
        back = frames.apply_affine(m2w, item["verts"].numpy())
        assert np.allclose(back, s.verts, atol=1e-3)
        # the mesh sits on the mask's boundary in the crop: nearly all vertices lie between an
        # inside and an outside voxel
        vox = frames.apply_affine(np.linalg.inv(frames.model_frame(crop, 2.0)), item["verts"].numpy())
        mask = item["mask"][0].numpy() > 0.5
        idx = np.clip(np.rint(vox).astype(int), 0, np.array(crop) - 1)
        near = [mask[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2, max(k - 1, 0):k + 2] for i, j, k in idx[::25]]
        assert np.mean([n.any() and not n.all() for n in near]) > 0.9


def test_split_has_no_subject_leakage():
    subjects = [f"s{i}" for i in range(35)]
    sp = split_subjects(subjects + subjects[:10], {"train": 24, "test": 11}, seed=4)
    assert len(sp["train"]) == 24 and len(sp["test"]) == 11
    assert not set(sp["train"]) & set(sp["test"])
    assert split_subjects(subjects, {"train": 24, "test": 11}, seed=4) == sp
    assert split_subjects(subjects, {"train": 24, "test": 11}, seed=5) != sp


def test_cache_key_tracks_config_and_source(tmp_path):
    root = box_case(tmp_path / "ds")
    (rec,) = read_folder_dataset(root)
    k1 = case_key(rec, CFG, None)
    assert case_key(rec, PreprocessConfig(spacing=1.5, crop_size=(24, 24, 20)), None) != k1
    cache = SampleCache(tmp_path / "cache")
    cache.put(rec, k1, prepare_case(rec, CFG))
    assert cache.get(rec, k1) is not None
    # rewrite the image with other content: a new key, so the stale entry is not found
    img = np.zeros((40, 40, 30), np.int16)
    save_nifti(img, np.diag([2.0, 2.0, 2.0, 1.0]), rec.image)
    k2 = case_key(rec, CFG, None)
    assert k2 != k1 and cache.get(rec, k2) is None
    assert not list((tmp_path / "cache").rglob("*.tmp*"))


# ---------------------------------------------------------------------------------- bad input
def _expect(rec, match, vertebrae=None):
    with pytest.raises(DataError, match=match) as err:
        prepare_case(rec, CFG, vertebrae, strict=True)
    return str(err.value)


def test_bad_inputs_name_file_and_problem(tmp_path):
    root = box_case(tmp_path)
    (rec,) = read_folder_dataset(root)
    lab = str(rec.labels)
    assert lab in _expect(rec, "absent", ["L1"])
    assert lab in _expect(rec, "unknown vertebra name", ["X9"])
    # corrupted file
    rec.image.write_bytes(b"\x1f\x8b garbage")
    assert str(rec.image) in _expect(rec, "cannot read")


def test_bad_shapes_nan_empty_cutoff_unknown_ids(tmp_path):
    aff = np.diag([2.0, 2.0, 2.0, 1.0])
    root = box_case(tmp_path)
    (rec,) = read_folder_dataset(root)
    good_labels = rec.labels.read_bytes()
    save_nifti(np.zeros((40, 40, 31), np.uint8), aff, rec.labels)
    _expect(rec, "shape")
    save_nifti(np.zeros((40, 40, 30), np.uint8), np.diag([2.0, 2.0, 2.5, 1.0]), rec.labels)
    _expect(rec, "affine")
    save_nifti(np.zeros((40, 40, 30), np.uint8), aff, rec.labels)
    _expect(rec, "empty mask")
    cut = np.zeros((40, 40, 30), np.uint8)
    cut[0:10, 10:20, 10:20] = 22
    save_nifti(cut, aff, rec.labels)
    _expect(rec, "cut off", ["L3"])
    rec.labels.write_bytes(good_labels)
    sub = np.zeros((40, 40, 30), np.uint8)
    sub[12:28, 10:30, 8:22] = 42
    save_nifti(sub, aff, rec.subregions)
    _expect(rec, "unknown ids")
    img = np.zeros((40, 40, 30), np.float32)
    img[3, 3, 3] = np.nan
    save_nifti(img, aff, rec.image)
    _expect(rec, "NaN")
    save_nifti(np.zeros((40, 40), np.float32), np.eye(4), rec.image)
    _expect(rec, "3-D")


def test_missing_case_file(tmp_path):
    root = box_case(tmp_path)
    (root / "labels" / "box.nii.gz").unlink()
    with pytest.raises(DataError, match="missing case file"):
        read_folder_dataset(root)


# ---------------------------------------------------------------------------------- real data
def test_real_tptbox_pir_l3_mesh():
    from data_modules.records import CaseRecord

    d = real_data("tptbox")
    rec = CaseRecord("tptbox", "tptbox", d / "sub-ct_label-22_ct.nii.gz", d / "sub-ct_seg-vert_label-22_msk.nii.gz")
    samples = prepare_case(rec, PreprocessConfig(spacing=1.0, crop_size=(96, 96, 64), margin=0))
    assert [s.vertebra for s in samples] == ["L3"]  # L2 and L4 are cut off by the crop border
    mesh = trimesh.Trimesh(samples[0].verts, samples[0].faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    assert 20_000 < mesh.volume < 80_000  # mm^3: a lumbar vertebra (17698 voxels of 3.375 mm^3)


def test_real_totalsegmentator_ras_l1_to_l5():
    from data_modules.records import CaseRecord

    d = real_data("totalsegmentator")
    names = {31: "L1", 30: "L2", 29: "L3", 28: "L4", 27: "L5"}
    rec = CaseRecord("ts", "ts", d / "example_ct.nii.gz", d / "spine_report" / "example_ct_report" / "totalseg.nii.gz",
                     label_names=names)
    samples = prepare_case(rec, PreprocessConfig(spacing=3.0, crop_size=(32, 32, 24), margin=0),
                           ["L1", "L2", "L3", "L4", "L5"])
    zs = [s.verts[:, 2].mean() for s in samples]
    assert [s.vertebra for s in samples] == ["L1", "L2", "L3", "L4", "L5"]
    assert all(a > b for a, b in zip(zs, zs[1:], strict=False))  # L1 is superior to L5 (RAS: +z up)
