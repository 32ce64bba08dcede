"""Preprocessing of one vertebra: the paper's Section 4.1 pipeline.

Reorientation, resampling and cropping happen in ONE interpolation: the crop is a RAS-aligned
isotropic grid (``spacing`` mm, ``crop_size`` voxels in (R, A, S) axis order) centred on the
vertebra (``crop_centre``: the centre of its world bounding box by default, or its voxel centroid),
and every crop voxel is sampled from the source volume at its world position
(``scipy.ndimage.affine_transform``). Any source orientation or oblique direction cosines
therefore land in the same canonical frame. The crop is stored ``margin`` voxels larger on every
side so training can draw the paper's random offset "from the vertebral center" without going
back to the source.

Crop centre. A lumbar vertebra's posterior elements (the spinous process reaches far behind the
mask centroid) pull its bounding box posterior of the centroid, so a crop centred
on the centroid wastes its anterior part and cuts the spinous process; the bounding-box centre
balances the crop around the anatomy. A vertebra larger than the crop is still prepared: marching
cubes closes its surface at the crop boundary, sub-region labels are looked up with clamping, and
one warning names the file, the vertebra and the fraction of its voxels outside the network's crop
(``VertebraSample.cut_fraction``). A vertebra that cannot be prepared at all (absent, cut off by
the image border, empty after resampling, no surface, no sub-region label) is skipped with a
warning naming it, or, with ``strict``, fails the case with a :class:`DataError` naming the file
and the vertebra.

The ground-truth surface is marching cubes + Laplacian smoothing of the resampled mask, kept in
world mm (``crop_to_world`` maps crop voxels to world); vertex sub-region labels come from a voxel
sub-region map (nearest labelled voxel) or from the 9 cutting planes; target points are the
centroids of each category's vertices (the paper's protocol).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage

from data_modules.errors import DataError
from data_modules.io import Volume, load_volume
from data_modules.records import CaseRecord
from gnnreg import SUBREGIONS
from gnnreg.mesh import frames
from gnnreg.mesh.curvature import mean_curvature
from gnnreg.mesh.labels import labels_from_planes, read_planes, vertex_labels_from_volume
from gnnreg.mesh.surface import mask_to_mesh

log = logging.getLogger(__name__)

#: bump when the output of this module changes, so cached entries are rebuilt
PREPROCESS_VERSION = 3
#: where a crop is centred: the vertebra's world bounding-box centre or its voxel centroid
CROP_CENTRES = ("bbox", "centroid")
#: the warning of a vertebra that cannot be prepared (its DataError, then this)
SKIP_WARNING = "%s; vertebra skipped (with --strict this fails the dataset)"


@dataclass(frozen=True)
class PreprocessConfig:
    spacing: float = 2.0
    crop_size: tuple[int, int, int] = (48, 48, 32)
    margin: int = 2
    hu_window: tuple[float, float] = (-1000.0, 2000.0)
    image_order: int = 1
    mesh_smoothing: int = 10
    crop_centre: str = "bbox"
    #: the expected whole-vertebra extent (R, A, S mm) that places the crop of a vertebra cut by
    #: the image border (:func:`completed_centre`); typical adult lumbar vertebrae
    vertebra_extent_mm: tuple[float, float, float] = (86.0, 86.0, 48.0)
    #: a vertebra the image border cuts is kept up to this estimated fraction of its bounding box
    #: outside the image (more: a neighbour's edge, skipped with a warning)
    max_outside_fraction: float = 0.35
    version: int = PREPROCESS_VERSION

    def __post_init__(self):
        if self.crop_centre not in CROP_CENTRES:
            raise ValueError(f"crop_centre: expected one of {CROP_CENTRES}, got {self.crop_centre!r}")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["crop_size"] = list(self.crop_size)
        d["hu_window"] = list(self.hu_window)
        d["vertebra_extent_mm"] = list(self.vertebra_extent_mm)
        return d


@dataclass
class VertebraSample:
    """A prepared vertebra (the data contract between data and model), numpy arrays only."""

    case: str
    subject: str
    vertebra: str
    label: int
    image: np.ndarray            # (X+2m, Y+2m, Z+2m) float32 in [0, 1] (clipped HU window)
    mask: np.ndarray             # same shape, uint8
    crop_to_world: np.ndarray    # 4x4 of the stored (padded) crop
    margin: int
    verts: np.ndarray            # (V, 3) world mm
    faces: np.ndarray            # (F, 3)
    normals: np.ndarray          # (V, 3) outward unit normals
    curvature: np.ndarray        # (V,) discrete mean curvature, 1/mm
    subregion: np.ndarray | None  # (V,) ids 1..10 or None
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # name -> world xyz
    source_affine: np.ndarray | None = None
    source_shape: tuple[int, int, int] | None = None
    #: fraction of the vertebra's source voxels outside the (centred) network crop
    cut_fraction: float = 0.0
    #: (X+2m, Y+2m, Z+2m) uint8, 1 where the source scan holds the voxel; ``None``: everywhere
    scan: np.ndarray | None = None

    @property
    def crop_centre(self) -> np.ndarray:
        """World centre (mm) of the crop: the vertebra centre it was prepared around."""
        return frames.apply_affine(self.crop_to_world, (np.asarray(self.image.shape) - 1) / 2.0)

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        d = {k: np.asarray(v) for k, v in self.__dict__.items()
             if k not in ("targets", "subregion", "source_shape") and v is not None}
        d["source_shape"] = np.asarray(self.source_shape)
        if self.subregion is not None:
            d["subregion"] = self.subregion
        d["target_names"] = np.asarray(list(self.targets))
        d["target_points"] = np.asarray([self.targets[k] for k in self.targets]).reshape(-1, 3)
        return d

    @classmethod
    def from_npz(cls, data) -> VertebraSample:
        names = [str(n) for n in data["target_names"]]
        targets = {n: data["target_points"][i] for i, n in enumerate(names)}
        kw = {k: data[k] for k in data.files if k not in ("target_names", "target_points")}
        for k in ("case", "subject", "vertebra"):
            kw[k] = str(kw[k])
        kw["label"] = int(kw["label"])
        kw["margin"] = int(kw["margin"])
        kw["cut_fraction"] = float(kw.get("cut_fraction", 0.0))
        kw["source_shape"] = tuple(int(x) for x in kw["source_shape"])
        kw.setdefault("subregion", None)
        kw.setdefault("scan", None)
        return cls(targets=targets, **kw)


def crop_grid(center_world: np.ndarray, shape: tuple[int, int, int], spacing: float) -> np.ndarray:
    """4x4 crop-voxel -> world affine of a RAS-aligned isotropic grid centred on ``center_world``."""
    affine = np.eye(4)
    affine[:3, :3] = np.diag([spacing] * 3)
    affine[:3, 3] = np.asarray(center_world) - spacing * (np.asarray(shape) - 1) / 2.0
    return affine


def resample_to_grid(volume: Volume, grid_to_world: np.ndarray, shape: tuple[int, int, int],
                     order: int, cval: float = 0.0) -> np.ndarray:
    """Sample ``volume`` at the world position of every voxel of the target grid.

    Only the source sub-block that covers the grid is touched (cubic interpolation prefilters
    just that block)."""
    grid_to_src = np.linalg.inv(volume.affine) @ grid_to_world
    corners = np.array(np.meshgrid(*[[0, s - 1] for s in shape], indexing="ij")).reshape(3, -1).T
    src_corners = frames.apply_affine(grid_to_src, corners)
    pad = 3
    lo = np.maximum(np.floor(src_corners.min(0)).astype(int) - pad, 0)
    hi = np.minimum(np.ceil(src_corners.max(0)).astype(int) + pad + 1, volume.array.shape)
    if np.any(hi <= lo):
        return np.full(shape, cval, dtype=np.float32)
    block = volume.array[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32)
    matrix = grid_to_src[:3, :3]
    offset = grid_to_src[:3, 3] - lo
    return ndimage.affine_transform(block, matrix, offset=offset, output_shape=shape, order=order,
                                    mode="constant", cval=cval, prefilter=order > 1)


def touches_border(mask: np.ndarray) -> bool:
    return bool(cut_sides(mask))


def cut_sides(mask: np.ndarray) -> list[tuple[int, int]]:
    """The image borders a mask touches, as (voxel axis, -1 for its first slice or +1 for its last)."""
    mask = np.asarray(mask)
    sides = []
    for axis in range(3):
        first = np.take(mask, 0, axis=axis).any()
        last = np.take(mask, mask.shape[axis] - 1, axis=axis).any()
        sides += [(axis, -1)] * bool(first) + [(axis, 1)] * bool(last)
    return sides


#: names of the world (RAS) directions, for messages
_DIRECTIONS = {(0, -1): "right", (0, 1): "left", (1, -1): "posterior", (1, 1): "anterior",
               (2, -1): "inferior", (2, 1): "superior"}


@dataclass(frozen=True)
class FieldOfViewCut:
    """A vertebra the image border cuts: which world sides, the crop centre completed from the
    visible part and the expected extent (:func:`completed_centre`), and the estimated fraction of
    its bounding box outside the image."""

    sides: tuple[tuple[int, int], ...]   # (world RAS axis, -1 low / +1 high)
    centre: np.ndarray
    outside_fraction: float

    def describe(self, path, vertebra: str) -> str:
        names = sorted({_DIRECTIONS[(a, s)] if (a, s) in _DIRECTIONS else f"axis {a}" for a, s in self.sides})
        names = [n if n not in ("left", "right") else f"patient {'left' if n == 'left' else 'right'}"
                 for n in names]
        return (f"{path}: vertebra {vertebra} is cut by the image border on the {', '.join(names)} side"
                f"{'s' if len(names) > 1 else ''} (about {self.outside_fraction:.0%} of its bounding box lies "
                "outside the image); the missing part counts as unknown and the crop is centred on the visible "
                "part plus the expected vertebra extent")


def completed_centre(affine: np.ndarray, mask: np.ndarray, extent_mm, how: str = "bbox") -> FieldOfViewCut | None:
    """Where to centre the crop of a vertebra cut by the image border, or ``None`` when no border
    cuts it.

    Along each world axis on which the visible part is cut on one side, the centre is the uncut
    edge plus half of ``extent_mm`` (the expected whole-vertebra extent along that axis, e.g. the
    model's reference vertebra), but never nearer the uncut edge than the visible part's own
    centre; along other axes it is the visible part's (``how``: bounding-box centre or centroid,
    :func:`crop_centre_world`). The outside fraction compares the visible bounding box with the
    completed one."""
    sides_vox = cut_sides(mask)
    if not sides_vox:
        return None
    ijk = np.argwhere(mask)
    world = frames.apply_affine(affine, ijk.astype(np.float64))
    lo, hi = world.min(axis=0), world.max(axis=0)
    centre = crop_centre_world(affine, ijk, how)
    extent = np.asarray(extent_mm, dtype=np.float64)
    sides = set()
    for axis, side in sides_vox:  # the voxel axis' direction in world: its dominant RAS axis and sign
        column = affine[:3, axis] * side
        world_axis = int(np.argmax(np.abs(column)))
        sides.add((world_axis, int(np.sign(column[world_axis]))))
    full_lo, full_hi = lo.copy(), hi.copy()
    for a in range(3):
        cut = {s for w, s in sides if w == a}
        if cut == {1}:
            centre[a] = max(lo[a] + extent[a] / 2.0, (lo[a] + hi[a]) / 2.0)
            full_hi[a] = max(hi[a], lo[a] + extent[a])
        elif cut == {-1}:
            centre[a] = min(hi[a] - extent[a] / 2.0, (lo[a] + hi[a]) / 2.0)
            full_lo[a] = min(lo[a], hi[a] - extent[a])
    visible = np.prod(np.maximum(hi - lo, 1e-6))
    full = np.prod(np.maximum(full_hi - full_lo, 1e-6))
    return FieldOfViewCut(tuple(sorted(sides)), centre, float(max(0.0, 1.0 - visible / full)))


def scan_coverage(source_affine: np.ndarray, source_shape, grid_to_world: np.ndarray, shape) -> np.ndarray:
    """(shape) uint8: 1 where a voxel centre of the grid lies inside the source image (the union of
    its voxel boxes), 0 outside the scan."""
    grid_to_src = np.linalg.inv(source_affine) @ grid_to_world
    ijk = np.indices(tuple(int(s) for s in shape), dtype=np.float64).reshape(3, -1).T
    src = frames.apply_affine(grid_to_src, ijk)
    inside = np.all((src >= -0.5) & (src <= np.asarray(source_shape) - 0.5), axis=1)
    return inside.reshape(tuple(int(s) for s in shape)).astype(np.uint8)


def check_pair(image: Volume, labels: Volume) -> None:
    if image.array.shape != labels.array.shape:
        raise DataError(labels.path, f"label map shape {labels.array.shape} differs from the image's "
                                     f"{image.array.shape} ({image.path})")
    if not np.allclose(image.affine, labels.affine, atol=1e-3):
        raise DataError(labels.path, f"label map affine differs from the image's ({image.path})")


def select_vertebrae(record: CaseRecord, labels: Volume,
                     requested: list[str] | None) -> tuple[list[tuple[str, int]], list[DataError]]:
    """The vertebrae of a case to prepare and the problems of those that cannot be.

    With ``requested`` names, each must be present; an absent one is returned as a
    :class:`DataError` naming the file and the vertebra (an unknown name is a configuration error
    and raises at once). A vertebra the image border cuts is kept (its preparation warns once,
    naming the sides): what lies outside the scan is unknown, and the losses ignore it. Without
    names, every labelled vertebra is chosen (those mostly outside the image are skipped when
    they are prepared, :func:`prepare_case`)."""
    present = {int(v) for v in np.unique(labels.array) if v != 0}
    if not present:
        raise DataError(labels.path, "empty mask: the label map has no labelled voxel")
    chosen, problems = [], []
    if requested:
        for name in requested:
            try:
                value = record.label_of(name)
            except KeyError:
                raise DataError(labels.path, f"unknown vertebra name {name!r} for this dataset's labels") from None
            if value not in present:
                problems.append(DataError(labels.path, f"vertebra {name} (label {value}) is absent"))
            else:
                chosen.append((name, value))
        return chosen, problems
    for value in sorted(present):
        name = record.label_names.get(value)
        if name is None:
            log.warning("%s: label %d has no vertebra name; skipped", labels.path, value)
            continue
        chosen.append((name, value))
    return chosen, problems


def crop_centre_world(affine: np.ndarray, ijk: np.ndarray, how: str = "bbox") -> np.ndarray:
    """World centre (mm) of a vertebra given its voxel indices ``ijk`` (N, 3) in a volume with
    voxel -> world ``affine``: the centre of the world (RAS-aligned, like the crop) bounding box of
    its voxel centres (``how="bbox"``) or their mean (``"centroid"``)."""
    if how not in CROP_CENTRES:
        raise ValueError(f"crop_centre: expected one of {CROP_CENTRES}, got {how!r}")
    world = frames.apply_affine(affine, np.asarray(ijk, dtype=np.float64))
    return (world.min(axis=0) + world.max(axis=0)) / 2.0 if how == "bbox" else world.mean(axis=0)


def outside_fraction(world: np.ndarray, centre: np.ndarray, crop_size: tuple[int, int, int],
                     spacing: float) -> float:
    """Fraction of the world points (N, 3) outside the crop of ``crop_size`` voxels of
    ``spacing`` mm centred on ``centre`` (the union of its voxel boxes)."""
    vox = frames.world_to_voxel(crop_grid(centre, crop_size, spacing), np.asarray(world, dtype=np.float64))
    outside = np.any((vox < -0.5) | (vox > np.asarray(crop_size) - 0.5), axis=1)
    return float(outside.mean())


def available_targets(verts: np.ndarray, labels: np.ndarray) -> dict[str, np.ndarray]:
    """Target points (category centroids) of the sub-regions that have vertices; a dataset whose
    labels lack a category simply has no target for it."""
    labels = np.asarray(labels)
    return {name: np.asarray(verts, np.float64)[labels == i + 1].mean(axis=0)
            for i, name in enumerate(SUBREGIONS) if np.any(labels == i + 1)}


def normalise_hu(image: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    lo, hi = window
    return ((np.clip(image, lo, hi) - lo) / (hi - lo)).astype(np.float32)


def hu_of(normalised: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    """The HU values (float64) of a crop :func:`normalise_hu` made over ``window`` (its inverse
    inside the window)."""
    lo, hi = (float(w) for w in window)
    return np.asarray(normalised, np.float64) * (hi - lo) + lo


def _subregion_ids(record: CaseRecord, subregions: Volume) -> np.ndarray:
    """Voxel sub-region map -> paper ids 1..10 (0 elsewhere); unknown ids are an error."""
    ids = {int(v) for v in np.unique(subregions.array) if v != 0}
    unknown = sorted(ids - set(record.subregion_names))
    if unknown:
        raise DataError(subregions.path, f"sub-region map has unknown ids {unknown} "
                                         f"(known: {sorted(record.subregion_names)})")
    lut = np.zeros(max(ids | {0}) + 1, dtype=np.int32)
    for value in ids:
        name = record.subregion_names[value]
        if name not in SUBREGIONS:
            raise DataError(subregions.path, f"sub-region id {value} is named {name!r}, "
                                             f"not one of {SUBREGIONS}")
        lut[value] = SUBREGIONS.index(name) + 1
    return lut[subregions.array]


def cut_warning(path, vertebra: str, cut: float, cfg: PreprocessConfig) -> str:
    """The one warning about a vertebra that leaves the network's crop (file, vertebra, fraction)."""
    crop_mm = " x ".join(f"{c * cfg.spacing:g}" for c in cfg.crop_size)
    return (f"{path}: vertebra {vertebra}: {cut:.2%} of its voxels lie outside the {crop_mm} mm crop "
            f"(centred on its {cfg.crop_centre}); prepared with its surface closed at the crop boundary")


class PreparedCase(list):
    """The prepared vertebrae of one case (a list of :class:`VertebraSample`); ``skipped`` holds
    the :class:`DataError` of every requested vertebra that could not be prepared."""

    def __init__(self, samples=(), skipped=()):
        super().__init__(samples)
        self.skipped: list[DataError] = list(skipped)


def prepare_case(record: CaseRecord, cfg: PreprocessConfig, vertebrae: list[str] | None = None,
                 strict: bool = False) -> PreparedCase:
    """Prepare every selected vertebra of one case (see module docstring).

    A bad file fails the case (:class:`DataError`). A vertebra that cannot be prepared is skipped
    with a warning naming the file, the vertebra and the problem, or with ``strict`` raises that
    :class:`DataError`."""
    from data_modules.hu import detect_hu_offset

    image = load_volume(record.image)
    labels = load_volume(record.labels, labels=True)
    check_pair(image, labels)
    offset = detect_hu_offset(image.array) if record.hu_offset is None else record.hu_offset
    if offset:
        image = Volume(image.array + np.float32(offset), image.affine, image.path)
    subreg = None
    if record.subregions is not None:
        subreg = load_volume(record.subregions, labels=True)
        check_pair(image, subreg)
        subreg = Volume(_subregion_ids(record, subreg), subreg.affine, subreg.path)
    planes = read_planes(record.planes) if record.planes is not None else None
    out = PreparedCase()

    def skip(err: DataError) -> None:
        if strict:
            raise err
        log.warning(SKIP_WARNING, err)
        out.skipped.append(err)

    chosen, problems = select_vertebrae(record, labels, vertebrae)
    for err in problems:
        skip(err)
    for name, value in chosen:
        binary = Volume((labels.array == value).astype(np.float32), labels.affine, labels.path)
        try:
            out.append(_prepare_vertebra(record, cfg, image, binary, subreg, planes, name, value))
        except DataError as err:
            skip(err)
        except ValueError as err:  # geometry failures (surface, labels): name the file and the vertebra
            skip(DataError(labels.path, f"vertebra {name}: {err}"))
    return out


def _prepare_vertebra(record, cfg, image, binary, subreg, planes, name, value) -> VertebraSample:
    ijk = np.argwhere(binary.array > 0)
    center = crop_centre_world(binary.affine, ijk, cfg.crop_centre)
    fov_cut = completed_centre(binary.affine, binary.array > 0, cfg.vertebra_extent_mm, cfg.crop_centre)
    if fov_cut is not None:
        if fov_cut.outside_fraction > cfg.max_outside_fraction:
            raise DataError(binary.path, f"vertebra {name} is cut off by the image border (about "
                                         f"{fov_cut.outside_fraction:.0%} of its bounding box outside the image, "
                                         f"more than {cfg.max_outside_fraction:.0%})")
        log.warning(fov_cut.describe(binary.path, name))
        center = fov_cut.centre
    cut = outside_fraction(frames.apply_affine(binary.affine, ijk), center, cfg.crop_size, cfg.spacing)
    if cut > 0:
        log.warning(cut_warning(binary.path, name, cut, cfg))
    shape = tuple(int(s) + 2 * cfg.margin for s in cfg.crop_size)
    crop_to_world = crop_grid(center, shape, cfg.spacing)
    img = resample_to_grid(image, crop_to_world, shape, cfg.image_order, cval=cfg.hu_window[0])
    mask = resample_to_grid(binary, crop_to_world, shape, order=1) > 0.5
    scan = None if fov_cut is None else scan_coverage(image.affine, image.array.shape, crop_to_world, shape)
    if not mask.any():
        raise DataError(binary.path, f"vertebra {name}: empty mask after resampling to {cfg.spacing} mm")
    # marching cubes on the one-voxel-padded mask closes a surface cut by the crop at its boundary
    mesh = mask_to_mesh(mask, crop_to_world, smoothing_iterations=cfg.mesh_smoothing, name="surface")
    verts = np.asarray(mesh.vertices)
    labels = None
    if planes is not None:
        vertebra_planes = planes.get(name, planes) if isinstance(planes, dict) else planes
        labels = labels_from_planes(verts, vertebra_planes)
    elif subreg is not None:
        sub = np.rint(resample_to_grid(Volume(subreg.array.astype(np.float32), subreg.affine),
                                       crop_to_world, shape, order=0)).astype(np.int32)
        sub[~mask] = 0
        if not sub.any():
            raise DataError(subreg.path, f"vertebra {name}: no sub-region label inside its mask")
        # a surface closed at the crop boundary may be smoothed beyond it: clamp into the crop
        labels = vertex_labels_from_volume(frames.world_to_voxel(crop_to_world, verts), sub,
                                           clamp=cut > 0 or touches_border(mask))
    targets = available_targets(verts, labels) if labels is not None else {}
    return VertebraSample(
        case=record.case, subject=record.subject, vertebra=name, label=value,
        image=normalise_hu(img, cfg.hu_window), mask=mask.astype(np.uint8),
        crop_to_world=crop_to_world, margin=cfg.margin, verts=verts.astype(np.float32),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
        curvature=mean_curvature(mesh).astype(np.float32), subregion=labels, targets=targets,
        source_affine=image.affine, source_shape=tuple(image.array.shape), cut_fraction=cut, scan=scan,
    )
