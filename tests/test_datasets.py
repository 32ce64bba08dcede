"""Dataset readers on small files written in each dataset's exact format and layout."""

from __future__ import annotations

import json
import logging
import os

import nibabel as nib
import nibabel.orientations as nio
import numpy as np
import pytest
import SimpleITK as sitk

from data_modules.datasets.lumseg import read_lumseg, verify_lumbar_labels
from data_modules.datasets.registry import DATASET_READERS, read_dataset
from data_modules.datasets.spiseg import SPISEG_LABELS, read_spiseg
from data_modules.datasets.totalseg import TOTALSEG_V1_SPINE, TOTALSEG_V2_SPINE, merge_totalseg_classes, read_totalseg
from data_modules.datasets.verse import label_centroids, read_verse, read_verse_centroids
from data_modules.datasets.xvertseg import XVERTSEG_LABELS, read_xvertseg
from data_modules.errors import DataError
from data_modules.hu import HUOffsetWarning, detect_hu_offset
from data_modules.io import load_volume
from data_modules.records import PAPER_SUBREGIONS
from data_modules.tptbox_subregions import TPTBOX_TO_PAPER, tptbox_to_paper

SHAPE = (20, 18, 24)


def _rotation(ax: float, az: float) -> np.ndarray:
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ rx


#: a proper rotation (det +1), not identity: MetaImage direction cosines (columns = axes)
ROT = _rotation(0.3, 0.7)
LUMBAR = ("L1", "L2", "L3", "L4", "L5")


def sitk_image(shape=SHAPE, dtype=np.int16, fill=0):
    """A SimpleITK image with non-identity direction, anisotropic spacing and an LPS origin."""
    img = sitk.GetImageFromArray(np.full(shape[::-1], fill, dtype=dtype))
    img.SetSpacing((1.5, 1.0, 2.0))
    img.SetOrigin((12.0, -30.0, 7.5))
    img.SetDirection(ROT.ravel().tolist())
    return img


def write_itk(img, array_ijk, path):
    out = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array_ijk, (2, 1, 0))))
    out.CopyInformation(img)
    sitk.WriteImage(out, str(path))


def blob(array, ijk, value):
    i, j, k = ijk
    array[i - 1:i + 2, j - 1:j + 2, k - 1:k + 2] = value


def lps_to_ras(p):
    return np.array([-p[0], -p[1], p[2]])


def centroid_world(volume, value):
    idx = np.argwhere(volume.array == value).mean(axis=0)
    return volume.affine[:3, :3] @ idx + volume.affine[:3, 3]


def stacked_labels(img, values, start=(10, 4, 3), step_mm=7.0):
    """Label cubes placed one above the other along the physical superior axis (LPS +z), first
    value on top; returns the array (i, j, k) and each blob's LPS physical centre (via SimpleITK)."""
    array = np.zeros(SHAPE, dtype=np.int16)
    top = np.array(img.TransformIndexToPhysicalPoint(start))
    centres = {}
    for n, value in enumerate(values):
        p = top + [0.0, 0.0, -step_mm * n] + [0, 0, step_mm * (len(values) - 1)]
        ijk = img.TransformPhysicalPointToIndex(tuple(p))
        assert all(1 <= c <= n - 2 for c, n in zip(ijk, SHAPE, strict=True))
        blob(array, ijk, value)
        centres[value] = np.array(img.TransformIndexToPhysicalPoint(ijk))
    assert all(np.count_nonzero(array == v) == 27 for v in values)  # no overlaps
    return array, centres


def ct_hu_plus_1000(rng):
    """Intensities as xVertSeg stores them: air 0, soft tissue ~1040, bone ~1400."""
    ct = np.zeros(SHAPE, dtype=np.int16)
    ct[3:17, 3:15, 3:21] = 1040
    ct[8:12, 7:11, 2:22] = 1400
    return (ct + rng.normal(0, 15, SHAPE)).astype(np.int16)


# --------------------------------------------------------------------------- xVertSeg
@pytest.fixture
def xvertseg_root(tmp_path):
    rng = np.random.default_rng(0)
    base = tmp_path / "xVertSeg.v1"
    for d in ("Data1/images", "Data1/masks", "Data2/images"):
        (base / d).mkdir(parents=True)
    img = sitk_image()
    centres = {}
    for n in ("001", "002"):
        write_itk(img, ct_hu_plus_1000(rng), base / f"Data1/images/image{n}.mhd")
        mask, centres[n] = stacked_labels(img, list(XVERTSEG_LABELS))
        write_itk(img, mask.astype(np.uint8), base / f"Data1/masks/mask{n}.mhd")
    write_itk(img, ct_hu_plus_1000(rng), base / "Data2/images/image016.mhd")
    return tmp_path, centres


def test_xvertseg_cases_labels_and_world_positions(xvertseg_root, caplog):
    root, centres = xvertseg_root
    with caplog.at_level(logging.INFO, logger="data_modules.datasets.xvertseg"):
        records = read_xvertseg(root)
    assert "skipped 1 images" in caplog.text
    assert [r.case for r in records] == ["image001", "image002"]
    assert read_xvertseg(root / "xVertSeg.v1")[1].labels == records[1].labels
    r = records[1]
    assert r.labels.name == "mask002.mhd" and r.image.name == "image002.mhd"
    assert r.label_names == {200: "L1", 210: "L2", 220: "L3", 230: "L4", 240: "L5"}
    assert r.hu_offset is None and r.dataset == "xvertseg"
    mask = load_volume(r.labels, labels=True)
    for value, p_lps in centres["002"].items():
        np.testing.assert_allclose(centroid_world(mask, value), lps_to_ras(p_lps), atol=1e-6)
    assert verify_lumbar_labels(r) == {name: 27 for name in LUMBAR}
    assert detect_hu_offset(load_volume(r.image).array) == -1000.0


def test_xvertseg_errors_name_the_file(xvertseg_root):
    root, _ = xvertseg_root
    d1 = root / "xVertSeg.v1" / "Data1"
    raw = d1 / "images" / "image001.raw"
    raw.write_bytes(raw.read_bytes()[:100])
    with pytest.raises(DataError, match=r"image001\.raw: raw data is short"):
        read_xvertseg(root)
    (d1 / "images" / "image001.mhd").unlink()
    raw.unlink()
    with pytest.raises(DataError, match=r"mask001\.mhd: label map without its image"):
        read_xvertseg(root)
    (d1 / "masks" / "mask001.mhd").unlink()
    (d1 / "masks" / "mask002.raw").unlink()
    with pytest.raises(DataError, match=r"mask002\.raw: raw data file named by mask002\.mhd is missing"):
        read_xvertseg(root)
    (d1 / "masks" / "mask002.mhd").unlink()
    with pytest.raises(DataError, match=r"masks/mask002\.mhd: label map for image image002\.mhd not found"):
        read_xvertseg(root)
    with pytest.raises(DataError, match="not an xVertSeg folder"):
        read_xvertseg(d1)


# --------------------------------------------------------------------------- SpiSeg
@pytest.fixture
def spiseg_root(tmp_path):
    img = sitk_image()
    lumbar = [v for v, n in SPISEG_LABELS.items() if n in LUMBAR]
    centres = {}
    for sub, case, suffix in (("train", "case1", ".mha"), ("train", "case2", ".mha"), ("test", "case11", ".mhd")):
        (tmp_path / sub).mkdir(exist_ok=True)
        write_itk(img, np.full(SHAPE, -1000, np.int16), tmp_path / sub / f"{case}{suffix}")
        labels, centres[case] = stacked_labels(img, [12, *lumbar])  # T12 then L1..L5
        write_itk(img, labels, tmp_path / sub / f"{case}_label{suffix}")
    return tmp_path, centres


def test_spiseg_pairs_label_convention_and_positions(spiseg_root):
    root, centres = spiseg_root
    records = read_spiseg(root, verify=True)
    assert [r.case for r in records] == ["case1", "case11", "case2"]
    r = records[1]
    assert r.image == root / "test" / "case11.mhd" and r.labels == root / "test" / "case11_label.mhd"
    assert [r.label_of(n) for n in LUMBAR] == [13, 14, 15, 16, 17] and r.hu_offset is None
    labels = load_volume(r.labels, labels=True)
    for value, p_lps in centres["case11"].items():
        np.testing.assert_allclose(centroid_world(labels, value), lps_to_ras(p_lps), atol=1e-6)


def test_spiseg_label_overrides_and_convention_checks(spiseg_root):
    root, _ = spiseg_root
    reversed_names = {13 + i: f"L{5 - i}" for i in range(5)}
    records = read_spiseg(root, case_label_names={"case2": reversed_names})
    assert records[0].label_names == SPISEG_LABELS and records[2].label_names == reversed_names
    with pytest.raises(DataError, match=r"case2_label\.mha: .*not ordered top to bottom"):
        read_spiseg(root, case_label_names={"case2": reversed_names}, verify=True)
    with pytest.raises(DataError, match=r"no L1/L2/L3/L4/L5 labels found.*values \[12, 13"):
        read_spiseg(root, label_names={"1": "L1", "2": "L2"}, verify=True)
    with pytest.raises(ValueError, match="not in the dataset"):
        read_spiseg(root, case_label_names={"case99": reversed_names})
    (root / "train" / "case2.mha").unlink()
    with pytest.raises(DataError, match=r"case2_label\.mha: label map without its image"):
        read_spiseg(root)


# --------------------------------------------------------------------------- LumSeg
def write_nifti(array, affine, path):
    path.parent.mkdir(parents=True, exist_ok=True)
    nib.save(nib.Nifti1Image(array, affine), str(path))


def test_lumseg_layout_config(tmp_path):
    affine = np.array([[0, 0, -0.8, 40], [-0.8, 0, 0, 10], [0, 1.2, 0, -50], [0, 0, 0, 1.0]])
    for case in ("pat01", "pat02"):
        write_nifti(np.zeros(SHAPE, np.int16), affine, tmp_path / "images" / f"{case}.nii.gz")
        labels = np.zeros(SHAPE, np.uint8)
        blob(labels, (5, 4, 6), 3)
        write_nifti(labels, affine, tmp_path / "labels" / f"{case}.nii.gz")
    records = read_lumseg(tmp_path, image_glob="images/*.nii.gz", label_pattern="../labels/{case}")
    assert [(r.case, r.labels.parent.name) for r in records] == [("pat01", "labels"), ("pat02", "labels")]
    assert records[0].label_of("L3") == 3
    vol = load_volume(records[0].labels, labels=True)
    np.testing.assert_allclose(centroid_world(vol, 3), affine[:3, :3] @ [5, 4, 6] + affine[:3, 3])
    # the default "{case}_label" layout beside the images, in MetaImage
    img = sitk_image()
    (tmp_path / "flat").mkdir()
    write_itk(img, np.zeros(SHAPE, np.int16), tmp_path / "flat" / "v1.mhd")
    write_itk(img, np.ones(SHAPE, np.uint8), tmp_path / "flat" / "v1_label.mhd")
    assert [r.labels.name for r in read_lumseg(tmp_path / "flat")] == ["v1_label.mhd"]
    write_nifti(np.zeros(SHAPE, np.uint8), affine, tmp_path / "labels" / "pat03.nii.gz")
    with pytest.raises(DataError, match=r"labels/pat03\.nii\.gz: label map without its image"):
        read_lumseg(tmp_path, image_glob="images/*.nii.gz", label_pattern="../labels/{case}")
    write_itk(img, np.ones(SHAPE, np.uint8), tmp_path / "flat" / "v1_label.mha")
    with pytest.raises(DataError, match="ambiguous label map for v1.mhd"):
        read_lumseg(tmp_path / "flat")


# --------------------------------------------------------------------------- VerSe
PIR = np.array([[0, 0, 1.0, -78], [-1.0, 0, 0, -135], [0, -2.0, 0, -34], [0, 0, 0, 1]])


def verse_mask():
    mask = np.zeros(SHAPE, np.uint8)
    for n, value in enumerate((20, 21, 22, 23, 24)):
        mask[6:12, 1 + 3 * n:3 + 3 * n, 8:14] = value
        mask[12:16, 1 + 3 * n, 10:12] = value  # posterior element: makes centroids asymmetric
    return mask


def test_verse_bids_and_flat_layouts(tmp_path):
    for folder, prefix in ((tmp_path / "bids", "sub-verse500_dir-ax"), (tmp_path / "flat", "sub-verse004")):
        sub = prefix.split("_")[0]
        raw = folder / "rawdata" / sub if folder.name == "bids" else folder
        der = folder / "derivatives" / sub if folder.name == "bids" else folder
        write_nifti(np.zeros(SHAPE, np.int16), PIR, raw / f"{prefix}_ct.nii.gz")
        write_nifti(verse_mask(), PIR, der / f"{prefix}_seg-vert_msk.nii.gz")
        records = read_verse(folder)
        assert [(r.case, r.subject) for r in records] == [(prefix, sub)]
        assert records[0].label_of("L1") == 20 and records[0].label_names[28] == "T13"
        assert records[0].hu_offset == 0.0
        assert verify_lumbar_labels(records[0]) == {n: 6 * 2 * 6 + 4 * 2 for n in LUMBAR}
    (tmp_path / "flat" / "sub-verse004_ct.nii.gz").unlink()
    with pytest.raises(DataError, match=r"sub-verse004_seg-vert_msk\.nii\.gz: mask without its image"):
        read_verse(tmp_path / "flat")


@pytest.mark.parametrize("direction", [("P", "I", "R"), ("L", "A", "S"), ("S", "L", "P")])
def test_verse_centroids_in_any_direction(tmp_path, direction):
    mask = verse_mask()
    img = nib.Nifti1Image(mask, PIR)
    # the JSON's X, Y, Z index the mask reoriented to `direction` (nibabel does the reorientation)
    ornt = nio.ornt_transform(nio.io_orientation(PIR), nio.axcodes2ornt(direction))
    turned = img.as_reoriented(ornt)
    assert nio.aff2axcodes(turned.affine) == direction
    data = np.asarray(turned.dataobj)
    entries = [{"direction": list(direction)}]
    for value in (20, 21, 22, 23, 24):
        x, y, z = np.argwhere(data == value).mean(axis=0)
        entries.append({"label": value, "X": x, "Y": y, "Z": z})
    entries.append({"label": 25, "X": float("nan"), "Y": 1.0, "Z": 1.0})
    path = tmp_path / "sub-verse500_seg-subreg_ctd.json"
    path.write_text(json.dumps(entries))
    centroids = read_verse_centroids(path, PIR, mask.shape)
    expected = label_centroids(mask, PIR)
    assert sorted(centroids) == sorted(LUMBAR)
    for name in LUMBAR:
        np.testing.assert_allclose(centroids[name], expected[name], atol=1e-9)
    # the independent per-label centroid: argwhere -> affine, by hand
    idx = np.argwhere(mask == 22).mean(axis=0)
    np.testing.assert_allclose(expected["L3"], PIR[:3, :3] @ idx + PIR[:3, 3])
    if direction != ("P", "I", "R"):
        with pytest.raises(DataError, match="pass mask_shape"):
            read_verse_centroids(path, PIR)


def test_verse_centroid_json_errors(tmp_path):
    path = tmp_path / "bad_ctd.json"
    path.write_text(json.dumps([{"label": 20, "X": 1, "Y": 2, "Z": 3}]))
    with pytest.raises(DataError, match=r"bad_ctd\.json: expected a list starting with"):
        read_verse_centroids(path, PIR)
    path.write_text(json.dumps([{"direction": ["P", "I", "R"]}, {"label": 20, "X": 1}]))
    with pytest.raises(DataError, match="bad centroid entry"):
        read_verse_centroids(path, PIR)


# --------------------------------------------------------------------------- TotalSegmentator
RAS = np.array([[1.5, 0, 0, -20], [0, 1.5, 0, 5], [0, 0, 3.0, 90], [0, 0, 0, 1]])


def test_totalseg_multilabel_v2_and_v1(tmp_path):
    seg = np.zeros(SHAPE, np.uint8)
    seg[:3] = 5  # liver: organs stay unnamed
    for n, value in enumerate((31, 30, 29, 28, 27)):  # L1..L5, top to bottom
        blob(seg, (10, 9, 21 - 4 * n), value)
    write_nifti(np.zeros(SHAPE, np.int16), RAS, tmp_path / "s01" / "ct.nii.gz")
    write_nifti(seg, RAS, tmp_path / "s01" / "seg_total.nii.gz")
    (r,) = read_totalseg(tmp_path, label_pattern="seg_total.nii.gz", verify=True)
    assert r.case == "s01" and [r.label_of(n) for n in LUMBAR] == [31, 30, 29, 28, 27]
    assert 5 not in r.label_names and r.label_names[32] == "T12" and r.label_names[26] == "S1"
    np.testing.assert_allclose(centroid_world(load_volume(r.labels, labels=True), 29),
                               RAS[:3, :3] @ [10, 9, 13] + RAS[:3, 3])
    assert read_totalseg(tmp_path, label_pattern="seg_total", version="v1")[0].label_names == TOTALSEG_V1_SPINE
    assert TOTALSEG_V1_SPINE[22] == "L1" and TOTALSEG_V1_SPINE[18] == "L5"
    with pytest.raises(ValueError, match="unknown TotalSegmentator class map version"):
        read_totalseg(tmp_path, label_pattern="seg_total", version="v3")


def test_totalseg_per_class_files_are_merged(tmp_path):
    classes = tmp_path / "s0007" / "segmentations"
    write_nifti(np.zeros(SHAPE, np.int16), RAS, tmp_path / "s0007" / "ct.nii.gz")
    expected = np.zeros(SHAPE, np.uint8)
    for n, name in enumerate(("L1", "L2", "L3", "L4", "L5", "S1")):
        m = np.zeros(SHAPE, np.uint8)
        m[5:15, 4:14, 20 - 3 * n:22 - 3 * n] = 1
        write_nifti(m, RAS, classes / f"vertebrae_{name}.nii.gz")
        expected[m > 0] = {v: k for k, v in TOTALSEG_V2_SPINE.items()}[name]
    sacrum = np.zeros(SHAPE, np.uint8)
    sacrum[5:15, 4:14, 0:2] = 1
    expected[sacrum > 0] = 25
    write_nifti(sacrum, RAS, classes / "sacrum.nii.gz")
    write_nifti(np.ones(SHAPE, np.uint8), RAS, classes / "liver.nii.gz")  # not a spine class
    with pytest.raises(ValueError, match="pass merge_dir"):
        read_totalseg(tmp_path)
    (r,) = read_totalseg(tmp_path, merge_dir=tmp_path / "merged", verify=True)
    assert r.case == "s0007" and r.labels == tmp_path / "merged" / "s0007.nii.gz"
    merged = load_volume(r.labels, labels=True)
    np.testing.assert_array_equal(merged.array, expected)
    np.testing.assert_allclose(merged.affine, RAS)
    assert r.label_of("L1") == 31 and r.label_of("sacrum") == 25
    stamp = os.stat(r.labels).st_mtime_ns
    read_totalseg(tmp_path, merge_dir=tmp_path / "merged")
    assert os.stat(r.labels).st_mtime_ns == stamp  # up to date: not rewritten
    assert not list((tmp_path / "merged").glob(".*tmp*"))
    # two classes claiming the same voxel, and a class on another grid
    clash = np.zeros(SHAPE, np.uint8)
    clash[5, 4, 20] = 1
    write_nifti(clash, RAS, classes / "vertebrae_T12.nii.gz")
    with pytest.raises(DataError, match=r"vertebrae_T12\.nii\.gz: 1 voxels are also labelled in vertebrae_L1"):
        merge_totalseg_classes(classes, tmp_path / "out.nii.gz")
    write_nifti(np.zeros((4, 4, 4), np.uint8), RAS, classes / "vertebrae_T12.nii.gz")
    with pytest.raises(DataError, match=r"vertebrae_T12\.nii\.gz: grid differs"):
        merge_totalseg_classes(classes, tmp_path / "out.nii.gz")
    assert not (tmp_path / "out.nii.gz").exists()


# --------------------------------------------------------------------------- registry
def test_registry_dispatches_and_checks_options(tmp_path, spiseg_root):
    root, _ = spiseg_root
    assert set(DATASET_READERS) == {"folder", "xvertseg", "spiseg", "lumseg", "verse", "totalseg"}
    assert [r.case for r in read_dataset("spiseg", root)] == ["case1", "case11", "case2"]
    with pytest.raises(ValueError, match="unknown dataset kind 'versee'"):
        read_dataset("versee", root)
    with pytest.raises(ValueError, match=r"does not take option\(s\) \['labelnames'\].*label_names"):
        read_dataset("spiseg", root, labelnames={})


# --------------------------------------------------------------------------- HU offset
def test_detect_hu_offset_rule():
    rng = np.random.default_rng(1)
    body = np.concatenate([rng.normal(-1000, 10, 4000), rng.normal(40, 20, 5000),
                           rng.normal(-100, 20, 2000), rng.normal(400, 100, 600)])
    assert detect_hu_offset(body) == 0.0
    assert detect_hu_offset(body + 1000) == -1000.0
    tight = np.concatenate([rng.normal(40, 20, 8000), rng.normal(300, 80, 1500)])  # no air, HU
    assert detect_hu_offset(tight) == 0.0
    assert detect_hu_offset(tight + 1000) == -1000.0
    padded = np.concatenate([tight + 1000, np.full(20000, -2024.0)])  # shifted padding left out
    assert detect_hu_offset(padded) == -1000.0
    ambiguous = np.concatenate([rng.normal(40, 10, 9000), rng.normal(1000, 30, 1200)])
    with pytest.warns(HUOffsetWarning, match="ambiguous"):
        assert detect_hu_offset(ambiguous) == -1000.0
    with pytest.raises(ValueError, match="padding"):
        detect_hu_offset(np.full(10, -3024.0))


# --------------------------------------------------------------------------- TPTBox sub-regions
def test_tptbox_to_paper_splits_the_arch_by_side_and_depth():
    # a toy vertebra in a P, I, R-oriented grid: axis 0 -> posterior, axis 2 -> patient right
    affine = np.array([[0, 0, 1.0, -20], [-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1]])
    sub = np.zeros((30, 6, 31), np.uint8)
    sub[0:8, :, 10:21] = 50          # body: anterior (small axis-0 index)
    sub[26:30, :, 14:17] = 42        # spinous process: posterior, midline (axis 2 = 15)
    sub[14:17, :, 0:3] = 43          # left costal process: small axis 2 = patient left
    sub[14:17, :, 28:31] = 44
    sub[14:17, :, 5:8], sub[14:17, :, 23:26] = 45, 46
    arch = {(10, 7): "LP", (10, 23): "RP", (21, 9): "LL", (21, 21): "RL"}
    for (i, k), _ in arch.items():
        sub[i, :, k] = 41
    ids = tptbox_to_paper(sub, affine)
    paper_id = {n: i for i, n in PAPER_SUBREGIONS.items()}
    for (i, k), expected in arch.items():
        assert PAPER_SUBREGIONS[int(ids[i, 0, k])] == expected
    for value, paper in TPTBOX_TO_PAPER.items():
        if (sub == value).any():
            assert set(np.unique(ids[sub == value])) == {paper_id[paper]}
    assert not tptbox_to_paper(sub, affine, split_arch=False)[sub == 41].any()
