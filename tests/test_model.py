"""Tests for gnnreg.model: U-Net shapes, Eq. 3 sampling, Eq. 1 graph convolution, the assembled
network's zero-init, training signal, topology independence, batching and global pose."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from gnnreg.mesh import frames, topology
from gnnreg.model import (
    CNNGNN,
    GraphConvEq1,
    ResidualUNet3D,
    alphas_to_model,
    batched_vertex_normals,
    model_to_norm_for,
    params_to_matrix,
    sample_features,
)
from gnnreg.model.sampling import trilinear
from gnnreg.model.unet import ResidualBlock3D

torch.set_num_threads(2)


def _sphere(subdivisions: int, radius: float = 0.5):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.long)


def _tiny_net(**kw) -> CNNGNN:
    torch.manual_seed(0)
    args = dict(encoder_channels=(4, 8, 16), gnn_hidden=8, gnn_layers_per_step=2, steps=3,
                alphas=(-1.5, 0.0, 1.5), spacing_mm=1.5)
    args.update(kw)
    return CNNGNN(**args)


def _image(batch: int = 1, shape=(12, 14, 15), seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 1, *shape, generator=g)


def _randomise_heads(net: CNNGNN, scale: float = 0.05) -> None:
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for step in net.steps:
            for p in step.displacement_head.parameters():
                p.copy_(scale * torch.randn(p.shape, generator=g))


# ---------------------------------------------------------------- U-Net


@pytest.mark.parametrize("shape", [(16, 16, 16), (13, 17, 20), (9, 11, 7)])
def test_unet_shapes_any_size(shape):
    torch.manual_seed(0)
    net = ResidualUNet3D(encoder_channels=(4, 8, 16), deep_supervision=True)
    logits, feats, aux = net(torch.randn(2, 1, *shape))
    assert logits.shape == (2, 1, *shape)
    half = [math.ceil(s / 2) for s in shape]
    quarter = [math.ceil(s / 2) for s in half]
    assert [tuple(f.shape) for f in feats] == [(2, 16, *quarter), (2, 8, *half), (2, 4, *shape)]
    assert net.feature_channels == (16, 8, 4)
    assert [tuple(a.shape) for a in aux] == [(2, 1, *half)]


def test_unet_custom_decoder_and_bad_args():
    net = ResidualUNet3D(encoder_channels=(4, 8, 16, 32), decoder_channels=(12, 6, 3))
    logits, feats = net(torch.randn(1, 1, 10, 10, 10))
    assert [f.shape[1] for f in feats] == [32, 12, 6, 3] and logits.shape == (1, 1, 10, 10, 10)
    with pytest.raises(ValueError, match="decoder_channels"):
        ResidualUNet3D(encoder_channels=(4, 8, 16), decoder_channels=(8,))
    with pytest.raises(ValueError, match="norm"):
        ResidualUNet3D(norm="group")
    with pytest.raises(ValueError, match="input"):
        net(torch.randn(1, 10, 10, 10))


def test_residual_block_is_skip_plus_convs():
    """With the conv branch switched off (zero second-norm scale and shift) the block is
    LeakyReLU(skip(x)); with an identity skip that is LeakyReLU(x)."""
    torch.manual_seed(0)
    block = ResidualBlock3D(3, 3, norm="instance")
    with torch.no_grad():
        block.norm2.weight.zero_()
        block.norm2.bias.zero_()
    x = torch.randn(1, 3, 5, 5, 5)
    torch.testing.assert_close(block(x), torch.nn.functional.leaky_relu(x, 0.01))
    proj = ResidualBlock3D(3, 6, stride=2)
    assert proj(x).shape == (1, 6, 3, 3, 3)


# ---------------------------------------------------------------- sampling (Eq. 3)

SHAPE = (5, 6, 7)
SPACING = 1.5


def _index_map(channels_offset: float = 0.0) -> torch.Tensor:
    """A (1, 2, 5, 6, 7) map: channel 0 holds the voxel's flat index, channel 1 its negative."""
    flat = torch.arange(np.prod(SHAPE), dtype=torch.float64).reshape(SHAPE)
    return torch.stack([flat + channels_offset, -flat - channels_offset])[None]


def _model_point(ijk) -> torch.Tensor:
    xyz = frames.apply_affine(frames.model_frame(SHAPE, SPACING), np.asarray(ijk, dtype=np.float64))
    return torch.tensor(xyz, dtype=torch.float64).reshape(1, 1, 3)


def _flat(i, j, k) -> float:
    return float((i * SHAPE[1] + j) * SHAPE[2] + k)


def test_model_to_norm_independent_of_spacing():
    m2n = model_to_norm_for(SHAPE, torch.zeros(1, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(m2n, frames.model_to_normalised(SHAPE, 0.37), atol=1e-12)
    np.testing.assert_allclose(m2n, frames.model_to_normalised(SHAPE, 2.0), atol=1e-12)


def test_sampling_at_voxel_and_along_normal():
    m2n = model_to_norm_for(SHAPE, torch.zeros(1, dtype=torch.float64))
    v = _model_point((3, 2, 4))
    n = torch.tensor([[[0.0, 1.0, 0.0]]], dtype=torch.float64)  # model axis 1 = voxel axis j
    one_voxel = alphas_to_model([SPACING], SHAPE, SPACING)[0]
    np.testing.assert_allclose(one_voxel, 2.0 / (max(SHAPE) - 1))
    fmap = _index_map()
    out = sample_features([fmap], v, n, [0.0, one_voxel, -2 * one_voxel], m2n)
    assert out.shape == (1, 1, 6)
    expected = [sign * _flat(3, j, 4) for j in (2, 3, 0) for sign in (1, -1)]
    np.testing.assert_allclose(out[0, 0].numpy(), expected, atol=1e-9)


def test_sampling_is_trilinear_and_layout_alpha_major():
    m2n = model_to_norm_for(SHAPE, torch.zeros(1, dtype=torch.float64))
    a, b = _model_point((1, 4, 2)), _model_point((2, 5, 3))
    mid = (a + b) / 2  # centre of a voxel cube: mean of its 8 corners
    corners = [_flat(i, j, k) for i in (1, 2) for j in (4, 5) for k in (2, 3)]
    n = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64)
    one_voxel = alphas_to_model([SPACING], SHAPE, SPACING)[0]
    second = _index_map(channels_offset=1000.0)[:, :1]  # a second map, one channel
    out = sample_features([_index_map(), second], mid, n, [0.0, one_voxel], m2n)[0, 0].numpy()
    c0 = np.mean(corners)
    c1 = np.mean([_flat(i, j, k + 1) for i in (1, 2) for j in (4, 5) for k in (2, 3)])
    np.testing.assert_allclose(out, [c0, -c0, c0 + 1000, c1, -c1, c1 + 1000], atol=1e-9)


def test_sampling_border_padding_and_errors():
    m2n = model_to_norm_for(SHAPE, torch.zeros(1, dtype=torch.float64))
    far = _model_point((0, 0, -5))  # 5 voxels outside along k: clamps to voxel (0, 0, 0)
    out = sample_features([_index_map()], far, torch.zeros_like(far), [0.0], m2n)
    np.testing.assert_allclose(out[0, 0].numpy(), [0.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="alphas"):
        sample_features([_index_map()], far, far, [], m2n)
    with pytest.raises(ValueError, match="feature_maps"):
        sample_features([_index_map()[0]], far, far, [0.0], m2n)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_sampling_split_over_threads_matches_one_grid_sample(threads):
    """One crop's points are split into a chunk per thread (the CPU kernel parallelises over the
    batch only): the same values, and the same gradients for the map and the points."""
    gen = torch.Generator().manual_seed(0)
    fmap = torch.randn((1, 3, 7, 6, 5), generator=gen, dtype=torch.float64, requires_grad=True)
    grid = (torch.rand((1, 1, 301, 3, 3), generator=gen, dtype=torch.float64) * 2.4 - 1.2).requires_grad_()
    ref = torch.nn.functional.grid_sample(fmap, grid, mode="bilinear", padding_mode="border",
                                          align_corners=True)[:, :, 0].permute(0, 2, 3, 1)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = trilinear(fmap, grid)
    finally:
        torch.set_num_threads(before)
    assert out.shape == ref.shape == (1, 301, 3, 3)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    weights = torch.randn(ref.shape, generator=gen, dtype=torch.float64)
    expected = torch.autograd.grad((ref * weights).sum(), [fmap, grid])
    got = torch.autograd.grad((out * weights).sum(), [fmap, grid])
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- graph convolution (Eq. 1)

EDGES = [(0, 1), (1, 2), (2, 3), (0, 2)]  # node 2 has 3 neighbours, node 3 one


def _eq1_numpy(x, w0, b0, w1, b1, relu):
    nbrs = {i: set() for i in range(4)}
    for a, b in EDGES:
        nbrs[a].add(b)
        nbrs[b].add(a)
    out = np.zeros((4, w0.shape[0]))
    for i in range(4):
        s = w0 @ x[i] + b0 + sum(w1 @ x[j] + b1 for j in nbrs[i])
        out[i] = s / (1 + len(nbrs[i]))
    return np.maximum(out, 0) if relu else out


@pytest.mark.parametrize("relu", [True, False])
def test_graph_conv_matches_eq1(relu):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 3))
    w0, w1 = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    b0, b1 = rng.normal(size=5), rng.normal(size=5)
    conv = GraphConvEq1(3, 5, activation=relu).double()
    with torch.no_grad():
        for lin, w, b in ((conv.lin0, w0, b0), (conv.lin1, w1, b1)):
            lin.weight.copy_(torch.tensor(w))
            lin.bias.copy_(torch.tensor(b))
    e = torch.tensor(EDGES).T
    ei = torch.cat([e, e.flip(0)], dim=1)
    expected = _eq1_numpy(x, w0, b0, w1, b1, relu)
    if relu:
        assert (expected == 0).any() and (expected > 0).any()  # the activation matters here
    out = conv(torch.tensor(x), ei)
    np.testing.assert_allclose(out.detach().numpy(), expected, atol=1e-12)
    batched = conv(torch.tensor(np.stack([x, 2 * x])), ei).detach().numpy()
    np.testing.assert_allclose(batched[0], expected, atol=1e-12)
    np.testing.assert_allclose(batched[1], _eq1_numpy(2 * x, w0, b0, w1, b1, relu), atol=1e-12)


def test_graph_conv_zero_init_and_width_check():
    conv = GraphConvEq1(3, 2, activation=False, zero_init=True)
    ei = torch.tensor([[0, 1], [1, 0]])
    assert torch.equal(conv(torch.randn(2, 3), ei), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="input features"):
        conv(torch.randn(2, 4), ei)


# ---------------------------------------------------------------- network


def test_batched_normals_match_radial_and_per_sample():
    v, f = _sphere(2)
    batch = torch.stack([v, 2 * v + 0.1])
    n = batched_vertex_normals(batch, f)
    radial = v / v.norm(dim=-1, keepdim=True)
    assert (n[0] * radial).sum(-1).min() > 0.99
    torch.testing.assert_close(n[1], topology.vertex_normals(batch[1], f))


def test_zero_init_outputs_reference_mesh():
    net = _tiny_net()
    v, f = _sphere(1)
    out = net(_image(), v, f)
    assert out["seg_logits"].shape == (1, 1, 12, 14, 15)
    assert len(out["meshes"]) == 3 and out["global_affine"] is None
    for mesh in out["meshes"]:
        assert torch.equal(mesh, v[None])
    assert torch.equal(out["displacements"], torch.zeros(1, len(v), 3))


def test_one_training_step_moves_mesh_and_gradients_reach_all_modules():
    net = _tiny_net()
    v, f = _sphere(1)
    target = 1.3 * v
    image = _image()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)

    def chamfer(pred):
        d = torch.cdist(pred[0], target)
        return d.min(1).values.pow(2).mean() + d.min(0).values.pow(2).mean()

    loss = chamfer(net(image, v, f)["meshes"][-1])
    loss.backward()
    # Zero-init: only the displacement heads see a gradient at the very first step.
    assert net.steps[-1].displacement_head.lin0.weight.grad.abs().sum() > 0
    assert net.steps[0].convs[0].lin0.weight.grad.abs().sum() == 0
    opt.step()
    opt.zero_grad()

    out = net(image, v, f)
    assert out["displacements"].abs().max() > 1e-4
    torch.testing.assert_close(out["displacements"], out["meshes"][-1] - v[None])
    chamfer(out["meshes"][-1]).backward()
    for name, p in [("unet encoder", net.unet.encoder[0].conv1.weight),
                    ("unet bottleneck", net.unet.encoder[-1].conv2.weight),
                    ("gnn step 0", net.steps[0].convs[0].lin1.weight),
                    ("gnn step 1", net.steps[1].convs[-1].lin0.weight)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name



def test_normal_residual_moves_every_vertex_along_its_normal_only():
    """``residual: normal``: each step's displacement is the free one projected onto the vertex
    normals of the mesh it moves (the same heads give the free displacement's normal part)."""
    v, f = _sphere(2)
    image = _image()
    free, normal = _tiny_net(), _tiny_net(residual="normal")
    _randomise_heads(free)
    _randomise_heads(normal)
    out_free, out = free(image, v, f), normal(image, v, f)
    start = out["gnn_start"]
    d_free = out_free["meshes"][0] - start
    n = batched_vertex_normals(start, f)
    step = out["meshes"][0] - start
    assert step.abs().max() > 1e-3
    torch.testing.assert_close(step, (d_free * n).sum(-1, keepdim=True) * n)
    for before, after in zip(out["meshes"][:-1], out["meshes"][1:], strict=True):
        moved, n = after - before, batched_vertex_normals(before, f)
        tangential = moved - (moved * n).sum(-1, keepdim=True) * n
        assert tangential.abs().max() < 1e-6
    with pytest.raises(ValueError, match="residual"):
        _tiny_net(residual="tangent")

def test_any_topology_and_batch_matches_single_samples():
    net = _tiny_net()
    _randomise_heads(net)
    image = _image(batch=2)
    for subdivisions, n_verts in ((1, 42), (2, 162)):
        v, f = _sphere(subdivisions)
        with torch.no_grad():
            out = net(image, v, f)
            assert out["meshes"][-1].shape == (2, n_verts, 3)
            assert out["displacements"].abs().max() > 1e-4
            for b in range(2):
                single = net(image[b:b + 1], v, f)
                torch.testing.assert_close(single["displacements"][0], out["displacements"][b],
                                           atol=1e-5, rtol=1e-4)
        assert not torch.allclose(out["displacements"][0], out["displacements"][1])


def test_feature_levels_alphas_and_bad_input():
    net = _tiny_net(alphas=[0.0], feature_levels=[-1, 0])
    assert net.feature_levels == [0, 2]
    assert net.steps[0].cnn_channels == 16 + 4 and net.steps[1].gnn_channels == 8 + 3
    v, f = _sphere(1)
    with pytest.raises(ValueError, match="feature_levels"):
        _tiny_net(feature_levels=[3])
    with pytest.raises(ValueError, match="global_pose"):
        _tiny_net(global_pose="rigid")
    with pytest.raises(ValueError, match="image"):
        net(torch.randn(1, 12, 14, 15), v, f)
    with pytest.raises(ValueError, match="faces"):
        net(_image(), v, f + len(v))
    with pytest.raises(ValueError, match="verts"):
        net(_image(), v[:, :2], f)


# ---------------------------------------------------------------- global pose


def test_global_affine_identity_then_hand_set():
    net = _tiny_net(global_pose="affine")
    v, f = _sphere(1)
    out = net(_image(), v, f)
    torch.testing.assert_close(out["global_affine"], torch.eye(4)[None])
    assert len(out["meshes"]) == 4 and torch.equal(out["meshes"][0], v[None])

    a = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.0], [0.1, 0.0, 1.0]])
    t = np.array([0.05, -0.1, 0.2])
    with torch.no_grad():
        net.global_pose.mlp[-1].bias.copy_(torch.tensor(np.concatenate([(a - np.eye(3)).ravel(), t])))
    out = net(_image(), v, f)
    expected = v.double().numpy() @ a.T + t
    np.testing.assert_allclose(out["meshes"][0][0].detach().numpy(), expected, atol=1e-6)
    # The GNN steps are still zero, so the global stage is the whole displacement.
    np.testing.assert_allclose(out["displacements"][0].detach().numpy(), expected - v.numpy(), atol=1e-6)


def test_similarity_parameters():
    p = torch.tensor([[0.0, 0.0, math.pi / 2, math.log(2.0), 0.1, 0.2, 0.3]], dtype=torch.float64)
    m = params_to_matrix(p, "similarity")[0].numpy()
    rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(m[:3, :3], 2.0 * rz90, atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(m[3], [0, 0, 0, 1])
    np.testing.assert_allclose(params_to_matrix(torch.zeros(2, 7), "similarity").numpy(),
                               np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-7)
    with pytest.raises(ValueError, match="similarity"):
        params_to_matrix(torch.zeros(1, 12), "similarity")


# ---------------------------------------------------------------- classical pose stage (issue 11)


def test_identity_pose_is_bit_for_bit_the_paper_path_and_a_pose_moves_the_gnn_start():
    net = _tiny_net()
    _randomise_heads(net)
    v, f = _sphere(2)
    image = _image()
    plain = net(image, v, f)
    same = net(image, v, f, pose=torch.eye(4)[None])
    for a, b in zip(plain["meshes"], same["meshes"], strict=True):
        assert torch.equal(a, b)
    assert torch.equal(plain["displacements"], same["displacements"]) and plain["pose"] is None
    pose = torch.eye(4)[None].clone()
    pose[0, :3, :3] *= 1.2
    pose[0, :3, 3] = torch.tensor([0.1, -0.05, 0.02])
    seen = []
    out = net(image, v, f, pose=lambda logits: seen.append(logits.shape) or pose)
    assert seen == [plain["seg_logits"].shape]  # the callable gets the U-Net's logits
    torch.testing.assert_close(out["gnn_start"], 1.2 * v[None] + pose[0, :3, 3])
    # the correspondence is the composed map v -> A v + d(v)
    torch.testing.assert_close(out["displacements"], out["meshes"][-1] - v[None])


def _vertebra_like_mask(shape=(24, 24, 16), scale=(1.0, 1.0, 1.0), shift=(0.0, 0.0, 0.0)):
    """A binary mask of an asymmetric blob (a body plus a posterior bar), crop voxels."""
    i, j, k = np.meshgrid(*[np.arange(s, dtype=float) for s in shape], indexing="ij")
    c = (np.asarray(shape) - 1) / 2 + np.asarray(shift)
    x, y, z = ((i - c[0]) / scale[0], (j - c[1]) / scale[1], (k - c[2]) / scale[2])
    body = (x / 6.0) ** 2 + ((y - 2.0) / 5.0) ** 2 + (z / 4.0) ** 2 <= 1.0
    bar = (np.abs(x + 1.0) <= 1.6) & (y >= -9.0) & (y <= 0.0) & (np.abs(z - 1.0) <= 1.6)
    return body | bar


def test_the_pose_stage_fits_only_the_references_part_the_scan_holds():
    """The scan ends inside the target vertebra (its superior half is blank): told where the scan
    holds the crop, the pose stage fits the reference's part there and recovers the shift; not
    told, the reference's part beyond the scan's end pulls it towards the visible part."""
    from gnnreg.model.pose_stage import PoseStage, surface_from_logits

    crop, spacing = (24, 24, 16), 2.0
    ref_v, _ = surface_from_logits(_vertebra_like_mask(crop).astype(float) * 2 - 1, crop, spacing)
    target = _vertebra_like_mask(crop, shift=(1.0, -0.5, 0.5))
    known = np.ones(crop, np.float32)
    known[:, :, 8:] = 0.0
    t = lambda a: torch.from_numpy(np.asarray(a, np.float32))[None, None]  # noqa: E731
    stage = PoseStage("rigid").set_geometry(crop, spacing)
    surface = stage.predicted_targets(t(target * 2.0 - 1.0), known=t(known))[0]
    ref = torch.as_tensor(ref_v, dtype=torch.float32)
    half = 23 * spacing / 2  # model unit in mm
    told = stage(ref, [surface], [t(known)[0]]).affine[0].double().numpy()
    blind = stage(ref, [surface]).affine[0].double().numpy()
    shift = np.array([1.0, -0.5, 0.5]) * spacing
    assert np.linalg.norm(told[:3, 3] * half - shift) < 1.0  # half a voxel
    assert np.linalg.norm(blind[:3, 3] * half - shift) > 1.5


def test_pose_stage_fits_the_reference_to_a_predicted_surface_and_falls_back_on_an_empty_mask():
    from gnnreg.model.pose_stage import PoseStage, surface_from_logits

    crop, spacing = (24, 24, 16), 2.0
    ref_v, _ = surface_from_logits(_vertebra_like_mask(crop).astype(float) * 2 - 1, crop, spacing)
    target_mask = _vertebra_like_mask(crop, scale=(1.15, 1.15, 1.15), shift=(1.0, -0.5, 0.5))
    tgt_v, tgt_n = surface_from_logits(target_mask.astype(float) * 2 - 1, crop, spacing)
    stage = PoseStage("similarity").set_geometry(crop, spacing)
    result = stage(torch.as_tensor(ref_v, dtype=torch.float32), [(tgt_v, tgt_n), None])
    pose = result.affine.double().numpy()
    scale = np.linalg.det(pose[0, :3, :3]) ** (1 / 3)
    assert abs(scale - 1.15) < 0.05
    half = 23 * spacing / 2  # model unit in mm
    np.testing.assert_allclose(pose[0, :3, 3] * half, np.array([1.0, -0.5, 0.5]) * spacing, atol=0.6)
    np.testing.assert_array_equal(pose[1], np.eye(4))  # no surface: centre alignment
    assert result.describe()[0].startswith("pose similarity") and "no predicted surface" in result.describe()[1]
    with pytest.raises(ValueError, match="pose_init"):
        PoseStage("projective")


def test_training_poses_are_fitted_once_per_vertebra_and_carried_into_every_crop(phantom_root, tmp_path):
    """``pose_target: gt``: the first crop of a vertebra is fitted by ICP and the pose kept in world mm;
    a later crop of it (another random offset, rotated and scaled) gets that pose carried into its
    own model frame, which lands the reference where a fresh ICP of that crop does."""
    from data_modules import VertebraDataModule
    from data_modules.dataset import collate, crop_item
    from gnnreg.lightning_module import GNNRegModule

    dm = VertebraDataModule(root=str(phantom_root), cache_dir=str(tmp_path / "cache"), spacing=3.0,
                            crop_size=[32, 32, 22], margin=1, reference_vertices=0)
    dm.setup()
    module = GNNRegModule(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1,
                          alphas=[0.0], spacing_mm=3.0, pose_init="affine")
    module.set_data(dm)
    sample = dm.dataset_for("train").sample(0)
    rot = np.array([[np.cos(0.2), -np.sin(0.2), 0], [np.sin(0.2), np.cos(0.2), 0], [0, 0, 1]]) * 1.1
    first = collate([crop_item(sample, (32, 32, 22), 3.0, offset=np.array([1, -1, 0]))])
    later = collate([crop_item(sample, (32, 32, 22), 3.0, offset=np.array([-1, 1, 1]), augment=rot)])
    ref = module.reference
    stage = module.pose_stage
    stage.ground_truth_poses(ref, first)
    assert len(stage._ground_truth) == 1
    carried = stage.ground_truth_poses(ref, later)
    assert len(stage._ground_truth) == 1  # the same vertebra: no new fit
    fresh = module.pose_stage(ref.verts_model, [(later["verts"][0], later["normals"][0])])
    assert fresh.fits[0].stage == "affine" and carried.fits[0].stage == "affine"

    def posed(pose):
        return frames.apply_affine(pose[0].double().numpy(), ref.verts_model.double().numpy())

    half = frames.half_extent_mm((32, 32, 22), 3.0)
    gap_mm = np.linalg.norm(posed(carried.affine) - posed(fresh.affine), axis=1) * half
    assert gap_mm.mean() < 0.3 * 3.0 and gap_mm.max() < 3.0  # within a third of a voxel on average
    # and the carried pose is not simply the first crop's model-frame pose (the crops differ)
    moved_mm = np.linalg.norm(posed(carried.affine) - posed(stage.ground_truth_poses(ref, first).affine), axis=1) * half
    assert moved_mm.mean() > 3.0


def _assert_same_convolution(ref, fast, x):
    """``fast`` (with ``ref``'s weights) gives ``ref``'s outputs and gradients (input, weight,
    bias) on ``x``, to float rounding."""
    fast.load_state_dict(ref.state_dict())
    x_ref, x_fast = x.clone().requires_grad_(), x.clone().requires_grad_()
    y_ref, y_fast = ref(x_ref), fast(x_fast)
    assert y_fast.shape == y_ref.shape
    cotangent = torch.rand_like(y_ref)
    (y_ref * cotangent).sum().backward()
    (y_fast * cotangent).sum().backward()
    pairs = [(y_fast, y_ref), (x_fast.grad, x_ref.grad), (fast.weight.grad, ref.weight.grad)]
    if ref.bias is not None:
        pairs.append((fast.bias.grad, ref.bias.grad))
    for a, b in pairs:
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * float(b.abs().max()))


@pytest.mark.parametrize("depth", [28, 27])
def test_the_unets_split_convolution_equals_torchs_in_values_and_gradients(depth):
    """A single CPU volume that torch would convolve with its slow kernel is convolved as two
    depth halves with a halo, in one oneDNN batch: the same outputs and gradients (input, weight,
    bias) as ``nn.Conv3d`` to float rounding, for even and odd depths; a batch of two is left to torch."""
    from torch import nn

    from gnnreg.model.unet import Conv3d

    if not torch.backends.mkldnn.is_available():
        pytest.skip("no oneDNN in this torch build: nothing is split")
    torch.manual_seed(0)
    ref, split = nn.Conv3d(16, 16, 3, padding=1), Conv3d(16, 16, 3, padding=1)
    x = torch.rand(1, 16, depth, 28, 16)
    assert split._split_pays(x, split.weight, split.bias)
    assert not split._split_pays(torch.cat([x, x]), split.weight, split.bias)
    _assert_same_convolution(ref, split, x)


@pytest.mark.parametrize("stride, bias", [(1, True), (2, False)])
def test_the_unets_pointwise_convolution_is_the_matrix_product(stride, bias):
    """A 1 x 1 x 1 convolution on the CPU (skips, head) runs as ``W @ x`` on every stride-th
    voxel: the same outputs and gradients as ``nn.Conv3d``."""
    from torch import nn

    from gnnreg.model.unet import Conv3d

    torch.manual_seed(1)
    ref, fast = nn.Conv3d(8, 3, 1, stride=stride, bias=bias), Conv3d(8, 3, 1, stride=stride, bias=bias)
    x = torch.rand(2, 8, 11, 10, 9)
    assert fast._pointwise(x)
    _assert_same_convolution(ref, fast, x)


def _unet_forward_backward(net, x):
    """``net``'s logits and feature maps on ``x``, after back-propagating a loss of all of them."""
    logits, features = net(x)
    ((logits ** 2).mean() + sum((f ** 2).mean() for f in features)).backward()
    return logits, features


def test_the_unets_bfloat16_autocast_rounds_only_its_convolutions():
    """``precision="bf16"``: the same weights give the float32 U-Net's logits and feature maps to
    bfloat16 rounding (not bit for bit: the convolutions did run in bfloat16), returned as float32,
    and the parameters' gradients stay float32 and point the same way."""
    from gnnreg.model.unet import ResidualUNet3D

    torch.manual_seed(0)
    full = ResidualUNet3D(1, 1, (8, 16))
    half = ResidualUNet3D(1, 1, (8, 16), precision="bf16")
    half.load_state_dict(full.state_dict())
    x = torch.rand(1, 1, 16, 14, 12)
    (l32, f32), (l16, f16) = _unet_forward_backward(full, x), _unet_forward_backward(half, x)
    for a, b in [(l16, l32), *zip(f16, f32, strict=True)]:
        assert a.dtype == torch.float32 and a.shape == b.shape
        err = float((a - b).abs().max() / b.abs().max())
        assert 0 < err < 3e-2, err
    for p32, p16 in zip(full.parameters(), half.parameters(), strict=True):
        assert p16.grad.dtype == torch.float32
        cos = torch.nn.functional.cosine_similarity(p16.grad.flatten(), p32.grad.flatten(), dim=0)
        assert cos > 0.99, cos


def test_unet_precision_auto_follows_the_hardware_and_names_are_checked(monkeypatch):
    """``auto`` is bfloat16 only where the CPU computes it natively; ``32`` (also as a YAML number)
    never autocasts; an unknown name is refused, naming the option."""
    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.model import unet

    cpu = torch.device("cpu")
    monkeypatch.setattr(unet, "_cpu_has_bf16", lambda: False)
    assert unet.autocast_dtype("auto", cpu) is None
    assert unet.autocast_dtype("bf16", cpu) is torch.bfloat16
    monkeypatch.setattr(unet, "_cpu_has_bf16", lambda: True)
    assert unet.autocast_dtype("auto", cpu) is torch.bfloat16
    assert unet.autocast_dtype("32", cpu) is None
    module = GNNRegModule(encoder_channels=[4, 8], unet_precision=32)
    assert module.network.unet.precision == "32"
    assert module.hparams.network["init_args"]["unet_precision"] == 32
    assert GNNRegModule(encoder_channels=[4, 8], unet_precision="auto").network.unet.precision == "auto"
    with pytest.raises(ValueError, match="unet_precision"):
        GNNRegModule(encoder_channels=[4, 8], unet_precision="fp16")


def test_the_unets_channels_last_layout_gives_the_same_outputs_and_gradients():
    """``memory_format="channels_last"``: weights and activations with the channels innermost, the
    same logits, feature maps and parameter gradients as the contiguous U-Net to float rounding
    (float32), including the 1 x 1 x 1 skips and head as the matrix product on channels-last input."""
    from gnnreg.model.unet import ResidualUNet3D

    torch.manual_seed(0)
    plain = ResidualUNet3D(1, 1, (4, 8, 16))
    last = ResidualUNet3D(1, 1, (4, 8, 16), memory_format="channels_last")
    last.load_state_dict(plain.state_dict())
    assert last.encoder[1].conv1.weight.is_contiguous(memory_format=torch.channels_last_3d)
    assert not last.encoder[1].conv1.weight.is_contiguous()
    x = torch.rand(1, 1, 20, 18, 12)
    (l_plain, f_plain), (l_last, f_last) = _unet_forward_backward(plain, x), _unet_forward_backward(last, x)
    for a, b in [(l_last, l_plain), *zip(f_last, f_plain, strict=True)]:
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))
    # the scale of the gradients: the 1-channel skip's 1 x 1 x 1 weights feed an instance norm that
    # cancels their scale, so their gradient is float noise around 0 and only an absolute bound fits
    scale = max(float(p.grad.abs().max()) for p in plain.parameters())
    for (name, p), q in zip(plain.named_parameters(), last.parameters(), strict=True):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-5 * scale,
                                   msg=lambda m, name=name: f"{name}: {m}")
    with pytest.raises(ValueError, match="unet_memory_format"):
        ResidualUNet3D(1, 1, (4, 8), memory_format="nhwc")


@pytest.mark.parametrize("stride, bias", [(1, True), (2, False)])
def test_the_unets_pointwise_convolution_on_channels_last_input(stride, bias):
    """The matrix-product path of a 1 x 1 x 1 convolution on a channels-last volume (voxel rows
    times W^T): ``nn.Conv3d``'s outputs and gradients, and a channels-last result."""
    from torch import nn

    from gnnreg.model.unet import Conv3d

    torch.manual_seed(2)
    ref, fast = nn.Conv3d(8, 3, 1, stride=stride, bias=bias), Conv3d(8, 3, 1, stride=stride, bias=bias)
    x = torch.rand(1, 8, 11, 10, 9).contiguous(memory_format=torch.channels_last_3d)
    assert fast._pointwise(x)
    fast.load_state_dict(ref.state_dict())
    assert fast(x).is_contiguous(memory_format=torch.channels_last_3d)
    _assert_same_convolution(ref, fast, x)


def test_graph_conv_sparse_sum_equals_the_scatter_with_gradients():
    """The CPU's sparse-product neighbour sum against PyG's scatter: values and gradients, with a
    repeated and a one-way edge, unbatched and batched."""
    torch.manual_seed(0)
    ei = torch.tensor([[0, 1, 1, 2, 3, 3, 0], [1, 0, 2, 1, 0, 0, 3]])  # 3 -> 0 twice, 0 -> 3 once
    conv = GraphConvEq1(4, 5, activation=True).double()
    results = []
    for sparse in (True, False):
        conv.sparse = sparse
        conv.zero_grad()
        x = torch.randn(2, 4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1), requires_grad=True)
        out = conv(x, ei)
        single = conv(x[1], ei)
        (out * torch.arange(out.numel(), dtype=out.dtype).reshape(out.shape)).sum().backward()
        results.append((out.detach(), single.detach(), x.grad, conv.lin1.weight.grad.clone()))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    torch.testing.assert_close(results[0][1], results[0][0][1], rtol=0, atol=1e-12)
    assert results[0][2].abs().sum() > 0


def test_graph_conv_sparse_sum_across_inference_mode():
    """An edge_index made under inference mode (evaluation) and the same conv trained afterwards:
    the cached operator is rebuilt outside inference mode, so the backward works."""
    conv = GraphConvEq1(2, 3)
    with torch.inference_mode():
        ei = torch.tensor([[0, 1, 1, 2], [1, 0, 2, 1]])
        inferred = conv(torch.ones(3, 2), ei)
    x = torch.ones(3, 2, requires_grad=True)
    out = conv(x, ei)
    out.sum().backward()
    torch.testing.assert_close(out.detach(), inferred)
    assert x.grad is not None and conv.lin1.weight.grad.abs().sum() > 0
