"""Tests of gnnreg.losses against hand-worked values and independent numpy/trimesh computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from gnnreg.losses import (
    CompositeLoss,
    LossNaNError,
    Schedule,
    bce_segmentation,
    curvature_weighted_chamfer,
    displacement_regularisation,
    edge_length,
    inter_normal_distance,
    intra_normal_consistency,
    lambda_decay,
    lambda_delay,
    nearest_index,
)
from gnnreg.mesh.topology import face_pairs, unique_edges, vertex_normals

RNG = np.random.default_rng(0)


def t64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def sphere(subdivisions: int = 1, noise: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A randomly perturbed (still closed, outward-oriented) icosphere."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    verts = mesh.vertices * (1.0 + noise * rng.standard_normal((len(mesh.vertices), 1)))
    return verts, np.asarray(mesh.faces)


def np_area_weighted_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex normals as the area-weighted mean of incident face normals, via trimesh's face data."""
    mesh = trimesh.Trimesh(verts, faces, process=False)
    summed = mesh.faces_sparse @ (mesh.face_normals * mesh.area_faces[:, None])
    return summed / np.linalg.norm(summed, axis=1, keepdims=True)


def np_nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Index of the nearest b for every a, brute force."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).argmin(1)


# ----------------------------------------------------------------------------- segmentation


def test_bce_matches_hand_formula():
    logits = RNG.normal(0, 3, size=(2, 1, 4, 5, 3))
    target = (RNG.random(logits.shape) > 0.5).astype(np.float64)
    p = 1.0 / (1.0 + np.exp(-logits))
    expected = -np.mean(target * np.log(p) + (1 - target) * np.log(1 - p))
    got = bce_segmentation(t64(logits), torch.as_tensor(target, dtype=torch.bool))
    assert got.item() == pytest.approx(expected, rel=1e-10)


def test_bce_is_finite_where_sigmoid_saturates():
    # sigmoid(100) == 1.0 in float32, so log(1 - p) would be -inf; the loss is exactly 100 / 2.
    logits = torch.tensor([100.0, -100.0])
    got = bce_segmentation(logits, torch.tensor([0.0, 0.0]))
    assert got.item() == pytest.approx(50.0, rel=1e-6)


def test_bce_shape_mismatch_raises():
    with pytest.raises(ValueError, match="target shape"):
        bce_segmentation(torch.zeros(2, 3), torch.zeros(3, 2))


# ----------------------------------------------------------------------------- chamfer


def np_weighted_chamfer(pred, gt, w):
    d = ((gt[:, None, :] - pred[None, :, :]) ** 2).sum(-1)  # (U, V)
    return np.mean(w * d.min(1)) + np.mean(w[d.argmin(0)] * d.min(0))


@pytest.mark.parametrize("weighted", [True, False])
def test_chamfer_matches_brute_force_numpy(weighted):
    pred, gt = RNG.normal(size=(7, 3)), RNG.normal(size=(5, 3))
    w = RNG.uniform(1.0, 5.0, size=5) if weighted else np.ones(5)
    got = curvature_weighted_chamfer(t64(pred), t64(gt), t64(w))
    assert got.item() == pytest.approx(np_weighted_chamfer(pred, gt, w), rel=1e-10)


def test_chamfer_pred_to_gt_uses_weight_of_nearest_gt_vertex():
    # pred (1,0,0) is nearest to gt 0 (weight 1), not gt 1 (weight 100):
    # gt->pred: (1 * 1 + 100 * 81) / 2 = 4050.5 ; pred->gt: 1 * 1 = 1.
    gt = torch.tensor([[0.0, 0, 0], [10.0, 0, 0]])
    pred = torch.tensor([[1.0, 0, 0]])
    got = curvature_weighted_chamfer(pred, gt, torch.tensor([1.0, 100.0]))
    assert got.item() == pytest.approx(4051.5)


def test_chamfer_batched_is_mean_of_samples():
    pred, gt, w = (
        t64(RNG.normal(size=(2, 6, 3))),
        t64(RNG.normal(size=(2, 4, 3))),
        t64(RNG.uniform(1, 3, (2, 4))),
    )
    batched = curvature_weighted_chamfer(pred, gt, w)
    single = [curvature_weighted_chamfer(pred[b], gt[b], w[b]) for b in range(2)]
    assert batched.item() == pytest.approx(sum(s.item() for s in single) / 2, rel=1e-12)


@pytest.mark.parametrize("method", ["cdist", "kdtree", "auto"])
def test_nearest_index_equals_brute_force(method):
    query, ref = RNG.normal(size=(2, 50, 3)), RNG.normal(size=(2, 40, 3))
    got = nearest_index(t64(query), t64(ref), method=method, max_pairwise=200)  # cdist: chunks of 2 rows
    for b in range(2):
        np.testing.assert_array_equal(got[b].numpy(), np_nearest(query[b], ref[b]))


def test_chamfer_bad_weights_shape_raises():
    with pytest.raises(ValueError, match="gt_weights"):
        curvature_weighted_chamfer(torch.zeros(3, 3), torch.zeros(4, 3), torch.ones(3))


# ----------------------------------------------------------------------------- normals


def test_topology_vertex_normals_are_area_weighted_not_trimesh_default():
    verts, faces = sphere(subdivisions=2)
    ours = vertex_normals(t64(verts), torch.as_tensor(faces)).numpy()
    np.testing.assert_allclose(ours, np_area_weighted_normals(verts, faces), atol=1e-10)
    # trimesh's own vertex_normals are angle-weighted: close, but not the same definition.
    angle_weighted = trimesh.Trimesh(verts, faces, process=False).vertex_normals
    deviation = np.abs(ours - angle_weighted).max()
    assert 1e-4 < deviation < 0.2


def test_inter_normal_distance_matches_numpy():
    # predicted: a perturbed tetrahedron; ground truth: a cube with random unit normals.
    pred = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]) + 0.05 * RNG.normal(size=(4, 3))
    tet_faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    cube = trimesh.creation.box()
    gt = np.asarray(cube.vertices)
    gt_n = RNG.normal(size=gt.shape)
    gt_n /= np.linalg.norm(gt_n, axis=1, keepdims=True)

    pred_n = np_area_weighted_normals(pred, tet_faces)
    to_pred, to_gt = np_nearest(gt, pred), np_nearest(pred, gt)
    expected = np.mean(1 - (gt_n * pred_n[to_pred]).sum(1)) + np.mean(1 - (pred_n * gt_n[to_gt]).sum(1))

    got = inter_normal_distance(t64(pred), torch.as_tensor(tet_faces), t64(gt), t64(gt_n))
    assert got.item() == pytest.approx(expected, rel=1e-10)


def test_inter_normal_distance_is_zero_on_identical_meshes():
    verts, faces = sphere()
    v, f = t64(verts), torch.as_tensor(faces)
    got = inter_normal_distance(v, f, v, 3.0 * vertex_normals(v, f))  # gt normals need not be unit
    assert got.item() == pytest.approx(0.0, abs=1e-12)


SQUARE = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
SQUARE_FACES = torch.tensor([[0, 1, 2], [0, 2, 3]])


def test_intra_normal_flat_square_is_zero():
    assert intra_normal_consistency(t64(SQUARE), SQUARE_FACES).item() == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("theta", [math.pi / 3, math.pi / 2])
def test_intra_normal_folded_square_is_one_minus_cos_fold(theta):
    # Rotate vertex 3 by theta about the shared diagonal (0,0,0)-(1,1,0): its foot on the axis is
    # (0.5, 0.5, 0), the radial vector (-0.5, 0.5, 0), and axis x radial = (0, 0, 1/sqrt 2).
    folded = SQUARE.copy()
    folded[3] = (
        [0.5, 0.5, 0]
        + math.cos(theta) * np.array([-0.5, 0.5, 0])
        + math.sin(theta) * np.array([0, 0, 1 / math.sqrt(2)])
    )
    got = intra_normal_consistency(t64(folded), SQUARE_FACES)
    assert got.item() == pytest.approx(1 - math.cos(theta), rel=1e-10)


# ----------------------------------------------------------------------------- edge length

UNIT_TET = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
UNIT_TET_FACES = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def test_edge_length_unit_tetrahedron():
    # three edges of length 1 and three of length sqrt 2: mean squared length (3 + 6) / 6 = 1.5
    edges = unique_edges(UNIT_TET_FACES)
    assert edges.shape == (6, 2)
    assert edge_length(t64(UNIT_TET), edges).item() == pytest.approx(1.5)


def test_edge_length_bad_edges_raise():
    with pytest.raises(ValueError, match=r"edges: indices must lie in \[0, 4\)"):
        edge_length(t64(UNIT_TET), torch.tensor([[0, 4]]))


# ----------------------------------------------------------------------------- displacement


def square_displacement():
    """Only vertex 2 moves, by (0, 0, 1), on the split square (degrees 3, 2, 3, 2)."""
    d = np.zeros((4, 3))
    d[2] = [0, 0, 1]
    return t64(d)


def test_displacement_inverse_length_by_hand():
    # vertex 0: neighbours 1, 2, 3 at lengths 1, sqrt2, 1 -> w02 = (1/sqrt2) / (2 + 1/sqrt2) = 1/(2 sqrt2 + 1)
    # vertex 1: neighbours 0, 2 at length 1 -> w12 = 1/2; vertex 3 likewise; vertex 2: residual d2.
    expected = (1 / (2 * math.sqrt(2) + 1) ** 2 + 0.25 + 1.0 + 0.25) / 4
    got = displacement_regularisation(square_displacement(), t64(SQUARE), unique_edges(SQUARE_FACES))
    assert got.item() == pytest.approx(expected, rel=1e-12)


def test_displacement_uniform_by_hand():
    # uniform weights: w02 = 1/3, w12 = w32 = 1/2 -> (1/9 + 1/4 + 1 + 1/4) / 4
    expected = (1 / 9 + 0.25 + 1.0 + 0.25) / 4
    got = displacement_regularisation(
        square_displacement(), t64(SQUARE), unique_edges(SQUARE_FACES), weighting="uniform"
    )
    assert got.item() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("weighting", ["inverse_length", "uniform"])
def test_displacement_zero_for_translation(weighting):
    verts, faces = sphere()
    translation = t64(np.broadcast_to([0.3, -1.2, 2.0], verts.shape).copy())
    got = displacement_regularisation(translation, t64(verts), unique_edges(torch.as_tensor(faces)), weighting)
    assert got.item() == pytest.approx(0.0, abs=1e-24)


def test_displacement_weights_detached_by_default():
    verts, faces = sphere(seed=1)
    v = t64(verts).requires_grad_(True)
    d = t64(RNG.normal(size=verts.shape)).requires_grad_(True)
    edges = unique_edges(torch.as_tensor(faces))
    g_detached, g_disp = torch.autograd.grad(
        displacement_regularisation(d, v, edges), [v, d], allow_unused=True, materialize_grads=True
    )
    (g_attached,) = torch.autograd.grad(displacement_regularisation(d, v, edges, detach_weights=False), v)
    assert torch.count_nonzero(g_detached) == 0 and g_disp.abs().max() > 0
    assert torch.isfinite(g_attached).all() and g_attached.abs().max() > 0


def test_displacement_isolated_vertex_raises():
    with pytest.raises(ValueError, match="no neighbour"):
        displacement_regularisation(torch.zeros(3, 3), torch.rand(3, 3), torch.tensor([[0, 1]]))


# ----------------------------------------------------------------------------- gradients


def test_every_loss_has_correct_finite_gradients():
    verts, faces = sphere(subdivisions=1, seed=2)
    f = torch.as_tensor(faces)
    edges = unique_edges(f)
    gt, gt_faces = sphere(subdivisions=1, noise=0.1, seed=3)
    gt_v = t64(gt * 1.1)
    gt_n = vertex_normals(gt_v, torch.as_tensor(gt_faces))
    gt_w = t64(RNG.uniform(1, 5, size=len(gt)))
    logits_target = (t64(RNG.normal(size=(1, 1, 3, 3, 3))), t64(RNG.random((1, 1, 3, 3, 3)) > 0.5))
    losses = {
        "seg": (lambda x: bce_segmentation(x, logits_target[1]), logits_target[0]),
        "chamfer": (lambda v: curvature_weighted_chamfer(v, gt_v, gt_w), t64(verts)),
        "norm_inter": (lambda v: inter_normal_distance(v, f, gt_v, gt_n), t64(verts)),
        "norm_intra": (lambda v: intra_normal_consistency(v, f), t64(verts)),
        "edge": (lambda v: edge_length(v, edges), t64(verts)),
        "disp": (
            lambda d: displacement_regularisation(d, t64(verts), edges),
            t64(RNG.normal(size=verts.shape)),
        ),
    }
    for name, (fn, x) in losses.items():
        x = x.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(fn(x), x)
        assert torch.isfinite(grad).all() and grad.abs().max() > 0, name
        # finite differences; nearest-neighbour assignments do not change within eps
        assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-5, fast_mode=True), name


# ----------------------------------------------------------------------------- schedules


def test_schedule_values_at_known_steps():
    assert lambda_delay(3000) == pytest.approx(0.5)
    assert lambda_delay(3001) == pytest.approx(0.75)  # arctan(1) = pi/4
    assert lambda_delay(0) == pytest.approx(0.0, abs=2e-4)
    assert lambda_delay(1e12) == pytest.approx(1.0, abs=1e-9)
    assert lambda_decay(10000) == pytest.approx(0.5)
    assert lambda_decay(11000) == pytest.approx(0.25)
    assert lambda_decay(0) == pytest.approx(0.96827448, abs=1e-7)  # 0.5 + arctan(10)/pi
    assert lambda_decay(1e12) == pytest.approx(0.0, abs=1e-9)


def test_schedule_dataclass_and_config():
    assert Schedule(kind="constant", value=0.7)(123456) == 0.7
    short = Schedule.from_config({"kind": "delay", "center": 30, "scale": 0.01})
    assert short(30) == pytest.approx(0.5) and short(30.01) == pytest.approx(0.75)
    assert Schedule.from_config(2.0) == Schedule(kind="constant", value=2.0)
    assert Schedule(kind="decay", center=10, scale=1, value=4.0)(11) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="seg_schedule"):
        Schedule.from_config({"kind": "cosine"}, "seg_schedule")
    with pytest.raises(ValueError, match="unknown Schedule fields"):
        Schedule.from_config({"kind": "delay", "centre": 3})


# ----------------------------------------------------------------------------- composite


@pytest.fixture(scope="module")
def case():
    ref, faces = sphere(subdivisions=1, noise=0.0)
    f = torch.as_tensor(faces)
    gen = torch.Generator().manual_seed(0)
    steps = [t64(ref) * s + 0.02 * torch.randn(len(ref), 3, generator=gen, dtype=torch.float64) for s in (1.1, 1.2)]
    gt, gt_faces = sphere(subdivisions=2, noise=0.05, seed=5)
    gt_v = t64(gt * 1.25)
    return {
        "seg_logits": torch.randn(1, 1, 4, 4, 4, generator=gen, dtype=torch.float64),
        "seg_target": torch.rand(1, 1, 4, 4, 4, generator=gen) > 0.5,
        "meshes": steps,
        "faces": f,
        "edges": unique_edges(f),
        "face_pairs": face_pairs(f),
        "displacements": [steps[0] - t64(ref), steps[1] - steps[0]],
        "gt_verts": gt_v,
        "gt_normals": vertex_normals(gt_v, torch.as_tensor(gt_faces)),
        "gt_weights": t64(RNG.uniform(1, 5, size=len(gt))),
    }


def test_composite_weights_follow_paper_schedules():
    w = CompositeLoss().weights(3001)
    assert w["delay"] == pytest.approx(0.75)
    assert w["seg"] == pytest.approx(lambda_decay(3001)) and w["edge"] == pytest.approx(5.0 * lambda_decay(3001))
    w = CompositeLoss(lambda_seg=2.0).weights(11000)
    assert w["seg"] == pytest.approx(0.5) and w["edge"] == pytest.approx(1.25)
    assert (w["chamfer"], w["norm_inter"], w["norm_intra"], w["disp"]) == (1.0, 0.01, 0.001, 0.1)


def test_composite_total_matches_independent_sum(case):
    step = 5000
    total, terms, w = CompositeLoss()(step, **case)
    c = case
    per_step = {
        "chamfer": [curvature_weighted_chamfer(m, c["gt_verts"], c["gt_weights"]) for m in c["meshes"]],
        "norm_inter": [inter_normal_distance(m, c["faces"], c["gt_verts"], c["gt_normals"]) for m in c["meshes"]],
        "norm_intra": [intra_normal_consistency(m, c["faces"]) for m in c["meshes"]],
        "edge": [edge_length(m, c["edges"]) for m in c["meshes"]],
        "disp": [
            displacement_regularisation(d, m, c["edges"]) for d, m in zip(c["displacements"], c["meshes"], strict=True)
        ],
    }
    lam = {
        "chamfer": 1.0,
        "norm_inter": 0.01,
        "norm_intra": 0.001,
        "edge": 5.0 * lambda_decay(step),
        "disp": 0.1,
    }
    bracket = sum(lam[k] * sum(v).item() for k, v in per_step.items())  # summed over steps
    seg = bce_segmentation(c["seg_logits"], c["seg_target"]).item()
    expected = lambda_decay(step) * seg + lambda_delay(step) * bracket
    assert total.item() == pytest.approx(expected, rel=1e-10)
    for k, v in per_step.items():
        assert terms[k].item() == pytest.approx(sum(v).item(), rel=1e-12), k
    mean_total, mean_terms, _ = CompositeLoss(step_reduction="mean")(step, **case)
    assert mean_terms["edge"].item() == pytest.approx(terms["edge"].item() / 2, rel=1e-12)


def test_composite_total_displacement_regularised_once_at_final_mesh(case):
    total_disp = case["meshes"][-1] - case["meshes"][0]
    _, terms, _ = CompositeLoss()(100, **(case | {"displacements": total_disp}))
    expected = displacement_regularisation(total_disp, case["meshes"][-1], case["edges"])
    assert terms["disp"].item() == pytest.approx(expected.item(), rel=1e-12)


@pytest.mark.parametrize(
    "kwargs, changed",
    [
        ({"use_curvature": False}, {"chamfer"}),
        ({"displacement_weighting": "uniform"}, {"disp"}),
        ({"disp_reg": False}, {"disp"}),
        ({"seg_schedule": 1.0}, set()),
        ({"edge_schedule": {"kind": "constant", "value": 1.0}}, set()),
    ],
)
def test_composite_ablation_switches_change_only_their_term(case, kwargs, changed):
    step = 12000
    base_total, base_terms, base_w = CompositeLoss()(step, **case)
    total, terms, w = CompositeLoss(**kwargs)(step, **case)
    for name, value in base_terms.items():
        if name in changed:
            assert name not in terms or not torch.isclose(terms[name], value), name
        else:
            assert torch.equal(terms[name], value), name
    if kwargs.get("disp_reg") is False:
        assert "disp" not in terms and w["disp"] == 0.0
        removed = base_w["delay"] * base_w["disp"] * base_terms["disp"]
        assert total.item() == pytest.approx((base_total - removed).item(), rel=1e-10)
    if "seg_schedule" in kwargs:
        assert w["seg"] == 1.0 and base_w["seg"] == pytest.approx(lambda_decay(step))
    if "edge_schedule" in kwargs:
        assert w["edge"] == 5.0 and base_w["edge"] == pytest.approx(5.0 * lambda_decay(step))
    if kwargs.get("use_curvature") is False:
        classical = sum(
            curvature_weighted_chamfer(m, case["gt_verts"], torch.ones_like(case["gt_weights"])) for m in case["meshes"]
        )
        assert terms["chamfer"].item() == pytest.approx(classical.item(), rel=1e-12)


def test_composite_nan_names_term_and_steps(case):
    broken = case["meshes"][1].clone()
    broken[3, 0] = float("nan")
    with pytest.raises(LossNaNError, match=r"'chamfer'.*deformation step 1.*t=42") as info:
        CompositeLoss()(42, **(case | {"meshes": [case["meshes"][0], broken]}))
    assert isinstance(info.value, ValueError) and info.value.deformation_step == 1
    bad_normals = case["gt_normals"].clone()
    bad_normals[0] = float("inf")
    with pytest.raises(LossNaNError, match=r"'norm_inter'.*deformation step 0.*t=7"):
        CompositeLoss()(7, **(case | {"gt_normals": bad_normals}))
    bad_logits = case["seg_logits"].clone()
    bad_logits[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(LossNaNError, match=r"'seg'.*voxel segmentation.*t=9"):
        CompositeLoss()(9, **(case | {"seg_logits": bad_logits}))


def test_composite_gradients_finite(case):
    meshes = [m.clone().requires_grad_(True) for m in case["meshes"]]
    logits = case["seg_logits"].clone().requires_grad_(True)
    disps = [meshes[0] - meshes[0].detach().mean(0), meshes[1] - meshes[0]]
    total, _, _ = CompositeLoss()(4000, **(case | {"meshes": meshes, "seg_logits": logits, "displacements": disps}))
    grads = torch.autograd.grad(total, [*meshes, logits])
    assert all(torch.isfinite(g).all() and g.abs().max() > 0 for g in grads)


def test_composite_ground_truth_lists_average_samples(case):
    # two samples whose ground truths have different vertex counts
    gt2, gt2_faces = sphere(subdivisions=1, noise=0.05, seed=9)
    gt2_v = t64(gt2)
    gt2_n = vertex_normals(gt2_v, torch.as_tensor(gt2_faces))
    gt2_w = t64(RNG.uniform(1, 5, size=len(gt2)))
    loss = CompositeLoss()
    batched_meshes = [torch.stack([m, 0.9 * m]) for m in case["meshes"]]
    batched_disp = [torch.stack([d, 0.9 * d]) for d in case["displacements"]]
    _, terms, _ = loss(
        20000,
        **(
            case
            | {
                "meshes": batched_meshes,
                "displacements": batched_disp,
                "gt_verts": [case["gt_verts"], gt2_v],
                "gt_normals": [case["gt_normals"], gt2_n],
                "gt_weights": [case["gt_weights"], gt2_w],
            }
        ),
    )
    _, first, _ = loss(20000, **case)
    second_case = case | {
        "meshes": [0.9 * m for m in case["meshes"]],
        "displacements": [0.9 * d for d in case["displacements"]],
        "gt_verts": gt2_v,
        "gt_normals": gt2_n,
        "gt_weights": gt2_w,
    }
    _, second, _ = loss(20000, **second_case)
    for name in ("chamfer", "norm_inter", "norm_intra", "edge", "disp"):
        assert terms[name].item() == pytest.approx((first[name] + second[name]).item() / 2, rel=1e-12), name


def test_composite_accepts_batched_tensors_with_per_sample_weights(case):
    loss = CompositeLoss()
    two = {
        "meshes": [torch.stack([m, 0.9 * m]) for m in case["meshes"]],
        "displacements": [torch.stack([d, 0.9 * d]) for d in case["displacements"]],
        "gt_verts": torch.stack([case["gt_verts"]] * 2),
        "gt_normals": torch.stack([case["gt_normals"]] * 2),
    }
    _, stacked, _ = loss(300, **(case | two | {"gt_weights": torch.stack([case["gt_weights"]] * 2)}))
    _, listed, _ = loss(300, **(case | two | {"gt_weights": [case["gt_weights"]] * 2}))
    for name, value in stacked.items():
        assert listed[name].item() == pytest.approx(value.item(), rel=1e-12), name


def test_composite_bad_config_and_inputs_raise(case):
    with pytest.raises(ValueError, match="displacement_weighting"):
        CompositeLoss(displacement_weighting="cotangent")
    with pytest.raises(ValueError, match="gt_weights: required"):
        CompositeLoss()(0, **(case | {"gt_weights": None}))
    with pytest.raises(ValueError, match="displacements: expected one tensor"):
        CompositeLoss()(0, **(case | {"displacements": case["displacements"][:1]}))


# ---------------------------------------------------------------- part-aware Chamfer (issue 11)
def _octant(points: np.ndarray) -> np.ndarray:
    """Sub-region ids 1..4 by the quadrant of the azimuth about z."""
    return (np.floor((np.arctan2(points[:, 1], points[:, 0]) + np.pi) / (np.pi / 2)).astype(int) % 4) + 1


def test_part_chamfer_matches_brute_force_per_part_and_sees_sliding():
    from gnnreg.losses.chamfer import part_chamfer

    gt, _ = sphere(subdivisions=3, noise=0.0)
    gt_labels = _octant(gt)
    weights = RNG.uniform(1, 5, size=len(gt))
    pred, _ = sphere(subdivisions=2, noise=0.03, seed=2)
    pred_labels = _octant(pred)
    loss = part_chamfer(t64(pred), torch.as_tensor(pred_labels), t64(gt), torch.as_tensor(gt_labels), t64(weights))
    expected = []
    for k in range(1, 5):  # an independent brute-force evaluation of each part's weighted Chamfer
        p, g, w = pred[pred_labels == k], gt[gt_labels == k], weights[gt_labels == k]
        d = ((g[:, None, :] - p[None, :, :]) ** 2).sum(-1)
        expected.append((w * d.min(1)).mean() + (w[d.argmin(0)] * d.min(0)).mean())
    assert loss.item() == pytest.approx(np.mean(expected), rel=1e-10)
    # sliding: the same sphere turned by 45 degrees about z with its labels carried along has
    # almost no plain Chamfer, but every part now straddles two of the target's parts
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    turned = gt @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    ones = torch.ones(len(gt), dtype=torch.float64)
    plain = curvature_weighted_chamfer(t64(turned), t64(gt), ones).item()
    part = part_chamfer(t64(turned), torch.as_tensor(gt_labels), t64(gt), torch.as_tensor(gt_labels), ones).item()
    aligned = part_chamfer(t64(gt), torch.as_tensor(gt_labels), t64(gt), torch.as_tensor(gt_labels), ones).item()
    assert aligned == 0.0 and plain < 0.01 and part > 20 * plain
    with pytest.raises(ValueError, match="share no sub-region"):
        part_chamfer(t64(gt), torch.full((len(gt),), 7), t64(gt), torch.as_tensor(gt_labels), ones)


def test_part_chamfer_ignores_unlabelled_and_unshared_parts_and_has_the_per_part_gradient():
    from gnnreg.losses.chamfer import part_chamfer

    gt, _ = sphere(subdivisions=3, noise=0.0)
    gt_labels = _octant(gt)
    gt_labels[gt[:, 2] > 0.8] = 9  # a part only the ground truth has
    pred, _ = sphere(subdivisions=2, noise=0.05, seed=3)
    pred_labels = _octant(pred)
    pred_labels[pred[:, 2] < -0.8] = 0  # unlabelled vertices
    weights = RNG.uniform(1, 5, size=len(gt))
    x = t64(pred).requires_grad_()
    loss = part_chamfer(x, torch.as_tensor(pred_labels), t64(gt), torch.as_tensor(gt_labels), t64(weights))
    loss.backward()
    y = t64(pred).requires_grad_()  # the same loss as a loop of per-part curvature-weighted Chamfers
    loop = torch.stack([curvature_weighted_chamfer(y[torch.as_tensor(pred_labels == k)], t64(gt[gt_labels == k]),
                                                   t64(weights[gt_labels == k])) for k in range(1, 5)]).mean()
    loop.backward()
    assert loss.item() == pytest.approx(loop.item(), rel=1e-12)
    assert torch.allclose(x.grad, y.grad, rtol=1e-10, atol=1e-14)
    assert x.grad[torch.as_tensor(pred_labels == 0)].abs().max() == 0.0


def test_composite_part_term_is_off_by_default_and_adds_lambda_part_times_its_steps(case):
    from gnnreg.losses.chamfer import part_chamfer

    step = 5000
    labels = {"pred_labels": torch.as_tensor(_octant(case["meshes"][0].numpy())),
              "gt_labels": torch.as_tensor(_octant(case["gt_verts"].numpy()))}
    base_total, base_terms, _ = CompositeLoss()(step, **case, **labels)
    assert "part" not in base_terms  # the paper's loss: labels ignored
    total, terms, w = CompositeLoss(lambda_part=2.0)(step, **case, **labels)
    parts = [part_chamfer(m, labels["pred_labels"], case["gt_verts"], labels["gt_labels"], case["gt_weights"])
             for m in case["meshes"]]
    assert terms["part"].item() == pytest.approx(sum(parts).item(), rel=1e-12)
    expected = base_total.item() + lambda_delay(step) * 2.0 * sum(parts).item()
    assert total.item() == pytest.approx(expected, rel=1e-10) and w["part"] == 2.0
    with pytest.raises(ValueError, match="sub-region labels"):
        CompositeLoss(lambda_part=1.0)(step, **case)


@pytest.mark.parametrize("method", ["kdtree", "cdist"])
def test_same_label_nearest_is_the_nearest_of_each_label(method):
    """Both search paths of the part-aware Chamfer give, for every point, its nearest point of the
    same label in the other set (checked against a search per label)."""
    from scipy.spatial import cKDTree

    from gnnreg.losses.chamfer import same_label_nearest

    rng = np.random.default_rng(12)
    a, b = rng.normal(scale=20.0, size=(300, 3)), rng.normal(scale=20.0, size=(200, 3))
    la, lb = rng.integers(1, 6, 300), rng.integers(1, 6, 200)
    b_to_a, a_to_b = same_label_nearest(torch.as_tensor(a), torch.as_tensor(la), torch.as_tensor(b),
                                        torch.as_tensor(lb), method)
    for k in range(1, 6):
        ia, ib = np.flatnonzero(la == k), np.flatnonzero(lb == k)
        np.testing.assert_array_equal(b_to_a.numpy()[ib], ia[cKDTree(a[ia]).query(b[ib])[1]])
        np.testing.assert_array_equal(a_to_b.numpy()[ia], ib[cKDTree(b[ib]).query(a[ia])[1]])
