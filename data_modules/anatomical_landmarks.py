"""Anatomical landmarks of a vertebra from its binary mask alone: points for measuring a
correspondence that no sub-region proposal or method is fitted to.

Four landmarks, the ones a surgical plan refers to:

* ``body centre``: the centroid of the vertebral body, from a given body mask (e.g. TotalSegmentator's
  ``vertebrae_body`` class or TPTBox's corpus sub-regions) or a given point (e.g. a VerSe centroid file);
* ``spinous tip``: the posterior end of the spinous process;
* ``right TP tip`` and ``left TP tip``: the lateral ends of the transverse processes.

Frame. Tips are extreme points, so they are defined in a per-vertebra frame (:func:`vertebra_frame`)
that follows the vertebra's own posture, not the scanner's axes: the anterior axis runs from the
whole mask's centroid (pulled back by the posterior elements) to the body centre, the right axis is
the world +x (patient right, RAS) made orthogonal to it, and the superior axis is their cross product.
In that frame

* the spinous tip is the most posterior part of the mask within a mid-sagittal slab (half-width
  ``slab_mm`` about the body centre's sagittal plane), then the part of the slab farthest along the
  direction from the body centre to that tip (within the sagittal plane), the direction re-estimated
  from each new tip (:data:`SPINOUS_UPDATES` times): a spinous process that slopes down ends in a
  tall blunt face whose upper corner is the most posterior point, while the direction through the
  process finds the middle of that face;
* a transverse-process tip is the most lateral part of the mask on its side.

A tip is the centroid of the mask's voxel centres within a depth (``tip_mm``; ``spinous_mm`` for the
spinous process's taller end) of the extreme coordinate (one voxel alone would jump with the
sampling), moved along the axis onto the extreme plus half a voxel's extent, so it lies on the mask's
surface rather than inside it.

Cut vertebrae. A scan that stops inside a vertebra hides the parts beyond its border. A landmark is
left out (with the reason in :attr:`VertebraLandmarks.missing`) when the voxels that define it touch the
image border; a transverse-process tip also when the vertebra touches the border on that side
(then the most lateral visible voxel is not the tip). The body centre of a cut body still orients
the frame but is not reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gnnreg.mesh import frames

#: the landmarks, in order
LANDMARKS = ("body centre", "spinous tip", "right TP tip", "left TP tip")
#: how often the spinous tip's direction is re-estimated from the tip found (module docstring)
SPINOUS_UPDATES = 2
#: world sides by (axis, sign): RAS
SIDES = {(0, 1): "R", (0, -1): "L", (1, 1): "A", (1, -1): "P", (2, 1): "S", (2, -1): "I"}


@dataclass
class VertebraLandmarks:
    """The landmarks one mask holds (world mm RAS), why the others are missing, the vertebra's
    frame (rows: right, anterior, superior unit vectors) and its origin (the body centre, also when
    a cut body leaves it out of ``points``), and the world sides ("R", "L", "A", "P", "S", "I") on
    which the vertebra touches the image border."""

    points: dict[str, np.ndarray]
    missing: dict[str, str] = field(default_factory=dict)
    frame: np.ndarray = field(default_factory=lambda: np.eye(3))
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    cut_sides: tuple[str, ...] = ()


def on_border(ijk: np.ndarray, shape) -> np.ndarray:
    """(N,) True for voxel indices on the first or last slice of any axis of an array of ``shape``."""
    ijk = np.asarray(ijk)
    return np.any((ijk == 0) | (ijk == np.asarray(shape) - 1), axis=1)


def border_sides(mask: np.ndarray, affine: np.ndarray) -> tuple[str, ...]:
    """The world sides (see :data:`SIDES`) on which ``mask`` touches its image's border: a voxel
    axis's first or last slice, named by the world axis that voxel axis runs along most."""
    out = []
    for axis in range(3):
        column = np.asarray(affine, np.float64)[:3, axis]
        world = int(np.argmax(np.abs(column)))
        sign = 1 if column[world] > 0 else -1
        if np.take(mask, 0, axis=axis).any():
            out.append(SIDES[(world, -sign)])
        if np.take(mask, -1, axis=axis).any():
            out.append(SIDES[(world, sign)])
    return tuple(sorted(set(out), key="RLAPSI".index))


def vertebra_frame(body_centre: np.ndarray, mask_centroid: np.ndarray) -> np.ndarray:
    """Rows (right, anterior, superior): the anterior axis from the mask centroid to the body
    centre, world +x made orthogonal to it, and their cross product (a right-handed RAS frame)."""
    anterior = np.asarray(body_centre, np.float64) - np.asarray(mask_centroid, np.float64)
    norm = np.linalg.norm(anterior)
    if norm < 1e-6:
        raise ValueError("vertebra frame: the body centre coincides with the mask centroid")
    anterior /= norm
    right = np.array([1.0, 0.0, 0.0]) - anterior[0] * anterior
    if np.linalg.norm(right) < 1e-6:
        raise ValueError("vertebra frame: the body centre lies straight left or right of the mask centroid")
    right /= np.linalg.norm(right)
    return np.stack([right, anterior, np.cross(right, anterior)])


def _tip(world: np.ndarray, border: np.ndarray, axis: np.ndarray, half_voxel: float,
         depth_mm: float) -> tuple[np.ndarray, bool]:
    """The tip of the points ``world`` (N, 3) along the unit ``axis``: the centroid of those within
    ``depth_mm`` of the greatest coordinate, moved along ``axis`` onto that coordinate plus
    ``half_voxel`` (the mask's surface); and whether any of those points lies on the image border."""
    coordinate = world @ axis
    top = coordinate.max()
    near = coordinate >= top - depth_mm
    centroid = world[near].mean(axis=0)
    return centroid + (top + half_voxel - centroid @ axis) * axis, bool(border[near].any())


def vertebra_landmarks(mask: np.ndarray, affine: np.ndarray, *, body_mask: np.ndarray | None = None,
                       body_centre: np.ndarray | None = None, slab_mm: float = 5.0, tip_mm: float = 3.0,
                       spinous_mm: float = 8.0) -> VertebraLandmarks:
    """The :data:`LANDMARKS` of the vertebra ``mask`` (non-zero voxels; ``affine`` voxel -> world mm)
    as the module docstring defines them. The body centre comes from ``body_centre`` (a world
    point) or else from the centroid of ``body_mask`` (same grid, restricted to ``mask``'s voxels);
    one of the two is needed. ``slab_mm``: the half-width of the spinous process's mid-sagittal
    slab; ``tip_mm`` and ``spinous_mm``: the depth over which a transverse-process tip's and the
    spinous tip's voxels are averaged. Each is at least the largest voxel spacing. Raises
    ``ValueError`` for an empty mask or a body mask outside it."""
    mask = np.asarray(mask) > 0
    affine = np.asarray(affine, np.float64)
    ijk = np.argwhere(mask)
    if not len(ijk):
        raise ValueError("vertebra landmarks: empty mask")
    world = frames.apply_affine(affine, ijk.astype(np.float64))
    border = on_border(ijk, mask.shape)
    missing: dict[str, str] = {}
    if body_centre is None:
        if body_mask is None:
            raise ValueError("vertebra landmarks: give body_mask or body_centre")
        body = np.argwhere(mask & (np.asarray(body_mask) > 0))
        if not len(body):
            raise ValueError("vertebra landmarks: the body mask does not overlap the vertebra")
        body_centre = frames.apply_affine(affine, body.mean(axis=0))
        if on_border(body, mask.shape).any():
            missing["body centre"] = "the body is cut by the image border"
    body_centre = np.asarray(body_centre, np.float64)
    frame = vertebra_frame(body_centre, world.mean(axis=0))
    points = {} if missing else {"body centre": body_centre}
    step = float(frames.voxel_spacing(affine).max())
    rel = world - body_centre

    def half_voxel(axis: np.ndarray) -> float:  # half a voxel box's extent along a world direction
        return 0.5 * float(np.abs(axis @ affine[:3, :3]).sum())

    # spinous tip: most posterior in the slab, then farthest along its own direction from the body
    # centre (in the sagittal plane), the direction updated twice
    slab = np.abs(rel @ frame[0]) <= max(slab_mm, step)
    tips = {}
    if slab.any():
        axis = -frame[1]
        for _ in range(SPINOUS_UPDATES + 1):
            tip, cut = _tip(rel[slab], border[slab], axis, half_voxel(axis), max(spinous_mm, step))
            axis = tip - (tip @ frame[0]) * frame[0]
            axis /= np.linalg.norm(axis)
        tips["spinous tip"] = tip, cut
    else:
        missing["spinous tip"] = "no mask voxel in its mid-sagittal slab"
    sides = border_sides(mask, affine)
    for name, side, sign in (("right TP tip", "R", 1.0), ("left TP tip", "L", -1.0)):
        if side in sides:
            missing[name] = f"the vertebra touches the image border on its {'right' if sign > 0 else 'left'}"
        else:
            tips[name] = _tip(rel, border, sign * frame[0], half_voxel(frame[0]), max(tip_mm, step))
    for name, (tip, cut) in tips.items():
        if cut:
            missing[name] = "its voxels touch the image border"
        else:
            points[name] = tip + body_centre
    return VertebraLandmarks({n: points[n] for n in LANDMARKS if n in points},
                             {n: missing[n] for n in LANDMARKS if n in missing}, frame, body_centre, sides)
