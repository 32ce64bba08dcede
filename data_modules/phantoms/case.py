"""One phantom case: the scene sampled and posed in the field of view, rendered on a (possibly
tilted, reoriented) voxel grid, scanned, and its central vertebra measured."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import nibabel as nib
import numpy as np

from data_modules.phantoms.anatomy import (
    FOV_MM,
    LEVEL_LABELS,
    MARGIN_MM,
    SUBJECT_SCALE,
    _plain,
    _rotation,
    _sample_tissue,
    _sample_vertebra,
    _sample_warp,
    _shape_level,
    scene_levels,
)
from data_modules.phantoms.rendering import _CHUNK, RENDER_BLUR_MM, _central_bounds, _frames, _render, _transform
from data_modules.phantoms.scanner import _sample_scanner, _scan
from gnnreg.mesh.frames import apply_affine

GENERATOR_VERSION = "3"

#: the cortex's HU and the posterior elements' cortical thickness (mm; uniform ranges). Real lumbar
#: processes read faint on clinical CTs (their thin cortex blurred with the cancellous bone inside),
#: so the ranges reach down to a thin, faint cortex as well as up to a thick, dense one
CORTICAL_HU = (400.0, 1400.0)
POSTERIOR_CORTEX_MM = (0.4, 2.5)


@dataclass
class PhantomCase:
    """One synthetic CT case (arrays indexed (i, j, k); ``affine`` maps voxel -> RAS world mm)."""

    name: str
    image: np.ndarray  # int16 HU
    labels: np.ndarray  # uint8, LEVEL_LABELS of the scene's levels
    subregions: np.ndarray  # uint8, 1..10 = SUBREGIONS of the central vertebra, 0 elsewhere
    affine: np.ndarray  # 4x4
    params: dict = field(default_factory=dict)

    @property
    def central_label(self) -> int:
        """The label of the complete, central vertebra (22 for the default L3)."""
        return int(self.params["labels"]["central"])


def _sample_scene(rng: np.random.Generator, level: str = "L3") -> dict:
    """Sample shapes, poses (in the central vertebra's frame), discs, soft tissue and the scanner's
    appearance; the same draws at every ``level`` (only the morphometry they scale differs)."""
    levels = scene_levels(level)
    subject = rng.uniform(*SUBJECT_SCALE)
    central = _sample_vertebra(rng, level, subject, 0.05)
    scene = {"subject_scale": subject, "levels": levels,
             "labels": {role: LEVEL_LABELS[lv] for role, lv in levels.items()},
             "central": {"shape": central, "warp": _sample_warp(rng, 1.0), "rotation_deg": [0.0, 0.0, 0.0],
                         "offset": [0.0, 0.0, 0.0]}}
    discs = {}
    for name, sign in (("above", 1.0), ("below", -1.0)):
        shape = _sample_vertebra(rng, _shape_level(levels[name]), subject, 0.04)
        gap = rng.uniform(2.5, 12.0)  # from degenerate discs (endplates nearly in contact) to healthy ones
        dz = central["body"]["height"] / 2 + gap + shape["body"]["height"] / 2
        lordosis = sign * rng.uniform(2.0, 7.0)  # lumbar lordosis: neighbours tilt towards the back
        rel_rot = [float(lordosis + rng.normal(0, 2)), float(rng.normal(0, 2)), float(rng.normal(0, 2))]
        offset = [float(rng.normal(0, 1.0)), float(rng.normal(0, 1.5)), float(sign * dz)]
        scene[name] = {"shape": shape, "warp": _sample_warp(rng, 0.6), "rotation_deg": rel_rot, "offset": offset}
        width = (central["body"]["width"] + shape["body"]["width"]) / 2 + 2.0
        depth = (central["body"]["depth"] + shape["body"]["depth"]) / 2 + 2.0
        neighbour_centre = np.asarray(offset) + _rotation(rel_rot) @ np.array([0.0, shape["body"]["y"], 0.0])
        mid = (np.array([0.0, central["body"]["y"], 0.0]) + neighbour_centre) / 2
        discs[name] = {"center": mid, "rotation_deg": [r / 2 for r in rel_rot], "width": width, "depth": depth,
                       "height": gap + 2.0, "exponent": 2.4}
    scene["discs"] = discs
    scene["tissue"] = _sample_tissue(rng, central)
    scene["hu"] = {"cortical": rng.uniform(*CORTICAL_HU), "cancellous": rng.uniform(40, 260),
                   "texture": rng.uniform(40, 130), "texture_mm": rng.uniform(0.6, 1.2),
                   "disc": rng.uniform(60, 110), "muscle": rng.uniform(30, 65), "fat": rng.uniform(-120, -70),
                   "tissue": rng.uniform(-90, 20), "viscera": rng.uniform(15, 45),
                   "vessel": rng.choice([rng.uniform(30, 60), rng.uniform(150, 320)]),
                   "csf": rng.uniform(0, 25), "air": -1000.0, "cortical_mm": rng.uniform(0.6, 1.4),
                   "posterior_cortical_mm": rng.uniform(*POSTERIOR_CORTEX_MM)}
    scene["scanner"] = _sample_scanner(rng)
    return _plain(scene)


def _tilt(deg: float) -> np.ndarray:
    """Rotation by ``deg`` about the fixed axis (1, 1, 0)/sqrt(2): the oblique direction cosines."""
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


def make_phantom(seed: int, spacing: float = 2.0, *, orientation: str = "RAS", oblique_deg: float = 0.0,
                 name: str | None = None, level: str = "L3") -> PhantomCase:
    """Generate one lumbar CT phantom (see the module docstring) whose central vertebra is ``level``.

    The anatomy depends on ``seed`` only; ``spacing`` (isotropic, mm), ``orientation`` (three axis
    codes, e.g. ``"RAS"``, ``"PIR"``, ``"LPS"``) and ``oblique_deg`` (tilt of the grid about the
    world axis (1, 1, 0)) change only how it is sampled and stored. Same arguments -> identical
    arrays."""
    if not (isinstance(spacing, (int, float)) and 0.2 <= spacing <= 5.0):
        raise ValueError(f"make_phantom: spacing must be a number of mm in [0.2, 5], got {spacing!r}")
    codes = tuple(str(orientation).upper())
    try:
        target = nib.orientations.axcodes2ornt(codes)
        if len(codes) != 3 or np.isnan(target).any() or sorted(target[:, 0]) != [0, 1, 2]:
            raise ValueError
    except ValueError:
        raise ValueError(f"make_phantom: orientation must be three axis codes like 'RAS' or 'PIR' "
                         f"(one of R/L, A/P, S/I each), got {orientation!r}") from None
    if not -45.0 <= oblique_deg <= 45.0:
        raise ValueError(f"make_phantom: oblique_deg must lie in [-45, 45], got {oblique_deg!r}")

    rng = np.random.default_rng(seed)
    scene = _sample_scene(rng, level)
    origin = rng.uniform([-60.0, -60.0, -400.0], [60.0, 60.0, 100.0])  # arbitrary scanner coordinates
    fov = np.asarray(FOV_MM)
    # pose: resample until the central vertebra fits inside the field of view with the margin
    for attempts in range(1, 101):  # noqa: B007 -- the count is reported in params
        rotation_deg = [rng.uniform(-8, 8), rng.uniform(-6, 6), rng.uniform(-10, 10)]
        frames = _frames(scene, _rotation(rotation_deg), origin)
        lo, hi = _central_bounds(scene, frames)
        slack = (fov - (hi - lo)) / 2 - MARGIN_MM
        if np.all(slack >= 0):
            break
    else:
        raise RuntimeError(f"make_phantom(seed={seed}): could not fit {level} in the field of view")
    centre = (lo + hi) / 2 + rng.uniform(-1, 1, 3) * np.minimum(slack, 4.0)
    noise_seed = int(rng.integers(2**31))

    shape = np.maximum(np.round(fov / spacing).astype(int), 1)
    direction = _tilt(oblique_deg) * spacing
    affine = np.eye(4)
    affine[:3, :3] = direction
    affine[:3, 3] = centre - direction @ ((shape - 1) / 2.0)

    sigma = math.sqrt(RENDER_BLUR_MM**2 + spacing**2 / 12.0)
    n = int(np.prod(shape))
    image = np.empty(n, np.float32)
    cancellous = np.empty(n, np.float32)
    labels = np.empty(n, np.uint8)
    subregions = np.empty(n, np.uint8)
    ii, jj, kk = np.indices(tuple(shape), dtype=np.float32).reshape(3, -1)
    for start in range(0, n, _CHUNK):
        sl = slice(start, start + _CHUNK)
        ijk = np.stack([ii[sl], jj[sl], kk[sl]], 1)
        points = _transform(ijk, affine[:3, :3].T.astype(np.float32)) + affine[:3, 3].astype(np.float32)
        image[sl], cancellous[sl], labels[sl], subregions[sl] = _render(points, scene, frames, sigma)
    labels, subregions = labels.reshape(shape), subregions.reshape(shape)
    image = _scan(image.reshape(shape), cancellous.reshape(shape), labels, scene, spacing,
                  np.random.default_rng(noise_seed))
    arrays = [image, labels, subregions]

    ornt = nib.orientations.ornt_transform(nib.orientations.io_orientation(affine), target)
    arrays = [np.ascontiguousarray(nib.orientations.apply_orientation(a, ornt)) for a in arrays]
    affine = affine @ nib.orientations.inv_ornt_aff(ornt, tuple(shape))

    params = _plain({"seed": seed, "spacing": spacing, "orientation": "".join(codes), "oblique_deg": oblique_deg,
                     "version": GENERATOR_VERSION, "pose": {"rotation_deg": rotation_deg, "attempts": attempts,
                     "central_rotation": _rotation(rotation_deg), "central_origin": origin, "fov_centre": centre},
                     **scene})
    params["sizes"] = vertebra_sizes(arrays[1] == scene["labels"]["central"], affine,
                                     scene["central"]["shape"]["morphometry"])
    return PhantomCase(name=name or f"phantom_{seed:03d}", image=arrays[0], labels=arrays[1],
                       subregions=arrays[2], affine=affine, params=params)


def vertebra_sizes(mask: np.ndarray, affine: np.ndarray, morphometry: dict | None = None) -> dict:
    """Measured size of one vertebra mask (mm, world axes as the affine gives them, voxel
    extents): left-right / anterior-posterior / superior-inferior extents, how far the most
    posterior voxel (spinous-process tip) lies behind the mask centroid and the most lateral one
    (transverse-process tip) beside it; ``morphometry`` (the sampled measures) is added as is."""
    ijk = np.argwhere(mask).astype(float)
    world = apply_affine(affine, ijk)
    voxel = np.linalg.norm(np.asarray(affine)[:3, :3], axis=0)
    ras = nib.orientations.io_orientation(affine)  # world axis of each voxel axis
    step = np.zeros(3)
    step[ras[:, 0].astype(int)] = voxel
    extent = world.max(0) - world.min(0) + step
    centroid = world.mean(0)
    out = {"width_lr": extent[0], "depth_ap": extent[1], "height_si": extent[2],
           "sp_tip_posterior": centroid[1] - world[:, 1].min(),
           "tp_tip_lateral": np.abs(world[:, 0] - centroid[0]).max()}
    if morphometry is not None:
        out.update({f"morphometry_{k}": v for k, v in morphometry.items()})
    return _plain({k: round(float(v), 2) for k, v in out.items()})
