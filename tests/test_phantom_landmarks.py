"""The phantoms' anatomical landmarks (data_modules.phantom_landmarks): exact inverse of the warp,
on the anatomy the images show, stored and read back with the dataset, and the TRE evaluation
reports at them."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import ndimage

from data_modules.datasets.folder import read_folder_dataset
from data_modules.phantom_landmarks import LANDMARKS, central_landmarks, landmark_part
from data_modules.phantom_warp import unwarp, warp
from data_modules.phantoms import make_phantom, write_phantom_dataset
from data_modules.phantoms.anatomy import _sample_warp
from data_modules.records import CaseRecord
from gnnreg import SUBREGIONS
from gnnreg.evaluation.protocol import Reference, evaluate
from gnnreg.evaluation.report import build_tables, landmark_comparisons
from gnnreg.registration.methods import ReferenceToTarget, RegistrationMethod, affine_transfer
from gnnreg.registration.points_io import PointSet, PointsFileError, write_points

#: the paper's sub-region of each phantom part (the articular processes: RAP / LAP, superior and inferior)
SUBREGION_OF = {"SP": "SP", "RL": "RL", "LL": "LL", "RTP": "RTP", "LTP": "LTP", "RSAP": "RAP", "RIAP": "RAP",
                "LSAP": "LAP", "LIAP": "LAP", "RP": "RP", "LP": "LP", "VB": "VB"}


@pytest.fixture(scope="module")
def case():
    return make_phantom(3, 1.0, orientation="PIR")


def test_unwarp_inverts_the_generators_warp():
    rng = np.random.default_rng(0)
    modes = _sample_warp(rng, 1.5)
    x = rng.uniform(-50, 50, (200, 3))
    q = unwarp(x, modes)
    assert np.abs(q - x).max() > 0.5  # the warp moves points: the inverse is not the identity
    np.testing.assert_allclose(warp(q.astype(np.float32), modes), x, atol=1e-4)  # float32 generator


def _voxels(case, world):
    ijk = (world - case.affine[:3, 3]) @ np.linalg.inv(case.affine[:3, :3]).T
    return np.rint(ijk).astype(int)


def test_landmarks_lie_on_the_anatomy_the_image_shows(case):
    """Axis mid-points and the body centre inside the central vertebra, in their own sub-region;
    the process tips (ends of their primitives, on the surface) within 1.5 mm of the mask."""
    lm = central_landmarks(case.params)
    assert list(lm) == list(LANDMARKS)
    central = case.labels == case.central_label
    outside = ndimage.distance_transform_edt(~central, sampling=1.0)
    for name, point in lm.items():
        i, j, k = _voxels(case, point)
        if name.endswith(" mid") or name == "VB centre":
            assert central[i, j, k], name
            assert SUBREGIONS[case.subregions[i, j, k] - 1] == SUBREGION_OF[landmark_part(name)], name
        # the body's anterior middle sits on its waist, which the voxelised mask rounds off: it
        # lies up to a few voxels outside the mask, in generator versions 2 and 3 alike
        assert outside[i, j, k] <= (2.5 if name == "VB anterior" else 1.5), name


def test_landmarks_are_world_points_whatever_the_grid():
    a = central_landmarks(make_phantom(3, 1.0, orientation="PIR").params)
    b = central_landmarks(make_phantom(3, 2.5, orientation="LPS", oblique_deg=20.0).params)
    c = central_landmarks(make_phantom(4, 2.5).params)
    assert all(np.allclose(a[n], b[n], atol=1e-9) for n in LANDMARKS)
    assert np.mean([np.linalg.norm(a[n] - c[n]) for n in LANDMARKS]) > 5.0  # another seed: another vertebra


def test_dataset_writes_landmarks_that_read_back(tmp_path):
    out = tmp_path / "ph"
    write_phantom_dataset(out, 2, seed=2, spacing=3.0, workers=1, levels=("L2", "L4"))
    params = json.loads((out / "params.json").read_text())
    for record, level in zip(read_folder_dataset(out), ("L2", "L4"), strict=True):
        assert record.landmarks == out / "landmarks" / f"{record.case}.mrk.json"
        read = record.read_landmarks()
        assert list(read) == [level]
        expected = central_landmarks(params[record.case])
        assert list(read[level]) == list(LANDMARKS)
        for name in LANDMARKS:
            np.testing.assert_allclose(read[level][name], expected[name], atol=1e-9)


def test_landmark_files_with_bad_labels_are_refused_naming_the_file(tmp_path):
    path = tmp_path / "case.csv"
    write_points(path, PointSet(["L3/SP tip", "SP base"], np.zeros((2, 3))))
    record = CaseRecord("case", "case", tmp_path / "i.nii.gz", tmp_path / "l.nii.gz", landmarks=path)
    with pytest.raises(PointsFileError, match=r"case\.csv.*'SP base' is not labelled <vertebra>/<landmark>"):
        record.read_landmarks()
    write_points(path, PointSet(["L3/SP tip", "L3/SP tip"], np.zeros((2, 3))))
    with pytest.raises(PointsFileError, match="given twice"):
        record.read_landmarks()
    assert CaseRecord("case", "case", path, path).read_landmarks() == {}


class _Shift(RegistrationMethod):
    """Maps every point by the same translation: reference -> target and between any two items."""

    def __init__(self, shift):
        self.name, self.shift = "Ours", np.asarray(shift, np.float64)

    def _map(self):
        return affine_transfer(np.block([[np.eye(3), self.shift[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))

    def reference_to_target(self, target):
        return ReferenceToTarget(target["mask"][0].numpy() > 0.5, np.zeros((4, 3)), self._map())

    def pairwise(self, source, target):
        return self._map()


def test_evaluation_reports_the_tre_at_landmarks():
    """Every target's landmarks are the reference's moved by (3, 4, 0) mm (one item lacks one):
    a method moving points by (3, 4, 0) has TRE 0 reference -> target and 5 mm between two targets
    (which coincide); one moving them by (3, 0, 0) 4 mm and 3 mm."""
    import torch

    rng = np.random.default_rng(1)
    ref_lm = {"SP tip": rng.normal(size=3), "RTP tip": rng.normal(size=3), "VB centre": rng.normal(size=3)}
    items, landmarks = [], {}
    for case in ("a", "b", "c"):
        items.append({"case": case, "vertebra": "L3", "mask": torch.ones(1, 2, 2, 2),
                      "verts": torch.zeros(4, 3), "model_to_world": torch.eye(4, dtype=torch.float64)})
        landmarks[f"{case}:L3"] = {n: p + np.array([3.0, 4.0, 0.0]) for n, p in ref_lm.items()}
    del landmarks["c:L3"]["VB centre"]  # a landmark one vertebra lacks is left out of its pairs
    reference = Reference(np.zeros((4, 3)), None, {})
    exact = evaluate([_Shift([3.0, 4.0, 0.0])], items, reference, n_pairs=6, progress=False,
                     landmarks=landmarks, reference_landmarks=ref_lm)
    assert exact.landmark_reference["value"].abs().max() < 1e-12
    np.testing.assert_allclose(exact.landmark_pair["value"], 5.0)
    shifted = evaluate([_Shift([3.0, 0.0, 0.0])], items, reference, n_pairs=6, progress=False,
                       landmarks=landmarks, reference_landmarks=ref_lm)
    np.testing.assert_allclose(shifted.landmark_reference["value"], 4.0)
    assert len(shifted.landmark_reference) == 3 + 3 + 2
    np.testing.assert_allclose(shifted.landmark_pair["value"], 3.0)
    assert len(shifted.landmark_pair) == 2 * 3 + 4 * 2  # pairs with c carry two landmarks
    table = build_tables(shifted, ["Ours"])["landmarks_tre_pair"]
    assert list(table.mean.columns) == ["SP", "RTP", "VB", "all"]
    assert table.mean.loc["Ours", "all"] == pytest.approx(3.0)
    assert shifted.tre_pair.empty  # no sub-region targets in these items: only the landmarks


def test_landmark_tests_are_their_own_bonferroni_family():
    rows = [{"method": m, "case": f"p{i}", "metric": n, "value": v + 0.1 * i + (0.5 if n == "SP tip" else 0.0)}
            for m, v in (("Ours", 1.0), ("NMI", 1.3), ("ICP", 2.0)) for i in range(6) for n in ("SP tip", "VB centre")]
    rows[0]["value"] += 0.05  # not a constant difference: a t statistic exists
    empty = pd.DataFrame(columns=["method", "case", "metric", "value"])
    from gnnreg.evaluation.protocol import EvaluationResults

    res = EvaluationResults(empty, empty, empty, empty, pd.DataFrame(columns=["method", "task", "seconds"]),
                            {}, empty, pd.DataFrame(rows))
    tests = landmark_comparisons(res)
    assert list(tests["task"]) == ["landmarks-pair"] * 2 and set(tests["other"]) == {"NMI", "ICP"}
    np.testing.assert_allclose(tests["p_bonferroni"], np.minimum(1.0, tests["p"] * 2))
    assert (tests["mean_diff"] > 0).all()
