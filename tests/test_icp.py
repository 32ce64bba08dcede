"""The classical pose stage (gnnreg.mesh.icp): known rigid, similarity and affine maps are
recovered whatever the vertex order, outlier blobs are trimmed, and implausible fits fall back."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from gnnreg.mesh import frames, icp


def _bumpy_mesh(seed=0, subdivisions=4):
    """An asymmetric closed surface (mm): an ellipsoid with smooth bumps, about 60 x 45 x 30 mm."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(sphere.vertices)
    rng = np.random.default_rng(seed)
    bumps = np.zeros(len(v))
    for _ in range(6):
        centre = rng.normal(size=3)
        centre /= np.linalg.norm(centre)
        bumps += rng.uniform(0.15, 0.35) * np.exp(-np.sum((v - centre) ** 2, axis=1) / 0.15)
    v = v * (1.0 + bumps)[:, None] * np.array([30.0, 22.0, 15.0]) + np.array([5.0, -3.0, 2.0])
    return trimesh.Trimesh(v, sphere.faces, process=False)


def _bumpy_surface(seed=0):
    return np.asarray(_bumpy_mesh(seed).vertices)


def _moved(mesh, affine, order):
    """The mesh's vertices and vertex normals under ``affine``, in the given order."""
    moved = mesh.copy()
    moved.apply_transform(affine)
    return np.asarray(moved.vertices)[order], np.asarray(moved.vertex_normals)[order]


def _transform(kind, rng):
    rot = Rotation.from_rotvec(np.deg2rad(12.0) * np.array([0.6, -0.5, 0.62])).as_matrix()
    linear = rot
    if kind in ("similarity", "affine"):
        linear = 1.15 * rot
    if kind == "affine":
        linear = linear @ np.array([[1.08, 0.05, 0.0], [0.0, 0.94, 0.06], [0.04, 0.0, 1.03]])
    return icp.homogeneous(linear, np.array([4.0, -6.0, 3.0]))


def _known_map(kind, seed, shuffle=True):
    """The bumpy mesh's vertices, the target under a known ``kind`` map (vertices shuffled or in
    order, and their normals), the map, and the generator that drew it."""
    rng = np.random.default_rng(seed)
    mesh = _bumpy_mesh()
    src = np.asarray(mesh.vertices)
    truth = _transform(kind, rng)
    tgt, normals = _moved(mesh, truth, rng.permutation(len(src)) if shuffle else np.arange(len(src)))
    return src, tgt, normals, truth, rng


@pytest.mark.parametrize("kind", ["rigid", "similarity", "affine"])
def test_fit_pose_recovers_a_known_map_whatever_the_vertex_order(kind):
    rng = np.random.default_rng(1)
    mesh = _bumpy_mesh()
    src = np.asarray(mesh.vertices)
    truth = _transform(kind, rng)
    tgt, normals = _moved(mesh, truth, rng.permutation(len(src)))
    fit = icp.fit_pose(src, tgt, kind, target_normals=normals, trim=0.05, iterations=(60, 60, 60),
                       max_points=10**6)
    assert fit.stage == kind and not fit.rejected
    extent = np.ptp(tgt, axis=0).max()
    err = np.abs(frames.apply_affine(fit.affine, src) - frames.apply_affine(truth, src)).max()
    assert err < 1e-3 * extent, (kind, err, extent)
    # a lower stage cannot represent the scaled / sheared map exactly
    if kind != "rigid":
        lower = icp.fit_pose(src, tgt, "rigid", target_normals=normals, trim=0.05, max_points=10**6)
        assert np.abs(frames.apply_affine(lower.affine, src) - frames.apply_affine(truth, src)).max() > 10 * err



def test_fit_pose_iterates_on_a_subsample_and_polishes_on_every_point():
    """Coarse-to-fine (the pose stage's setting): the stages iterate on ``icp_points`` of the
    points, whose closest points are only approximate partners, then the requested stage polishes
    on all of them and recovers the map as the full-density fit does."""
    rng = np.random.default_rng(3)
    mesh = _bumpy_mesh()
    src = np.asarray(mesh.vertices)
    truth = _transform("affine", rng)
    tgt, normals = _moved(mesh, truth, rng.permutation(len(src)))
    extent = np.ptp(tgt, axis=0).max()

    def error(**kw):
        fit = icp.fit_pose(src, tgt, "affine", target_normals=normals, trim=0.05, iterations=(60, 60, 60),
                           max_points=10**6, icp_points=len(src) // 4, **kw)
        assert fit.stage == "affine"
        return np.abs(frames.apply_affine(fit.affine, src) - frames.apply_affine(truth, src)).max()

    coarse, polished = error(), error(polish_iterations=20)
    assert polished < 1e-3 * extent, (polished, extent)
    assert coarse > 10 * polished, (coarse, polished)

def test_fit_pose_trims_outlier_blobs():
    src, tgt, normals, truth, rng = _known_map("similarity", 2, shuffle=False)
    blob = rng.normal(size=(int(0.06 * len(tgt)), 3)) * 3.0 + tgt.mean(axis=0) + np.array([70.0, 0.0, 0.0])
    blob_normals = rng.normal(size=blob.shape)
    blob_normals /= np.linalg.norm(blob_normals, axis=1, keepdims=True)
    dirty_tgt, dirty_n = np.concatenate([tgt, blob]), np.concatenate([normals, blob_normals])
    loose = icp.PoseChecks(max_residual_mm=1e9, min_overlap=0.0)
    clean = icp.fit_pose(src, tgt, "similarity", target_normals=normals, trim=0.1, max_points=10**6)
    dirty = icp.fit_pose(src, dirty_tgt, "similarity", target_normals=dirty_n, trim=0.1, max_points=10**6)
    untrimmed = icp.fit_pose(src, dirty_tgt, "similarity", target_normals=dirty_n, trim=0.0, max_points=10**6,
                             checks=loose)
    extent = np.ptp(tgt, axis=0).max()

    def err(f):
        return np.linalg.norm(frames.apply_affine(f.affine, src) - frames.apply_affine(truth, src), axis=1).mean()

    assert dirty.stage == "similarity"
    assert err(dirty) < 0.01 * extent
    assert err(untrimmed) > 3 * err(dirty)  # the blob pulls an untrimmed fit
    assert err(clean) < 1e-3 * extent


def test_an_implausible_stage_falls_back_and_says_why():
    src = _bumpy_surface()
    # a target twice the size: the similarity stage's scale is refused, the rigid one kept
    tgt = 2.0 * (src - src.mean(axis=0)) + src.mean(axis=0)
    fit = icp.fit_pose(src, tgt, "affine", checks=icp.PoseChecks(max_residual_mm=1e9, min_overlap=0.0))
    assert fit.stage == "rigid" and fit.fell_back
    assert "scale" in fit.rejected["similarity"]
    assert "similarity: scale" in fit.describe() and "rejected" in fit.describe()
    # no stage passes a strict residual: centroid alignment, the pure translation
    none = icp.fit_pose(src, tgt, "affine", checks=icp.PoseChecks(max_residual_mm=1e-3))
    assert none.stage == "centroid"
    np.testing.assert_allclose(none.affine[:3, :3], np.eye(3))
    np.testing.assert_allclose(none.affine[:3, 3], tgt.mean(axis=0) - src.mean(axis=0))


class _RefuseFirst(icp.PoseChecks):
    """Refuses the first ``n`` fits it is asked about (the best start's chain is checked first,
    its highest stage first), passes the rest."""

    def __init__(self, n: int):
        super().__init__(max_residual_mm=1e9, min_overlap=0.0)
        self.n, self.calls = n, 0

    def failures(self, affine, residual, overlap):
        self.calls += 1
        return ["refused by the test"] if self.calls <= self.n else []


def test_a_refused_best_start_is_retried_from_the_other_starts():
    src, tgt, normals, truth, _ = _known_map("affine", 2)
    kw = dict(target_normals=normals, trim=0.05, iterations=(60, 60, 60), max_points=10**6)
    plain = icp.fit_pose(src, tgt, "affine", **kw)
    assert plain.start_rank == 0 and "rotation start" not in plain.describe()
    # the best start's affine fit refused: the next start's chain reaches the affine map, not the
    # best chain's similarity fit (which passed, and is only the fall-back)
    fit = icp.fit_pose(src, tgt, "affine", checks=_RefuseFirst(1), **kw)
    assert fit.stage == "affine" and fit.start_rank == 1 and not fit.fell_back
    assert fit.rejected == {"affine": "refused by the test"}
    assert "from rotation start 2 by score" in fit.describe()
    extent = np.ptp(tgt, axis=0).max()
    assert np.abs(frames.apply_affine(fit.affine, src) - frames.apply_affine(truth, src)).max() < 1e-3 * extent
    # every start's affine fit refused (each chain: affine refused, similarity passes): the best
    # similarity fit over the seven chains, the best start's reason reported
    checks = icp.PoseChecks(max_residual_mm=1e9, min_overlap=0.0, max_anisotropy=1.0 + 1e-9)
    lower = icp.fit_pose(src, tgt, "affine", checks=checks, **kw)
    assert lower.stage == "similarity" and lower.fell_back and "anisotropy" in lower.rejected["affine"]


def test_mode_none_is_the_centroid_translation_and_bad_arguments_are_refused():
    src = _bumpy_surface()
    fit = icp.fit_pose(src, src + 3.0, "none")
    assert fit.stage == "centroid" and not fit.fell_back
    np.testing.assert_allclose(fit.affine[:3, 3], 3.0)
    with pytest.raises(ValueError, match="pose mode"):
        icp.fit_pose(src, src, "projective")
    with pytest.raises(ValueError, match="at least 4"):
        icp.fit_pose(src[:3], src, "rigid")


def test_umeyama_and_least_squares_against_exact_maps():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3))
    truth = _transform("similarity", rng)
    np.testing.assert_allclose(icp.umeyama(x, frames.apply_affine(truth, x)), truth, atol=1e-10)
    aff = _transform("affine", rng)
    np.testing.assert_allclose(icp.least_squares_affine(x, frames.apply_affine(aff, x)), aff, atol=1e-10)
    rigid = icp.umeyama(x, frames.apply_affine(truth, x), scaling=False)
    np.testing.assert_allclose(np.linalg.det(rigid[:3, :3]), 1.0, atol=1e-10)


def test_surface_overlap_counts_both_sides_so_surplus_or_missing_target_surface_halves_one_term():
    src = _bumpy_surface()

    def overlap(tgt):
        return icp.surface_overlap(cKDTree(tgt).query(src)[0], cKDTree(src).query(tgt)[0], 3.0)

    assert overlap(src) == pytest.approx(1.0)
    # a mask that also holds a second, far surface (a neighbouring vertebra's piece): only the
    # target side drops, to 1/2, so the symmetric overlap is 3/4 where the target side alone read 1/2
    assert overlap(np.concatenate([src, src + np.array([200.0, 0.0, 0.0])])) == pytest.approx(0.75)
    # a target missing half of the surface: the source side drops instead
    half = src[src[:, 0] > np.median(src[:, 0])]
    assert overlap(half) == pytest.approx(0.75, abs=0.03)
    assert overlap(src + np.array([200.0, 0.0, 0.0])) == 0.0


def test_the_kdtree_finds_scipys_nearest_points_and_works_in_a_forked_worker():
    """The ICP's k-d tree (pykdtree) returns the exact nearest points, as scipy's cKDTree, and a
    forked DataLoader-like worker (torch set to one thread, as DataLoader workers are) can still
    query after its parent ran both torch's OpenMP pool and the queries."""
    import multiprocessing

    import torch

    rng = np.random.default_rng(4)
    data, queries = rng.normal(size=(3000, 3)) * 20, rng.normal(size=(2000, 3)) * 25
    d, i = icp.KDTree(data).query(queries)
    d_ref, i_ref = cKDTree(data).query(queries)
    np.testing.assert_array_equal(i.astype(np.int64), i_ref)
    np.testing.assert_allclose(d, d_ref, rtol=1e-12)
    torch.nn.functional.conv3d(torch.rand(1, 4, 24, 24, 24), torch.rand(4, 4, 3, 3, 3))
    child = multiprocessing.get_context("fork").Process(target=_query_in_worker, args=(data, queries))
    child.start()
    child.join(timeout=60)
    if child.is_alive():
        child.kill()
        pytest.fail("a forked worker hung in its first k-d tree query")
    assert child.exitcode == 0


def _query_in_worker(data, queries):
    import torch

    torch.set_num_threads(1)
    icp.KDTree(data).query(queries)


@pytest.mark.parametrize("kind", ["rigid", "affine"])
def test_a_target_the_scan_cuts_is_fitted_from_the_source_points_it_could_show(kind):
    """A scan's range ends inside the target (a third of it above is missing). Told which moved
    source points the scan holds, the fit recovers the map; paired everywhere, the source's part
    beyond the scan's end pulls it onto the visible part."""
    rng = np.random.default_rng(2)
    mesh = _bumpy_mesh()
    src = np.asarray(mesh.vertices)
    truth = _transform(kind, rng)
    tgt, normals = _moved(mesh, truth, rng.permutation(len(src)))
    end = np.quantile(tgt[:, 2], 0.65)
    visible = tgt[:, 2] <= end
    extent = np.ptp(tgt, axis=0).max()

    def error(fit):
        return np.abs(frames.apply_affine(fit.affine, src) - frames.apply_affine(truth, src)).max()

    kw = dict(target_normals=normals[visible], trim=0.05, iterations=(60, 60, 60), max_points=10**6)
    told = icp.fit_pose(src, tgt[visible], kind, source_known=lambda p: p[:, 2] <= end, **kw)
    blind = icp.fit_pose(src, tgt[visible], kind, **kw)
    assert told.stage == kind and error(told) < 1e-3 * extent, (error(told), extent)
    assert error(blind) > 0.01 * extent, (error(blind), extent)
    # everywhere known is the plain fit
    plain = icp.fit_pose(src, tgt, kind, **{**kw, "target_normals": normals})
    same = icp.fit_pose(src, tgt, kind, source_known=lambda p: np.ones(len(p), bool),
                        **{**kw, "target_normals": normals})
    np.testing.assert_array_equal(plain.affine, same.affine)
