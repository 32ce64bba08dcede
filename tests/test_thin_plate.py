"""The smoothing thin-plate Phi (gnnreg.registration.thin_plate) and the interpolator choice (phi)."""

import numpy as np
import pytest
from scipy.interpolate import RBFInterpolator

from gnnreg.registration.interpolator import DegenerateCorrespondenceError, PiecewiseLinearInterpolator
from gnnreg.registration.phi import Phi
from gnnreg.registration.thin_plate import ThinPlateBasis, ThinPlateInterpolator


def _sphere(n: int, radius: float = 20.0, seed: int = 0) -> np.ndarray:
    """Points on an ellipsoid's surface (mm), like a mesh's vertices: no interior points."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    return radius * u / np.linalg.norm(u, axis=1, keepdims=True) * np.array([1.0, 0.8, 0.6])


def _affine(points: np.ndarray) -> np.ndarray:
    a = np.array([[1.1, 0.1, -0.05], [-0.08, 0.95, 0.12], [0.03, -0.1, 1.05]])
    return points @ a.T + np.array([3.0, -2.0, 5.0])


@pytest.mark.parametrize("smoothing", [0.0, 0.5, 20.0])
def test_agrees_with_scipy_rbf(smoothing):
    """The same system as scipy's RBFInterpolator (thin_plate_spline, degree 1, smoothing N s)."""
    rng = np.random.default_rng(1)
    src = _sphere(300)
    dst = src + rng.normal(scale=1.5, size=src.shape) + np.sin(src[:, [1, 2, 0]] / 7.0)
    query = rng.uniform(-25, 25, size=(50, 3))
    ours = ThinPlateInterpolator.from_pairs(src, dst, smoothing)(query).points
    scipy = query + RBFInterpolator(src, dst - src, kernel="thin_plate_spline", degree=1,
                                    smoothing=len(src) * smoothing)(query)
    np.testing.assert_allclose(ours, scipy, atol=1e-7)


def test_interpolates_without_smoothing_and_smooths_with_it():
    rng = np.random.default_rng(2)
    src = _sphere(200)
    dst = src + rng.normal(scale=1.0, size=src.shape)
    exact = ThinPlateInterpolator.from_pairs(src, dst, 0.0)(src).points
    np.testing.assert_allclose(exact, dst, atol=1e-6)
    smooth = ThinPlateInterpolator.from_pairs(src, dst, 20.0)(src).points
    assert np.abs(smooth - dst).max() > 0.3  # no longer exact at the noisy pairs


@pytest.mark.parametrize("smoothing", [0.0, 20.0, 1e6])
def test_reproduces_an_affine_map_everywhere(smoothing):
    src = _sphere(150, seed=3)
    phi = ThinPlateInterpolator.from_pairs(src, _affine(src), smoothing)
    query = np.array([[0.0, 0.0, 0.0], [5.0, -3.0, 2.0], [60.0, 0.0, 0.0]])  # the last far outside the hull
    out = phi(query)
    np.testing.assert_allclose(out.points, _affine(query), atol=1e-6)
    assert out.outside_hull.tolist() == [False, False, True]


def test_smoothing_filters_vertex_noise_that_the_piecewise_linear_phi_carries():
    """An affine correspondence whose vertices slid by noise: the interior points carried by the
    smoothed spline are closer to the true map than Sec. 2's exact interpolator's."""
    rng = np.random.default_rng(40)  # not the sphere's seed: noise independent of the positions
    src = _sphere(1000, seed=4)
    noisy = _affine(src) + rng.normal(scale=1.5, size=src.shape)
    interior = rng.uniform(-8, 8, size=(40, 3)) * np.array([1.0, 0.8, 0.6])
    truth = _affine(interior)
    err_pl = np.linalg.norm(PiecewiseLinearInterpolator(src, noisy)(interior).points - truth, axis=1).mean()
    err_tps = np.linalg.norm(ThinPlateInterpolator.from_pairs(src, noisy, 20.0)(interior).points - truth,
                             axis=1).mean()
    assert err_tps < 0.5 * err_pl


def test_one_basis_serves_every_destination():
    src = _sphere(120, seed=5)
    basis = ThinPlateBasis(src, 5.0)
    query = np.random.default_rng(5).uniform(-10, 10, size=(7, 3))
    for k in range(3):
        dst = src + np.random.default_rng(10 + k).normal(size=src.shape)
        np.testing.assert_array_equal(basis.fit(dst)(query).points,
                                      ThinPlateInterpolator.from_pairs(src, dst, 5.0)(query).points)


def test_degenerate_and_bad_input():
    flat = np.c_[np.random.default_rng(6).normal(size=(20, 2)), np.zeros(20)]
    with pytest.raises(DegenerateCorrespondenceError, match="coplanar"):
        ThinPlateBasis(flat, 1.0)
    with pytest.raises(DegenerateCorrespondenceError, match="at least 4"):
        ThinPlateBasis(np.eye(3), 1.0)
    with pytest.raises(ValueError, match="smoothing"):
        ThinPlateBasis(_sphere(10), -1.0)
    twice = np.concatenate([_sphere(30), _sphere(30)[:5]])
    with pytest.raises(DegenerateCorrespondenceError, match="repeated points"):
        ThinPlateBasis(twice, 0.0)
    assert np.isfinite(ThinPlateBasis(twice, 1.0).fit(twice + 1.0)(np.zeros(3)).points).all()  # smoothing copes


def test_phi_choice():
    src = _sphere(100, seed=7)
    dst = _affine(src) + np.random.default_rng(7).normal(scale=0.5, size=src.shape)
    p = np.array([[1.0, 2.0, -1.0]])
    paper = Phi()
    assert paper.kind == "piecewise_linear"
    np.testing.assert_array_equal(paper(src, dst, paper.basis(src))(p).points,
                                  PiecewiseLinearInterpolator(src, dst)(p).points)
    tps = Phi("thin_plate", 3.0)
    np.testing.assert_array_equal(tps(src, dst, tps.basis(src))(p).points,
                                  ThinPlateInterpolator.from_pairs(src, dst, 3.0)(p).points)
    with pytest.raises(ValueError, match="not the thin-plate system"):
        tps(src, dst, Phi("thin_plate", 4.0).basis(src))
    with pytest.raises(ValueError, match="interpolator"):
        Phi("nearest")
    with pytest.raises(ValueError, match="needs interpolator 'thin_plate'"):
        Phi("piecewise_linear", 1.0)


def test_a_model_carries_its_interpolator():
    """The choice is a model hyperparameter (stored in checkpoints); ``transfer``'s carry_points uses it."""
    from types import SimpleNamespace

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.registration.inference import carry_points

    small = dict(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1)
    assert GNNRegModule(**small).phi == Phi()
    module = GNNRegModule(**small, interpolator="thin_plate", interpolator_smoothing=5.0)
    assert module.phi == Phi("thin_plate", 5.0) and module.hparams.phi["init_args"]["kind"] == "thin_plate"
    with pytest.raises(ValueError, match="interpolator"):
        GNNRegModule(**small, interpolator="nearest")
    ref = _sphere(80, seed=8)
    rng = np.random.default_rng(8)
    t1, t2 = (SimpleNamespace(verts_world=_affine(ref) + rng.normal(size=ref.shape), faces=None) for _ in range(2))
    p = np.array([[0.5, -1.0, 2.0]])
    np.testing.assert_allclose(carry_points(p, ref, t2, t1, module.phi).points,
                               ThinPlateInterpolator.from_pairs(t1.verts_world, t2.verts_world, 5.0)(p).points)
    np.testing.assert_allclose(carry_points(p, ref, t2, None, module.phi).points,
                               ThinPlateInterpolator.from_pairs(ref, t2.verts_world, 5.0)(p).points)
    np.testing.assert_allclose(carry_points(p, ref, t2).points,  # no phi: the paper's
                               PiecewiseLinearInterpolator(ref, t2.verts_world)(p).points)


AXES = np.array([1.0, 0.8, 0.6])


def _normals(points: np.ndarray) -> np.ndarray:
    """Unit normals of :func:`_sphere`'s ellipsoid at its points."""
    g = points / (20.0 * AXES) ** 2
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def test_least_squares_spline_on_every_point_isotropic_is_the_exact_one():
    rng = np.random.default_rng(11)
    src = _sphere(120, seed=11)
    dst = src + rng.normal(scale=1.0, size=src.shape) + np.sin(src[:, [2, 0, 1]] / 6.0)
    query = rng.uniform(-20, 20, size=(30, 3))
    exact = ThinPlateBasis(src, 3.0)
    assert not exact.least_squares
    squares = ThinPlateBasis(src, 3.0, centres=len(src))  # every point a centre, isotropic: the same spline
    assert squares.least_squares
    np.testing.assert_allclose(squares.fit(dst)(query).points, exact.fit(dst)(query).points, atol=1e-6)


@pytest.mark.parametrize("weight, centres", [(0.03, 40), (0.3, 0), (1.0, 25)])
def test_normal_trusting_spline_reproduces_an_affine_map_everywhere(weight, centres):
    src = _sphere(150, seed=3)
    basis = ThinPlateBasis(src, 3.0, normals=_normals(src), tangential_weight=weight, centres=centres)
    query = np.array([[0.0, 0.0, 0.0], [5.0, -3.0, 2.0], [60.0, 0.0, 0.0]])
    np.testing.assert_allclose(basis.fit(_affine(src))(query).points, _affine(query), atol=1e-6)
    assert len(basis.centres) == (centres or len(src))


def test_normal_trusting_spline_is_not_carried_off_by_vertices_sliding_along_the_surface():
    """An affine correspondence whose vertices slid along the surface by a smooth random field
    (2 mm): the interior points carried by the normal-trusting spline are much closer to the true
    map than the isotropic spline's, at the same smoothing."""
    src = _sphere(400, seed=12)
    n = _normals(src)
    rng = np.random.default_rng(13)
    field = np.sin(src @ rng.normal(scale=0.15, size=(3, 3)) + rng.uniform(0, 6, 3))  # smooth, not affine
    slide = field - (field * n).sum(1, keepdims=True) * n
    slide *= 2.0 / np.linalg.norm(slide, axis=1).mean()
    dst = _affine(src + slide)
    query = rng.uniform(-0.5, 0.5, size=(40, 3)) * 20.0 * AXES  # inside the ellipsoid
    error = {w: np.linalg.norm(ThinPlateBasis(src, 3.0, normals=n, tangential_weight=w, centres=150).fit(dst)(query)
                               .points - _affine(query), axis=1).mean() for w in (1.0, 0.03)}
    assert error[1.0] > 0.4  # the slide does carry the isotropic spline's points (0.54 mm)
    assert error[0.03] < 0.5 * error[1.0]  # 0.21 mm


def test_normal_trusting_phi_options():
    src = _sphere(60, seed=5)
    with pytest.raises(ValueError, match="tangential_weight: must lie in"):
        Phi("thin_plate", 3.0, 0.0)
    with pytest.raises(ValueError, match="options of the 'thin_plate' interpolator"):
        Phi("piecewise_linear", 0.0, 0.5)
    with pytest.raises(ValueError, match="centres: must be >= 0"):
        Phi("thin_plate", 3.0, 1.0, -1)
    phi = Phi("thin_plate", 3.0, 0.03, 20)
    assert phi.needs_normals and not Phi("thin_plate", 3.0).needs_normals
    with pytest.raises(ValueError, match="needs the source mesh's faces"):
        phi.basis(src)
    with pytest.raises(ValueError, match="needs the source's vertex normals"):
        ThinPlateBasis(src, 3.0, tangential_weight=0.5)
    with pytest.raises(ValueError, match="not the thin-plate system"):  # another centre count
        Phi("thin_plate", 3.0, 1.0, 30)(src, src, ThinPlateBasis(src, 3.0, centres=20))


def test_normal_trusting_phi_takes_the_normals_of_the_source_mesh():
    """Phi computes the vertex normals from the source mesh's faces; the same as giving them."""
    import torch
    import trimesh

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.mesh.topology import vertex_normals

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    src = np.asarray(mesh.vertices) * AXES
    faces = np.asarray(mesh.faces)
    dst = _affine(src) + np.random.default_rng(4).normal(scale=0.5, size=src.shape)
    phi = Phi("thin_plate", 3.0, 0.03, 30)
    normals = vertex_normals(torch.as_tensor(src), torch.as_tensor(faces)).numpy()  # the paper's n(v)
    assert (normals * trimesh.Trimesh(src, faces, process=False).vertex_normals).sum(1).min() > 0.999
    p = np.array([[1.0, 2.0, -1.0], [-4.0, 0.0, 3.0]])
    expected = ThinPlateBasis(src, 3.0, normals=normals, tangential_weight=0.03, centres=30).fit(dst)(p).points
    np.testing.assert_allclose(phi(src, dst, faces=faces)(p).points, expected, atol=1e-9)
    small = dict(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1)
    module = GNNRegModule(**small, interpolator="thin_plate", interpolator_smoothing=3.0,
                          interpolator_tangential_weight=0.03, interpolator_centres=30)
    assert module.phi == phi


def test_inverse_of_a_spline():
    rng = np.random.default_rng(14)
    src = _sphere(200, seed=14)
    phi = ThinPlateBasis(src, 3.0, normals=_normals(src), tangential_weight=0.03, centres=60).fit(
        _affine(src) + np.sin(src[:, [1, 2, 0]] / 8.0))
    p = rng.uniform(-10, 10, size=(25, 3))
    q, converged = phi.inverse(p)
    assert converged.all()
    np.testing.assert_allclose(phi(q).points, p, atol=1e-4)
    affine = ThinPlateBasis(src, 3.0).fit(_affine(src))
    q, converged = affine.inverse(_affine(p), max_iter=2)  # the affine part's Newton step: exact at once
    assert converged.all()
    np.testing.assert_allclose(q, p, atol=1e-6)


def _slid(points: np.ndarray, seed: int) -> np.ndarray:
    """``points`` on the ellipsoid moved along it by a smooth random field of mean length 2 mm."""
    rng = np.random.default_rng(seed)
    n = _normals(points)
    field = np.sin(points @ rng.normal(scale=0.15, size=(3, 3)) + rng.uniform(0, 6, 3))
    slide = field - (field * n).sum(1, keepdims=True) * n
    return points + 2.0 * slide / np.linalg.norm(slide, axis=1).mean()


def test_inverse_consistent_phi_is_the_mean_of_forward_and_inverted_backward():
    """Two meshes of one surface whose vertices slid independently (each 2 mm), related by a known
    affine map: the mean of the two estimates carries interior points closer to the map than
    the forward spline alone, and equals that mean."""
    from gnnreg.registration.thin_plate import InverseConsistentTransfer

    truth = _sphere(400, seed=21)
    a, b = _slid(truth, 1), _affine(_slid(truth, 2))
    q = np.random.default_rng(21).uniform(-0.5, 0.5, size=(40, 3)) * 20.0 * AXES
    lin = np.array([[1.1, 0.1, -0.05], [-0.08, 0.95, 0.12], [0.03, -0.1, 1.05]])
    n_b = _normals(truth) @ np.linalg.inv(lin)  # normals transform with A^-T
    forward = ThinPlateBasis(a, 3.0, normals=_normals(truth), tangential_weight=0.03, centres=150).fit(b)
    backward = ThinPlateBasis(b, 3.0, normals=n_b, tangential_weight=0.03, centres=150).fit(a)
    both = InverseConsistentTransfer(forward, backward)
    moved = both(q)
    assert not both.inverse_failed.any()
    back, _ = backward.inverse(q, start=forward(q).points)
    np.testing.assert_allclose(moved.points, 0.5 * (forward(q).points + back), atol=1e-9)
    err = {k: np.linalg.norm(v - _affine(q), axis=1).mean() for k, v in (("forward", forward(q).points),
                                                                        ("both", moved.points))}
    assert err["both"] < 0.95 * err["forward"]  # 0.70 against 0.76 mm
    exact = InverseConsistentTransfer(ThinPlateBasis(truth, 3.0).fit(_affine(truth)),
                                      ThinPlateBasis(_affine(truth), 3.0).fit(truth))
    np.testing.assert_allclose(exact(q).points, _affine(q), atol=1e-6)  # an affine pair: exact both ways


def test_inverse_consistent_phi_option():
    import trimesh

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.registration.thin_plate import InverseConsistentTransfer

    with pytest.raises(ValueError, match="options of the 'thin_plate' interpolator"):
        Phi("piecewise_linear", inverse_consistent=True)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    src, faces = np.asarray(mesh.vertices) * AXES, np.asarray(mesh.faces)
    dst = _affine(src) + np.random.default_rng(5).normal(scale=0.3, size=src.shape)
    phi = Phi("thin_plate", 3.0, 0.03, 30, True)
    out = phi(src, dst, faces=faces)
    assert isinstance(out, InverseConsistentTransfer)
    given = phi(src, dst, phi.basis(src, faces), dst_basis=phi.basis(dst, faces))
    p = np.array([[1.0, 2.0, -1.0]])
    np.testing.assert_allclose(out(p).points, given(p).points, atol=1e-12)
    small = dict(encoder_channels=[4, 8], gnn_hidden=8, gnn_layers_per_step=1, steps=1)
    module = GNNRegModule(**small, interpolator="thin_plate", interpolator_smoothing=3.0,
                          interpolator_tangential_weight=0.03, interpolator_centres=30,
                          interpolator_inverse_consistent=True)
    assert module.phi == phi
