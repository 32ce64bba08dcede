"""One plan onto many CTs: list input (folder, glob, CSV), the content-hash inference cache, one
failing target among several, every ordered pair (``correspond``)."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from data_modules.io import load_volume
from gnnreg import SUBREGIONS
from gnnreg.cli.batch import MAX_STATUS, CTSpec, InferenceCache, cmd_correspond, read_list
from gnnreg.cli.transfer import cmd_transfer
from gnnreg.mesh import frames
from gnnreg.registration.inference import load_model
from gnnreg.registration.points_io import PointSet, read_points, write_points


def centroids_file(root: Path, name: str, out: Path) -> Path:
    sub = load_volume(root / "subregions" / f"{name}.nii.gz", labels=True)
    pts = np.stack([frames.apply_affine(sub.affine, np.argwhere(sub.array == i + 1).mean(axis=0)) for i in range(10)])
    write_points(out, PointSet(list(SUBREGIONS), pts))
    return out


def rows_of(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_folder_a_glob_and_a_csv_list_the_same_cts(phantom_root, tmp_path):
    folder = read_list(str(phantom_root), vertebra="L3")
    assert [s.name for s in folder] == [f"phantom_{i:03d}" for i in range(6)]
    assert all(s.labels == phantom_root / "labels" / s.image.name and s.vertebra == "L3" for s in folder)
    assert read_list(str(phantom_root / "images" / "phantom_00[0-5].nii.gz"), vertebra="L3") == folder
    table = tmp_path / "list.csv"
    table.write_text("image,labels,vertebra\n" + "".join(
        f"{s.image},{s.labels},L3\n" for s in folder))
    assert read_list(str(table)) == folder
    (tmp_path / "rel.csv").write_text("image,center\nsub/a.nii.gz,\"1,2,3\"\n")
    rel = read_list(str(tmp_path / "rel.csv"))
    assert rel[0].image == tmp_path / "sub" / "a.nii.gz" and rel[0].centre == "1,2,3" and rel[0].labels is None
    with pytest.raises(ValueError, match="holds no CT images"):
        read_list(str(tmp_path / "nothing*.nii.gz"))


def test_the_cache_computes_each_content_once_and_a_changed_file_again(smoke_checkpoint, phantom_root, tmp_path):
    model = load_model(smoke_checkpoint)
    for sub in ("images", "labels"):
        (tmp_path / sub).mkdir()
        shutil.copy(phantom_root / sub / "phantom_000.nii.gz", tmp_path / sub / "a.nii.gz")
    spec = CTSpec(tmp_path / "images" / "a.nii.gz", tmp_path / "labels" / "a.nii.gz", "L3")
    cache = InferenceCache(model, folder=tmp_path / "cache")
    first = cache.get(spec)
    assert cache.get(spec).cached and cache.computed == 1
    again = InferenceCache(model, folder=tmp_path / "cache")  # a second run: from the disk
    hit = again.get(spec)
    assert hit.cached and again.computed == 0
    np.testing.assert_array_equal(hit.seg.verts_world, first.seg.verts_world)
    assert hit.seg.pose == first.seg.pose
    # changed files (another CT under the same names) are recomputed
    for sub in ("images", "labels"):
        shutil.copy(phantom_root / sub / "phantom_001.nii.gz", tmp_path / sub / "a.nii.gz")
    changed = again.get(spec)
    assert not changed.cached and again.computed == 1
    assert np.abs(changed.seg.verts_world - first.seg.verts_world).max() > 1.0
    # another fit onto the given mask (--no-fit, a new setting) is another model: not the cached result
    from gnnreg.model.surface_fit import SurfaceFit

    model.module.surface_fit = SurfaceFit(iterations=5)
    fitted = InferenceCache(model, folder=tmp_path / "cache").key(spec)
    assert fitted != again.key(spec)
    model.module.predicted_fit = SurfaceFit(iterations=5)  # so is another fit onto the U-Net's mask
    assert InferenceCache(model, folder=tmp_path / "cache").key(spec) not in (fitted, again.key(spec))


def test_one_source_onto_a_list_with_a_broken_target(smoke_checkpoint, phantom_root, tmp_path, capsys):
    points = centroids_file(phantom_root, "phantom_000", tmp_path / "p.csv")
    broken = tmp_path / "broken.nii.gz"
    broken.write_bytes(b"not a nifti")
    table = tmp_path / "targets.csv"
    names = ["phantom_001", "phantom_002", "phantom_003"]
    lines = [f"{phantom_root / 'images' / n}.nii.gz,{phantom_root / 'labels' / n}.nii.gz,L3" for n in names]
    lines.insert(1, f"{broken},{phantom_root / 'labels' / 'phantom_002.nii.gz'},L3")
    table.write_text("image,labels,vertebra\n" + "\n".join(lines) + "\n")
    src = ["--source", str(phantom_root / "images" / "phantom_000.nii.gz"), "--source-labels",
           str(phantom_root / "labels" / "phantom_000.nii.gz"), "--source-vertebra", "L3"]
    out = tmp_path / "out"
    status = cmd_transfer(["--checkpoint", str(smoke_checkpoint), *src, "--target", str(table), "--points",
                           str(points), "--out", str(out), "--no-cache"])
    captured = capsys.readouterr()
    assert status == 1
    assert "failed phantom_000 -> broken:" in captured.err and "broken.nii.gz" in captured.err
    assert "4 inference(s) run" in captured.out  # the source once, three good targets once each
    summary = rows_of(out / "summary.csv")
    assert [r["target"] for r in summary] == ["phantom_001", "broken", "phantom_002", "phantom_003"]
    assert [r["status"] for r in summary] == ["ok", "failed", "ok", "ok"]
    assert sorted(p.name for p in out.iterdir()) == ["phantom_001.csv", "phantom_002.csv", "phantom_003.csv",
                                                     "summary.csv"]
    # the list's output for a target is what a single transfer writes
    single = tmp_path / "single.csv"
    assert cmd_transfer(["--checkpoint", str(smoke_checkpoint), *src, "--target",
                         str(phantom_root / "images" / "phantom_002.nii.gz"), "--target-labels",
                         str(phantom_root / "labels" / "phantom_002.nii.gz"), "--target-vertebra", "L3",
                         "--points", str(points), "--out", str(single)]) == 0
    np.testing.assert_allclose(read_points(out / "phantom_002.csv").points, read_points(single).points, atol=1e-9)
    assert MAX_STATUS == 100


def test_correspond_runs_every_ordered_pair_with_one_inference_per_ct(smoke_checkpoint, phantom_root, tmp_path,
                                                                      capsys):
    pts = tmp_path / "points"
    pts.mkdir()
    names = ["phantom_000", "phantom_001", "phantom_002"]
    for n in names:
        centroids_file(phantom_root, n, pts / f"{n}.csv")
    status = cmd_correspond(["--checkpoint", str(smoke_checkpoint), "--images",
                             str(phantom_root / "images" / "phantom_00[0-2].nii.gz"), "--vertebra", "L3",
                             "--points", str(pts), "--out", str(tmp_path / "out"), "--no-cache"])
    assert status == 0
    assert "3 inference(s) run" in capsys.readouterr().out
    summary = rows_of(tmp_path / "out" / "summary.csv")
    assert {(r["source"], r["target"]) for r in summary} == {(a, b) for a in names for b in names if a != b}
    for a in names:
        for b in names:
            if a != b:
                assert len(read_points(tmp_path / "out" / f"{a}__{b}.csv")) == 10


def test_a_bad_source_is_one_error_before_any_target(smoke_checkpoint, phantom_root, tmp_path, capsys):
    from gnnreg.cli import main

    far = tmp_path / "far.csv"
    write_points(far, PointSet(["far"], np.array([[1e4, 0.0, 0.0]])))
    status = main(["transfer", "--checkpoint", str(smoke_checkpoint), "--source",
                   str(phantom_root / "images" / "phantom_000.nii.gz"), "--source-labels",
                   str(phantom_root / "labels" / "phantom_000.nii.gz"), "--source-vertebra", "L3",
                   "--target", str(phantom_root), "--target-vertebra", "L3", "--points", str(far),
                   "--out", str(tmp_path / "out"), "--no-cache"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and err[-1].startswith(f"error: {far}: 1 point(s) lie outside the source image")
    assert not (tmp_path / "out").exists()


def test_a_ct_without_a_plausible_surface_is_warned_about_once_per_batch(capsys):
    """The batch commands say a CT's pose warning once, however many pairs it is in; one command
    on one pair says each side's."""
    from gnnreg.cli.options import _warn_pose
    from gnnreg.registration.inference import Segmentation

    def seg(stage):
        return Segmentation(np.zeros((4, 3)), np.zeros((1, 3), np.int64), None, np.zeros(3), np.eye(4),
                            np.zeros((2, 2, 2)), pose_stage=stage)

    bad, good = seg("none"), seg("similarity")
    said: set = set()
    for _ in range(3):
        _warn_pose([("air.nii.gz", bad), ("ct.nii.gz", good), ("none.nii.gz", None)], said)
    err = capsys.readouterr().err
    assert err.count("warning: air.nii.gz") == 1 and "ct.nii.gz" not in err and said == {"air.nii.gz"}
    _warn_pose([("air.nii.gz", bad), ("air.nii.gz", bad)])
    assert capsys.readouterr().err.count("warning: air.nii.gz") == 2
