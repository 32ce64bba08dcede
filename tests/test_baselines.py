"""Learning-based baselines and the method adapters: losses against numpy/scipy, dense-field point
transfer on known world-space maps, a few training steps of VoxelMorph and WeaklySup, the
DataModule/checkpoint wiring, and NiftyReg behind the evaluation interface (skipped without its
binaries)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.lib.stride_tricks import sliding_window_view
from scipy import ndimage
from scipy.spatial.transform import Rotation
from scipy.special import erf

from gnnreg.baselines import losses
from gnnreg.baselines.dense import DenseField, crop_to_world, identity_grid, warp
from gnnreg.baselines.methods import DenseFieldMethod, NiftyRegMethod
from gnnreg.baselines.module import load_dense_module
from gnnreg.baselines.reference_image import ReferenceImage
from gnnreg.baselines.voxelmorph import VoxelMorphModule
from gnnreg.baselines.weaklysup import WeaklySupModule
from gnnreg.evaluation.metrics import dice
from gnnreg.mesh import frames

pytestmark = pytest.mark.filterwarnings("ignore:monai.networks.blocks.Warp")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny convolutions: two OpenMP threads on a shared 2-core machine ran them 40x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def affine(axes, origin) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = axes, origin
    return m


def item(image: np.ndarray, crop2world: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """A crop_item-like dict: the crop's model_to_world is crop_to_world @ model_frame^-1."""
    shape = image.shape
    out = {"image": torch.as_tensor(image, dtype=torch.float32)[None],
           "model_to_world": torch.as_tensor(crop2world @ np.linalg.inv(frames.model_frame(shape, 2.0)))}
    if mask is not None:
        out["mask"] = torch.as_tensor(mask, dtype=torch.float32)[None]
    return out


def grid_world(crop2world: np.ndarray, shape) -> np.ndarray:
    return frames.voxel_to_world(crop2world, identity_grid(shape, dtype=torch.float64).permute(1, 2, 3, 0).numpy())


def field_for(world_map, fixed: np.ndarray, moving: np.ndarray, shape) -> torch.Tensor:
    """The voxel displacement u with M_m (x + u(x)) = world_map(M_f x)."""
    x = identity_grid(shape, dtype=torch.float64).permute(1, 2, 3, 0).numpy()
    target = frames.world_to_voxel(moving, world_map(frames.voxel_to_world(fixed, x)))
    return torch.from_numpy(target - x).permute(3, 0, 1, 2)


# --------------------------------------------------------------------------- frames


@pytest.mark.parametrize("spacing", [0.5, 2.0])
def test_crop_to_world_inverts_the_model_frame_at_any_spacing(spacing):
    shape = (12, 10, 8)
    c2w = affine(np.diag([spacing] * 3) @ Rotation.from_euler("z", 20, degrees=True).as_matrix(), [3.0, -4.0, 7.0])
    crop = {"image": torch.zeros(1, *shape),
            "model_to_world": torch.as_tensor(c2w @ np.linalg.inv(frames.model_frame(shape, spacing)))}
    np.testing.assert_allclose(crop_to_world(crop), c2w, atol=1e-12)


# --------------------------------------------------------------------------- losses


def test_dice_bce_ssd_match_numpy():
    rng = np.random.default_rng(0)
    p, t = rng.uniform(0.05, 0.95, (2, 1, 4, 5, 6)), (rng.uniform(size=(2, 1, 4, 5, 6)) > 0.5).astype(float)
    P, T = torch.from_numpy(p), torch.from_numpy(t)
    per_sample = [1 - 2 * (p[b] * t[b]).sum() / (p[b].sum() + t[b].sum()) for b in range(2)]
    assert float(losses.dice_loss(P, T, eps=0.0)) == pytest.approx(np.mean(per_sample), rel=1e-12)
    bce = -np.mean(t * np.log(p) + (1 - t) * np.log(1 - p))
    assert float(losses.bce_loss(P, T)) == pytest.approx(bce, rel=1e-9)
    assert float(losses.ssd_loss(P, T)) == pytest.approx(np.mean((p - t) ** 2), rel=1e-12)
    # identical hard masks: Dice loss 0
    assert float(losses.dice_loss(T, T)) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="dice_loss"):
        losses.dice_loss(P, T[:, :, :3])


def _ncc_numpy(a: np.ndarray, b: np.ndarray, win: int, eps: float) -> float:
    """Brute force over zero-padded windows: cc = cov^2 / (var_a var_b + eps) with n = win^3."""
    r = win // 2
    wa = sliding_window_view(np.pad(a, r), (win,) * 3)
    wb = sliding_window_view(np.pad(b, r), (win,) * 3)
    n = win**3
    sa, sb = wa.sum(axis=(-3, -2, -1)), wb.sum(axis=(-3, -2, -1))
    cross = (wa * wb).sum(axis=(-3, -2, -1)) - sa * sb / n
    va = (wa * wa).sum(axis=(-3, -2, -1)) - sa**2 / n
    vb = (wb * wb).sum(axis=(-3, -2, -1)) - sb**2 / n
    return 1.0 - float(np.mean(cross**2 / (va * vb + eps)))


def test_local_ncc_matches_brute_force_and_is_safe_on_flat_images():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(7, 6, 5)), rng.normal(size=(7, 6, 5))
    A, B = (torch.from_numpy(x)[None, None] for x in (a, b))
    assert float(losses.ncc_loss(A, B, window=3, eps=1e-5)) == pytest.approx(_ncc_numpy(a, b, 3, 1e-5), rel=1e-9)
    # a scaled image is perfectly correlated, cc ~ 1 in every window (zero padding scales too)
    assert float(losses.ncc_loss(A, 3 * A, window=3, eps=1e-9)) == pytest.approx(0.0, abs=1e-6)
    # flat images: windows inside the volume have zero variance (cc = 0 / eps = 0, not NaN);
    # only windows reaching the zero padding see structure
    flat = torch.full((1, 1, 10, 10, 10), 0.3, dtype=torch.float64, requires_grad=True)
    loss = losses.ncc_loss(flat, torch.full_like(flat, 0.7), window=3)
    loss.backward()
    expected = _ncc_numpy(np.full((10,) * 3, 0.3), np.full((10,) * 3, 0.7), 3, 1e-5)
    assert torch.isfinite(loss) and float(loss.detach()) == pytest.approx(expected, rel=1e-9)
    assert expected == pytest.approx(8**3 / 10**3, abs=1e-4)  # cc: 0 in the 8^3 flat windows, ~1 elsewhere
    assert torch.isfinite(flat.grad).all()
    assert float(flat.grad[0, 0, 2:-2, 2:-2, 2:-2].abs().max()) < 1e-20  # all their windows are flat
    with pytest.raises(ValueError, match="odd"):
        losses.ncc_loss(A, B, window=4)


def test_bending_energy_and_gradient_smoothness_of_polynomial_fields():
    a, b, c = 0.3, -0.7, 0.4
    i, j, k = identity_grid((9, 8, 7), dtype=torch.float64)
    u = torch.stack([a * i**2, b * i * j, c * k])[None]
    # u0_ii = 2a, u1_ij = b, u2 linear: (4a^2 + 2 b^2) / 3 components
    assert float(losses.bending_energy(u)) == pytest.approx((4 * a**2 + 2 * b**2) / 3, rel=1e-12)
    lin = torch.stack([c * i, torch.zeros_like(i), torch.zeros_like(i)])[None]
    assert float(losses.gradient_smoothness(lin)) == pytest.approx(c**2 / 9, rel=1e-12)
    r = np.random.default_rng(2).normal(size=(1, 3, 5, 6, 7))
    expected = np.mean([np.mean(np.diff(r, axis=d) ** 2) for d in (2, 3, 4)])
    assert float(losses.gradient_smoothness(torch.from_numpy(r))) == pytest.approx(expected, rel=1e-12)


def test_multiscale_labels_smooth_like_scipy():
    rng = np.random.default_rng(3)
    p, t = rng.uniform(size=(12, 11, 10)), (rng.uniform(size=(12, 11, 10)) > 0.6).astype(float)
    for sigma in (1.0, 2.0):
        ours = losses.gaussian_smooth(torch.from_numpy(p)[None, None], sigma)[0, 0].numpy()
        np.testing.assert_allclose(ours, ndimage.gaussian_filter(p, sigma, mode="constant", truncate=3.0), atol=1e-12)

    def dice_np(x, y):
        return 1 - 2 * (x * y).sum() / (x.sum() + y.sum())

    expected = np.mean([dice_np(p, t)] + [dice_np(*(ndimage.gaussian_filter(v, s, mode="constant", truncate=3.0)
                                                     for v in (p, t))) for s in (1.0, 2.0)])
    fn = losses.multiscale(losses.dice_loss, [0, 1, 2])
    ours = fn(torch.from_numpy(p)[None, None], torch.from_numpy(t)[None, None])
    assert float(ours) == pytest.approx(expected, rel=1e-6)


# --------------------------------------------------------------------------- dense fields

SHAPE = (14, 12, 10)
FIXED = affine(np.eye(3) * 2.0, [-40.0, 10.0, 100.0])


def test_warp_samples_the_moving_volume_at_x_plus_u():
    vol = torch.from_numpy(np.random.default_rng(4).normal(size=(1, 1, *SHAPE)))
    u = torch.zeros(1, 3, *SHAPE, dtype=torch.float64)
    u[:, 0], u[:, 2] = 1.0, -2.0
    out = warp(vol, u)
    np.testing.assert_allclose(out[0, 0, :-1, :, 2:].numpy(), vol[0, 0, 1:, :, :-2].numpy(), atol=1e-12)


def test_dense_field_carries_points_by_a_known_world_translation():
    t = np.array([3.0, -5.0, 2.5])
    moving = affine(np.eye(3) * 2.0, [-37.0, 6.0, 98.0])  # another crop position
    field = DenseField(field_for(lambda y: y + t, FIXED, moving, SHAPE), FIXED, moving)
    points = FIXED[:3, 3] + np.random.default_rng(5).uniform(4, 16, size=(20, 3))
    fwd = field.fixed_to_moving(points)
    np.testing.assert_allclose(fwd.points, points + t, atol=1e-9)
    back = field.moving_to_fixed(points + t)
    np.testing.assert_allclose(back.points, points, atol=1e-3)
    assert not fwd.outside_hull.any() and not back.outside_hull.any()
    assert field.fixed_to_moving(np.array([500.0, 0.0, 0.0])).outside_hull.all()


def test_dense_field_inverts_a_known_affine_map_and_warps_on_the_fixed_grid():
    A = 1.03 * Rotation.from_euler("xyz", [3, -2, 4], degrees=True).as_matrix()
    centre = grid_world(FIXED, SHAPE).reshape(-1, 3).mean(0)
    world_map = lambda y: (y - centre) @ A.T + centre + np.array([1.5, 2.0, -1.0])  # noqa: E731
    moving = affine(np.eye(3) * 2.0, FIXED[:3, 3] + np.array([2.0, -1.0, 3.0]))
    field = DenseField(field_for(world_map, FIXED, moving, SHAPE), FIXED, moving)
    points = centre + np.random.default_rng(6).uniform(-5, 5, size=(30, 3))
    np.testing.assert_allclose(field.fixed_to_moving(points).points, world_map(points), atol=1e-9)
    back = field.moving_to_fixed(world_map(points))
    np.testing.assert_allclose(back.points, points, atol=1e-3)
    assert not back.outside_hull.any()
    # a linear intensity in moving world coordinates is warped exactly (trilinear is exact)
    g = np.array([0.3, -0.2, 0.1])
    image = torch.from_numpy(grid_world(moving, SHAPE) @ g)[None]
    warped = field.warp(image)[0].numpy()
    expected = world_map(grid_world(FIXED, SHAPE)) @ g
    inner = (slice(3, -3),) * 3
    np.testing.assert_allclose(warped[inner], expected[inner], atol=1e-9)


# --------------------------------------------------------------------------- training


def blob_pair(shape=(12, 12, 12), shift=(2.0, -1.5, 1.0)):
    x = identity_grid(shape, dtype=torch.float32)
    c = torch.tensor([(n - 1) / 2 for n in shape]).reshape(3, 1, 1, 1)

    def blob(centre):
        r = ((x - centre) ** 2).sum(0).sqrt()
        return torch.sigmoid(4.0 - r)[None, None]

    moving = blob(c)
    fixed = blob(c + torch.tensor(shift).reshape(3, 1, 1, 1))
    return moving, (moving > 0.5).float(), fixed, (fixed > 0.5).float()


@pytest.mark.parametrize("make", [
    lambda: VoxelMorphModule(channels=[4, 8, 8, 8], unet_out_channels=8, final_conv_channels=[8],
                             spacing_mm=2.0, label_loss="bce", image_loss="ssd", lr=3e-3,
                             smooth_before_warp=True, label_scales=[1, 2]),
    lambda: WeaklySupModule(num_channel_initial=4, extract_levels=[0, 1], spacing_mm=2.0,
                            label_loss="dice", label_scales=[0, 1, 2], lambda_smooth=0.01, lr=3e-3),
], ids=["voxelmorph", "weaklysup"])
def test_modules_reduce_their_loss_on_a_shifted_pair(make):
    torch.manual_seed(0)
    module = make()
    moving, moving_mask, fixed, fixed_mask = blob_pair()
    opt = module.configure_optimizers()
    history = []
    for _ in range(20):
        loss, terms = module.loss_terms(moving, moving_mask, fixed, fixed_mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(terms["label"].detach()))
    assert history[-1] < 0.7 * history[0], history


def test_voxelmorph_as_configured_recovers_a_known_translation_in_a_few_dozen_steps():
    """Issue 15: VoxelMorph-Dice with the cpu profile's settings (configs/baselines/voxelmorph_dice.yaml:
    network, lr, integration, regulariser), trained on one pair whose fixed image is the moving one
    translated by t voxels, predicts u = -t (warped(x) = moving(x + u)) to within one voxel over the
    fixed object after 40 steps; at the start the field is the identity, |t| = 3 voxels off."""
    import yaml

    config = Path(__file__).resolve().parents[1] / "configs" / "baselines" / "voxelmorph_dice.yaml"
    init = yaml.safe_load(config.read_text())["model"]["init_args"]
    shape, t = (24, 24, 16), torch.tensor([2.0, -2.0, 1.0])
    x = identity_grid(shape, dtype=torch.float32)
    c = torch.tensor([(n - 1) / 2 for n in shape]).reshape(3, 1, 1, 1)

    def ball(centre):  # radius 5 voxels, a 1-voxel soft edge
        return torch.sigmoid(2.0 * (5.0 - ((x - centre) ** 2).sum(0).sqrt()))[None, None]

    moving, fixed = ball(c), ball(c + t.reshape(3, 1, 1, 1))
    moving_mask, fixed_mask = (moving > 0.5).float(), (fixed > 0.5).float()
    inside = fixed_mask[0, 0] > 0.5
    torch.manual_seed(0)
    module = VoxelMorphModule(spacing_mm=2.0, **init)

    def error() -> torch.Tensor:
        with torch.no_grad():
            return (module(moving, fixed)[0][:, inside] + t[:, None]).norm(dim=0)

    assert float(error().mean()) == pytest.approx(float(t.norm()), abs=0.01)
    opt = module.configure_optimizers()
    for _ in range(40):
        loss, _ = module.loss_terms(moving, moving_mask, fixed, fixed_mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    err = error()
    assert float(err.mean()) < 1.0 and float(err.quantile(0.9)) < 1.5, (float(err.mean()), float(err.max()))


def test_network_input_is_rescaled_to_the_unit_range_per_image():
    """VoxelMorph's preprocessing: each image is mapped to [0, 1] by its own min/max, so an affine
    change of one image's intensities (a CT window, a HU offset) leaves the field unchanged; with
    ``normalize_intensity=False`` it changes it."""
    torch.manual_seed(0)
    moving, _, fixed, _ = blob_pair()
    for flag in (True, False):
        torch.manual_seed(1)
        module = VoxelMorphModule(channels=[4, 8], unet_out_channels=4, final_conv_channels=[4], spacing_mm=2.0,
                                  integration_steps=0, normalize_intensity=flag)
        torch.nn.init.normal_(module.network.net[-1].final_conv_out.conv.weight, 0.0, 0.1)
        u = module(moving, fixed)
        u_scaled = module(0.3 * moving + 0.28, 1000.0 * fixed - 1024.0)
        if flag:
            scaled = module.intensity(0.3 * moving + 0.28)
            assert float(scaled.min()) == 0.0 and float(scaled.max()) == pytest.approx(1.0)
            torch.testing.assert_close(u_scaled, u, atol=1e-5, rtol=1e-4)
        else:
            assert (u_scaled - u).abs().max() > 1e-2
    flat = torch.full((1, 1, 4, 4, 4), 7.0)
    assert torch.equal(module.intensity(flat), flat) and torch.equal(
        VoxelMorphModule(channels=[4, 8], spacing_mm=2.0).intensity(flat), torch.zeros_like(flat))


def test_bce_of_a_warped_binary_mask_has_no_gradient_at_the_identity_unless_smoothed_before_the_warp():
    """Issue 15's diagnosis of VoxelMorph-BCE-SSD: at the identity (where training starts) the warped
    binary mask is exactly 0 or 1 everywhere, where the clamped BCE has zero derivative, so the label
    term gives the field no gradient at all (smoothing both labels after the warp, DeepReg's
    multi-scale form, does not change that at scale 0). With ``smooth_before_warp`` both masks are
    Gaussian-smoothed first: the gradient is non-zero and points towards the known translation."""
    _, moving_mask, _, fixed_mask = blob_pair(shape=(16, 16, 16), shift=(3.0, 0.0, 0.0))
    kw = dict(channels=[2, 2], unet_out_channels=2, final_conv_channels=[2], spacing_mm=2.0, label_loss="bce")
    plain = VoxelMorphModule(**kw)
    smoothed = VoxelMorphModule(smooth_before_warp=True, label_scales=[1, 2], **kw)

    def grad(module):
        u = torch.zeros(1, 3, 16, 16, 16, requires_grad=True)
        loss = module._label_term(moving_mask, u, fixed_mask)
        loss.backward()
        return u.grad[0]

    assert float(grad(plain).abs().max()) == 0.0
    g = grad(smoothed)
    # fixed = moving shifted by +3 voxels along axis 0: warped(x) = moving(x + u) needs u = (-3, 0, 0),
    # so the descent direction -g pulls the field to negative u_0, several times more than along the
    # other axes (not zero there: at integer positions grid_sample's derivative is one-sided)
    assert float(-g[0].sum()) < 0.0
    assert float(g[0].sum()) > 3.0 * max(float(g[1].sum().abs()), float(g[2].sum().abs()))
    # and along u_0 the smoothed loss is lowest at the true shift (BCE of soft labels has an entropy
    # floor, so not at 0)
    def loss_at(shift: float) -> float:
        u = torch.zeros(1, 3, 16, 16, 16)
        u[:, 0] = shift
        return float(smoothed._label_term(moving_mask, u, fixed_mask))

    losses_along = {s_: loss_at(s_) for s_ in (0.0, -1.0, -2.0, -3.0, -4.0)}
    assert min(losses_along, key=losses_along.get) == -3.0, losses_along
    assert losses_along[0.0] > losses_along[-1.0] > losses_along[-2.0] > losses_along[-3.0], losses_along


def test_intensity_window_maps_every_image_alike():
    """``intensity_window`` rescales by one fixed window for every image, where the per-image min/max
    depends on what else the crop holds (on the phantoms: 0.0 with air in the crop, 0.25 without):
    the same tissue value maps to the same network input in both crops."""
    module = VoxelMorphModule(channels=[2, 2], spacing_mm=2.0, intensity_window=[0.25, 0.75])
    with_air = torch.tensor([0.0, 0.35, 0.6]).reshape(1, 1, 3, 1, 1)
    without = torch.tensor([0.25, 0.35, 0.6]).reshape(1, 1, 3, 1, 1)
    torch.testing.assert_close(module.intensity(with_air)[0, 0, :, 0, 0], torch.tensor([0.0, 0.2, 0.7]))
    torch.testing.assert_close(module.intensity(without)[0, 0, 1:], module.intensity(with_air)[0, 0, 1:])
    minmax = VoxelMorphModule(channels=[2, 2], spacing_mm=2.0)
    assert abs(float(minmax.intensity(without)[0, 0, 1] - minmax.intensity(with_air)[0, 0, 1])) > 0.1
    for bad in ([0.5, 0.5], [0.1]):
        with pytest.raises(ValueError, match="intensity_window"):
            VoxelMorphModule(channels=[2, 2], intensity_window=bad)


def test_voxelmorph_init_keras_is_he_normal_and_torch_keeps_the_default():
    """``init="keras"``: the original VoxelMorph's he_normal (std sqrt(2 / fan_in), truncated at
    2 std, zero bias); ``"torch"``: torch's default (std 1 / sqrt(3 fan_in)); the output convolution
    is N(0, 1e-5) either way."""
    torch.manual_seed(0)
    for init, expected in (("keras", lambda fan: (2.0 / fan) ** 0.5), ("torch", lambda fan: (1.0 / (3 * fan)) ** 0.5)):
        module = VoxelMorphModule(channels=[16, 32, 32, 32], spacing_mm=2.0, init=init)
        out = module.network.net[-1].final_conv_out.conv
        convs = [c for c in module.network.modules() if isinstance(c, torch.nn.Conv3d) and c is not out]
        for conv in convs:
            w = conv.weight.detach()
            assert float(w.std()) == pytest.approx(expected(w[0].numel()), rel=0.1), (init, tuple(w.shape))
            if init == "keras":
                assert float(w.abs().max()) <= 2.0 * (2.0 / w[0].numel()) ** 0.5 / 0.8796 + 1e-6
                assert float(conv.bias.abs().max()) == 0.0
        assert float(out.weight.detach().std()) == pytest.approx(1e-5, rel=0.2)
    with pytest.raises(ValueError, match="init"):
        VoxelMorphModule(init="official")


def test_integration_downsize_integrates_the_velocity_at_a_coarser_grid():
    """VoxelMorph's ``int_downsize``: the velocity is resized by 1/k (values too), integrated and
    resized back. A smooth velocity integrates to nearly the same displacement as at full resolution
    (a constant one exactly, away from the zero-padded border); the output keeps the input's grid."""
    kw = dict(channels=[2, 2], unet_out_channels=2, final_conv_channels=[2], spacing_mm=2.0)
    full, coarse = VoxelMorphModule(**kw), VoxelMorphModule(integration_downsize=2, **kw)
    shape = (24, 20, 16)
    v = torch.zeros(1, 3, *shape)
    v[:, 0] = 0.8
    inner = (slice(None), slice(None), slice(6, -6), slice(6, -6), slice(6, -6))
    torch.testing.assert_close(coarse.to_displacement(v)[inner], v[inner], atol=1e-4, rtol=0)
    i, j, k = identity_grid(shape)
    smooth = torch.stack([torch.sin(i / 6.0), torch.cos(j / 5.0), 0.5 * torch.sin(k / 4.0 + 1.0)])[None]
    u_full, u_coarse = full.to_displacement(smooth), coarse.to_displacement(smooth)
    assert u_coarse.shape == smooth.shape
    assert float((u_coarse - u_full)[inner].abs().max()) < 0.05
    with pytest.raises(ValueError, match="integration_downsize"):
        VoxelMorphModule(integration_downsize=0, **kw)


def test_module_rejects_unknown_losses():
    with pytest.raises(ValueError, match="label_loss='mse'"):
        VoxelMorphModule(label_loss="mse")
    with pytest.raises(ValueError, match="both 'none'"):
        WeaklySupModule(label_loss="none", image_loss="none")


# --------------------------------------------------------------------------- adapters


def constant_field_module(u) -> VoxelMorphModule:
    """A VoxelMorph whose output convolution is zeroed and biased: the field is ``u`` everywhere."""
    module = VoxelMorphModule(channels=[2, 2], unet_out_channels=2, final_conv_channels=[2],
                              integration_steps=0, spacing_mm=2.0)
    out = module.network.net[-1].final_conv_out.conv
    with torch.no_grad():
        out.weight.zero_()
        out.bias.copy_(torch.tensor(u))
    return module


def test_dense_field_method_with_a_hand_set_field():
    u = np.array([1.0, -2.0, 0.5])  # voxels on the target grid: target x <-> reference x + u
    rng = np.random.default_rng(7)
    ref_c2w = affine(np.eye(3) * 2.0, [10.0, 20.0, 30.0])
    tgt_c2w = affine(np.eye(3) * 2.0, [-6.0, 4.0, 12.0])
    ref_mask = np.zeros(SHAPE)
    ref_mask[4:9, 3:8, 2:7] = 1
    ref_item = item(rng.uniform(size=SHAPE), ref_c2w, ref_mask)
    points = frames.voxel_to_world(ref_c2w, rng.uniform(3, 8, size=(5, 3)))
    module = constant_field_module(u)
    module.reference = ReferenceImage(ref_item["image"], ref_item["mask"], ref_c2w, ["SP", "VB"], points[:2],
                                      points, np.zeros((0, 3), int), None)
    target = item(rng.uniform(size=SHAPE), tgt_c2w, np.zeros(SHAPE))
    method = DenseFieldMethod(module)
    assert method.name == "VoxelMorph-BCE-SSD"
    out = method.reference_to_target(target)
    # reference point p -> target voxel M_r^-1 p - u
    expected = frames.voxel_to_world(tgt_c2w, frames.world_to_voxel(ref_c2w, points) - u)
    np.testing.assert_allclose(out.reference_vertices, expected, atol=1e-4)
    np.testing.assert_allclose(out.transfer(points[:2]).points, expected[:2], atol=1e-4)
    assert out.mask.shape == SHAPE and out.mask.dtype == bool
    # target voxel x shows reference voxel x + u: the box moves by -u = (-1, +2, -0.5) -> (3:8, 5:10, ~1.5:6.5)
    box = np.zeros(SHAPE, bool)
    box[3:8, 5:10, 2:6] = True
    assert dice(out.mask, box) > 0.85
    # pairwise source -> target: fixed = source, so p -> M_t (M_s^-1 p + u), no inversion
    pair = DenseFieldMethod(module).pairwise(ref_item, target)
    np.testing.assert_allclose(pair(points).points,
                               frames.voxel_to_world(tgt_c2w, frames.world_to_voxel(ref_c2w, points) + u), atol=1e-6)


def test_validation_scores_centre_alignment_with_the_zero_field():
    """``evaluate_item(centre=True)`` scores no registration (the same voxel of both centred crops),
    whatever the network predicts: the floor the convergence figure draws."""
    u = np.array([2.0, 0.0, 0.0])
    ref_c2w, tgt_c2w = affine(np.eye(3) * 2.0, [10.0, 20.0, 30.0]), affine(np.eye(3) * 2.0, [-6.0, 4.0, 12.0])
    ref_mask, tgt_mask = np.zeros(SHAPE), np.zeros(SHAPE)
    ref_mask[4:9, 3:8, 2:7] = 1
    tgt_mask[2:7, 3:8, 2:7] = 1  # the reference box moved by -u: the field u registers it exactly
    ref_item, target = item(np.zeros(SHAPE), ref_c2w, ref_mask), item(np.zeros(SHAPE), tgt_c2w, tgt_mask)
    ref_vox = np.array([[5.0, 5.0, 4.0], [7.0, 4.0, 3.0]])
    module = constant_field_module(u)
    module.reference = ReferenceImage(ref_item["image"], ref_item["mask"], ref_c2w, ["SP", "VB"],
                                      frames.voxel_to_world(ref_c2w, ref_vox), None, None, None)
    target["targets"] = torch.from_numpy(frames.voxel_to_world(tgt_c2w, ref_vox - u))
    target["target_names"] = ["SP", "VB"]
    registered, centre = module.evaluate_item(target), module.evaluate_item(target, centre=True)
    assert registered["dice"] == pytest.approx(1.0) and registered["tre_reference"] == pytest.approx(0.0, abs=1e-3)
    assert centre["dice"] == pytest.approx(dice(ref_mask > 0.5, tgt_mask > 0.5))
    assert centre["tre_reference"] == pytest.approx(2.0 * np.linalg.norm(u))  # 2 mm voxels


@pytest.fixture(scope="module")
def datamodule(phantom_root, tmp_path_factory):
    from data_modules import VertebraDataModule

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the cpu profile's reference size: the reference drawn here (phantom_005 L3, bounding-box
        # centred) has a genus-3 surface at 2 mm (Euler number -4), which the quadric decimation
        # cannot take below about 1000 vertices as a closed manifold
        dm = VertebraDataModule(root=str(phantom_root), cache_dir=str(tmp_path_factory.mktemp("cache")),
                                reference_vertices=1500)
        dm.setup("fit")
    return dm


def test_module_trains_on_the_datamodule_and_its_checkpoint_rebuilds_the_method(datamodule, tmp_path):
    import lightning as L

    torch.manual_seed(0)
    module = VoxelMorphModule(channels=[4, 8, 8, 8], unet_out_channels=8, final_conv_channels=[8],
                              spacing_mm=datamodule.preprocess.spacing, lr=1e-3)
    trainer = L.Trainer(max_steps=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1,
                        accelerator="cpu", default_root_dir=str(tmp_path))
    # the untrained field is ~0 (output weights ~1e-5): the reference voxel grid maps onto the
    # target's, so TRE and Dice are those of the crops' voxel correspondence
    metrics = trainer.validate(module, datamodule=datamodule, verbose=False)[0]
    ref, tgt = datamodule.reference_mesh, datamodule.val_dataloader().dataset[0]
    ref_item = datamodule.reference_item()
    moved = frames.apply_affine(crop_to_world(tgt) @ np.linalg.inv(crop_to_world(ref_item)),
                                np.stack([ref.targets[n] for n in tgt["target_names"]]))
    tre = np.linalg.norm(moved - tgt["targets"].numpy(), axis=1).mean()
    assert metrics["val/tre_reference"] == pytest.approx(tre, abs=0.02)
    assert metrics["val/dice"] == pytest.approx(dice(ref_item["mask"][0] > 0.5, tgt["mask"][0] > 0.5), abs=0.01)
    trainer.fit(module, datamodule=datamodule)
    assert trainer.global_step == 2
    path = tmp_path / "vm.ckpt"
    trainer.save_checkpoint(path)
    loaded = load_dense_module(path)
    assert isinstance(loaded, VoxelMorphModule) and loaded.hparams.channels == [4, 8, 8, 8]
    torch.testing.assert_close(loaded.state_dict(), module.state_dict())
    torch.testing.assert_close(loaded.reference.image, ref_item["image"])
    np.testing.assert_allclose(loaded.reference.verts_world, ref.verts)
    out = DenseFieldMethod(loaded).reference_to_target(tgt)
    assert out.mask.shape == tuple(tgt["mask"].shape[1:]) and out.reference_vertices.shape == ref.verts.shape
    assert np.isfinite(out.reference_vertices).all()


# --------------------------------------------------------------------------- NiftyReg


def phantom_crop(c2w: np.ndarray, shape, shift) -> tuple[np.ndarray, np.ndarray]:
    """A blurred box with off-centre blobs in world mm, its content moved by ``shift``."""
    x = grid_world(c2w, shape) - shift
    lo, hi = np.array([-12.0, -9.0, -10.0]), np.array([10.0, 11.0, 8.0])
    box = np.prod([0.5 * (erf((x[..., a] - lo[a]) / 2) - erf((x[..., a] - hi[a]) / 2)) for a in range(3)], axis=0)
    value = box + sum(np.exp(-0.5 * (((x - m) / 4.0) ** 2).sum(-1)) for m in ([6, -4, 3], [-5, 5, -4], [2, 7, 6]))
    return value, box > 0.5


def test_niftyreg_method_carries_reference_targets_on_a_shifted_pair(niftyreg_binaries, tmp_path):
    shape, t = (32, 32, 32), np.array([4.0, -2.0, 2.0])
    ref_c2w = affine(np.eye(3) * 2.0, [-31.0, -31.0, -31.0])
    # the target crop sits elsewhere, a whole number of voxels from the shifted reference grid so
    # that a nearest-neighbour resample of the reference mask can reproduce the target's exactly
    tgt_c2w = affine(np.eye(3) * 2.0, [-29.0, -35.0, -27.0])
    ref_img, ref_mask = phantom_crop(ref_c2w, shape, np.zeros(3))
    tgt_img, tgt_mask = phantom_crop(tgt_c2w, shape, t)
    points = np.random.default_rng(8).uniform([-8, -5, -6], [6, 7, 4], size=(12, 3))
    ref_item = item(ref_img, ref_c2w, ref_mask)
    reference = ReferenceImage(ref_item["image"], ref_item["mask"], ref_c2w, [], None, points)
    method = NiftyRegMethod(reference, workdir=tmp_path, extra_args=("-ln", "2", "-maxit", "100"))
    assert method.version() and method.name == "NiftyReg-SSD"
    out = method.reference_to_target(item(tgt_img, tgt_c2w, tgt_mask))
    error = np.linalg.norm(out.reference_vertices - (points + t), axis=1)
    assert error.max() < 1.5, error
    assert out.mask.shape == shape and dice(out.mask, tgt_mask) > 0.9
    assert dice(ref_mask, tgt_mask) < 0.85  # the registration did the work
    back = method.pairwise(item(tgt_img, tgt_c2w), ref_item)(points + t)
    assert np.linalg.norm(back.points - points, axis=1).max() < 1.5
    assert not back.outside_hull.any()
    assert not any(tmp_path.iterdir())  # the temporary folders are gone
    # without a reference (benchmarks/real_ct.py's pairs): pairwise only, the same map
    alone = NiftyRegMethod(None, workdir=tmp_path, extra_args=("-ln", "2", "-maxit", "100"))
    again = alone.pairwise(item(tgt_img, tgt_c2w), ref_item)(points + t)
    np.testing.assert_allclose(again.points, back.points, atol=1e-6)
    with pytest.raises(ValueError, match="pairwise only"):
        alone.reference_to_target(item(tgt_img, tgt_c2w, tgt_mask))


# --------------------------------------------------------------------------- affine pre-alignment


def similarity_map(angles_deg, scale: float, t) -> np.ndarray:
    """4x4 world map y = scale R x + t."""
    return affine(scale * Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix(), t)


def test_dense_field_composes_the_pre_alignment_voxel_map_after_the_displacement():
    """fixed voxel x -> moving voxel V (x + u(x)): points both ways and the warp of a linear image."""
    from gnnreg.baselines.prealign import voxel_map

    moving = affine(np.eye(3) * 2.0, FIXED[:3, 3] + np.array([5.0, -3.0, 2.0]))
    centre = grid_world(FIXED, SHAPE).reshape(-1, 3).mean(0)
    world = affine(np.eye(3), centre) @ similarity_map([4, -3, 2], 1.04, [1.0, -0.5, 2.0]) @ affine(np.eye(3), -centre)
    V = voxel_map(world, FIXED, moving)
    t_vox = np.array([0.5, -0.25, 0.75])
    u = torch.from_numpy(np.broadcast_to(t_vox[:, None, None, None], (3, *SHAPE)).copy())
    field = DenseField(u, FIXED, moving, V)
    expected_map = lambda p: frames.apply_affine(world, p + FIXED[:3, :3] @ t_vox)  # noqa: E731
    points = centre + np.random.default_rng(9).uniform(-5, 5, size=(25, 3))
    np.testing.assert_allclose(field.fixed_to_moving(points).points, expected_map(points), atol=1e-9)
    back = field.moving_to_fixed(expected_map(points))
    np.testing.assert_allclose(back.points, points, atol=1e-3)
    assert not back.outside_hull.any()
    g = np.array([0.2, 0.1, -0.3])
    image = torch.from_numpy(grid_world(moving, SHAPE) @ g)[None]
    warped = field.warp(image)[0].numpy()
    inner = (slice(4, -4),) * 3
    np.testing.assert_allclose(warped[inner], (expected_map(grid_world(FIXED, SHAPE)) @ g)[inner], atol=1e-9)
    # the batched warp the training step uses is the same resampling
    batched = warp(image[None], u[None], affine=torch.from_numpy(V)[None])[0, 0].numpy()
    np.testing.assert_allclose(batched, warped, atol=1e-12)
    with pytest.raises(ValueError, match="affine must be"):
        warp(image[None], u[None], affine=torch.eye(4)[None].repeat(2, 1, 1))


def test_voxel_maps_of_a_batch_reuse_each_samples_world_affine_for_shifted_crops(monkeypatch):
    """One reg_aladin run per sample: its world affine serves every randomly shifted crop of it, and
    each crop's voxel map is M_ref^-1 A_w M_crop."""
    import gnnreg.baselines.prealign as prealign

    world = similarity_map([5, 0, -4], 1.1, [2.0, 1.0, -3.0])
    calls = []
    monkeypatch.setattr(prealign, "aladin_affine", lambda fixed, moving, **kw: calls.append(fixed["case"]) or world)
    monkeypatch.setattr(prealign.nr, "niftyreg_version", lambda: "test")
    module = VoxelMorphModule(channels=[4, 8], unet_out_channels=4, final_conv_channels=[4], spacing_mm=2.0,
                              pre_align="affine")
    ref_c2w = affine(np.eye(3) * 2.0, [-40.0, 3.0, 7.0])
    module.reference = ReferenceImage(torch.zeros(1, *SHAPE), torch.zeros(1, *SHAPE), ref_c2w)
    crops = [affine(np.eye(3) * 2.0, FIXED[:3, 3] + 2.0 * np.array(s)) for s in ([2, 0, 0], [1, -2, 0], [0, 1, 1])]
    batches = [{"image": torch.zeros(2, 1, *SHAPE), "mask": torch.zeros(2, 1, *SHAPE),
                "model_to_world": torch.stack([item(np.zeros(SHAPE), c, None)["model_to_world"] for c in (c2w, FIXED)]),
                "case": ["a", "b"], "vertebra": ["L3", "L3"]} for c2w in crops]
    for batch, c2w in zip(batches, crops, strict=True):
        maps = module._voxel_maps(module._batch_items(batch), module.reference.item()).double().numpy()
        for m, crop in zip(maps, (c2w, FIXED), strict=True):
            np.testing.assert_allclose(m, np.linalg.inv(ref_c2w) @ world @ crop, atol=1e-4)
    assert calls == ["a", "b"]
    # without pre-alignment: no map and no run
    plain = VoxelMorphModule(channels=[4, 8], unet_out_channels=4, final_conv_channels=[4], spacing_mm=2.0)
    plain.reference = module.reference
    assert plain._voxel_maps(plain._batch_items(batches[0]), plain.reference.item()) is None
    with pytest.raises(ValueError, match="pre_align"):
        VoxelMorphModule(spacing_mm=2.0, pre_align="rigid")


def moved_phantom(c2w: np.ndarray, shape, world_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`phantom_crop`'s content carried by the world map y = world_map x."""
    y = grid_world(c2w, shape)
    x = frames.apply_affine(np.linalg.inv(world_map), y)
    lo, hi = np.array([-12.0, -9.0, -10.0]), np.array([10.0, 11.0, 8.0])
    box = np.prod([0.5 * (erf((x[..., a] - lo[a]) / 2) - erf((x[..., a] - hi[a]) / 2)) for a in range(3)], axis=0)
    value = box + sum(np.exp(-0.5 * (((x - m) / 4.0) ** 2).sum(-1)) for m in ([6, -4, 3], [-5, 5, -4], [2, 7, 6]))
    return value, box > 0.5


def test_aladin_pre_alignment_recovers_a_known_affine_and_the_untrained_network_keeps_it(niftyreg_binaries,
                                                                                         tmp_path):
    """reg_aladin's matrix, taken back from the centred frames, is the world map between the crops
    (a known rotation, scaling and shift, crops cut at different world positions); the cache reads it
    back from disk without a new run; a pre-aligned VoxelMorph whose network is still the identity
    registers through exactly that map."""
    from gnnreg.baselines.prealign import AffineCache

    shape = (32, 32, 32)
    truth = similarity_map([6, -4, 3], 1.06, [3.0, -2.0, 2.0])
    fixed_c2w = affine(np.eye(3) * 2.0, [-29.0, -33.0, -31.0])
    moving_c2w = affine(np.eye(3) * 2.0, [-27.0, -32.0, -26.0])
    f_img, f_mask = moved_phantom(fixed_c2w, shape, np.eye(4))
    m_img, m_mask = moved_phantom(moving_c2w, shape, truth)
    fixed, moving = item(f_img, fixed_c2w, f_mask), item(m_img, moving_c2w, m_mask)
    cache = AffineCache(tmp_path / "prealign")
    found = cache.get(fixed, moving)  # NiftyReg's defaults
    again = AffineCache(tmp_path / "prealign")
    np.testing.assert_array_equal(again.get(fixed, moving), found)
    assert (cache.runs, again.runs) == (1, 0) and len(list((tmp_path / "prealign").iterdir())) == 1
    points = np.random.default_rng(10).uniform([-10, -8, -8], [8, 9, 6], size=(30, 3))
    error = np.linalg.norm(frames.apply_affine(found, points) - frames.apply_affine(truth, points), axis=1)
    assert error.max() < 1.0, error  # half a voxel

    torch.manual_seed(0)
    module = VoxelMorphModule(channels=[4, 8], unet_out_channels=4, final_conv_channels=[4], spacing_mm=2.0,
                              pre_align="affine").eval()
    module.pre_align_cache = cache
    field = module.register(moving, fixed)
    assert cache.runs == 1
    np.testing.assert_allclose(field.fixed_to_moving(points).points, frames.apply_affine(found, points), atol=0.05)
    warped = field.warp(moving["mask"])[0].numpy() > 0.5
    assert dice(warped, f_mask) > 0.93 > dice(m_mask, f_mask) + 0.1
