"""Crop centre and field of view (issue 12): the profiles' crops hold a real-sized lumbar vertebra,
one larger than the crop is prepared with one warning, one that cannot be prepared is skipped by
name (or fails the dataset with ``strict``), and the real CTs prepare in the cpu profile uncut.

The vertebrae here are synthetic masks of given outer extents (body anterior, arch, transverse and
spinous processes), built so that their bounding-box centre is the world origin while their
centroid lies in the heavy body, like a real vertebra's."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh

from data_modules.cache import case_key
from data_modules.datasets.folder import read_folder_dataset
from data_modules.errors import DataError
from data_modules.io import save_nifti
from data_modules.preprocess import PreprocessConfig, crop_centre_world, prepare_case
from data_modules.vertebra_datamodule import VertebraDataModule
from gnnreg.mesh import frames
from tests.conftest import real_data

ROOT = Path(__file__).resolve().parents[1]
#: the largest real L3 measured (TPTBox, voxel boxes): 94.5 x 94.5 x 55.5 mm (R x A x S)
LARGEST_REAL_L3_MM = (94.5, 94.5, 55.5)


def profile(name: str) -> PreprocessConfig:
    """The preprocessing of ``configs/<name>.yaml`` (its data section), read from the file."""
    from gnnreg.config_files import merged_config

    data = merged_config(ROOT / "configs" / f"{name}.yaml")["data"]["init_args"]
    return PreprocessConfig(spacing=float(data["spacing"]), crop_size=tuple(data["crop_size"]),
                            margin=int(data["margin"]), crop_centre=data.get("crop_centre", "bbox"))


def vertebra_mask(extent_mm, spacing: float = 1.0, pad_mm: float = 12.0):
    """(labels, sub-regions, affine): one vertebra (label 22) of outer extents ``extent_mm``
    (R, A, S) whose world bounding box is centred on the origin, on a RAS grid of ``spacing``."""
    w, d, h = (float(e) for e in extent_mm)
    n = np.ceil((np.array([w, d, h]) + 2 * pad_mm) / spacing).astype(int)
    affine = np.diag([spacing] * 3 + [1.0])
    affine[:3, 3] = -spacing * (n - 1) / 2.0
    x, y, z = (frames.apply_affine(affine, np.indices(n).reshape(3, -1).T).T).reshape(3, *n)
    inside = lambda lo, hi, v, eps=1e-6: (v >= lo + eps) & (v <= hi - eps)  # noqa: E731
    # voxel centres fill [-e/2 + s/2, e/2 - s/2]: the voxel boxes span exactly the extent
    hx, hy, hz = w / 2 - spacing / 2, d / 2 - spacing / 2, h / 2 - spacing / 2
    body_depth = 0.38 * d
    body_y = hy - body_depth / 2
    body = ((x / (0.26 * w)) ** 2 + ((y - body_y) / (body_depth / 2)) ** 2 <= 1) & inside(-0.36 * h, 0.36 * h, z)
    arch = inside(-0.18 * w, 0.18 * w, x) & inside(-0.12 * d, body_y, y) & inside(-0.3 * h, 0.3 * h, z)
    transverse = inside(-hx - 1, hx + 1, x) & inside(-0.1 * d, 0.02 * d, y) & inside(-0.08 * h, 0.08 * h, z)
    spinous = inside(-0.04 * w, 0.04 * w, x) & inside(-hy - 1, -0.05 * d, y) & inside(-hz - 1, 0.05 * h, z)
    articular = (inside(0.1 * w, 0.2 * w, np.abs(x)) & inside(-0.14 * d, -0.02 * d, y)
                 & inside(-0.3 * h, hz + 1, z))
    sub = np.zeros(n, np.uint8)
    sub[arch] = np.where(x[arch] > 0, 8, 9)             # RP / LP
    sub[articular] = np.where(x[articular] > 0, 6, 7)  # RAP / LAP
    sub[transverse] = np.where(x[transverse] > 0, 4, 5)  # RTP / LTP
    sub[spinous] = 1                                    # SP
    sub[body] = 10                                      # VB
    labels = np.where(sub > 0, 22, 0).astype(np.uint8)
    return labels, sub, affine


def write_case(root: Path, labels, sub, affine, name: str = "case") -> Path:
    image = np.where(labels > 0, 700, -50).astype(np.int16)
    for folder, array in (("images", image), ("labels", labels), ("subregions", sub)):
        save_nifti(array, affine, root / folder / f"{name}.nii.gz")
    return root


def crop_voxels(sample, verts=None):
    """Vertices (default: the ground-truth mesh's) in voxels of the centred network crop."""
    m = sample.margin
    to_world = sample.crop_to_world.copy()
    to_world[:3, 3] += to_world[:3, :3] @ np.full(3, m)
    return frames.world_to_voxel(to_world, sample.verts if verts is None else verts)


def test_synthetic_vertebra_has_the_asked_extents_and_a_posterior_bbox_centre():
    labels, sub, affine = vertebra_mask(LARGEST_REAL_L3_MM)
    ijk = np.argwhere(labels > 0)
    world = frames.apply_affine(affine, ijk)
    np.testing.assert_allclose(world.max(0) - world.min(0) + 1.0, LARGEST_REAL_L3_MM, atol=1.0)
    np.testing.assert_allclose(crop_centre_world(affine, ijk, "bbox"), 0.0, atol=0.5)
    centroid = crop_centre_world(affine, ijk, "centroid")
    assert centroid[1] > 8.0  # the body pulls the centroid anterior, as on the real CTs (9-15 mm)
    assert set(np.unique(sub)) == {0, 1, 4, 5, 6, 7, 8, 9, 10}


# the paper profile's 0.5 mm surface (78k vertices) takes about a minute, most of it in the mean
# curvature (trimesh's discrete_mean_curvature_measure)
@pytest.mark.parametrize("name", ["cpu", pytest.param("paper", marks=pytest.mark.slow)])
def test_largest_real_l3_prepares_whole_in_both_profiles(tmp_path, caplog, name):
    cfg = profile(name)
    assert cfg.crop_centre == "bbox"
    (rec,) = read_folder_dataset(write_case(tmp_path, *vertebra_mask(LARGEST_REAL_L3_MM)))
    with caplog.at_level(logging.WARNING):
        (s,) = prepare_case(rec, cfg)
    assert s.cut_fraction == 0.0 and not caplog.records
    vox = crop_voxels(s)
    assert np.all(vox >= -0.5) and np.all(vox <= np.asarray(cfg.crop_size) - 0.5)  # whole mesh in the crop
    # cpu: the paper's random training offsets (up to the margin) keep the mesh in the crop too;
    # the paper's 96 x 96 x 64 mm leaves < 1 mm R-L/A-P, less than its 4 mm offsets (README)
    slack = np.minimum(vox.min(0) + 0.5, np.asarray(cfg.crop_size) - 0.5 - vox.max(0))
    assert np.all(slack >= cfg.margin) == (name == "cpu"), slack * cfg.spacing
    mesh = trimesh.Trimesh(s.verts, s.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    np.testing.assert_allclose(s.crop_centre, 0.0, atol=0.5)  # centred on the bounding box


def test_centroid_centring_cuts_what_bbox_centring_keeps(tmp_path, caplog):
    (rec,) = read_folder_dataset(write_case(tmp_path, *vertebra_mask(LARGEST_REAL_L3_MM)))
    cpu = profile("cpu")
    centroid = PreprocessConfig(**{**cpu.as_dict(), "crop_size": cpu.crop_size, "hu_window": cpu.hu_window,
                                   "crop_centre": "centroid"})
    assert case_key(rec, centroid, None) != case_key(rec, cpu, None)  # the centre is part of the cache key
    with caplog.at_level(logging.WARNING):
        (s,) = prepare_case(rec, centroid)
    # centred on the centroid the spinous-process tip (posterior, -y) leaves the crop
    assert s.cut_fraction > 0 and len(caplog.records) == 1
    assert crop_voxels(s)[:, 1].min() < -0.5


def test_oversized_vertebra_warns_once_and_prepares(tmp_path, caplog):
    labels, sub, affine = vertebra_mask((130.0, 124.0, 76.0), spacing=1.5)
    (rec,) = read_folder_dataset(write_case(tmp_path, labels, sub, affine))
    cfg = profile("cpu")
    with caplog.at_level(logging.WARNING):
        (s,) = prepare_case(rec, cfg)
    # the fraction cut, recomputed from the source voxels: outside the crop box around its centre
    # (at 1.5 mm no source voxel centre lies on the box's faces)
    ijk = np.argwhere(labels > 0)
    np.testing.assert_allclose(s.crop_centre, crop_centre_world(affine, ijk, "bbox"), atol=1e-9)
    half = np.asarray(cfg.crop_size) * cfg.spacing / 2
    expected = np.mean(np.any(np.abs(frames.apply_affine(affine, ijk) - s.crop_centre) > half, axis=1))
    assert 0.01 < expected and s.cut_fraction == pytest.approx(expected)
    (warning,) = [r.getMessage() for r in caplog.records]
    assert str(rec.labels) in warning and "vertebra L3" in warning and f"{100 * expected:.2f}%" in warning
    mesh = trimesh.Trimesh(s.verts, s.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0  # closed at the crop boundary
    vox = crop_voxels(s)
    assert vox.min() < -0.5 or np.any(vox > np.asarray(cfg.crop_size) - 0.5)  # it does leave the crop
    assert {"SP", "RTP", "LTP", "VB"} <= set(s.targets)  # labels looked up (clamped) at the boundary


def _two_vertebrae(tmp_path: Path) -> Path:
    """L3 (complete) and L4: a single 1 mm voxel, empty once resampled to 2 mm."""
    labels, sub, affine = vertebra_mask((60.0, 60.0, 36.0))
    labels[tuple(np.array(labels.shape) // 2 + [0, 0, 16])] = 23
    return write_case(tmp_path, labels, sub, affine)


def test_unpreparable_vertebra_is_skipped_by_name_or_fails_when_strict(tmp_path, caplog):
    (rec,) = read_folder_dataset(_two_vertebrae(tmp_path / "ds"))
    cfg = profile("cpu")
    with caplog.at_level(logging.WARNING):
        prepared = prepare_case(rec, cfg)
    assert [s.vertebra for s in prepared] == ["L3"]
    (skipped,) = prepared.skipped
    assert str(skipped).startswith(f"{rec.labels}: vertebra L4: empty mask after resampling")
    assert any(str(rec.labels) in m and "vertebra L4" in m and "skipped" in m for m in caplog.messages)
    with pytest.raises(DataError, match=r"vertebra L4: empty mask") as err:
        prepare_case(rec, cfg, strict=True)
    assert str(rec.labels) in str(err.value)
    # a requested vertebra that is absent is skipped the same way
    assert [s.vertebra for s in prepare_case(rec, cfg, ["L3", "L1"])] == ["L3"]
    with pytest.raises(DataError, match=r"vertebra L1 \(label 20\) is absent"):
        prepare_case(rec, cfg, ["L3", "L1"], strict=True)


def test_datamodule_repeats_cached_warnings_and_strict_fails_from_the_cache(tmp_path, caplog):
    root = _two_vertebrae(tmp_path / "ds")
    cfg = profile("cpu")
    kw = dict(root=str(root), cache_dir=str(tmp_path / "cache"), spacing=cfg.spacing,
              crop_size=list(cfg.crop_size), margin=cfg.margin)
    first = VertebraDataModule(**kw).prepare_data(progress=False)
    assert [p.name.split(".")[0] for p in first["case"]] == ["case__L3"]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        again = VertebraDataModule(**kw).prepare_data(progress=False)  # from the cache
    assert again == first and any("vertebra L4" in m and "skipped" in m for m in caplog.messages)
    with pytest.raises(DataError, match="vertebra L4: empty mask"):
        VertebraDataModule(**kw, strict=True).prepare_data(progress=False)


# ------------------------------------------------------------------------------- real data
def test_real_lumbar_vertebrae_prepare_uncut_in_the_cpu_profile(caplog):
    from data_modules.datasets.totalseg import TOTALSEG_V2_SPINE
    from data_modules.records import CaseRecord

    ts, tpt = real_data("totalsegmentator"), real_data("tptbox")
    cases = [(CaseRecord("ts", "ts", ts / "example_ct.nii.gz",
                         ts / "spine_report" / "example_ct_report" / "totalseg.nii.gz",
                         label_names=dict(TOTALSEG_V2_SPINE)), ["L1", "L2", "L3", "L4", "L5"]),
             (CaseRecord("tptbox", "tptbox", tpt / "sub-ct_label-22_ct.nii.gz",
                         tpt / "sub-ct_seg-vert_label-22_msk.nii.gz"), ["L3"])]
    cfg = profile("cpu")
    with caplog.at_level(logging.WARNING):
        samples = [s for rec, names in cases for s in prepare_case(rec, cfg, names, strict=True)]
    assert [s.vertebra for s in samples] == ["L1", "L2", "L3", "L4", "L5", "L3"]
    assert [s.cut_fraction for s in samples] == [0.0] * 6 and not caplog.records
    for s in samples:
        vox = crop_voxels(s)
        assert np.all(vox >= -0.5) and np.all(vox <= np.asarray(cfg.crop_size) - 0.5), s.vertebra


# ------------------------------------------------------------------------------- commands
def _small_dataset(root: Path, broken: str | None = None, unpreparable: str | None = None) -> Path:
    """Three small cases (one subject each); ``broken`` gets an unreadable image, ``unpreparable``
    an extra one-voxel L4."""
    for name in ("a", "b", "c"):
        labels, sub, affine = vertebra_mask((60.0, 60.0, 36.0), spacing=2.0)
        if name == unpreparable:
            labels[tuple(np.array(labels.shape) // 2 + [0, 0, 9])] = 23
        write_case(root, labels, sub, affine, name)
    if broken:
        (root / "images" / f"{broken}.nii.gz").write_bytes(b"\x1f\x8b not a volume")
    return root


def _run(argv, capsys) -> tuple[int, list[str]]:
    from gnnreg.cli import main

    status = main(argv)
    return status, capsys.readouterr().err.strip().splitlines()


def test_fit_on_a_dataset_with_a_broken_file_ends_with_one_error_line(tmp_path, capsys):
    root = _small_dataset(tmp_path / "ds", broken="b")
    status, err = _run(["fit", "--config", str(ROOT / "configs" / "smoke.yaml"), "--data.root", str(root),
                        "--data.cache_dir", str(tmp_path / "cache"), "--run_dir", str(tmp_path / "run"),
                        "--wandb", "false"], capsys)
    assert status == 2
    assert err[-1].startswith(f"error: {root / 'images' / 'b.nii.gz'}: ")
    assert [line for line in err if line.startswith("error:")] == [err[-1]]


def test_prepare_skips_by_name_and_strict_fails_the_dataset(tmp_path, capsys, caplog):
    root = _small_dataset(tmp_path / "ds", unpreparable="c")
    argv = ["prepare", "--config", str(ROOT / "configs" / "cpu.yaml"), "--data.root", str(root),
            "--data.cache_dir", str(tmp_path / "cache"), "--data.reference_vertices", "0"]
    with caplog.at_level(logging.WARNING):
        status, _ = _run(argv, capsys)
    assert status == 0
    assert any(f"{root / 'labels' / 'c.nii.gz'}: vertebra L4: empty mask" in m for m in caplog.messages)
    status, err = _run([*argv, "--strict"], capsys)  # from the cache, as a fresh prepare would
    assert status == 2 and err[-1] == (f"error: {root / 'labels' / 'c.nii.gz'}: vertebra L4: empty mask after "
                                       "resampling to 2.0 mm")
    assert [line for line in err if "error" in line] == [err[-1]]  # the progress bar, then one line


def test_real_ct_benchmark_skips_cleanly_without_the_real_data(tmp_path, capsys):
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from real_ct import main, real_cases

    assert real_cases(tmp_path) == []
    assert main([str(tmp_path / "no.ckpt"), "--real", str(tmp_path)]) == 0
    assert capsys.readouterr().out.startswith(f"skipped: no real CTs under {tmp_path}")


def test_real_ct_pair_tre_against_a_known_rigid_map():
    """The real-CT pair table's arithmetic: a target that is the source turned by 10 degrees and
    shifted is carried exactly by a perfect Ours correspondence and by Affine ICP of the two
    surfaces, while centre alignment is off by the rotation's lever arm."""
    import sys

    import trimesh
    from scipy.spatial.transform import Rotation

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from real_ct import PAIRS, RealVertebra, format_pairs, pair_tre

    from gnnreg.registration.inference import Segmentation

    sphere = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(0)
    bumps = rng.uniform(0.97, 1.03, (len(sphere.vertices), 1))
    verts = np.asarray(sphere.vertices) * np.array([40.0, 30.0, 20.0]) * bumps
    mesh = trimesh.Trimesh(verts, sphere.faces, process=False)
    rot = Rotation.from_rotvec(np.deg2rad(10.0) * np.array([0.0, 0.0, 1.0])).as_matrix()
    shift = np.array([3.0, -2.0, 60.0])
    points = np.array([[30.0, 0.0, 0.0], [0.0, 20.0, 5.0], [-10.0, -15.0, 8.0], [0.0, 0.0, 0.0]])

    def vertebra(r, t):
        moved = verts @ r.T + t
        seg = Segmentation(moved, sphere.faces, None, t, np.eye(4), np.zeros((2, 2, 2)))
        return RealVertebra(moved, np.asarray(mesh.vertex_normals) @ r.T, points @ r.T + t, moved.mean(axis=0),
                            seg, None)

    (src_key, tgt_key) = PAIRS[0]
    rows = pair_tre({src_key: vertebra(np.eye(3), np.zeros(3)), tgt_key: vertebra(rot, shift)})
    assert len(rows) == 1
    row = rows[0]
    assert row["Ours"] < 1e-6 and row["Affine ICP (GT masks)"] < 1e-2
    lever = np.linalg.norm((points - verts.mean(axis=0))[:, :2], axis=1)  # distance from the turn's axis
    expected = np.mean(2 * lever * np.sin(np.deg2rad(10.0) / 2))  # a 10-degree turn about the centroid
    assert abs(row["centre alignment"] - expected) < 1e-6
    assert "Affine ICP" not in row  # no U-Net surfaces given
    assert format_pairs(rows).splitlines()[2].split(" | ")[2] == "-"


def test_real_ct_both_tracks_meet_on_their_shared_pairs():
    """The given-mask track has pairs without a CT; NiftyReg meets Ours (given masks) only on the
    pairs both tracks hold, and the means are over those alone."""
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from real_ct import same_pairs

    image = [{"pair": "a", "Ours": 9.0, "NiftyReg-NMI": 3.0, "centre alignment": 5.0}]
    given = [{"pair": "a", "Ours (given masks)": 4.0, "Affine ICP (given masks)": 6.0, "centre alignment": 5.0},
             {"pair": "b", "Ours (given masks)": 1.0, "Affine ICP (given masks)": 2.0, "centre alignment": 7.0}]
    line = same_pairs(image, given)
    assert line.startswith("On the 1 pairs of both tracks")
    for text in ("Ours (given masks) 4.00", "Affine ICP (given masks) 6.00", "NiftyReg-NMI 3.00", "Ours 9.00",
                 "centre alignment 5.00"):
        assert text in line, text
    assert same_pairs([], given) == ""
