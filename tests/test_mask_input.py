"""The mask-conditioned model's input: the corruptions of real segmenters (each kind, seeded),
dropout within a field of view, the assembled channels, and the model's image-only result without a mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from data_modules import mask_corruption as mc
from gnnreg.model.inputs import assemble, given_mask, input_channels


def vertebra_like(shape=(40, 40, 24)) -> tuple[np.ndarray, np.ndarray]:
    """A body (ellipsoid) with a posterior spinous process and two transverse processes, and a
    CT-like image: bright bone in the mask and in the neighbours' slabs above and below it."""
    x, y, z = np.indices(shape, dtype=np.float64)
    c = (np.asarray(shape) - 1) / 2
    body = ((x - c[0]) / 8) ** 2 + ((y - c[1] - 6) / 7) ** 2 + ((z - c[2]) / 6) ** 2 <= 1
    spinous = (np.abs(x - c[0]) <= 1.5) & (y >= c[1] - 16) & (y <= c[1]) & (np.abs(z - c[2]) <= 2)
    transverse = (np.abs(x - c[0]) <= 16) & (np.abs(y - c[1] + 1) <= 1.5) & (np.abs(z - c[2]) <= 1.5)
    mask = body | spinous | transverse
    image = np.where(mask, 0.6, 0.3).astype(np.float32)
    neighbour = np.where(body[:, :, int(c[2])][:, :, None], 0.6, 0.3)  # the bodies above and below
    image[:, :, : int(c[2]) - 6] = neighbour
    image[:, :, int(c[2]) + 7:] = neighbour
    return mask, image


def rng(seed=0):
    return np.random.default_rng(seed)


def test_each_corruption_is_seeded_and_does_what_it_says():
    mask, image = vertebra_like()
    n = mask.sum()
    for name, fn in [("jitter", lambda m, r: mc.jitter_boundary(m, r)),
                     ("erode_dilate", lambda m, r: mc.erode_or_dilate(m, r)),
                     ("lose_tip", lambda m, r: mc.lose_tip(m, r, 2.0)),
                     ("leak", lambda m, r: mc.leak(m, image, r)),
                     ("holes", lambda m, r: mc.punch_holes(m, r)),
                     ("coarsen", lambda m, r: mc.coarsen(m, r, 1.0, (2.0, 3.0)))]:
        a, b, other = fn(mask, rng(3)), fn(mask, rng(3)), fn(mask, rng(4))
        np.testing.assert_array_equal(a, b, err_msg=name)  # same seed, same mask
        assert a.dtype == bool and a.shape == mask.shape, name
        assert (a != mask).any(), f"{name} left the mask unchanged"
        dice = 2 * (a & mask).sum() / (a.sum() + n)
        assert dice > 0.6, f"{name}: Dice {dice:.2f} -- a corruption, not a different mask"
        if name != "erode_dilate":
            assert not np.array_equal(a, other) or name in ("holes",), f"{name} ignores its seed"
    # erosion/dilation by exactly one voxel
    eroded = ndimage.binary_erosion(mask)
    dilated = ndimage.binary_dilation(mask)
    outs = {mc.erode_or_dilate(mask, rng(s)).sum() for s in range(8)}
    assert outs == {eroded.sum(), dilated.sum()}
    # a lost tip removes only voxels far out along one direction, never the body's centre
    lost = mc.lose_tip(mask, rng(1), 2.0)
    removed = np.argwhere(mask & ~lost)
    assert len(removed) > 0 and not (lost & ~mask).any()
    centroid = np.argwhere(mask).mean(axis=0)
    assert np.linalg.norm(removed - centroid, axis=1).min() > 5.0
    # leakage only adds bright voxels touching the mask's superior or inferior end
    leaked = mc.leak(mask, image, rng(2))
    added = leaked & ~mask
    assert added.any() and not (mask & ~leaked).any() and (image[added] > mc.BONE).all()
    # holes only remove voxels inside
    holed = mc.punch_holes(mask, rng(5))
    assert not (holed & ~mask).any() and (mask & ~holed).any()
    assert (mask & ~holed).sum() == (ndimage.binary_erosion(mask) & ~holed).sum()  # never the boundary layer


def test_mask_input_probabilities_are_checked():
    with pytest.raises(ValueError, match="probability"):
        mc.MaskInput(dropout=1.5)


def test_draw_drops_masks_and_images_at_their_rates():
    mask, image = vertebra_like()
    spec = mc.MaskInput(dropout=0.3, image_dropout=0.2)
    scan = np.ones(mask.shape, np.float32)
    scan[:8] = 0  # a field of view that stops short of the crop on the right
    draws = [spec.draw(image, mask, scan, 3.0, rng(s)) for s in range(200)]
    no_mask = np.mean([d["mask_known"].max() == 0 for d in draws])
    no_image = np.mean([d["fov"].max() == 0 for d in draws])
    assert 0.2 < no_mask < 0.4 and 0.08 < no_image < 0.25
    for d in draws:
        assert not (d["given_mask"] > d["mask_known"]).any()  # no mask evidence where nothing is known
        assert not (np.abs(d["image"]) * (1 - d["fov"])).any()  # no CT outside its field of view
        assert d["mask_known"].max() > 0 or d["fov"].max() > 0  # never both withheld
        assert not d["mask_known"][:8].any() and not d["fov"][:8].any()  # beyond the scan: unknown
    np.testing.assert_array_equal(spec.draw(image, mask, scan, 2.0, rng(9))["given_mask"],
                                  spec.draw(image, mask, scan, 2.0, rng(9))["given_mask"])


def test_assembled_channels_say_what_is_known():
    image = torch.rand(2, 1, 4, 5, 6)
    mask = (torch.rand(2, 1, 4, 5, 6) > 0.5).float()
    assert input_channels("image") == 1 and input_channels("image+mask") == 4
    assert assemble("image", image, mask=mask) is image  # the paper's network: the mask is ignored
    only_image = assemble("image+mask", image)
    np.testing.assert_array_equal(only_image[:, 1], 1)  # the whole crop imaged
    np.testing.assert_array_equal(only_image[:, 2:], 0)  # no mask: nothing known of it
    fov = torch.ones_like(image)
    fov[..., :2] = 0
    both = assemble("image+mask", image, fov, mask)
    got_mask, known = given_mask("image+mask", both)
    torch.testing.assert_close(known, fov)  # a mask is known where the scan is
    torch.testing.assert_close(got_mask, mask * fov)
    mask_only = assemble("image+mask", None, mask=mask)
    np.testing.assert_array_equal(mask_only[:, :2], 0)
    np.testing.assert_array_equal(mask_only[:, 3], 1)
    with pytest.raises(ValueError, match="input_mode"):
        assemble("mask+image", image)


def test_one_checkpoint_gives_the_image_only_result_without_a_mask():
    """Mask dropout's promise: a mask-conditioned model given no mask computes exactly what it
    computes on the input whose mask channels say "not given"; a given mask changes the result."""
    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.mesh import frames
    from gnnreg.mesh.surface import mask_to_mesh
    from gnnreg.model.reference_state import ReferenceState

    torch.manual_seed(0)
    module = GNNRegModule(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1,
                          alphas=[0.0], spacing_mm=2.0, input_mode="image+mask").eval()
    mask, image = vertebra_like((24, 24, 16))
    mesh = mask_to_mesh(mask, frames.model_frame((24, 24, 16), 2.0), smoothing_iterations=5, name="test")
    module.reference = ReferenceState(torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32),
                                      torch.as_tensor(np.asarray(mesh.faces)))
    x = torch.from_numpy(image)[None, None]
    with torch.no_grad():
        alone = module(x)
        explicit = module(x, mask=torch.zeros_like(x), mask_known=torch.zeros_like(x))
        given = module(x, mask=torch.from_numpy(mask.astype(np.float32))[None, None])
    for key in ("seg_logits", "displacements"):
        torch.testing.assert_close(alone[key], explicit[key])
    assert (given["seg_logits"] - alone["seg_logits"]).abs().max() > 1e-4  # the mask reaches the network


def test_nearest_voxel_inverts_the_model_frame_and_the_losses_drop_the_unscanned_surface():
    from gnnreg.lightning_module import _inside_scan
    from gnnreg.mesh import frames

    shape = (10, 8, 6)
    ijk = np.array([[0, 0, 0], [9, 7, 5], [4, 3, 2]])
    model = frames.apply_affine(frames.model_frame(shape, 2.0), ijk)
    np.testing.assert_array_equal(frames.nearest_voxel(shape, model + 0.01), ijk)
    # three times as far from the centre: c + 3 (ijk - c), clipped into the crop
    np.testing.assert_array_equal(frames.nearest_voxel(shape, model * 3), [[0, 0, 0], [9, 7, 5], [3, 2, 1]])
    scan = torch.ones((1, 1, *shape))
    scan[..., 5:, :, :] = 0  # the scan stops half way along the first axis
    verts = torch.as_tensor(frames.apply_affine(frames.model_frame(shape, 2.0), np.array(
        [[1, 3, 2], [3, 3, 2], [4, 3, 2], [8, 3, 2]], dtype=float)), dtype=torch.float32)
    batch = {"scan": scan, "verts": [verts], "normals": [verts], "curvature": [torch.arange(4.0)]}
    kept = _inside_scan(batch)
    torch.testing.assert_close(kept["curvature"][0], torch.tensor([0.0, 1.0]))  # the edge and beyond go
    whole = {**batch, "scan": torch.ones_like(scan)}
    assert _inside_scan(whole) is whole  # a crop wholly inside the scan is left as it is


def test_surface_fit_brings_the_mesh_onto_the_given_mask_and_only_with_a_mask():
    """With a given mask the module fits its final mesh onto the mask's surface (SurfaceFit);
    without one its output is the network's own."""
    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.mesh import frames
    from gnnreg.mesh.kdtree import KDTree
    from gnnreg.mesh.surface import mask_to_mesh
    from gnnreg.model.reference_state import ReferenceState
    from gnnreg.model.surface_fit import SurfaceFit

    shape = (24, 24, 16)
    mask, image = vertebra_like(shape)
    frame = frames.model_frame(shape, 2.0)
    truth = mask_to_mesh(mask, frame, smoothing_iterations=5, name="truth")
    start = mask_to_mesh(ndimage.binary_erosion(mask), frame, smoothing_iterations=5, name="reference")
    outputs = {}
    for iterations in (0, 5):
        torch.manual_seed(0)
        module = GNNRegModule(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1,
                              alphas=[0.0], spacing_mm=2.0, input_mode="image+mask",
                              surface_fit=SurfaceFit(iterations=iterations)).eval()
        module.crop_size = shape
        module.pose_stage.set_geometry(shape)
        module.reference = ReferenceState(torch.as_tensor(np.asarray(start.vertices), dtype=torch.float32),
                                          torch.as_tensor(np.asarray(start.faces)))
        x = torch.from_numpy(image)[None, None]
        with torch.no_grad():
            given = module(x, mask=torch.from_numpy(mask.astype(np.float32))[None, None])["meshes"][-1][0]
            alone = module(x)["meshes"][-1][0]
        outputs[iterations] = given.double().numpy(), alone.double().numpy()
    tree = KDTree(np.asarray(truth.vertices, np.float64))
    off, on = (tree.query(np.ascontiguousarray(outputs[i][0]), k=1)[0].mean() for i in (0, 5))
    assert on < 0.5 * off, (on, off)
    np.testing.assert_allclose(outputs[5][1], outputs[0][1])  # no mask: no fit


def test_the_modules_fit_trims_pairs_in_mm_not_in_model_units():
    """The module fits in mm: with trim_mm 6 a surface 3 mm off pulls a stiff mesh onto it, one
    whose nearest point is 20 mm off (a gross error of the mask) leaves it where the network put
    it. In model units (1 = the crop's half extent, 23 mm here) both would be pulled."""
    import trimesh

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.model.reference_state import ReferenceState
    from gnnreg.model.surface_fit import SurfaceFit

    shape, spacing = (24, 24, 16), 2.0
    half = (max(shape) - 1) * spacing / 2.0
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10.0 / half)
    verts = torch.as_tensor(np.asarray(sphere.vertices), dtype=torch.float32)
    module = GNNRegModule(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1, alphas=[0.0],
                          spacing_mm=spacing, input_mode="image+mask",
                          surface_fit=SurfaceFit(iterations=30, stiffness=(1e4,), trim_mm=6.0)).eval()
    ref = ReferenceState(verts, torch.as_tensor(np.asarray(sphere.faces)))
    known = torch.ones(shape, dtype=torch.bool)
    normals = np.asarray(sphere.vertex_normals)
    moved = {}
    for shift_mm in (3.0, 40.0):
        surface = np.asarray(sphere.vertices) + np.array([shift_mm / half, 0.0, 0.0])
        out = module._fitted(verts[None], [(module.surface_fit, (surface, normals), known)], ref)[0].double().numpy()
        moved[shift_mm] = (out - verts.double().numpy()).mean(axis=0) * half
    np.testing.assert_allclose(moved[3.0], [3.0, 0.0, 0.0], atol=0.1)
    np.testing.assert_allclose(moved[40.0], [0.0, 0.0, 0.0], atol=1e-3)


def test_the_unets_mask_grows_into_its_faint_voxels_only_from_its_sure_ones():
    """grow_to: a faint arm (probability 0.4) attached to the sure core (0.9) joins the mask, a faint
    blob that touches no sure voxel does not, and an arm fainter than grow_to stays out; 0.5 is
    the plain mask; nothing grows beyond the scan's end. The U-Net's surface then reaches along
    the arm."""
    from gnnreg.mesh import frames
    from gnnreg.model.pose_stage import PoseStage, grown_mask
    from gnnreg.model.surface_fit import SurfaceFit

    def logit(p):
        return float(np.log(p / (1 - p)))

    shape = (24, 24, 16)
    logits = np.full(shape, logit(0.01), np.float32)
    logits[8:16, 8:16, 5:11] = logit(0.9)   # the core
    logits[16:22, 11:13, 7:9] = logit(0.4)  # an arm touching it
    logits[2:5, 2:5, 2:5] = logit(0.4)      # a faint blob apart
    logits[11:13, 2:8, 7:9] = logit(0.2)    # a fainter arm touching it
    core = logits > 0
    np.testing.assert_array_equal(grown_mask(logits, 0.5), core)
    grown = grown_mask(logits, 0.3)
    arm = np.zeros(shape, bool)
    arm[16:22, 11:13, 7:9] = True
    np.testing.assert_array_equal(grown, core | arm)
    scan = np.ones(shape, bool)
    scan[18:] = False  # the scan ends in the arm: it grows up to there, not beyond
    np.testing.assert_array_equal(grown_mask(logits, 0.3, within=scan), core | (arm & scan))
    with pytest.raises(ValueError, match="grow_to"):
        SurfaceFit(grow_to=0.6)
    reach = {}
    stage = PoseStage("affine").set_geometry(shape, 2.0)
    for grow_to in (0.5, 0.3):
        verts, _ = stage.predicted_targets(torch.from_numpy(logits)[None, None], grow_to=grow_to)[0]
        reach[grow_to] = frames.world_to_voxel(frames.model_frame(shape, 2.0), verts)[:, 0].max()
    assert reach[0.5] < 16.5 and reach[0.3] > 20.5, reach


def test_predicted_fit_brings_the_mesh_onto_the_unets_mask_only_without_a_given_mask():
    """predicted_fit: with no given mask the final mesh is fitted onto the U-Net's own mask's
    surface (here a box the logits draw), within trim_mm; an item with a given mask is left to
    surface_fit (off here), and with predicted_fit off nothing moves."""
    import trimesh

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.mesh import frames
    from gnnreg.mesh.kdtree import KDTree
    from gnnreg.model.pose_stage import surface_from_logits
    from gnnreg.model.reference_state import ReferenceState
    from gnnreg.model.surface_fit import SurfaceFit

    shape, spacing = (24, 24, 16), 2.0
    logits = torch.full((2, 1, *shape), -5.0)
    logits[:, :, 6:18, 7:17, 4:12] = 5.0  # the U-Net's mask: a 24 x 20 x 16 mm box
    box, _ = surface_from_logits(logits[0, 0].numpy(), shape, spacing)
    half = frames.half_extent_mm(shape, spacing)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=6.0 / half)
    verts = torch.as_tensor(np.asarray(sphere.vertices), dtype=torch.float32)
    ref = ReferenceState(verts, torch.as_tensor(np.asarray(sphere.faces)))
    meshes = verts[None].repeat(2, 1, 1)
    mask = torch.ones((2, 1, *shape))
    known = torch.ones((2, 1, *shape))
    known[1] = 0.0  # item 1: no mask given (nothing of it known)
    tree = KDTree(np.asarray(box, np.float64) * half)

    def gap(v):
        return tree.query(np.ascontiguousarray(v.double().numpy() * half), k=1)[0].mean()

    out = {}
    for iterations in (0, 5):
        module = GNNRegModule(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1, alphas=[0.0],
                              spacing_mm=spacing, input_mode="image+mask",
                              predicted_fit=SurfaceFit(iterations=iterations, trim_mm=8.0)).eval()
        module.pose_stage.set_geometry(shape)
        surfaces = module.pose_stage.given_targets(mask, known)
        out[iterations] = module.fit_final(meshes, logits, (mask, known), lambda s=surfaces: s, None, ref)
    torch.testing.assert_close(out[0], meshes)
    torch.testing.assert_close(out[5][0], meshes[0])  # the given mask's item: surface_fit is off
    assert gap(out[5][1]) < 0.5 * gap(meshes[1]), (gap(out[5][1]), gap(meshes[1]))


def test_the_cap_a_scan_edge_closes_is_left_out_of_the_pose_stages_targets():
    """A mask the scan cuts is closed by a cap on the scan's edge: neither the given mask's surface
    nor the U-Net's (with the scan's extent known) keeps it; with the whole crop known both keep all."""
    from gnnreg.mesh import frames
    from gnnreg.model.pose_stage import PoseStage

    shape = (24, 24, 16)
    stage = PoseStage("affine").set_geometry(shape, 2.0)
    box = np.zeros(shape, np.float32)
    box[4:20, 6:18, 4:12] = 1.0
    known = np.ones(shape, np.float32)
    known[:10] = 0.0  # the scan stops at x = 10 voxels: the box's part below it is not seen
    seen = box * known
    t = lambda a: torch.from_numpy(a)[None, None]  # noqa: E731
    given = stage.given_targets(t(seen), t(known))[0][0]
    unet = stage.predicted_targets(t(seen * 2.0 - 1.0), known=t(known))[0][0]
    whole = stage.predicted_targets(t(seen * 2.0 - 1.0))[0][0]
    to_voxel = np.linalg.inv(frames.model_frame(shape, 2.0))
    for verts in (given, unet):
        x = frames.apply_affine(to_voxel, verts)[:, 0]
        assert x.min() > 10.4, x.min()  # no vertex on the cap at x = 9.5
    assert frames.apply_affine(to_voxel, whole)[:, 0].min() < 10.0  # without the scan's extent the cap stays
    assert len(unet) < len(whole)
