"""``gnnreg segment`` / ``gnnreg transfer`` on phantoms with a smoke-trained model: the mask on the
original grid, the mesh in world mm, points files (CSV, Slicer markups, LPS/RAS), transfers that
carry true sub-region centroids (also between orientations and spacings), the exact identity
CT1 -> CT1, the atlas mode, and every bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from data_modules.errors import DataError
from data_modules.io import load_volume, save_nifti
from data_modules.phantoms import make_phantom
from gnnreg import SUBREGIONS
from gnnreg.cli import main
from gnnreg.cli.transfer import _glue, cmd_segment, cmd_transfer
from gnnreg.evaluation.metrics import dice
from gnnreg.mesh import frames
from gnnreg.mesh.io import labels_to_colors, read_ply
from gnnreg.registration.inference import inside_image, mesh_mask
from gnnreg.registration.points_io import PointSet, PointsFileError, read_points, write_points

ROOT = Path(__file__).resolve().parents[1]
SMOKE = str(ROOT / "configs" / "smoke.yaml")
L3 = 22


@pytest.fixture(scope="module")
def ckpt(phantom_root, tmp_path_factory) -> str:
    """A smoke model trained for 4 steps (no validation): barely trained, but a real checkpoint."""
    tmp = tmp_path_factory.mktemp("tools_fit")
    assert main(["fit", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir", str(tmp / "cache"),
                 "--run_dir", str(tmp / "run"), "--wandb", "false", "--trainer.enable_progress_bar", "false",
                 "--trainer.max_steps", "4", "--trainer.limit_val_batches", "0"]) == 0
    return str(tmp / "run" / "checkpoints" / "last.ckpt")


def world_centroids(sub: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """True sub-region centroids (10, 3) world mm: mean world position of each id's voxels."""
    return np.stack([frames.apply_affine(affine, np.argwhere(sub == i + 1).mean(axis=0)) for i in range(10)])


def save_case(folder: Path, case, name: str) -> dict:
    paths = {k: folder / f"{name}{s}.nii.gz" for k, s in (("image", ""), ("labels", "_labels"), ("sub", "_sub"))}
    save_nifti(case.image, case.affine, paths["image"])
    save_nifti(case.labels, case.affine, paths["labels"])
    return {**paths, "case": case, "truth": world_centroids(case.subregions, case.affine)}


@pytest.fixture(scope="module")
def two_grids(tmp_path_factory) -> dict:
    """The same anatomy (seed 11) stored as RAS at 2 mm and as PIR at 1.5 mm."""
    folder = tmp_path_factory.mktemp("grids")
    return {"ras": save_case(folder, make_phantom(11, 2.0, orientation="RAS"), "ras2"),
            "pir": save_case(folder, make_phantom(11, 1.5, orientation="PIR"), "pir15")}


def write_csv(path: Path, names, points) -> Path:
    write_points(path, PointSet(list(names), np.asarray(points, np.float64)))
    return path


def read_csv_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def csv_points(path: Path) -> np.ndarray:
    return np.array([[float(r[c]) for c in "xyz"] for r in read_csv_rows(path)])


def args_for(case: dict, side: str) -> list[str]:
    return [f"--{side}", str(case["image"]), f"--{side}-labels", str(case["labels"]), f"--{side}-vertebra", "L3"]


# -------------------------------------------------------------------------------------- segment
def test_segment_mask_on_original_grid_and_mesh_in_world(ckpt, two_grids, tmp_path, capsys):
    case = two_grids["pir"]  # PIR, 1.5 mm: the model works at 3 mm RAS
    assert cmd_segment(["--checkpoint", ckpt, "--image", str(case["image"]), "--labels", str(case["labels"]),
                        "--vertebra", "L3", "--out", str(tmp_path / "seg")]) == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed
    assert "  pose " in printed  # the smoke profile has the pose stage: its account is printed
    mask_vol = load_volume(tmp_path / "seg" / "pir15_mask.nii.gz", labels=True)
    truth = case["case"].labels == L3
    assert mask_vol.array.shape == truth.shape
    np.testing.assert_allclose(mask_vol.affine, case["case"].affine, atol=1e-5)
    pred = mask_vol.array > 0
    assert pred.any()
    d = dice(pred, truth)
    c_pred = frames.apply_affine(mask_vol.affine, np.argwhere(pred).mean(axis=0))
    c_true = frames.apply_affine(mask_vol.affine, np.argwhere(truth).mean(axis=0))
    print(f"segment dice {d:.3f}, centroid offset {np.linalg.norm(c_pred - c_true):.2f} mm")
    assert d > 0.3 and np.linalg.norm(c_pred - c_true) < 10.0
    # the mesh: world mm, near the true vertebra's voxels, labelled and coloured like the reference
    ply = read_ply(tmp_path / "seg" / "pir15_mesh.ply")
    bone = frames.apply_affine(case["case"].affine, np.argwhere(truth))
    dist, _ = cKDTree(bone).query(ply["verts"])
    print(f"mesh vertex to bone: median {np.median(dist):.2f}, 90th percentile {np.percentile(dist, 90):.2f} mm")
    assert np.median(dist) < 4.0 and np.percentile(dist, 90) < 10.0
    assert np.linalg.norm(ply["verts"].mean(axis=0) - c_true) < 10.0
    assert set(np.unique(ply["labels"])) == set(range(1, 11))
    np.testing.assert_array_equal(ply["colors"], labels_to_colors(ply["labels"]))
    # the same vertebra located by its centre (negative value first: argparse must take it) -> same
    # mask; the labelled vertebra was centred as the model's crops are (bounding-box centre)
    from gnnreg.registration.inference import vertebra_centre

    c_crop = vertebra_centre(load_volume(case["labels"], labels=True), "L3", crop_centre="bbox")
    centre = ",".join(f"{v:.6f}" for v in c_crop)
    assert _glue(["--center", "-1,2,3"]) == ["--center=-1,2,3"]
    assert cmd_segment(["--checkpoint", ckpt, "--image", str(case["image"]), "--center", centre,
                        "--out", str(tmp_path / "seg2")]) == 0
    again = load_volume(tmp_path / "seg2" / "pir15_mask.nii.gz", labels=True).array
    assert dice(again > 0, pred) > 0.99


@pytest.mark.parametrize("order", [1, 3])
def test_crop_is_the_one_preprocessing_makes(ckpt, two_grids, order):
    """The network's input for a new CT equals the training pipeline's crop (prepare_case +
    crop_item) at the checkpoint's settings, which come from the run's config.yaml (margin 1 there,
    2 by default: a cubic prefilter would see another block)."""
    from data_modules.dataset import crop_item
    from data_modules.preprocess import PreprocessConfig, prepare_case
    from data_modules.records import CaseRecord
    from gnnreg.registration.inference import load_model, prepare_crop, vertebra_centre

    model = load_model(ckpt, image_order=None if order == 1 else order)
    cfg = model.config
    assert (cfg.spacing, cfg.crop_size, cfg.hu_window, cfg.margin) == (3.0, (32, 32, 22), (-1000.0, 2000.0), 1)
    assert cfg.image_order == order and "config.yaml" in cfg.source
    case = two_grids["pir"]
    record = CaseRecord("pir15", "pir15", case["image"], case["labels"])
    pre = PreprocessConfig(spacing=3.0, crop_size=(32, 32, 22), margin=1, image_order=order)
    item = crop_item(prepare_case(record, pre, ["L3"])[0], pre.crop_size, pre.spacing)
    centre = vertebra_centre(load_volume(case["labels"], labels=True), "L3")
    crop, crop_to_world = prepare_crop(load_volume(case["image"]), centre, cfg)
    np.testing.assert_allclose(crop, item["image"][0].numpy(), atol=1e-6)
    model_to_world = crop_to_world @ np.linalg.inv(frames.model_frame(cfg.crop_size, cfg.spacing))
    np.testing.assert_allclose(model_to_world, item["model_to_world"].numpy(), atol=1e-9)


def test_mesh_mask_is_exact_on_an_oblique_grid():
    """Voxelised on a rotated, anisotropic grid, a sphere mesh gives the analytic ball (up to the
    polyhedron's inscribed gap)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=9.0)
    centre = np.array([3.0, -7.0, 11.0])
    rot = trimesh.transformations.rotation_matrix(0.4, [1, 2, 3])[:3, :3]
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([0.9, 1.3, 0.7])
    affine[:3, 3] = centre - affine[:3, :3] @ np.array([15.0, 11.0, 16.0])
    mask = mesh_mask(sphere.vertices + centre, sphere.faces, affine, (30, 22, 33))
    r = np.linalg.norm(frames.apply_affine(affine, np.argwhere(np.ones(mask.shape))) - centre, axis=1)
    flat = mask.reshape(-1)
    # the convex polyhedron contains the ball of its smallest face-plane distance
    inscribed = np.abs(np.einsum("ij,ij->i", sphere.face_normals, sphere.vertices[sphere.faces[:, 0]])).min()
    assert flat[r < inscribed].all() and not flat[r > 9.0].any()
    assert not mesh_mask(sphere.vertices + 500.0, sphere.faces, affine, (30, 22, 33)).any()


# ---------------------------------------------------------------------------------- points files
def test_csv_round_trip_keeps_names_columns_and_flags(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text("name,x,y,z,note\nentry L,1.5,-2.25,3,left screw\ntarget L,-4e1,5,6.125,\n")
    ps = read_points(src)
    assert ps.names == ["entry L", "target L"]
    np.testing.assert_array_equal(ps.points, [[1.5, -2.25, 3.0], [-40.0, 5.0, 6.125]])
    out = write_points(tmp_path / "out.csv", ps.moved(ps.points + 1.0),
                       {"outside_hull": [False, True], "outside_image": [True, False]})
    rows = read_csv_rows(out)
    assert [r["note"] for r in rows] == ["left screw", ""]
    assert [r["outside_hull"] for r in rows] == ["0", "1"] and [r["outside_image"] for r in rows] == ["1", "0"]
    again = read_points(out)  # old flag columns are not carried as user columns
    assert list(again.columns) == ["note"]
    np.testing.assert_array_equal(again.points, ps.points + 1.0)


def markups_doc(kind="Fiducial", system="LPS", points=((1.0, 2.0, 3.0),), **extra):
    cps = [{"id": str(i + 1), "label": f"P-{i + 1}", "description": "mine", "associatedNodeID": "vtkMRMLNode1",
            "position": list(p), "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
           for i, p in enumerate(points)]
    return {"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                       "Schema/markups-schema-v1.0.3.json#",
            "markups": [{"type": kind, "coordinateSystem": system, "coordinateUnits": "mm", "controlPoints": cps,
                         "measurements": [{"name": "length", "enabled": True, "value": 12.3}],
                         "display": {"color": [0.4, 1.0, 1.0]}, **extra}]}


def test_markups_lps_ras_conversion_on_known_numbers(tmp_path):
    lps = tmp_path / "lps.mrk.json"
    lps.write_text(json.dumps(markups_doc(points=[(1.0, 2.0, 3.0), (-10.5, 0.0, 7.0)])))
    np.testing.assert_array_equal(read_points(lps).points, [[-1.0, -2.0, 3.0], [10.5, -0.0, 7.0]])
    doc = markups_doc("Line", "RAS", points=[(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)])
    unset = {"id": "3", "label": "unset", "position": "", "positionStatus": "undefined"}
    doc["markups"][0]["controlPoints"].append(dict(unset))
    ras = tmp_path / "ras.mrk.json"
    ras.write_text(json.dumps(doc))
    ps = read_points(ras)
    assert ps.names == ["P-1", "P-2"]  # the undefined point is not a point to carry
    np.testing.assert_array_equal(ps.points, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    out = write_points(tmp_path / "o.mrk.json", ps.moved(ps.points + [10.0, 0.0, 0.0]),
                       {"outside_hull": [True, False], "outside_image": [False, False]}, {"target": "t.nii.gz"})
    written = json.loads(out.read_text())
    m = written["markups"][0]
    assert m["type"] == "Line" and m["coordinateSystem"] == "LPS" and "measurements" not in m
    assert m["display"] == {"color": [0.4, 1.0, 1.0]}
    cp = m["controlPoints"]
    assert cp[0]["position"] == [-11.0, -2.0, 3.0] and cp[1]["position"] == [-14.0, -5.0, 6.0]
    assert cp[0]["orientation"] == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]  # Slicer's RAS -> LPS rule
    assert cp[0]["label"] == "P-1" and cp[0]["associatedNodeID"] == ""
    assert cp[0]["description"] == "mine; gnnreg: outside_hull=1 outside_image=0"
    assert cp[2] == unset
    assert written["gnnreg"]["outside_hull"] == {"count": 1, "labels": ["P-1"]}
    assert written["gnnreg"]["target"] == "t.nii.gz"
    back = read_points(out)  # and back to the same RAS numbers; the tag is replaced, not appended
    np.testing.assert_array_equal(back.points, ps.points + [10.0, 0.0, 0.0])
    again = json.loads(write_points(tmp_path / "o2.mrk.json", back, {"outside_hull": [False, False]}).read_text())
    assert again["markups"][0]["controlPoints"][0]["description"] == "mine; gnnreg: outside_hull=0"


# -------------------------------------------------------------------------------------- transfer
def test_transfer_identity_is_exact(ckpt, two_grids, tmp_path):
    case = two_grids["ras"]
    names = [*SUBREGIONS, "far"]
    far = case["truth"].mean(axis=0) + [0.0, 0.0, 30.0]  # outside the vertebra's hull, inside the image
    pts = write_csv(tmp_path / "p.csv", names, np.vstack([case["truth"], far]))
    assert cmd_transfer(["--checkpoint", ckpt, *args_for(case, "source"), *args_for(case, "target"),
                         "--points", str(pts), "--out", str(tmp_path / "o.csv")]) == 0
    rows = read_csv_rows(tmp_path / "o.csv")
    assert [r["name"] for r in rows] == names
    np.testing.assert_allclose(csv_points(tmp_path / "o.csv"), read_points(pts).points, rtol=0, atol=1e-9)
    assert rows[-1]["outside_hull"] == "1"  # extrapolated, yet exact: every displacement is zero
    assert all(r["outside_image"] == "0" for r in rows)


def test_transfer_between_orientations_and_spacings(ckpt, two_grids, tmp_path):
    """RAS 2 mm -> PIR 1.5 mm of the same anatomy, markups in and out: the source's centroids land
    on the target's (which are the same world points up to the sampling)."""
    src, tgt = two_grids["ras"], two_grids["pir"]
    doc = markups_doc(points=[frames.ras_to_lps(p) for p in src["truth"]])
    path = tmp_path / "c.mrk.json"
    path.write_text(json.dumps(doc))
    assert cmd_transfer(["--checkpoint", ckpt, *args_for(src, "source"), *args_for(tgt, "target"),
                         "--points", str(path), "--out", str(tmp_path / "o.mrk.json")]) == 0
    moved = read_points(tmp_path / "o.mrk.json").points
    err = np.linalg.norm(moved - tgt["truth"], axis=1)
    print(f"RAS 2 mm -> PIR 1.5 mm: centroid error mean {err.mean():.2f} max {err.max():.2f} mm")
    assert err.max() < 2.0


def test_transfer_between_two_phantoms_csv_and_markups(ckpt, phantom_root, tmp_path, capsys):
    cases = {}
    for name in ("phantom_000", "phantom_001"):
        sub = load_volume(phantom_root / "subregions" / f"{name}.nii.gz", labels=True)
        lab = load_volume(phantom_root / "labels" / f"{name}.nii.gz", labels=True)
        cases[name] = {"image": phantom_root / "images" / f"{name}.nii.gz",
                       "labels": phantom_root / "labels" / f"{name}.nii.gz",
                       "truth": world_centroids(sub.array, sub.affine),
                       "centre": frames.apply_affine(lab.affine, np.argwhere(lab.array == L3).mean(axis=0))}
    a, b = cases["phantom_000"], cases["phantom_001"]
    common = ["--checkpoint", ckpt, *args_for(a, "source"), *args_for(b, "target")]
    write_csv(tmp_path / "p.csv", SUBREGIONS, a["truth"])
    (tmp_path / "p.mrk.json").write_text(json.dumps(markups_doc(points=[frames.ras_to_lps(p) for p in a["truth"]])))
    assert cmd_transfer([*common, "--points", str(tmp_path / "p.csv"), "--out", str(tmp_path / "o.csv")]) == 0
    assert cmd_transfer([*common, "--points", str(tmp_path / "p.mrk.json"), "--out", str(tmp_path / "o.mrk.json")]) == 0
    moved = csv_points(tmp_path / "o.csv")
    np.testing.assert_allclose(read_points(tmp_path / "o.mrk.json").points, moved, atol=1e-9)
    summary = json.loads((tmp_path / "o.mrk.json").read_text())["gnnreg"]
    poses = summary["pose_stage"]
    assert set(poses) == {"source", "target"} and all(p.startswith("pose ") for p in poses.values())
    assert summary["interpolator"] == {"kind": "thin_plate", "smoothing": 3.0, "tangential_weight": 0.03,
                                       "centres": 200, "inverse_consistent": True}  # the smoke profile's Phi
    ours = np.linalg.norm(moved - b["truth"], axis=1).mean()
    centres = np.linalg.norm(a["truth"] + (b["centre"] - a["centre"]) - b["truth"], axis=1).mean()
    unmoved = np.linalg.norm(a["truth"] - b["truth"], axis=1).mean()
    print(f"phantom_000 -> phantom_001: transfer {ours:.2f} mm, centre alignment {centres:.2f} mm, "
          f"untransferred {unmoved:.2f} mm")
    assert ours < 0.3 * unmoved and ours < centres + 3.0


def test_transfer_from_the_reference_frame(ckpt, two_grids, tmp_path, capsys):
    """Atlas mode: the reference's own sub-region targets carried into a CT land near its true
    centroids; a point far from everything is extrapolated and flagged outside the image."""
    import torch

    state = torch.load(ckpt, map_location="cpu", weights_only=False)["reference_mesh"]
    names, targets = list(state["target_names"]), state["targets_world"].double().numpy()
    far = targets.mean(axis=0) + [0.0, 0.0, 1000.0]
    write_csv(tmp_path / "atlas.csv", [*names, "far"], np.vstack([targets, far]))
    tgt = two_grids["pir"]
    assert cmd_transfer(["--checkpoint", ckpt, "--source", "reference", *args_for(tgt, "target"),
                         "--points", str(tmp_path / "atlas.csv"), "--out", str(tmp_path / "o.csv")]) == 0
    assert "outside_image: far" in capsys.readouterr().err
    rows = read_csv_rows(tmp_path / "o.csv")
    moved = csv_points(tmp_path / "o.csv")
    truth = tgt["truth"][[SUBREGIONS.index(n) for n in names]]
    err = np.linalg.norm(moved[:-1] - truth, axis=1)
    print(f"reference -> PIR phantom: target error mean {err.mean():.2f} mm")
    assert err.mean() < 10.0
    assert rows[-1]["outside_hull"] == "1" and rows[-1]["outside_image"] == "1"
    assert all(r["outside_image"] == "0" for r in rows[:-1])
    tgt_vol = load_volume(tgt["image"])
    np.testing.assert_array_equal(inside_image(moved, tgt_vol), [r["outside_image"] == "0" for r in rows])


def test_vertebra_cut_by_the_image_border_is_segmented_with_one_warning(ckpt, two_grids, tmp_path, caplog):
    """The phantom's L4 is a neighbour the image border cuts: it is accepted, with one warning that
    names the label file, the vertebra and the side, and its crop centre lies beyond the visible
    part's towards the cut."""
    import logging

    from data_modules.preprocess import crop_centre_world
    from gnnreg.registration.inference import locate_vertebra

    case = two_grids["ras"]
    labels = load_volume(case["labels"], labels=True)
    with caplog.at_level(logging.WARNING):
        assert cmd_segment(["--checkpoint", ckpt, "--image", str(case["image"]), "--labels", str(case["labels"]),
                            "--vertebra", "L4", "--out", str(tmp_path / "seg")]) == 0
    cut = [r.getMessage() for r in caplog.records if "cut by the image border" in r.getMessage()]
    assert len(cut) == 1 and "vertebra L4" in cut[0] and case["labels"].name in cut[0] and "inferior" in cut[0]
    assert (tmp_path / "seg" / "ras2_mask.nii.gz").is_file()
    found = locate_vertebra(labels, "L4", extent_mm=(86.0, 86.0, 48.0))
    visible = crop_centre_world(labels.affine, np.argwhere(labels.array == 23), "bbox")
    assert found.cut is not None and found.centre[2] < visible[2] - 1.0  # completed downwards (inferior)
    np.testing.assert_allclose(found.centre[:2], visible[:2])


# ------------------------------------------------------------------------------------- bad input
def test_bad_input_is_refused_before_anything_is_written(ckpt, two_grids, tmp_path):
    case = two_grids["ras"]
    good = write_csv(tmp_path / "p.csv", ["a"], case["truth"][:1])
    out = tmp_path / "o.csv"
    base = ["--checkpoint", ckpt, *args_for(case, "source"), *args_for(case, "target")]

    def refuse(exc, text, argv, fn=cmd_transfer):
        with pytest.raises(exc, match=text):
            fn(argv)
        assert not out.exists() and not (tmp_path / "seg").exists()

    refuse(FileNotFoundError, "nope.ckpt: checkpoint not found",
           ["--checkpoint", str(tmp_path / "nope.ckpt"), *base[2:], "--points", str(good), "--out", str(out)])
    refuse(FileNotFoundError, "none.csv: points file not found", [*base, "--points", str(tmp_path / "none.csv"),
                                                                 "--out", str(out)])
    refuse(DataError, "missing.nii.gz: file not found",
           [*base[:2], "--source", str(tmp_path / "missing.nii.gz"), *base[4:], "--points", str(good),
            "--out", str(out)])
    # unknown vertebra name; a known one absent from the label map
    seg = ["--checkpoint", ckpt, "--image", str(case["image"]), "--labels", str(case["labels"]), "--out",
           str(tmp_path / "seg")]
    refuse(ValueError, "--vertebra: vertebra 'L9'", [*seg, "--vertebra", "L9"], cmd_segment)
    refuse(DataError, "L1 \\(label 20\\) is absent", [*seg, "--vertebra", "L1"], cmd_segment)
    refuse(ValueError, "exactly one", [*seg, "--vertebra", "L3", "--center", "1,2,3"], cmd_segment)
    refuse(ValueError, "--center: expected three numbers",
           ["--checkpoint", ckpt, "--image", str(case["image"]), "--center", "1,2", "--out", str(tmp_path / "seg")],
           cmd_segment)
    refuse(ValueError, "--center: 1e4,0,0 lies outside the image",
           ["--checkpoint", ckpt, "--image", str(case["image"]), "--center", "1e4,0,0", "--out", str(tmp_path / "seg")],
           cmd_segment)
    # points files: another markups type, not markups, invalid JSON, empty CSV and empty markups
    bad = tmp_path / "bad.mrk.json"
    for content, text in ((markups_doc("ROI"), "type 'ROI'"), (markups_doc("Plane"), "type 'Plane'"),
                          ({"nodes": []}, "not a Slicer markups file"), ("{", "invalid JSON"),
                          (markups_doc(points=[]), "no points")):
        bad.write_text(content if isinstance(content, str) else json.dumps(content))
        refuse(PointsFileError, text, [*base, "--points", str(bad), "--out", str(out)])
    (tmp_path / "empty.csv").write_text("name,x,y,z\n")
    refuse(PointsFileError, "empty.csv: no points", [*base, "--points", str(tmp_path / "empty.csv"), "--out", str(out)])
    (tmp_path / "cols.csv").write_text("label,x,y\nA,1,2\n")
    refuse(PointsFileError, "lacks column", [*base, "--points", str(tmp_path / "cols.csv"), "--out", str(out)])
    # a source point outside the source image is an error naming the points file and the point
    outside = write_csv(tmp_path / "out_src.csv", ["in", "off"],
                        [case["truth"][0], case["truth"][0] + [0.0, 0.0, 500.0]])
    refuse(PointsFileError, "out_src.csv: 1 point\\(s\\) lie outside the source image .*\\(off\\)",
           [*base, "--points", str(outside), "--out", str(out)])
    refuse(PointsFileError, "unknown points file type",
           [*base, "--points", str(good), "--out", str(tmp_path / "o.txt")])
    refuse(ValueError, "--source-center: not used with --source reference",
           ["--checkpoint", ckpt, "--source", "reference", "--source-center", "1,2,3", *args_for(case, "target"),
            "--points", str(good), "--out", str(out)])
