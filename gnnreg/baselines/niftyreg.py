"""NiftyReg baseline: ``reg_f3d`` free-form deformation (Modat et al. 2010).

The paper (Sec. 3) ran NiftyReg "with SSD as the similarity measure regularised by bending
energy, with otherwise default configurations"; :func:`register_f3d` does that by default
(``--ssd``, ``-be 0.001``), optionally after a ``reg_aladin`` affine initialisation.

Direction convention (verified in ``tests/test_niftyreg.py``)
-------------------------------------------------------------
NiftyReg calls the fixed image the *reference* (``-ref``) and the moving image the *floating*
image (``-flo``). The deformation field written by ``reg_transform -ref fixed -def cpp out`` lives on
the fixed image's grid and holds, at every fixed voxel, the world position (mm, RAS, the frame
nibabel's ``img.affine`` reports) of the corresponding point in the moving image::

    T(x_fixed) = x_moving

So points move fixed -> moving by *sampling* T (:func:`map_points_fixed_to_moving`, exact up to
trilinear interpolation of the field), while images move moving -> fixed by *resampling*
(``warped`` = moving image on the fixed grid). Carrying points moving -> fixed needs T^-1, which
:func:`map_points_moving_to_fixed` solves per point by Newton's method.

For TRE of a reference -> target registration the simplest correct choice is
``fixed = reference`` and ``moving = target``: the reference's points are then carried to the
target by sampling, ``p_target = T(p_reference)``, with no inversion. Use
:func:`transfer_points` with ``points_in="fixed"`` for that; ``points_in="moving"`` inverts.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sysconfig
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Literal

import nibabel as nib
import numpy as np
from scipy import ndimage

from gnnreg.mesh.frames import voxel_to_world, world_to_voxel

BINARIES = ("reg_aladin", "reg_f3d", "reg_resample", "reg_transform")
BIN_ENV = "GNNREG_NIFTYREG_BIN"
INSTALL_HINT = (
    "Install the NiftyReg baseline with `make install-baselines`, or with\n"
    "    CMAKE_POLICY_VERSION_MINIMUM=3.5 pip install --no-cache-dir '.[baselines]'\n"
    "(PyPI niftyreg==1.5.70rc1 is source-only and builds the reg_* binaries into "
    "site-packages/niftyreg/bin/ or, with scikit-build >= 1.0, the environment's bin/), or point the "
    "environment variable "
    f"{BIN_ENV} at a folder holding {', '.join(BINARIES)}."
)

# NiftyReg's nifti reader prints this and zero-fills the rest when an image file is cut short.
_TRUNCATED_READ = "nifti_read_buffer"
# NiftyReg's NREG_TRANS_TYPE codes, stored in intent_p1 of fields it writes (intent_name NREG_TRANS).
_DEF_FIELD, _DISP_FIELD = 0, 1

Space = Literal["fixed", "moving"]


class NiftyRegNotFound(RuntimeError):
    """The NiftyReg command-line binaries cannot be found."""


class NiftyRegError(RuntimeError):
    """A NiftyReg command failed; the message holds the command line and the tail of its output."""

    def __init__(self, cmd: Sequence[str], returncode: int, stdout: str, stderr: str, reason: str = ""):
        self.cmd = [str(c) for c in cmd]
        self.returncode = returncode
        self.stdout = stdout
        self.stderr = stderr
        why = reason or f"exited with status {returncode}"
        super().__init__(
            f"NiftyReg command {why}:\n  $ {shlex.join(self.cmd)}\n"
            f"--- stderr (tail) ---\n{_tail(stderr)}\n--- stdout (tail) ---\n{_tail(stdout)}"
        )


# --------------------------------------------------------------------------- binaries


def find_binaries() -> dict[str, Path]:
    """Locate reg_aladin, reg_f3d, reg_resample and reg_transform.

    Looks in the folder named by ``$GNNREG_NIFTYREG_BIN`` if it is set (and nowhere else), otherwise
    in the installed ``niftyreg`` package's ``bin/`` folder, then in this Python environment's
    scripts folder (where a build with scikit-build >= 1.0 installs them; a venv's ``bin/`` is not
    on ``PATH`` unless activated), then on ``PATH``. All four come from the same place, so versions
    never mix. Raises :class:`NiftyRegNotFound` with install hints.
    """
    override = os.environ.get(BIN_ENV)
    if override:
        found = _binaries_in(Path(override))
        if found is None:
            missing = [b for b in BINARIES if not _is_executable(Path(override) / b)]
            raise NiftyRegNotFound(
                f"{BIN_ENV}={override!r} lacks executable(s) {', '.join(missing)}.\n{INSTALL_HINT}"
            )
        return found
    package_bin, scripts = _package_bin_dir(), _environment_scripts_dir()
    for folder in (package_bin, scripts):
        if folder is not None and (found := _binaries_in(folder)) is not None:
            return found
    on_path = {b: shutil.which(b) for b in BINARIES}
    if all(on_path.values()):
        return {b: Path(p) for b, p in on_path.items()}
    looked = (f"the niftyreg package ({package_bin or 'not installed'}), the environment's scripts "
              f"folder ({scripts}) and PATH")
    raise NiftyRegNotFound(f"NiftyReg binaries not found in {looked}.\n{INSTALL_HINT}")


def niftyreg_version(binaries: dict[str, Path] | None = None) -> str:
    """The version the binaries print (``reg_f3d --version``, e.g. ``"1.5.70"``), for the run log."""
    binaries = binaries or find_binaries()
    cmd = [str(binaries["reg_f3d"]), "--version"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    version = proc.stdout.strip().splitlines()[-1].strip() if proc.stdout.strip() else ""
    if proc.returncode != 0 or not version:
        raise NiftyRegError(cmd, proc.returncode, proc.stdout, proc.stderr, "printed no version")
    return version


def _package_bin_dir() -> Path | None:
    try:
        import niftyreg
    except ImportError:
        return None
    return Path(niftyreg.bin_path)


def _environment_scripts_dir() -> Path | None:
    """The running environment's scripts folder (a venv's ``bin/``)."""
    path = sysconfig.get_path("scripts")
    return Path(path) if path else None


def _binaries_in(folder: Path) -> dict[str, Path] | None:
    paths = {b: folder / b for b in BINARIES}
    return paths if all(_is_executable(p) for p in paths.values()) else None


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


# --------------------------------------------------------------------------- running


@dataclass(frozen=True)
class F3DResult:
    """Outputs of :func:`register_f3d`, all inside its ``workdir``.

    ``cpp``: B-spline control-point grid (includes the affine initialisation when one was used);
    ``warped``: moving image resampled onto the fixed grid; ``deformation``: dense field on the
    fixed grid, T(x_fixed) = x_moving in world mm; ``affine``: reg_aladin matrix (text) or None;
    ``log``: the commands and their standard output; ``seconds``: wall time of the whole run.
    """

    fixed: Path
    moving: Path
    cpp: Path
    warped: Path
    deformation: Path
    affine: Path | None
    log: str
    seconds: float

    def transfer_points(self, points: np.ndarray, *, points_in: Space) -> np.ndarray:
        """Carry world points from ``points_in`` space to the other one (see :func:`transfer_points`)."""
        return transfer_points(self.deformation, points, points_in=points_in)


def register_f3d(
    fixed: Path,
    moving: Path,
    workdir: Path,
    *,
    similarity: Literal["ssd", "nmi"] = "ssd",
    bending_energy: float = 0.001,
    affine_init: bool = False,
    threads: int = 1,
    extra_args: Sequence[str] = (),
    aladin_args: Sequence[str] = (),
) -> F3DResult:
    """Register ``moving`` (NiftyReg's floating image) to ``fixed`` (its reference image).

    Runs ``reg_aladin`` first when ``affine_init`` (its matrix goes to ``reg_f3d -aff``), then
    ``reg_f3d --ssd|--nmi -be bending_energy -omp threads [extra_args]``, then
    ``reg_transform -ref fixed -def cpp deformation``. Everything runs in a temporary folder inside
    ``workdir``; ``cpp.nii.gz``, ``warped.nii.gz``, ``deformation.nii.gz`` (and ``affine.txt``)
    are moved into ``workdir`` only once every step has succeeded.
    """
    fixed, moving = _check_image(fixed, "fixed"), _check_image(moving, "moving")
    if similarity not in ("ssd", "nmi"):
        raise ValueError(f"similarity must be 'ssd' or 'nmi', got {similarity!r}")
    if not np.isfinite(bending_energy) or bending_energy < 0:
        raise ValueError(f"bending_energy must be a finite number >= 0, got {bending_energy!r}")
    threads = _check_threads(threads)
    binaries = find_binaries()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    omp = ["-omp", str(threads)]

    start = time.perf_counter()
    log: list[str] = []
    with tempfile.TemporaryDirectory(prefix=".niftyreg-", dir=workdir) as tmp_name:
        tmp = Path(tmp_name)
        names = {"cpp": "cpp.nii.gz", "warped": "warped.nii.gz", "deformation": "deformation.nii.gz"}
        init: list[str] = []
        if affine_init:
            names["affine"] = "affine.txt"
            aladin_res = tmp / "aladin_warped.nii.gz"
            log.append(_run([binaries["reg_aladin"], "-ref", fixed, "-flo", moving,
                             "-aff", tmp / names["affine"], "-res", aladin_res, *omp, *aladin_args],
                            tmp, threads, expect=[tmp / names["affine"]]))
            init = ["-aff", str(tmp / names["affine"])]
        log.append(_run([binaries["reg_f3d"], "-ref", fixed, "-flo", moving, *init,
                         "-cpp", tmp / names["cpp"], "-res", tmp / names["warped"],
                         f"--{similarity}", "-be", repr(float(bending_energy)), *omp, *extra_args],
                        tmp, threads, expect=[tmp / names["cpp"], tmp / names["warped"]]))
        log.append(_run([binaries["reg_transform"], "-ref", fixed,
                         "-def", tmp / names["cpp"], tmp / names["deformation"], *omp],
                        tmp, threads, expect=[tmp / names["deformation"]]))
        outputs = {key: workdir / name for key, name in names.items()}
        for key, name in names.items():
            os.replace(tmp / name, outputs[key])
    return F3DResult(
        fixed=fixed, moving=moving, cpp=outputs["cpp"], warped=outputs["warped"],
        deformation=outputs["deformation"], affine=outputs.get("affine"),
        log="\n".join(log), seconds=time.perf_counter() - start,
    )


def resample(
    reference: Path,
    floating: Path,
    transform: Path,
    out: Path,
    interpolation: Literal["nearest", "linear", "cubic"] = "linear",
    *,
    pad: float = 0.0,
    threads: int = 1,
) -> Path:
    """Resample ``floating`` onto the grid of ``reference`` through ``transform`` (reg_resample).

    ``transform`` maps reference -> floating positions: a ``reg_f3d`` control-point grid, a
    deformation field, or a ``reg_aladin`` matrix. Use ``"nearest"`` (``-inter 0``) for masks and
    label maps. ``out`` is written only when reg_resample succeeds.
    """
    orders = {"nearest": 0, "linear": 1, "cubic": 3}
    if interpolation not in orders:
        raise ValueError(f"interpolation must be one of {sorted(orders)}, got {interpolation!r}")
    reference, floating = _check_image(reference, "reference"), _check_image(floating, "floating")
    transform = _check_transform(transform)
    threads = _check_threads(threads)
    binaries = find_binaries()
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".niftyreg-", dir=out.parent) as tmp_name:
        tmp_out = Path(tmp_name) / out.name
        _run([binaries["reg_resample"], "-ref", reference, "-flo", floating, "-trans", transform,
              "-res", tmp_out, "-inter", str(orders[interpolation]), "-pad", repr(float(pad)),
              "-omp", str(threads)], Path(tmp_name), threads, expect=[tmp_out])
        os.replace(tmp_out, out)
    return out


def _run(cmd: Sequence[object], cwd: Path, threads: int, expect: Sequence[Path]) -> str:
    """Run one NiftyReg command; raise :class:`NiftyRegError` unless it exits 0 and writes ``expect``."""
    cmd = [str(c) for c in cmd]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    try:
        proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    except OSError as err:
        raise NiftyRegError(cmd, -1, "", str(err), f"could not start ({err})") from err
    if proc.returncode < 0:  # NiftyReg segfaults on some bad inputs (e.g. an unreadable -trans file)
        raise NiftyRegError(cmd, proc.returncode, proc.stdout, proc.stderr,
                            f"was killed by {signal.Signals(-proc.returncode).name}")
    if proc.returncode != 0:
        raise NiftyRegError(cmd, proc.returncode, proc.stdout, proc.stderr)
    if _TRUNCATED_READ in proc.stderr:  # nifti_read_buffer zero-fills a short file and carries on
        raise NiftyRegError(cmd, proc.returncode, proc.stdout, proc.stderr,
                            "read an input image whose voxel data is truncated")
    missing = [str(p) for p in expect if not Path(p).is_file()]
    if missing:
        raise NiftyRegError(cmd, proc.returncode, proc.stdout, proc.stderr,
                            f"exited 0 but did not write {', '.join(missing)}")
    return f"$ {shlex.join(cmd)}\n{proc.stdout}{proc.stderr}"


def _check_image(path: Path, name: str) -> Path:
    """Resolve ``path`` and make sure it is a NIfTI image whose world frame is defined.

    NiftyReg and nibabel agree on the world frame when the sform or the qform is set (both use the
    sform first); with both codes 0 nibabel invents a centred frame that NiftyReg does not share.
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"{name} image {path} does not exist")
    try:
        header = nib.load(path).header
    except Exception as err:  # nibabel raises several types for unreadable files
        raise ValueError(f"{name} image {path} is not a readable NIfTI file: {err}") from err
    if not isinstance(header, nib.Nifti1Header):
        raise ValueError(f"{name} image {path} is not NIfTI ({type(header).__name__})")
    if int(header["sform_code"]) == 0 and int(header["qform_code"]) == 0:
        raise ValueError(f"{name} image {path} has neither sform nor qform set: its world frame is undefined")
    return path


def _check_transform(path: Path) -> Path:
    """A NIfTI transformation (grid or field), or a text file holding a 4x4 affine matrix.

    reg_resample silently misreads or segfaults on anything else, so it is checked here."""
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"transform file {path} does not exist")
    if path.name.endswith((".nii", ".nii.gz")):
        return _check_image(path, "transform")
    try:
        matrix = np.loadtxt(path, ndmin=2)
    except ValueError as err:
        raise ValueError(f"transform {path} is neither NIfTI nor a 4x4 affine matrix text: {err}") from err
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise ValueError(f"transform {path} holds a {matrix.shape} array, expected a 4x4 affine matrix")
    return path


def _check_threads(threads: int) -> int:
    if int(threads) != threads or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    return int(threads)


def _tail(text: str, lines: int = 20) -> str:
    return "\n".join(text.strip().splitlines()[-lines:]) or "(empty)"


# --------------------------------------------------------------------------- point transfer


@dataclass(frozen=True)
class DeformationField:
    """A dense NiftyReg deformation on the fixed grid: ``positions[i, j, k]`` = T(x_fixed) in world
    mm of the moving image, for the fixed voxel (i, j, k); ``affine`` is the fixed grid's voxel ->
    world matrix."""

    positions: np.ndarray  # (X, Y, Z, 3)
    affine: np.ndarray  # (4, 4)

    @classmethod
    def load(cls, path: Path) -> DeformationField:
        """Read a field written by ``reg_transform -def`` (or ``-disp``, converted to positions)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"deformation field {path} does not exist")
        img = nib.load(path)
        if img.ndim != 5 or img.shape[3] != 1 or img.shape[4] != 3:
            raise ValueError(f"deformation field {path} has shape {img.shape}, expected (X, Y, Z, 1, 3)")
        header = img.header
        data = np.asarray(img.dataobj, dtype=np.float64)[:, :, :, 0, :]
        kind = int(header["intent_p1"]) if _intent_name(header) == "NREG_TRANS" else _DEF_FIELD
        if kind == _DISP_FIELD:
            data = data + _grid_world(img.affine, data.shape[:3])
        elif kind != _DEF_FIELD:
            raise ValueError(f"{path} is a NiftyReg transformation of type {kind}, not a dense field")
        return cls(positions=data, affine=np.asarray(img.affine, dtype=np.float64))

    def sample(self, points_fixed: np.ndarray, *, outside: Literal["raise", "nan"] = "raise") -> np.ndarray:
        """T at world points of the fixed image (N, 3), by trilinear interpolation of the field.

        Points outside the fixed grid raise a ValueError (``outside="raise"``) or give NaN."""
        if outside not in ("raise", "nan"):
            raise ValueError(f"outside must be 'raise' or 'nan', got {outside!r}")
        points = _check_points(points_fixed)
        ijk = world_to_voxel(self.affine, points)
        bad = ((ijk < -1e-6) | (ijk > self._upper + 1e-6)).any(axis=1)
        if bad.any() and outside == "raise":
            raise ValueError(
                f"{int(bad.sum())} of {len(points)} points lie outside the fixed image grid, e.g. "
                f"{points[bad][0].tolist()} (world mm); pass outside='nan' to get NaN for them"
            )
        out = _trilinear(self.positions, np.clip(ijk, 0.0, self._upper))
        out[bad] = np.nan
        return out

    def jacobian(self, points_fixed: np.ndarray) -> np.ndarray:
        """dT/dx (N, 3, 3) at world points of the fixed image, from central differences of the field
        interpolated trilinearly."""
        ijk = np.clip(world_to_voxel(self.affine, _check_points(points_fixed)), 0.0, self._upper)
        sampled = _trilinear(self._d_dijk.reshape(*self._d_dijk.shape[:3], 9), ijk).reshape(-1, 3, 3)
        return sampled @ np.linalg.inv(self.affine[:3, :3])

    def clamp(self, points_fixed: np.ndarray) -> np.ndarray:
        """World points moved to the nearest position inside the fixed grid (voxel-wise clip)."""
        ijk = world_to_voxel(self.affine, _check_points(points_fixed))
        return voxel_to_world(self.affine, np.clip(ijk, 0.0, self._upper))

    @cached_property
    def _upper(self) -> np.ndarray:
        return np.asarray(self.positions.shape[:3], dtype=np.float64) - 1.0

    @cached_property
    def _d_dijk(self) -> np.ndarray:
        """dT_a / d(ijk)_b on the grid, shape (X, Y, Z, 3 [a], 3 [b])."""
        return np.stack(np.gradient(self.positions, axis=(0, 1, 2)), axis=-1)


def map_points_fixed_to_moving(
    deformation_field: Path | DeformationField,
    points_fixed: np.ndarray,
    *,
    outside: Literal["raise", "nan"] = "raise",
) -> np.ndarray:
    """Carry world points (N, 3) of the FIXED image to the MOVING image: x_moving = T(x_fixed).

    T is sampled trilinearly at each point's voxel position in the fixed grid (the field's grid).
    """
    return _as_field(deformation_field).sample(points_fixed, outside=outside)


def map_points_moving_to_fixed(
    deformation_field: Path | DeformationField,
    points_moving: np.ndarray,
    *,
    tol_mm: float = 1e-3,
    max_iter: int = 50,
) -> np.ndarray:
    """Carry world points (N, 3) of the MOVING image to the FIXED image: solve T(x) = p for x.

    Newton's method, x <- x - J_T(x)^-1 (T(x) - p), started from the sampled inverse-displacement
    guess x0 = p - (T(p) - p). Points whose residual |T(x) - p| stays above ``tol_mm`` (the
    solution lies outside the fixed grid, or T folds there) come back as NaN.
    """
    field = _as_field(deformation_field)
    target = _check_points(points_moving)
    x = field.clamp(target)
    x = field.clamp(x - (field.sample(x) - x))
    for _ in range(max_iter):
        residual = field.sample(x) - target
        if (np.linalg.norm(residual, axis=1) <= tol_mm).all():
            break
        jac = field.jacobian(x)
        jac[np.abs(np.linalg.det(jac)) < 1e-9] = np.eye(3)
        x = field.clamp(x - np.linalg.solve(jac, residual[..., None])[..., 0])
    residual = np.linalg.norm(field.sample(x) - target, axis=1)
    x[~(residual <= tol_mm)] = np.nan
    return x


def transfer_points(
    deformation_field: Path | DeformationField,
    points: np.ndarray,
    *,
    points_in: Space,
) -> np.ndarray:
    """Carry world points from the space named by ``points_in`` ("fixed" or "moving") to the other.

    ``points_in="fixed"`` samples T (exact); ``points_in="moving"`` inverts T by Newton's method.
    """
    if points_in == "fixed":
        return map_points_fixed_to_moving(deformation_field, points)
    if points_in == "moving":
        return map_points_moving_to_fixed(deformation_field, points)
    raise ValueError(f"points_in must be 'fixed' or 'moving', got {points_in!r}")


def _as_field(field: Path | DeformationField) -> DeformationField:
    return field if isinstance(field, DeformationField) else DeformationField.load(Path(field))


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    return points


def _trilinear(volume: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of the channels of ``volume`` (X, Y, Z, C) at voxel positions (N, 3)."""
    coords = ijk.T
    return np.stack(
        [ndimage.map_coordinates(volume[..., c], coords, order=1, mode="nearest")
         for c in range(volume.shape[-1])],
        axis=-1,
    )


def _grid_world(affine: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*(np.arange(n, dtype=np.float64) for n in shape), indexing="ij"), axis=-1)
    return voxel_to_world(affine, ijk)


def _intent_name(header: nib.Nifti1Header) -> str:
    name = header["intent_name"]
    return (name.item() if hasattr(name, "item") else name).decode(errors="replace").strip("\x00 ")
