"""Given vertebra masks as real segmenters give them: the training-time corruption of the
mask-conditioned model's mask input (``input_mode: image+mask``, :mod:`gnnreg.model.inputs`).

A model driven by a given mask must not learn that the mask is exact: TotalSegmentator's or a
VerSe rater's masks err in typical ways, and each is one function here, applied to a crop's
boolean mask (R, A, S voxel axes, isotropic ``spacing`` mm, as :mod:`data_modules.dataset` crops):

* :func:`jitter_boundary` -- the boundary moved by a smooth random field of about a voxel;
* :func:`erode_or_dilate` -- the whole mask one voxel thinner or fatter;
* :func:`lose_tip` -- a process tip (spinous or one transverse) missed;
* :func:`leak` -- leakage into the bone next to the mask above or below it (the neighbour vertebra
  or the disc's endplate), grown through bright voxels of the CT;
* :func:`punch_holes` -- small holes inside;
* :func:`coarsen` -- the mask of a coarser scan (a few millimetres) brought to the crop's grid.

A scan that stops short of the vertebra (the field of view) is not a mask error: it cuts the CT
too, for any model, and is drawn before the mask (:mod:`data_modules.field_of_view`); outside it
the mask is unknown.

:class:`MaskInput` draws which of them happen to one training crop, and whether the mask (or the
CT) is withheld altogether (dropout), so that one checkpoint serves image-only, image+mask and
mask-only inference. Every function takes a ``numpy.random.Generator``: the same seed gives the
same mask.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

#: the corruption kinds, in the order :class:`MaskInput` applies them
KINDS = ("coarsen", "jitter", "erode_dilate", "lose_tip", "leak", "holes")
#: normalised CT value of bone: 150 HU in the default window (-1000, 2000) HU
BONE = (150.0 + 1000.0) / 3000.0


def _as_bool(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise ValueError(f"mask: expected a 3-D array, got shape {mask.shape}")
    return mask > 0.5 if mask.dtype != bool else mask


def jitter_boundary(mask: np.ndarray, rng: np.random.Generator, amplitude: float = 1.0,
                    smoothness: float = 2.0) -> np.ndarray:
    """The boundary moved in and out by a smooth random field (``amplitude`` voxels, correlated
    over ``smoothness`` voxels): the mask is the zero level set of its signed distance plus it."""
    mask = _as_bool(mask)
    signed = ndimage.distance_transform_edt(mask) - ndimage.distance_transform_edt(~mask)
    noise = ndimage.gaussian_filter(rng.standard_normal(mask.shape), smoothness)
    noise *= amplitude / max(float(noise.std()), 1e-12)
    return (signed + noise) > 0


def erode_or_dilate(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The mask eroded or dilated (even odds) by one voxel (6-connected)."""
    mask = _as_bool(mask)
    op = ndimage.binary_erosion if rng.random() < 0.5 else ndimage.binary_dilation
    out = op(mask, iterations=1)
    return out if out.any() else mask


def lose_tip(mask: np.ndarray, rng: np.random.Generator, spacing: float, fraction: tuple = (0.55, 0.8)) -> np.ndarray:
    """One process tip missed: the voxels beyond a plane across the spinous process (posterior:
    -A, the crop's axis 1 decreasing) or a transverse process (left or right: axis 0), placed at
    ``fraction`` of the mask's extent from its centroid in that direction."""
    mask = _as_bool(mask)
    ijk = np.argwhere(mask)
    if len(ijk) < 27:
        return mask
    direction = [np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0])][rng.integers(3)]
    centroid = ijk.mean(axis=0)
    along = (ijk - centroid) @ direction
    cut = rng.uniform(*fraction) * along.max()
    out = mask.copy()
    drop = ijk[along > cut]
    out[tuple(drop.T)] = False
    return out


def leak(mask: np.ndarray, image: np.ndarray, rng: np.random.Generator, depth: tuple = (1, 4),
         bone: float = BONE) -> np.ndarray:
    """Leakage into the bone above or below the vertebra (the neighbour, or the endplate across
    the disc): the mask grown by up to ``depth`` voxels through voxels of ``image`` (the
    normalised CT crop) brighter than ``bone``, beyond the mask's superior or inferior end (the
    crop's axis 2)."""
    mask = _as_bool(mask)
    if mask.shape != np.shape(image):
        raise ValueError(f"leak: mask shape {mask.shape} != image shape {np.shape(image)}")
    zs = np.nonzero(mask.any(axis=(0, 1)))[0]
    if len(zs) == 0:
        return mask
    k = int(rng.integers(depth[0], depth[1] + 1))
    z = np.arange(mask.shape[2])
    superior = rng.random() < 0.5
    lo, hi = zs.min(), zs.max()
    band = (z >= hi - k) if superior else (z <= lo + k)
    grown = mask.copy()
    bright = np.asarray(image) > bone
    for _ in range(k):
        grown |= ndimage.binary_dilation(grown) & bright & band[None, None, :]
    return grown


def punch_holes(mask: np.ndarray, rng: np.random.Generator, count: tuple = (1, 4),
                radius: tuple = (1.0, 2.0)) -> np.ndarray:
    """``count`` small balls (``radius`` voxels) removed inside the mask, each centred more than
    its radius plus a voxel from the background (a hole, not a dent in the boundary)."""
    mask = _as_bool(mask)
    inside = np.argwhere(ndimage.distance_transform_edt(mask) > radius[1] + 1.0)
    if len(inside) == 0:
        return mask
    out = mask.copy()
    grid = np.indices(mask.shape).reshape(3, -1).T
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        c = inside[rng.integers(len(inside))]
        r = rng.uniform(*radius)
        near = grid[np.all(np.abs(grid - c) <= np.ceil(r), axis=1)]
        ball = near[np.linalg.norm(near - c, axis=1) <= r]
        out[tuple(ball.T)] = False
    return out


def coarsen(mask: np.ndarray, rng: np.random.Generator, spacing: float, resolution: tuple = (1.0, 3.0)) -> np.ndarray:
    """The mask of a scan of coarser voxels (drawn in ``resolution`` mm, per axis) resampled to
    the crop's ``spacing``: area-averaged onto the coarse grid, thresholded there, and brought
    back by linear interpolation (the segmenter's mask, upsampled as a viewer would)."""
    mask = _as_bool(mask)
    coarse = np.asarray([rng.uniform(*resolution) for _ in range(3)])
    factors = np.maximum(coarse / spacing, 1.0)
    if np.allclose(factors, 1.0):
        return mask
    small = ndimage.zoom(mask.astype(np.float32), 1.0 / factors, order=1, grid_mode=True, mode="grid-constant") > 0.5
    back = ndimage.zoom(small.astype(np.float32), np.asarray(mask.shape) / np.asarray(small.shape), order=1,
                        grid_mode=True, mode="grid-constant")
    out = np.zeros_like(mask)
    sl = tuple(slice(0, min(a, b)) for a, b in zip(mask.shape, back.shape, strict=True))
    out[sl] = back[sl] > 0.5
    return out if out.any() else mask


@dataclass(frozen=True)
class MaskInput:
    """How training crops' mask inputs are drawn (the data module's ``mask_input``).

    Args:
        dropout: probability that no mask is given (the image-only case).
        image_dropout: probability that no CT is given, with a mask (the mask-only case).
        coarsen, jitter, erode_dilate, lose_tip, leak, holes: probability of each corruption.
    """

    dropout: float = 0.3
    image_dropout: float = 0.1
    coarsen: float = 0.4
    jitter: float = 0.5
    erode_dilate: float = 0.3
    lose_tip: float = 0.3
    leak: float = 0.2
    holes: float = 0.2

    def __post_init__(self):
        for name, p in asdict(self).items():
            if not 0.0 <= float(p) <= 1.0:
                raise ValueError(f"mask_input.{name}: a probability in [0, 1], got {p}")

    def corrupt(self, mask: np.ndarray, image: np.ndarray, spacing: float, rng: np.random.Generator) -> np.ndarray:
        """One draw of the corruptions of a given mask (see the module docstring)."""
        out = _as_bool(mask)
        for kind in KINDS:
            if rng.random() >= getattr(self, kind):
                continue
            if kind == "coarsen":
                out = coarsen(out, rng, spacing)
            elif kind == "jitter":
                out = jitter_boundary(out, rng)
            elif kind == "erode_dilate":
                out = erode_or_dilate(out, rng)
            elif kind == "lose_tip":
                out = lose_tip(out, rng, spacing)
            elif kind == "leak":
                out = leak(out, image, rng)
            else:
                out = punch_holes(out, rng)
        return out

    def draw(self, image: np.ndarray, mask: np.ndarray, scan: np.ndarray, spacing: float,
             rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The network's input parts of one training crop (float32 arrays of the crop's shape):
        ``image`` (blank outside the field of view), ``fov``, ``given_mask`` and ``mask_known``.
        A withheld mask (``dropout``) has zero mask and known channels; a withheld CT
        (``image_dropout``, only with a mask) zero image and field-of-view channels. ``scan`` is
        where the crop's scan holds it (its field of view, cut or not:
        :mod:`data_modules.field_of_view`)."""
        fov = np.asarray(scan, dtype=np.float32)
        drop_mask = rng.random() < self.dropout
        drop_image = not drop_mask and rng.random() < self.image_dropout
        zeros = np.zeros_like(fov)
        given = zeros if drop_mask else (self.corrupt(mask, image, spacing, rng) & (fov > 0)).astype(np.float32)
        return {"image": zeros if drop_image else np.where(fov > 0, image, 0.0).astype(np.float32),
                "fov": zeros if drop_image else fov, "given_mask": given,
                "mask_known": zeros if drop_mask else fov}
