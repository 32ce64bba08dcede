"""Correspondences (Sec. 2) and the piecewise linear interpolator Phi."""

import numpy as np
import pytest
from scipy.interpolate import LinearNDInterpolator

from gnnreg.registration import (
    DegenerateCorrespondenceError,
    PiecewiseLinearInterpolator,
    direct_pairwise,
    pairwise_through_reference,
    reference_to_target,
)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _cloud(rng, n=300):
    return rng.uniform(-20.0, 20.0, size=(n, 3))


# --- correspondences --------------------------------------------------------------------------


def test_reference_to_target_pairs_vertex_with_moved_vertex(rng):
    v = _cloud(rng, 10)
    d = rng.normal(size=(10, 3))
    src, dst = reference_to_target(v, d)
    np.testing.assert_array_equal(src, v)
    np.testing.assert_allclose(dst, v + d)


def test_pairwise_through_reference_follows_the_papers_formula(rng):
    v_ref = _cloud(rng, 12)
    d1, d2 = rng.normal(size=(12, 3)), rng.normal(size=(12, 3))
    src, dst = pairwise_through_reference(v_ref, d1, d2)
    np.testing.assert_allclose(src, v_ref + d1)
    np.testing.assert_allclose(dst, (v_ref + d1) - d1 + d2)
    np.testing.assert_allclose(dst, v_ref + d2)


def test_pairwise_composes_the_two_reference_maps(rng):
    """Phi(R^{t1,t2}) on v_t1 points is the t2 prediction of the same reference vertex."""
    v_ref = _cloud(rng, 200)
    a1, a2 = np.eye(3) + 0.05 * rng.normal(size=(3, 3)), np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    d1, d2 = v_ref @ a1.T + 3.0 - v_ref, v_ref @ a2.T - 2.0 - v_ref
    src, dst = pairwise_through_reference(v_ref, d1, d2)
    p_ref = rng.uniform(-5, 5, size=(20, 3))
    p_t1 = p_ref @ a1.T + 3.0
    out = PiecewiseLinearInterpolator(src, dst)(p_t1)
    np.testing.assert_allclose(out.points, p_ref @ a2.T - 2.0, atol=1e-9)


def test_direct_pairwise_pairs_mesh_with_its_deformation(rng):
    v, w = _cloud(rng, 5), _cloud(rng, 5)
    src, dst = direct_pairwise(v, w)
    np.testing.assert_array_equal(src, v)
    np.testing.assert_array_equal(dst, w)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((np.zeros((4, 2)), np.zeros((4, 3))), "ref_verts"),
        ((np.zeros((4, 3)), np.zeros((5, 3))), "displacements: expected 4 points"),
        ((np.zeros((4, 3)), np.full((4, 3), np.nan)), "displacements: contains NaN"),
    ],
)
def test_reference_to_target_rejects_bad_input(args, message):
    with pytest.raises(ValueError, match=message):
        reference_to_target(*args)


def test_pairwise_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="d_t2"):
        pairwise_through_reference(np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="mesh_t1_deformed_onto_t2"):
        direct_pairwise(np.zeros((4, 3)), np.zeros((3, 3)))


# --- interpolator -----------------------------------------------------------------------------


def _interior(rng, src, m):
    """Random points certainly inside the hull: convex combinations of source points."""
    w = rng.dirichlet(np.ones(4), size=m)
    idx = rng.integers(0, len(src), size=(m, 4))
    return np.einsum("mk,mkc->mc", w, src[idx])


def test_reproduces_an_affine_map_exactly_inside_the_hull(rng):
    src = _cloud(rng)
    a = rng.normal(size=(3, 3))
    t = rng.normal(size=3) * 10
    interp = PiecewiseLinearInterpolator(src, src @ a.T + t)
    p = _interior(rng, src, 500)
    out = interp(p)
    assert not out.outside_hull.any()
    np.testing.assert_allclose(out.points, p @ a.T + t, atol=1e-9, rtol=0)


def test_exact_at_source_points(rng):
    src = _cloud(rng, 100)
    dst = src + rng.normal(size=src.shape)
    out = PiecewiseLinearInterpolator(src, dst)(src)
    np.testing.assert_allclose(out.points, dst, atol=1e-9)


def test_matches_scipy_linear_nd_interpolator_on_a_nonlinear_field(rng):
    src = _cloud(rng)
    disp = np.stack([np.sin(src[:, 0] / 5), src[:, 1] * src[:, 2] / 50, np.cos(src[:, 2] / 7)], axis=1)
    interp = PiecewiseLinearInterpolator(src, src + disp)
    p = _interior(rng, src, 400)
    expected = LinearNDInterpolator(interp.tri, disp)(p)  # same triangulation, scipy's barycentrics
    out = interp(p)
    np.testing.assert_allclose(out.points - p, expected, atol=1e-10)
    # And against scipy with its own triangulation of the same points.
    np.testing.assert_allclose(out.points - p, LinearNDInterpolator(src, disp)(p), atol=1e-10)


def test_a_shared_triangulation_gives_the_same_maps_and_must_be_of_the_same_points(rng):
    from gnnreg.registration.interpolator import triangulate

    src = _cloud(rng)
    tri = triangulate(src)
    p = np.vstack([_interior(rng, src, 50), [[60.0, 0.0, 0.0]]])  # inside, and one outside the hull
    for shift in (rng.normal(size=(len(src), 3)), 3.0 * rng.normal(size=(len(src), 3))):
        own = PiecewiseLinearInterpolator(src, src + shift)(p)
        shared = PiecewiseLinearInterpolator(src, src + shift, triangulation=tri)(p)
        np.testing.assert_array_equal(shared.points, own.points)
        np.testing.assert_array_equal(shared.outside_hull, own.outside_hull)
    with pytest.raises(ValueError, match="triangulation"):
        PiecewiseLinearInterpolator(src + 1.0, src, triangulation=tri)
    with pytest.raises(DegenerateCorrespondenceError):
        triangulate(np.c_[src[:, :2], np.zeros(len(src))])  # flat: no volume


def test_outside_hull_falls_back_to_inverse_distance_weighting():
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    disp = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 3], [4, 0, 0], [0, 5, 5]], dtype=float)
    interp = PiecewiseLinearInterpolator(src, src + disp, k=3, power=2.0)
    p = np.array([3.0, 0.0, 0.0])
    # Distances from p: (1,0,0) 2, (1,1,1) sqrt(6), (0,0,0) 3, (0,1,0) and (0,0,1) sqrt(10);
    # k=3 keeps the first three, weights 1/d^2.
    w = np.array([1 / 4, 1 / 6, 1 / 9])
    d = (w[0] * disp[1] + w[1] * disp[4] + w[2] * disp[0]) / w.sum()
    out = interp(p)
    assert out.outside_hull.tolist() == [True]
    np.testing.assert_allclose(out.points[0], p + d, atol=1e-12)


def test_mixed_inside_and_outside_points_are_flagged(rng):
    src = _cloud(rng, 50)
    interp = PiecewiseLinearInterpolator(src, src + 1.0)
    p = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    out = interp(p)
    assert out.outside_hull.tolist() == [False, True]
    # A constant displacement is reproduced by the fallback too (weights sum to one).
    np.testing.assert_allclose(out.points, p + 1.0, atol=1e-12)


def test_identity_when_source_equals_target(rng):
    src = _cloud(rng, 80)
    p = np.concatenate([_interior(rng, src, 30), rng.uniform(50, 60, size=(5, 3))])
    out = PiecewiseLinearInterpolator(src, src.copy())(p)
    np.testing.assert_array_equal(out.outside_hull, [False] * 30 + [True] * 5)
    np.testing.assert_allclose(out.points, p, atol=1e-12)


def test_single_point_input_returns_one_row(rng):
    src = _cloud(rng, 20)
    out = PiecewiseLinearInterpolator(src, src + 2.0)(np.zeros(3))
    assert out.points.shape == (1, 3) and out.outside_hull.shape == (1,)


def test_coplanar_sources_raise_a_clear_error(rng):
    src = np.c_[rng.uniform(size=(20, 2)), np.zeros(20)]
    with pytest.raises(DegenerateCorrespondenceError, match="coplanar"):
        PiecewiseLinearInterpolator(src, src)
    with pytest.raises(DegenerateCorrespondenceError, match="at least 4"):
        PiecewiseLinearInterpolator(src[:3], src[:3])


def test_bad_arguments_are_named():
    src = np.eye(4, 3)
    with pytest.raises(ValueError, match="dst: expected 4 points"):
        PiecewiseLinearInterpolator(src, src[:3])
    with pytest.raises(ValueError, match="points: expected an"):
        PiecewiseLinearInterpolator(src, src)(np.zeros((2, 2)))


def test_a_unet_mask_on_no_bone_is_warned_about_even_when_a_pose_fits():
    """Image only, a U-Net may draw a shape on air or fat that some pose stage fits; the median CT
    value under its mask (where the scan holds it) then says there is no bone there."""
    from gnnreg.registration.inference import BONE_EVIDENCE_HU, Segmentation, mask_hu

    window = (-1000.0, 2000.0)
    image = np.full((6, 6, 6), 0.0, np.float32)  # -1000 HU
    image[:3] = (300.0 + 1000.0) / 3000.0  # bone on one half
    fov = np.ones_like(image)
    logits = np.full(image.shape, -1.0)
    logits[1:5] = 1.0  # two slabs on bone, two on air: the median is between
    assert mask_hu({"image": image, "fov": fov}, logits, window) == pytest.approx(-350.0, abs=1e-3)
    fov[3:] = 0  # the air half outside the scan does not count
    assert mask_hu({"image": image, "fov": fov}, logits, window) == pytest.approx(300.0, abs=1e-3)
    assert np.isnan(mask_hu({"fov": fov}, logits, window))  # no CT (mask only)
    assert np.isnan(mask_hu({"image": image, "fov": fov}, -np.ones_like(logits), window))  # empty mask

    def seg(hu, mode="image", stage="affine"):
        return Segmentation(np.zeros((4, 3)), np.zeros((1, 3), np.int64), None, np.zeros(3), np.eye(4),
                            np.zeros((2, 2, 2)), "pose affine", mode, stage, hu)

    warning = seg(-1000.0).pose_warning("air.nii.gz")
    assert "air.nii.gz" in warning and "lies on no bone (its median is -1000 HU)" in warning
    assert "give the vertebra's label map" in warning
    assert seg(BONE_EVIDENCE_HU + 150.0).pose_warning("ct.nii.gz") is None
    assert seg(float("nan")).pose_warning("ct.nii.gz") is None
    assert seg(-1000.0, mode="image+mask").pose_warning("ct.nii.gz") is None  # the pose came from the given mask
    assert "every pose stage was rejected" in seg(200.0, stage="centroid").pose_warning("ct.nii.gz")
