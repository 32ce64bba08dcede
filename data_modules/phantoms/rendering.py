"""Rendering a phantom scene analytically to ideal HU on voxel points: every vertebra and disc in its
local frame, the layered intensities blurred by the render kernel, labels and sub-regions."""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from data_modules.phantom_warp import warp
from data_modules.phantoms.anatomy import (
    _FAR,
    ROLES,
    _canal,
    _disc,
    _in_box,
    _local_bounds,
    _rotation,
    _superellipse,
    _vertebra,
    _warp_bound,
)

#: blur (mm) of the analytic render; the scanner's kernel and slice profile are added on the voxel grid
RENDER_BLUR_MM = 0.3


_CHUNK = 1 << 20  # voxels evaluated at once (bounds memory at fine spacing)


def _frames(scene: dict, pose: np.ndarray, origin: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World -> local maps ``q = (p - c) @ R`` (R local -> world rotation, c local origin in world)
    of each vertebra and disc."""
    frames = {"central": (pose, origin)}
    for name in ("above", "below"):
        rel = _rotation(scene[name]["rotation_deg"])
        frames[name] = (pose @ rel, origin + pose @ np.asarray(scene[name]["offset"]))
        disc = scene["discs"][name]
        frames[f"disc_{name}"] = (pose @ _rotation(disc["rotation_deg"]), origin + pose @ np.asarray(disc["center"]))
    return frames


def _transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``points @ matrix`` for (N, 3) points: einsum, since a multithreaded BLAS call on an
    (N, 3) x (3, 3) product is ten times slower on a busy machine."""
    return np.einsum("ij,jk->ik", points, matrix)


def _local(points: np.ndarray, frame: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    rot, c = frame
    return _transform(points.astype(np.float32, copy=False) - c.astype(np.float32), rot.astype(np.float32))


def _vertebra_world(points: np.ndarray, vert: dict, frame, *, regions: bool):
    """Distance (far value outside its bounding box), regions and local y (anterior; far
    posterior outside the box) of one vertebra at world points."""
    d = np.full(len(points), _FAR, np.float32)
    y = np.full(len(points), -_FAR, np.float32)
    reg = np.zeros(len(points), np.uint8) if regions else None
    q = _local(points, frame)
    lo, hi = _local_bounds(vert["shape"], _warp_bound(vert["warp"]) + 4.0)
    inside = _in_box(q, lo, hi)
    if inside.size:
        dv, rv = _vertebra(warp(q[inside], vert["warp"]), vert["shape"], regions=regions)
        d[inside] = dv
        y[inside] = q[inside, 1]
        if regions:
            reg[inside] = rv
    return d, reg, y


def _ellipse_weight(q: np.ndarray, item: dict, sigma: float) -> np.ndarray:
    """Blurred indicator of an elliptic cylinder ``item`` (centre, half axes in the xy plane),
    evaluated within 6 sigma of its bounding box (0 beyond)."""
    centre, half = np.asarray(item["center"]), np.asarray(item["half"])
    near = _in_box(q, centre - half - 6 * sigma, centre + half + 6 * sigma)
    weight = np.zeros(len(q), np.float32)
    d = _superellipse(q[near, 0] - centre[0], q[near, 1] - centre[1], *half, 2.0)
    weight[near] = ndtr(-d / sigma)
    return weight


def _render(points: np.ndarray, scene: dict, frames: dict, sigma: float):
    """HU (float32, noise-free, before the scanner), the cancellous-bone weight (where the
    trabecular texture goes), vertebra labels and central sub-regions at world ``points``."""
    hu = scene["hu"]
    tissue = scene["tissue"]
    q3 = _local(points, frames["central"])
    skin = tissue["skin"]
    d_skin = _superellipse(q3[:, 0] - skin["center"][0], q3[:, 1] - skin["center"][1],
                           skin["half_width"], skin["half_depth"], 2.0)
    image = hu["air"] + (hu["fat"] - hu["air"]) * ndtr(-d_skin / sigma)
    image += (hu["tissue"] - image) * ndtr(-(d_skin + tissue["fat_mm"]) / (sigma + 2.0))  # under subcutaneous fat
    image += (hu["viscera"] - image) * ndtr((q3[:, 1] - tissue["viscera_y"]) / (sigma + 4.0))
    for muscle in tissue["muscles"]:
        image += (hu["muscle"] - image) * _ellipse_weight(q3, muscle, sigma)
    for vessel in tissue["vessels"]:
        image += (hu["vessel"] - image) * _ellipse_weight(q3, vessel, sigma)
    d_canal = _canal(q3, scene["central"]["shape"]["canal"])
    image += (hu["csf"] - image) * ndtr(-d_canal / sigma)
    for name in ("above", "below"):
        d_disc = _disc(_local(points, frames[f"disc_{name}"]), scene["discs"][name])
        image += (hu["disc"] - image) * ndtr(-d_disc / sigma)
    dists, ys, regions = [], [], None
    for name in ROLES:
        d, reg, y = _vertebra_world(points, scene[name], frames[name], regions=name == "central")
        dists.append(d)
        ys.append(y)
        regions = reg if reg is not None else regions
    dists = np.stack(dists)
    owner = np.argmin(dists, axis=0)
    every = np.arange(len(points))
    d_bone = dists[owner, every]
    image += (hu["cortical"] - image) * ndtr(-d_bone / sigma)
    # cortex ~1 mm over the body, thicker over the slender posterior elements (behind the body)
    behind = ndtr(-np.stack(ys)[owner, every] / 3.0)
    cortex = hu["cortical_mm"] + (hu["posterior_cortical_mm"] - hu["cortical_mm"]) * behind
    cancellous = ndtr((-d_bone - cortex) / sigma)
    image += (hu["cancellous"] - hu["cortical"]) * cancellous
    values = np.array([scene["labels"][role] for role in ROLES], np.uint8)
    labels = np.where(d_bone < 0, values[owner], 0).astype(np.uint8)
    subregions = np.where(labels == scene["labels"]["central"], regions, 0).astype(np.uint8)
    return image.astype(np.float32), cancellous.astype(np.float32), labels, subregions


def _central_bounds(scene: dict, frames: dict, step: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box of the central vertebra, from its distance on a ``step`` mm grid
    (padded by ``step``)."""
    rot, c = frames["central"]
    lo, hi = _local_bounds(scene["central"]["shape"], _warp_bound(scene["central"]["warp"]))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    corners = corners @ rot.T + c
    axes = [np.arange(a, b + step, step) for a, b in zip(corners.min(0), corners.max(0), strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    d, _, _ = _vertebra_world(grid, scene["central"], frames["central"], regions=False)
    inside = grid[d < 0]
    return inside.min(0) - step, inside.max(0) + step
