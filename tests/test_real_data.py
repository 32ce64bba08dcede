"""Readers and label conventions on the real files in ``../shared/data/real`` (beside the repo
root), checked against the numbers in each folder's ``SOURCE.md``. Skipped when absent."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from data_modules.datasets.lumseg import verify_lumbar_labels
from data_modules.datasets.totalseg import TOTALSEG_V2_SPINE, read_totalseg
from data_modules.datasets.verse import label_centroids, read_verse, read_verse_centroids
from data_modules.errors import DataError
from data_modules.hu import detect_hu_offset
from data_modules.io import load_volume
from data_modules.records import PAPER_SUBREGIONS, VERSE_LABELS
from data_modules.tptbox_subregions import TPTBOX_SUBREGIONS, TPTBOX_TO_PAPER, tptbox_to_paper
from gnnreg.mesh.frames import voxel_to_world

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
LUMBAR = ("L1", "L2", "L3", "L4", "L5")


def folder(name: str) -> Path:
    path = REAL / name
    if not path.is_dir():
        pytest.skip(f"real data not present: {path}")
    return path


def labels_and_counts(array: np.ndarray) -> dict[int, int]:
    values, counts = np.unique(array, return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True) if v}


def test_totalsegmentator_example():
    root = folder("totalsegmentator")
    (record,) = read_totalseg(root, image_glob="example_ct.nii.gz",
                              label_pattern="example_seg_fast_force_split.nii.gz")
    assert record.case == "example_ct" and record.hu_offset == 0.0
    assert [record.label_of(n) for n in LUMBAR] == [31, 30, 29, 28, 27]
    assert (record.label_names[32], record.label_names[33], record.label_names[26],
            record.label_names[25]) == ("T12", "T11", "S1", "sacrum")
    assert verify_lumbar_labels(record) == {"L5": 2508, "L4": 2442, "L3": 2446, "L2": 2236,
                                            "L1": 2220}
    seg = load_volume(record.labels, labels=True)
    assert seg.array.shape == (122, 101, 112) and seg.axcodes == ("R", "A", "S")
    np.testing.assert_allclose(seg.spacing, 3.0)
    np.testing.assert_allclose(seg.affine[:3, 3], (-177.956, 11.319, 94.302), atol=1e-3)
    assert labels_and_counts(seg.array)[33] == 83
    ct = load_volume(record.image)
    assert (ct.array.min(), ct.array.max()) == (-1207, 3382)
    assert detect_hu_offset(ct.array) == 0.0 and detect_hu_offset(ct.array + 1000) == -1000.0
    spine = load_volume(root / "spine_report" / "example_ct_report" / "totalseg.nii.gz", labels=True)
    assert set(labels_and_counts(spine.array)) == set(range(26, 34))
    assert {TOTALSEG_V2_SPINE[v] for v in range(26, 34)} == {"S1", *LUMBAR, "T12", "T11"}


def test_tptbox_l3_crop_and_subregion_mapping():
    root = folder("tptbox")
    vert = load_volume(root / "sub-ct_seg-vert_label-22_msk.nii.gz", labels=True)
    sub = load_volume(root / "sub-ct_seg-subreg_label-22_msk.nii.gz", labels=True)
    ct = load_volume(root / "sub-ct_label-22_ct.nii.gz")
    for v in (vert, sub, ct):
        assert v.array.shape == (73, 47, 73) and v.axcodes == ("P", "I", "R")
        np.testing.assert_allclose(v.affine, [[0, 0, 1.5, -78], [-1.5, 0, 0, -135],
                                              [0, -1.5, 0, -34.2], [0, 0, 0, 1]], atol=1e-4)
    assert labels_and_counts(vert.array) == {21: 6567, 22: 17698, 23: 12083}
    assert {VERSE_LABELS[v] for v in (21, 22, 23)} == {"L2", "L3", "L4"}
    assert set(labels_and_counts(sub.array)) == set(TPTBOX_SUBREGIONS) == set(TPTBOX_TO_PAPER) | {41}
    assert detect_hu_offset(ct.array) == 0.0

    paper = tptbox_to_paper(sub.array, sub.affine, vert.array)
    l3 = vert.array == 22
    assert np.array_equal(paper > 0, sub.array > 0)  # every labelled voxel is mapped
    counts = labels_and_counts(np.where(l3, paper, 0))
    assert set(counts) == set(PAPER_SUBREGIONS)  # all ten sub-regions on the complete L3
    sub_l3 = labels_and_counts(np.where(l3, sub.array, 0))
    ids = {n: i for i, n in PAPER_SUBREGIONS.items()}
    assert counts[ids["VB"]] == sub_l3[49] + sub_l3[50]
    assert counts[ids["RAP"]] == sub_l3[46] + sub_l3[48] and counts[ids["SP"]] == sub_l3[42]
    assert sum(counts[ids[n]] for n in ("RP", "LP", "RL", "LL")) == sub_l3[41]

    def centre(name):
        return voxel_to_world(sub.affine, np.argwhere(l3 & (paper == ids[name])).mean(axis=0))

    for right, left in (("RTP", "LTP"), ("RL", "LL"), ("RP", "LP"), ("RAP", "LAP")):
        assert centre(right)[0] > centre(left)[0] + 3.0  # RAS +x = patient right
    for pedicle, lamina in (("RP", "RL"), ("LP", "LL")):
        assert centre(pedicle)[1] > centre(lamina)[1] + 5.0  # RAS +y = anterior
    assert centre("VB")[1] > centre("RP")[1] > centre("SP")[1]


def test_verse_sample_mask_and_centroids():
    root = folder("verse")
    mask_path = root / "sub-verse004_seg-vert_msk.nii.gz"
    # the CT is not part of the sample copy: the reader names the missing image
    with pytest.raises(DataError, match=r"sub-verse004_seg-vert_msk\.nii\.gz: mask without its image "
                                        r"\(sub-verse004_ct\.nii\.gz not found\)"):
        read_verse(root)
    mask = load_volume(mask_path, labels=True)
    assert mask.array.shape == (161, 338, 61) and mask.axcodes == ("P", "I", "R")
    np.testing.assert_allclose(mask.spacing, (1.0, 1.0, 2.0), atol=1e-3)
    counts = labels_and_counts(mask.array)
    assert set(counts) == set(range(16, 25))
    assert {VERSE_LABELS[v]: counts[v] for v in range(20, 25)} == {
        "L1": 19136, "L2": 26865, "L3": 29006, "L4": 29982, "L5": 29117}

    json_path = root / "sub-verse004_seg-subreg_ctd.json"
    centroids = read_verse_centroids(json_path, mask.affine, mask.array.shape)
    whole = label_centroids(mask.array, mask.affine)
    assert sorted(centroids) == sorted(VERSE_LABELS[v] for v in range(16, 25))
    inv = np.linalg.inv(mask.affine)
    for value in range(16, 25):
        name = VERSE_LABELS[value]
        c = centroids[name]
        ijk = np.rint(voxel_to_world(inv, c)).astype(int)
        assert mask.array[tuple(ijk)] == value  # each centroid lies inside its own vertebra
        d = c - whole[name]
        assert abs(d[0]) < 3.0 and abs(d[2]) < 5.0  # left-right, inferior-superior
        assert 5.0 < d[1] < 20.0  # anterior of the whole-vertebra centroid: a BODY centroid
        # centroid of the anterior half (world y) of the label: the body, within a few mm
        idx = np.argwhere(mask.array == value)
        world = voxel_to_world(mask.affine, idx)
        y = world[:, 1]
        body = world[y >= y.min() + 0.5 * (y.max() - y.min())].mean(axis=0)
        assert np.linalg.norm(c - body) < 5.0, name
    # the JSON's X, Y, Z are the mask's array axes 0, 1, 2 (direction P, I, R = the mask's codes)
    raw = nib.load(str(mask_path))
    np.testing.assert_allclose(centroids["L3"], raw.affine[:3, :3] @ [46.5, 202.0, 29.8] + raw.affine[:3, 3])
