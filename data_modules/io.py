"""Reading and writing volumes: one internal representation for every format.

A :class:`Volume` is a 3-D numpy array indexed (i, j, k) plus the 4x4 affine that maps voxel
indices to RAS world millimetres (the NIfTI / nibabel convention). NIfTI is read with nibabel;
MetaImage (``.mha``/``.mhd``+``.raw``) and NRRD with SimpleITK, whose LPS origin and direction
cosines are converted to RAS here. Every problem raises :class:`DataError` naming the file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import nibabel as nib
import numpy as np

from data_modules.errors import DataError
from gnnreg.atomic import atomic_write

NIFTI_SUFFIXES = (".nii", ".nii.gz")
ITK_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class Volume:
    array: np.ndarray
    affine: np.ndarray
    path: Path | None = None

    @property
    def spacing(self) -> np.ndarray:
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def axcodes(self) -> tuple[str, ...]:
        return nib.aff2axcodes(self.affine)


def _suffix(path: Path) -> str:
    name = path.name.lower()
    for s in NIFTI_SUFFIXES + ITK_SUFFIXES:
        if name.endswith(s):
            return s
    return path.suffix.lower()


def load_volume(path: str | Path, *, labels: bool = False) -> Volume:
    """Read a 3-D image (``labels=False``, float32) or an integer label map (``labels=True``).

    Raises :class:`DataError` for a missing/unreadable/corrupted file, a volume that is not
    3-D, non-finite voxels, non-integer labels or a singular affine.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    suffix = _suffix(path)
    if suffix in NIFTI_SUFFIXES:
        array, affine = _read_nifti(path)
    elif suffix in ITK_SUFFIXES:
        array, affine = _read_itk(path)
    else:
        raise DataError(path, f"unsupported file type {suffix!r} (expected NIfTI, MetaImage or NRRD)")
    while array.ndim > 3 and array.shape[-1] == 1:
        array = array[..., 0]
    if array.ndim != 3:
        raise DataError(path, f"expected a 3-D volume, got shape {tuple(array.shape)}")
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise DataError(path, "the voxel-to-world affine is singular or not finite")
    if labels:
        if np.issubdtype(array.dtype, np.floating):
            if not np.all(np.isfinite(array)):
                raise DataError(path, "label map contains NaN or inf voxels")
            rounded = np.rint(array)
            if np.any(np.abs(rounded - array) > 1e-3):
                raise DataError(path, "label map has non-integer values")
            array = rounded
        if array.min() < 0:
            raise DataError(path, "label map has negative labels")
        array = array.astype(np.int32)
    else:
        array = array.astype(np.float32, copy=False)
        if not np.all(np.isfinite(array)):
            bad = int(np.count_nonzero(~np.isfinite(array)))
            raise DataError(path, f"image contains {bad} NaN or inf voxels")
    return Volume(np.ascontiguousarray(array), affine.astype(np.float64), path)


def _read_nifti(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        img = nib.load(str(path))
        array = np.asanyarray(img.dataobj)
        affine = img.affine
    except Exception as exc:  # nibabel raises many types for corrupt files
        raise DataError(path, f"cannot read NIfTI file ({type(exc).__name__}: {exc})") from None
    return np.asarray(array), np.asarray(affine)


def _check_metaimage_header(path: Path) -> None:
    """Give clear errors for the common broken ``.mhd`` cases before SimpleITK sees them."""
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise DataError(path, f"cannot read MetaImage header ({exc})") from None
    fields = dict(
        (m.group(1).strip(), m.group(2).strip())
        for m in re.finditer(r"^\s*([A-Za-z]+)\s*=\s*(.*?)\s*$", text, re.M)
    )
    data_file = fields.get("ElementDataFile")
    if data_file is None:
        raise DataError(path, "MetaImage header has no ElementDataFile")
    if data_file.upper() == "LOCAL" or data_file.upper().startswith("LIST"):
        return
    raw = path.parent / data_file
    if not raw.is_file():
        raise DataError(raw, f"raw data file named by {path.name} is missing")
    try:
        dims = [int(x) for x in fields["DimSize"].split()]
    except (KeyError, ValueError):
        raise DataError(path, "MetaImage header has no valid DimSize") from None
    sizes = {"MET_UCHAR": 1, "MET_CHAR": 1, "MET_USHORT": 2, "MET_SHORT": 2, "MET_UINT": 4,
             "MET_INT": 4, "MET_FLOAT": 4, "MET_DOUBLE": 8, "MET_ULONG": 8, "MET_LONG": 8}
    etype = fields.get("ElementType", "")
    compressed = fields.get("CompressedData", "False").lower() == "true"
    if etype in sizes and not compressed:
        channels = int(fields.get("ElementNumberOfChannels", "1"))
        expected = int(np.prod(dims)) * sizes[etype] * channels
        actual = raw.stat().st_size
        if actual < expected:
            raise DataError(raw, f"raw data is short: {actual} bytes, header {path.name} needs {expected}")


def _read_itk(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import SimpleITK as sitk

    if _suffix(path) == ".mhd":
        _check_metaimage_header(path)
    try:
        img = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown error"
        raise DataError(path, f"cannot read image ({first})") from None
    if img.GetDimension() != 3:
        raise DataError(path, f"expected a 3-D volume, got {img.GetDimension()}-D")
    array = sitk.GetArrayFromImage(img)  # (k, j, i)
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise DataError(path, "expected a scalar image, got a vector image")
    array = np.transpose(array, (2, 1, 0))
    direction = np.asarray(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    lps = np.eye(4)
    lps[:3, :3] = direction @ np.diag(img.GetSpacing())
    lps[:3, 3] = img.GetOrigin()
    return array, LPS_TO_RAS @ lps


def save_nifti(array: np.ndarray, affine: np.ndarray, path: str | Path) -> Path:
    """Write a NIfTI file atomically (temporary name, then rename), qform/sform code 1."""
    path = Path(path)
    img = nib.Nifti1Image(np.asarray(array), np.asarray(affine, dtype=np.float64))
    img.set_qform(affine, code=1)
    img.set_sform(affine, code=1)
    with atomic_write(path) as tmp:
        nib.save(img, str(tmp))
    return path
