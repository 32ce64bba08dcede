"""Automatic sub-region planes: agreement with the phantoms' known parts and the real TPTBox L3,
side semantics, invariance to how the array is stored, errors; the ``gnnreg subregions`` CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from data_modules.errors import DataError
from data_modules.io import save_nifti
from data_modules.phantoms import make_phantom
from data_modules.subregion_planes import agreement, propose_labels, propose_planes, vertebra_frame
from gnnreg import SUBREGIONS
from gnnreg.cli.subregions import cmd_subregions
from gnnreg.mesh.io import labels_to_colors, read_ply
from gnnreg.mesh.labels import PLANE_NAMES, labels_from_planes, read_planes, write_planes
from gnnreg.mesh.surface import mask_to_mesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from conftest import real_data  # noqa: E402
from subregion_agreement import case_agreement, tptbox_agreement  # noqa: E402

ID = {name: i + 1 for i, name in enumerate(SUBREGIONS)}
PAIRS = (("RTP", "LTP"), ("RAP", "LAP"), ("RP", "LP"), ("RL", "LL"))
#: Per-case agreement floor on phantoms. The plane constants were chosen on 8 phantoms at 1.5 mm
#: of the first generator (seeds 100-107: pooled 0.870, worst case 0.852). On the real-sized
#: phantoms (generator version 2: articular processes overlapping the pedicles in depth, as on the
#: TPTBox L3) these 4 seeds at 2 mm measure 0.720 / 0.817 / 0.800 / 0.791, near the TPTBox L3's
#: 0.729; 0.68 (the TPTBox floor) leaves that spread as margin and stays above labelling every
#: vertex VB (the majority class, about 0.5 of the vertices) + 0.15, which the test also rules out.
PHANTOM_FLOOR = 0.68
#: TPTBox L3: measured 0.729. Its arch split into pedicle/lamina is itself a heuristic
#: (data_modules.tptbox_subregions) and its articular processes overlap the pedicles in depth, which
#: no plane of the 9-plane decision tree can separate; the floor guards against regressions.
TPTBOX_FLOOR = 0.68


@pytest.fixture(scope="module")
def phantoms():
    return [make_phantom(seed, 2.0) for seed in range(4)]


def _mesh(case):
    mask = case.labels == case.central_label
    return mask, np.asarray(mask_to_mesh(mask, case.affine, smoothing_iterations=10).vertices)


def test_agreement_by_hand():
    true = np.array([1, 1, 1, 10, 10, 0, 4])
    pred = np.array([1, 2, 1, 10, 3, 7, 4])
    r = agreement(pred, true)
    assert r["n"] == 6 and r["overall"] == pytest.approx(4 / 6)  # the unlabelled vertex is ignored
    assert r["recall"]["SP"] == pytest.approx(2 / 3) and r["recall"]["VB"] == 0.5 and r["recall"]["RTP"] == 1.0
    assert np.isnan(r["recall"]["LL"]) and r["count"]["SP"] == 3
    with pytest.raises(ValueError, match="same length"):
        agreement(pred[:3], true)


def test_phantom_agreement_sides_and_all_categories(phantoms):
    for case in phantoms:
        mask, verts = _mesh(case)
        r = case_agreement(mask, case.subregions, case.affine, case.name)
        assert r["overall"] >= PHANTOM_FLOOR, (case.name, r)
        assert r["overall"] > r["count"]["VB"] / r["n"] + 0.15
        pred = propose_labels(mask, case.affine, verts)
        assert set(np.unique(pred)) == set(range(1, 11)), case.name  # all 10 categories proposed
        for right, left in PAIRS:  # RAS+: patient right has the larger world x
            assert verts[pred == ID[right], 0].mean() > verts[pred == ID[left], 0].mean() + 5.0, (case.name, right)
        # anatomical order along the anterior axis: SP behind the laminae, behind the pedicles, behind VB
        y = {name: verts[pred == ID[name]] @ vertebra_frame(mask, case.affine).anterior for name in SUBREGIONS}
        assert y["SP"].mean() < y["RL"].mean() < y["RP"].mean() < y["VB"].mean()


def test_planes_do_not_depend_on_the_stored_orientation(phantoms):
    case = phantoms[0]
    stored = make_phantom(0, 2.0, orientation="PIR")
    assert stored.labels.shape != case.labels.shape
    a = propose_planes(case.labels == case.central_label, case.affine)
    b = propose_planes(stored.labels == case.central_label, stored.affine)
    for name in PLANE_NAMES:
        np.testing.assert_allclose(b[name]["point"], a[name]["point"], atol=1e-6)
        np.testing.assert_allclose(b[name]["normal"], a[name]["normal"], atol=1e-6)


def test_mirrored_vertebra_swaps_sides(phantoms):
    """Mirroring world x (patient right <-> left) must swap every R/L label and keep the others."""
    case = phantoms[1]
    mask, verts = _mesh(case)
    flip = np.diag([-1.0, 1.0, 1.0, 1.0])
    pred = propose_labels(mask, case.affine, verts)
    mirrored = propose_labels(mask, flip @ case.affine, verts * [-1.0, 1.0, 1.0])
    swap = np.arange(11)
    for right, left in PAIRS:
        swap[ID[right]], swap[ID[left]] = ID[left], ID[right]
    assert np.mean(mirrored == swap[pred]) > 0.95


def test_tptbox_agreement_and_sides():
    real_data("tptbox", "sub-ct_seg-subreg_label-22_msk.nii.gz")
    r = tptbox_agreement()
    assert r["overall"] >= TPTBOX_FLOOR, r
    assert r["recall"]["VB"] > 0.85 and r["recall"]["RTP"] > 0.85 and r["recall"]["LTP"] > 0.85


def test_bad_masks_are_refused():
    with pytest.raises(ValueError, match="solid: mask is empty"):
        propose_planes(np.zeros((8, 8, 8)), np.eye(4), name="solid")
    block = np.zeros((20, 20, 20), bool)
    block[3:17, 3:17, 3:17] = True
    with pytest.raises(ValueError, match="block: no vertebral canal"):
        propose_planes(block, np.eye(4), name="block")


# --------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def nifti_case(tmp_path_factory, phantoms):
    folder = tmp_path_factory.mktemp("cli")
    case = phantoms[2]
    save_nifti(case.image, case.affine, folder / "p2.nii.gz")
    save_nifti(case.labels, case.affine, folder / "p2_labels.nii.gz")
    return folder, case


def test_cli_propose_then_export(nifti_case, capsys):
    folder, case = nifti_case
    out = folder / "out"
    args = ["--labels", str(folder / "p2_labels.nii.gz"), "--vertebra", "L3"]
    assert cmd_subregions(["propose", "--image", str(folder / "p2.nii.gz"), *args, "--out", str(out)]) == 0
    assert "p2_L3.ply" in capsys.readouterr().out
    planes = read_planes(out / "p2_L3.planes.json")
    expected = propose_planes(case.labels == case.central_label, case.affine)
    for name in PLANE_NAMES:
        # NIfTI stores the affine in float32
        np.testing.assert_allclose(planes[name]["point"], expected[name]["point"], atol=1e-4)
    ply = read_ply(out / "p2_L3.ply")
    np.testing.assert_array_equal(ply["labels"], labels_from_planes(ply["verts"], planes))
    np.testing.assert_array_equal(ply["colors"], labels_to_colors(ply["labels"]))
    assert set(np.unique(ply["labels"])) == set(range(1, 11))
    # a reviewed file: move the midsagittal plane 100 mm to the left -> every vertex is "right"
    doc = json.loads((out / "p2_L3.planes.json").read_text())
    doc["planes"]["midsagittal"]["point"][0] -= 100.0
    reviewed = folder / "reviewed.json"
    write_planes(reviewed, doc["planes"])
    assert cmd_subregions(["export", "--planes", str(reviewed), *args, "--out", str(folder / "r.ply")]) == 0
    exported = read_ply(folder / "r.ply")
    np.testing.assert_array_equal(exported["labels"], labels_from_planes(exported["verts"], read_planes(reviewed)))
    assert not np.isin(exported["labels"], [ID[n] for n in ("LL", "LTP", "LAP", "LP")]).any()


def test_cli_errors_name_the_file(nifti_case, capsys):
    folder, _ = nifti_case
    labels = str(folder / "p2_labels.nii.gz")
    with pytest.raises(DataError, match=r"p2_labels\.nii\.gz: vertebra L5 \(label 24, verse\) is absent"):
        cmd_subregions(["propose", "--image", str(folder / "p2.nii.gz"), "--labels", labels,
                        "--vertebra", "L5", "--out", str(folder / "x")])
    with pytest.raises(DataError, match=r"p2_labels\.nii\.gz: vertebra 'L3x' has no label"):
        cmd_subregions(["propose", "--image", str(folder / "p2.nii.gz"), "--labels", labels,
                        "--vertebra", "L3x", "--out", str(folder / "x")])
    with pytest.raises(DataError, match=r"p2\.nii\.gz: not a planes file"):
        cmd_subregions(["export", "--planes", str(folder / "p2.nii.gz"), "--labels", labels,
                        "--vertebra", "L3", "--out", str(folder / "x.ply")])
    with pytest.raises(DataError, match=r"nope\.json: planes file not found"):
        cmd_subregions(["export", "--planes", str(folder / "nope.json"), "--labels", labels,
                        "--vertebra", "L3", "--out", str(folder / "x.ply")])
    bad = folder / "bad.json"
    bad.write_text('{"format": "gnnreg-planes/1", "frame": "world", "planes": {}}')
    with pytest.raises(DataError, match=r"bad\.json: missing planes"):
        cmd_subregions(["export", "--planes", str(bad), "--labels", labels, "--vertebra", "L3",
                        "--out", str(folder / "x.ply")])
    with pytest.raises(SystemExit) as exit_:
        cmd_subregions(["propose", "--help"])
    assert exit_.value.code == 0 and "--label-names" in capsys.readouterr().out
