"""NiftyReg wrapper on synthetic pairs with a known translation.

The phantom is a continuous world-space function (a blurred box plus Gaussian blobs); the moving
image samples it shifted by ``t``, so the true correspondence is x_moving = x_fixed + t whatever
the two grids are. Needs the NiftyReg binaries (``make install-baselines``); skipped otherwise.
"""

from __future__ import annotations

import os
import subprocess

import nibabel as nib
import numpy as np
import pytest
from scipy.special import erf

from gnnreg.baselines import niftyreg as nr
from gnnreg.mesh.frames import voxel_to_world

CENTRE = np.array([-37.0, 19.0, -96.0])  # phantom centre, world mm (non-trivial origin)
BOX_LO, BOX_HI = CENTRE + np.array([-14.0, -10.0, -16.0]), CENTRE + np.array([12.0, 14.0, 10.0])
SHAPE = (40, 40, 40)
SPACING = 2.0
SHIFT = np.array([4.0, -6.0, 2.0])  # moving content = fixed content translated by SHIFT (mm)
FAST = ("-ln", "2", "-maxit", "100")


def phantom(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intensity and box mask at world points x (..., 3)."""
    box = np.prod([0.5 * (erf((x[..., a] - BOX_LO[a]) / 2.0) - erf((x[..., a] - BOX_HI[a]) / 2.0))
                   for a in range(3)], axis=0)
    value = box.copy()
    rng = np.random.default_rng(0)
    for _ in range(8):
        mean, sigma, amp = CENTRE + rng.uniform(-22, 22, 3), rng.uniform(3, 6, 3), rng.uniform(0.5, 1.0)
        value += amp * np.exp(-0.5 * (((x - mean) / sigma) ** 2).sum(-1))
    return value, box > 0.5


def centred_affine(axes: np.ndarray, shape: tuple[int, int, int], centre: np.ndarray) -> np.ndarray:
    """voxel -> world affine with 3x3 part ``axes`` whose grid centre lands on ``centre``."""
    affine = np.eye(4)
    affine[:3, :3] = axes
    affine[:3, 3] = centre - axes @ ((np.asarray(shape) - 1) / 2.0)
    return affine


def grid_world(affine: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1)
    return voxel_to_world(affine, ijk)


def save(path, data: np.ndarray, affine: np.ndarray):
    img = nib.Nifti1Image(np.asarray(data, dtype=np.float32), affine)
    img.set_qform(affine, code=1)
    img.set_sform(affine, code=1)
    nib.save(img, path)
    return path


def make_pair(folder, fixed_affine, moving_affine, shift, moving_shape=SHAPE):
    """Write fixed/moving images and masks; moving content is the fixed content moved by ``shift``."""
    x_fixed, x_moving = grid_world(fixed_affine, SHAPE), grid_world(moving_affine, moving_shape)
    (f_img, f_mask), (m_img, m_mask) = phantom(x_fixed), phantom(x_moving - shift)
    return {
        "fixed": save(folder / "fixed.nii.gz", f_img, fixed_affine),
        "moving": save(folder / "moving.nii.gz", m_img, moving_affine),
        "fixed_mask": f_mask,
        "moving_mask": save(folder / "moving_mask.nii.gz", m_mask, moving_affine),
    }


def inner_points(n: int, margin: float = 4.0) -> np.ndarray:
    """Seeded world points inside the box, ``margin`` mm from its faces."""
    return np.random.default_rng(1).uniform(BOX_LO + margin, BOX_HI - margin, size=(n, 3))


def dice(a: np.ndarray, b: np.ndarray) -> float:
    return 2.0 * np.logical_and(a, b).sum() / (a.sum() + b.sum())


@pytest.fixture(scope="module")
def binaries(niftyreg_binaries):
    return niftyreg_binaries


@pytest.fixture(scope="module")
def translated(binaries, tmp_path_factory):
    """Axis-aligned 40^3 grid at 2 mm, both images on the same grid, reg_f3d with SSD only."""
    folder = tmp_path_factory.mktemp("translated")
    affine = centred_affine(np.eye(3) * SPACING, SHAPE, CENTRE + 1.0)
    pair = make_pair(folder, affine, affine, SHIFT)
    result = nr.register_f3d(pair["fixed"], pair["moving"], folder / "out", extra_args=FAST)
    return pair, result


def test_field_carries_fixed_points_to_moving_by_the_shift(translated):
    _, result = translated
    points = inner_points(60)
    mapped = nr.map_points_fixed_to_moving(result.deformation, points)
    error = np.linalg.norm(mapped - (points + SHIFT), axis=1)
    assert error.max() < 1.0, error.max()  # the opposite sign would be off by |2 t| = 14.9 mm
    assert error.mean() < 0.5


def test_sampling_matches_niftyreg_landmark_transform(translated, binaries, tmp_path):
    """Our trilinear sampling of the dense field agrees with NiftyReg's own ``reg_transform -land``."""
    pair, result = translated
    points = inner_points(25, margin=0.0) + 0.37  # off the voxel centres
    np.savetxt(tmp_path / "in.txt", points)
    subprocess.run([str(binaries["reg_transform"]), "-ref", str(pair["fixed"]),
                    "-land", str(result.cpp), str(tmp_path / "in.txt"), str(tmp_path / "out.txt")],
                   check=True, capture_output=True)
    expected = np.loadtxt(tmp_path / "out.txt")
    np.testing.assert_allclose(nr.map_points_fixed_to_moving(result.deformation, points), expected, atol=0.05)


def test_displacement_field_file_loads_to_the_same_positions(translated, binaries, tmp_path):
    pair, result = translated
    disp = tmp_path / "disp.nii.gz"
    subprocess.run([str(binaries["reg_transform"]), "-ref", str(pair["fixed"]),
                    "-disp", str(result.cpp), str(disp)], check=True, capture_output=True)
    from_disp, from_def = nr.DeformationField.load(disp), nr.DeformationField.load(result.deformation)
    np.testing.assert_allclose(from_disp.positions, from_def.positions, atol=1e-3)
    np.testing.assert_allclose(from_disp.affine, from_def.affine)


def test_moving_points_go_back_through_the_inverse(translated):
    _, result = translated
    points = inner_points(40)
    field = nr.DeformationField.load(result.deformation)
    back = nr.map_points_moving_to_fixed(field, points + SHIFT)
    assert np.linalg.norm(back - points, axis=1).max() < 1.0
    round_trip = nr.map_points_moving_to_fixed(field, field.sample(points), tol_mm=1e-4)
    np.testing.assert_allclose(round_trip, points, atol=1e-3)
    np.testing.assert_array_equal(nr.transfer_points(field, points + SHIFT, points_in="moving"), back)
    np.testing.assert_array_equal(result.transfer_points(points, points_in="fixed"), field.sample(points))


def test_inverse_of_points_outside_the_grid_is_nan(translated):
    _, result = translated
    far = np.array([[500.0, 500.0, 500.0], CENTRE + SHIFT])
    out = nr.map_points_moving_to_fixed(result.deformation, far)
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


def test_nearest_neighbour_mask_resample_recovers_the_fixed_mask(translated, tmp_path):
    pair, result = translated
    for transform in (result.cpp, result.deformation):
        out = nr.resample(pair["fixed"], pair["moving_mask"], transform, tmp_path / "mask.nii.gz", "nearest")
        warped = np.asarray(nib.load(out).dataobj)
        assert set(np.unique(warped)) <= {0.0, 1.0}  # nearest neighbour: no blended labels
        assert dice(warped > 0.5, pair["fixed_mask"]) > 0.9
    unregistered = np.asarray(nib.load(pair["moving_mask"]).dataobj) > 0.5  # same grid as fixed
    assert dice(unregistered, pair["fixed_mask"]) < 0.7


def test_oriented_grids_with_affine_init(binaries, tmp_path):
    """Fixed axes permuted and flipped (det < 0), moving on another grid, a larger shift."""
    fixed_axes = SPACING * np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    fixed_affine = centred_affine(fixed_axes, SHAPE, CENTRE)
    moving_shape = (44, 40, 36)
    shift = np.array([7.0, -9.0, 5.0])
    moving_centre = CENTRE + np.array([3.0, -2.0, 4.0])
    moving_affine = centred_affine(np.diag([1.8, 2.0, 2.2]), moving_shape, moving_centre)
    pair = make_pair(tmp_path, fixed_affine, moving_affine, shift, moving_shape)
    result = nr.register_f3d(pair["fixed"], pair["moving"], tmp_path / "out", affine_init=True,
                             extra_args=FAST, aladin_args=("-rigOnly",))  # rigid keeps the test fast
    assert result.affine is not None and result.affine.is_file()
    matrix = np.loadtxt(result.affine)  # Affine x Reference = Floating: fixed world -> moving world
    np.testing.assert_allclose(voxel_to_world(matrix, CENTRE), CENTRE + shift, atol=1.0)
    points = inner_points(60)
    mapped = nr.map_points_fixed_to_moving(result.deformation, points)
    error = np.linalg.norm(mapped - (points + shift), axis=1)
    assert error.max() < 1.0, error.max()
    assert {p.name for p in (tmp_path / "out").iterdir()} == {
        "cpp.nii.gz", "warped.nii.gz", "deformation.nii.gz", "affine.txt"}


def test_missing_binaries_explain_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setenv(nr.BIN_ENV, str(tmp_path))
    with pytest.raises(nr.NiftyRegNotFound) as err:
        nr.find_binaries()
    message = str(err.value)
    for hint in ("make install-baselines", "CMAKE_POLICY_VERSION_MINIMUM=3.5", "--no-cache-dir",
                 ".[baselines]", "reg_f3d", str(tmp_path)):
        assert hint in message
    monkeypatch.delenv(nr.BIN_ENV)
    monkeypatch.setattr(nr, "_package_bin_dir", lambda: None)
    monkeypatch.setattr(nr, "_environment_scripts_dir", lambda: tmp_path / "scripts")
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(nr.NiftyRegNotFound, match="make install-baselines"):
        nr.find_binaries()


def fake_binaries(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        (folder / name).write_text("#!/bin/sh\n")
        (folder / name).chmod(0o755)
    return {name: folder / name for name in names}


def test_binaries_in_the_environment_scripts_folder_are_found(tmp_path, monkeypatch):
    """scikit-build >= 1.0 installs niftyreg's reg_* into the venv's bin/ (not on PATH unless the venv
    is activated) and leaves the package's bin/ empty; a package bin/ with all four still wins, and
    a folder holding only some of them is never mixed with another."""
    monkeypatch.delenv(nr.BIN_ENV, raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    package, scripts = tmp_path / "package_bin", tmp_path / "venv_bin"
    package.mkdir()
    monkeypatch.setattr(nr, "_package_bin_dir", lambda: package)
    monkeypatch.setattr(nr, "_environment_scripts_dir", lambda: scripts)
    expected = fake_binaries(scripts, nr.BINARIES)
    assert nr.find_binaries() == expected
    fake_binaries(package, nr.BINARIES[:2])  # incomplete: still the scripts folder
    assert nr.find_binaries() == expected
    complete = fake_binaries(package, nr.BINARIES)
    assert nr.find_binaries() == complete


def test_environment_variable_overrides_the_search(binaries, tmp_path, monkeypatch):
    for name, path in binaries.items():
        os.symlink(path, tmp_path / name)
    monkeypatch.setenv(nr.BIN_ENV, str(tmp_path))
    assert nr.find_binaries() == {name: tmp_path / name for name in nr.BINARIES}


def test_version_is_the_binaries_own(binaries):
    import niftyreg

    version = nr.niftyreg_version()
    assert version[0].isdigit() and version.count(".") == 2
    assert niftyreg.__version__.startswith(version)  # e.g. binaries 1.5.70, package 1.5.70rc1


def test_failing_command_reports_command_and_keeps_workdir_clean(translated, tmp_path):
    pair, _ = translated
    img = nib.load(pair["fixed"])
    truncated = tmp_path / "truncated.nii"  # header readable, voxel data cut short
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj), img.affine, img.header), truncated)
    truncated.write_bytes(truncated.read_bytes()[:2000])
    with pytest.raises(nr.NiftyRegError, match="truncated") as err:
        nr.register_f3d(truncated, pair["moving"], tmp_path / "out", extra_args=FAST)
    assert "reg_f3d" in str(err.value) and str(truncated) in str(err.value)
    assert list((tmp_path / "out").iterdir()) == []

    absent_mask = tmp_path / "absent_mask.nii.gz"  # reg_f3d segfaults on an unreadable -rmask
    with pytest.raises(nr.NiftyRegError, match="killed by SIGSEGV") as err:
        nr.register_f3d(pair["fixed"], pair["moving"], tmp_path / "out", extra_args=("-rmask", absent_mask))
    assert "reg_f3d" in str(err.value) and str(absent_mask) in str(err.value)
    assert list((tmp_path / "out").iterdir()) == []


def test_bad_arguments_are_named(translated, tmp_path):
    pair, result = translated
    with pytest.raises(ValueError, match="similarity"):
        nr.register_f3d(pair["fixed"], pair["moving"], tmp_path, similarity="ncc")
    no_frame = tmp_path / "no_frame.nii.gz"
    img = nib.Nifti1Image(np.zeros((4, 4, 4), np.float32), np.eye(4))
    img.set_qform(None, code=0)
    img.set_sform(None, code=0)
    nib.save(img, no_frame)
    with pytest.raises(ValueError, match="neither sform nor qform"):
        nr.register_f3d(no_frame, pair["moving"], tmp_path)
    with pytest.raises(FileNotFoundError, match="moving image"):
        nr.register_f3d(pair["fixed"], tmp_path / "absent.nii.gz", tmp_path)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        nr.map_points_fixed_to_moving(result.deformation, CENTRE)
    with pytest.raises(ValueError, match="outside the fixed image grid"):
        nr.map_points_fixed_to_moving(result.deformation, np.array([[500.0, 0.0, 0.0]]))
    assert np.isnan(nr.map_points_fixed_to_moving(result.deformation, np.array([[500.0, 0, 0]]),
                                                  outside="nan")).all()
    with pytest.raises(ValueError, match="points_in"):
        nr.transfer_points(result.deformation, CENTRE[None], points_in="reference")
    with pytest.raises(ValueError, match="expected"):
        nr.DeformationField.load(pair["fixed"])
    garbage = tmp_path / "transform.txt"  # reg_resample would misread this silently
    garbage.write_text("not a transformation\n")
    with pytest.raises(ValueError, match="4x4 affine") as err:
        nr.resample(pair["fixed"], pair["moving"], garbage, tmp_path / "res.nii.gz")
    assert str(garbage) in str(err.value) and not (tmp_path / "res.nii.gz").exists()
