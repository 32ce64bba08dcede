"""The reference vertebra's choice: the medoid shape (data_modules.reference_mesh.medoid) and the
DataModule's ``reference_choice``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from data_modules.reference_mesh import medoid


def _shape(bump: np.ndarray | None, affine: np.ndarray, seed: int):
    """An ellipsoid-like closed surface (world mm) with an optional radial bump field, then posed by
    ``affine``: (vertices, unit normals)."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(sphere.vertices)
    radius = np.ones(len(v)) if bump is None else 1.0 + 0.35 * np.exp(-8 * np.sum((v - bump) ** 2, axis=1))
    v = v * radius[:, None] * np.array([25.0, 18.0, 12.0])
    v = v @ affine[:3, :3].T + affine[:3, 3]
    mesh = trimesh.Trimesh(v, sphere.faces, process=False)
    order = np.random.default_rng(seed).permutation(len(v))  # any vertex order
    return np.asarray(mesh.vertices)[order], np.asarray(mesh.vertex_normals)[order]


def _pose(deg: float, scale: float, shift) -> np.ndarray:
    t = np.radians(deg)
    out = np.eye(4)
    out[:3, :3] = scale * np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    out[:3, 3] = shift
    return out


def test_medoid_is_the_shape_without_a_peculiarity_whatever_the_poses():
    """Five surfaces, four with a bump at a different place and one without: after taking out pose
    (rotations of 10-20 degrees, scales 0.9-1.15, shifts), the plain one differs least from all."""
    bumps = [np.array(b) / np.linalg.norm(b) for b in ([1, 0, 0], [0, 1, 0], [-1, 0, 0.3], [0, -1, 0.5])]
    shapes = [_shape(b, _pose(10 + 3 * k, 0.9 + 0.05 * k, [k, -2 * k, 3]), k) for k, b in enumerate(bumps)]
    shapes.insert(2, _shape(None, _pose(-15, 1.15, [5, 5, 5]), 9))
    best, scores = medoid([s[0] for s in shapes], [s[1] for s in shapes])
    assert best == 2
    assert scores.shape == (5,) and np.all(scores[[0, 1, 3, 4]] > scores[2] * 1.2)


def test_a_single_vertebra_is_its_own_medoid():
    v, n = _shape(None, np.eye(4), 0)
    assert medoid([v], [n])[0] == 0


def test_datamodule_reference_choice(phantom_root, tmp_path):
    from data_modules import VertebraDataModule

    # 1000 vertices: some of these vertebrae's 2 mm surfaces have handles (thin processes) that the
    # quadric decimation cannot keep closed at fewer, as in the baselines' data module fixture
    common = dict(root=str(phantom_root), cache_dir=str(tmp_path / "cache"), spacing=2.0, crop_size=[56, 56, 32],
                  reference_vertices=1000, split={"train": 4, "test": 2}, seed=0)
    with pytest.raises(ValueError, match="reference_choice"):
        VertebraDataModule(**common, reference_choice="mean")
    dm = VertebraDataModule(**common, reference_choice="medoid")
    dm.prepare_data(progress=False)
    dm.setup()
    cached = list((tmp_path / "cache" / "references").glob("medoid.*.json"))
    assert len(cached) == 1
    record = json.loads(cached[0].read_text())
    # the medoid is chosen among the whole training vertebrae: the ones the image border cuts
    # train, but their meshes hold only the visible part
    train = sorted(p.name for p in dm.whole_samples("train"))
    assert len(train) < len(dm.samples["train"])  # this split holds cut ones
    assert sorted(record["mean_residual_mm"]) == train
    scores = record["mean_residual_mm"]
    assert dm.reference_source.name == record["medoid"] == min(scores, key=scores.get)
    # the cached choice is read back, not recomputed: a planted choice is obeyed
    other = next(n for n in train if n != record["medoid"])
    cached[0].write_text(json.dumps({"medoid": other}))
    again = VertebraDataModule(**common, reference_choice="medoid")
    again.prepare_data(progress=False)
    again.setup()
    assert again.reference_source.name == other
    # an explicit reference_case wins over the choice
    case = other.split("__")[0]
    explicit = VertebraDataModule(**common, reference_choice="medoid", reference_case=case)
    explicit.prepare_data(progress=False)
    explicit.setup()
    assert explicit.reference_mesh.case == case
