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
from gnnreg.registration.inference import vertebra_label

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


def real_ct_benchmark():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import real_ct

    return real_ct


def test_cross_patient_pairs_and_their_anatomical_landmarks():
    """The benchmark's cross-patient pairs (every same-level ordered pair of two patients) and the
    landmarks of each real vertebra, where real lumbar anatomy puts them; the vertebrae the TPTBox
    scan cuts keep only what it holds."""
    from data_modules.anatomical_landmarks import LANDMARKS

    for name in ("totalsegmentator", "tptbox", "verse"):
        folder(name)
    real_ct = real_ct_benchmark()
    patients = real_ct.real_patients(REAL)
    assert [p.name for p in patients] == ["TotalSegmentator", "TPTBox", "VerSe"]
    assert [p.image is None for p in patients] == [False, False, True]  # VerSe: the mask alone
    labels = {p.name: load_volume(p.labels, labels=True) for p in patients}
    schemes = {p.name: p.label_names for p in patients}
    landmarks = {(p.name, n): lm for p in patients for n, lm in real_ct.patient_landmarks(p, labels[p.name]).items()}
    assert list(landmarks) == [("TotalSegmentator", n) for n in LUMBAR] + [("TPTBox", n) for n in ("L2", "L3", "L4")] \
        + [("VerSe", n) for n in LUMBAR]
    pairs = real_ct.cross_pairs(landmarks)
    assert len(pairs) == len(set(pairs)) == 2 + 6 + 6 + 6 + 2  # L1 and L5 in two patients, L2-L4 in three
    assert all(s[0] != t[0] and s[1] == t[1] for s, t in pairs)
    assert pairs[:2] == [(("TotalSegmentator", "L1"), ("VerSe", "L1")), (("VerSe", "L1"), ("TotalSegmentator", "L1"))]
    assert [p for p in pairs if "VerSe" not in (p[0][0], p[1][0])] == [
        ((a, n), (b, n)) for n in ("L2", "L3", "L4") for a, b in (("TotalSegmentator", "TPTBox"),
                                                                   ("TPTBox", "TotalSegmentator"))]

    cut = {("TPTBox", "L2"): (("S",), ["spinous tip"]), ("TPTBox", "L4"): (("I",), ["right TP tip", "left TP tip"])}
    for key, (sides, held) in cut.items():
        assert landmarks[key].cut_sides == sides and list(landmarks[key].points) == held, key
    verse = read_verse_centroids(REAL / "verse" / "sub-verse004_seg-subreg_ctd.json", labels["VerSe"].affine,
                                 labels["VerSe"].array.shape)
    for (patient, name), lm in landmarks.items():
        if (patient, name) in cut:
            continue
        assert list(lm.points) == list(LANDMARKS) and lm.cut_sides == (), (patient, name)
        volume = labels[patient]
        mask = volume.array == vertebra_label(name, schemes[patient])
        centroid = voxel_to_world(volume.affine, np.argwhere(mask).mean(axis=0))
        body, spinous, right, left = (lm.points[n] for n in LANDMARKS)
        ap = (body - centroid) @ lm.frame[1]
        assert 8.0 < ap < 16.0, (patient, name, ap)  # in front of the whole mask's, which the processes pull back
        tip = (spinous - centroid) @ lm.frame.T
        assert -65.0 < tip[1] < -40.0 and abs(tip[0]) < 6.0, (patient, name, tip)
        lateral = [(p - body) @ lm.frame[0] for p in (right, left)]
        assert lateral[0] > 30.0 and lateral[1] < -30.0, (patient, name, lateral)
        assert right[0] > body[0] > left[0]  # world x: patient right
        if patient == "VerSe":
            np.testing.assert_allclose(body, verse[name])  # the centroid file's body centroid
    sub = load_volume(REAL / "tptbox" / "sub-ct_seg-subreg_label-22_msk.nii.gz", labels=True)
    corpus = np.isin(sub.array, (49, 50)) & (labels["TPTBox"].array == 22)
    np.testing.assert_allclose(landmarks[("TPTBox", "L3")].points["body centre"],
                               voxel_to_world(sub.affine, np.argwhere(corpus).mean(axis=0)))

    # the cut vertebrae's crop centres: from the uncut end and a whole vertebra's extent (here L3's)
    def bbox(mask):
        world = voxel_to_world(labels["TPTBox"].affine, np.argwhere(mask))
        return world.min(axis=0), world.max(axis=0)

    lo, hi = bbox(labels["TPTBox"].array == 22)
    for name, value, sign in (("L2", 21, 1), ("L4", 23, -1)):
        mask = labels["TPTBox"].array == value
        centre = real_ct.visible_centre(mask, labels["TPTBox"].affine, landmarks[("TPTBox", name)], hi - lo)
        up = sign * (centre - (lo + hi) / 2)[2]  # along the spine, away from L3
        assert 28.0 < up < 42.0, (name, up)
        assert sign * (centre - np.mean(bbox(mask), axis=0))[2] > 8.0  # beyond the visible part's centre


def test_cross_patient_rows_of_a_known_rigid_map():
    """The cross-patient table's arithmetic without a model: a target that is a real vertebra turned
    by 8 degrees and shifted is carried by Affine ICP of the two given masks' surfaces, while
    centre alignment is off by the turn's lever arm; without segmentations there is no
    image-only row and no Ours column."""
    from scipy.spatial.transform import Rotation

    from data_modules.anatomical_landmarks import LANDMARKS, VertebraLandmarks
    from data_modules.io import Volume
    from gnnreg.registration.inference import InferenceConfig

    real_ct = real_ct_benchmark()
    patient = real_ct.real_patients(folder("totalsegmentator").parent)[0]
    labels = load_volume(patient.labels, labels=True)
    lm = real_ct.patient_landmarks(patient, labels)["L3"]
    binary = Volume((labels.array == 29).astype(np.uint8), labels.affine, labels.path)
    verts, normals = real_ct.given_surface(binary, InferenceConfig(3.0, (32, 32, 22)))
    centre = verts.mean(axis=0)
    rot = Rotation.from_rotvec(np.deg2rad(8.0) * np.array([0.0, 0.0, 1.0])).as_matrix()
    shift = np.array([4.0, -3.0, 50.0])

    def moved(p):
        return (np.asarray(p) - centre) @ rot.T + centre + shift

    turned = VertebraLandmarks({n: moved(p) for n, p in lm.points.items()}, {}, lm.frame @ rot.T, moved(lm.origin))
    vertebrae = {("A", "L3"): real_ct.PatientVertebra(lm, centre, (verts, normals)),
                 ("B", "L3"): real_ct.PatientVertebra(turned, moved(centre), (moved(verts), normals @ rot.T))}
    image_rows, mask_rows = real_ct.cross_pair_tre(vertebrae)
    assert image_rows == [] and [r["pair"] for r in mask_rows] == ["A L3 -> B L3", "B L3 -> A L3"]
    for row in mask_rows:
        assert row["landmarks"] == "BSRL" and row["cut"] == "" and "Ours (given masks)" not in row
        assert row["Affine ICP (given masks)"] < 0.05
        points = np.stack(list(lm.points.values()))
        lever = np.linalg.norm((points - centre)[:, :2], axis=1)
        assert abs(row["centre alignment"] - np.mean(2 * lever * np.sin(np.deg2rad(8.0) / 2))) < 1e-6
        assert set(row["by landmark"]) == {"Affine ICP (given masks)", "centre alignment"}
        assert np.isclose(np.mean(list(row["by landmark"]["centre alignment"].values())), row["centre alignment"])
    by_landmark = real_ct.format_by_landmark(mask_rows, real_ct.MASK_TRACK).splitlines()
    assert [line.split(" | ")[:2] for line in by_landmark[2:]] == [[f"| {n}", "2"] for n in LANDMARKS]
    table = real_ct.format_pairs(mask_rows, real_ct.MASK_TRACK, ("landmarks", "cut")).splitlines()
    assert table[0] == "| pair | landmarks | cut | Ours (given masks) | Affine ICP (given masks) | centre alignment |"
    assert table[2].split(" | ")[3] == "-" and table[-2].startswith("| mean |") and table[-1].startswith("| worst |")


def test_landmark_reach_says_how_far_a_mask_leaves_each_landmark():
    """The cross-patient vertebra table's reach columns on a known geometry: a sphere of radius
    10 mm around the body centre; a tip 25 mm out lies 15 mm from it, a point on it 0 mm, and a
    vertebra Ours did not segment has no U-Net reach."""
    from types import SimpleNamespace

    real_ct = real_ct_benchmark()
    rng = np.random.default_rng(0)
    u = rng.normal(size=(4000, 3))
    sphere = 10.0 * u / np.linalg.norm(u, axis=1, keepdims=True)
    points = {"body centre": np.zeros(3), "spinous tip": np.array([0.0, -25.0, 0.0]),
              "right TP tip": np.array([10.0, 0.0, 0.0])}
    assert real_ct.landmark_reach(points, (sphere, sphere / 10.0)) == "B 10, S 15, R 0"
    assert real_ct.landmark_reach(points, None) == "-"
    lm = SimpleNamespace(points=points, missing={}, cut_sides=())
    v = real_ct.PatientVertebra(lm, np.zeros(3), (sphere, sphere / 10.0), ct=True,
                                unet_surface=(sphere * 0.5, sphere / 10.0))
    w = real_ct.PatientVertebra(lm, np.zeros(3), (sphere, sphere / 10.0))
    rows = real_ct.format_vertebrae({("A", "L3"): v, ("B", "L3"): w}).splitlines()
    assert rows[0].endswith("| landmarks to the given mask (mm) | to the U-Net's mask (mm) |")
    assert rows[2].endswith("| B 10, S 15, R 0 | B 5, S 20, R 5 |")
    assert rows[3].endswith("| B 10, S 15, R 0 | - |")
