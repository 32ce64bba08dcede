"""Lumbar vertebra CT phantoms: the project's embedded default data.

No public spine CT can be downloaded here, so the demo, training and tests use synthetic cases
that look like the paper's data (Li et al., MIDL 2023, Sec. 3): a complete central lumbar vertebra
(``level``, L1-L5; L3 by default, VerSe label 22) with its ten sub-regions (SP, RL, LL, RTP, LTP, RAP,
LAP, RP, LP, VB) and its partial neighbours above and below (VerSe labels one less and one more, L2 and
L4 for L3), cut off by the image border. Above L1 the neighbour is shaped like an L1 (a stand-in for
T12, label 19), below L5 like an L5 (a stand-in for the sacrum, label 26): only a part of each shows.

Geometry. Each vertebra is an implicit solid built in a vertebra-local anatomical frame (mm,
+x patient right, +y anterior, +z superior, origin at the centre of the vertebral body's
posterior wall): one smooth signed-distance primitive per part (a waisted superelliptic cylinder
for the body, tapered rounded boxes along a centre-line for the processes, laminae and
pedicles), combined by a polynomial smooth-min (blend ``BLEND_MM``) and with the vertebral canal
(an elliptic cylinder) smoothly subtracted, so the bone is one solid ring around an open canal.
A voxel's sub-region is the part whose primitive is the most inside (smallest distance; ties go
to the part listed first in :data:`gnnreg.SUBREGIONS`), so the ten labels partition the mask.

Size. The parts' dimensions come from published lumbar morphometry
(:data:`LUMBAR_MORPHOMETRY`: vertebral body width/depth/height, pedicle width/height, canal
width/depth, transverse-process span, spinous-process length for L1-L5) times a subject scale
(:data:`SUBJECT_SCALE`, shared by the three vertebrae of a case), with extra spread of the
transverse and spinous processes (:data:`TP_SCALE`, :data:`SP_SCALE`). Over seeds the L3's
whole-vertebra extents cover those measured on the real CTs (72-99 mm left-right, 78-93 mm
anterior-posterior, 42-54 mm superior-inferior), large vertebrae (>= 95 mm span) included; each
case's measured size (:func:`vertebra_sizes`) is in its ``params["sizes"]`` and in the dataset's
``sizes.csv``.

Variability. Every part has its own size and angle jitter (left and right sampled separately),
the vertebra is posed (rotation about each axis, offset inside the field of view) and warped by a
smooth random displacement of a few low-frequency sine modes (:func:`data_modules.phantom_warp.warp`). Disc spaces range
from narrow (endplates nearly in contact) to healthy; the inferior articular processes sit inside
the superior ones of the vertebra below (facet joints in contact).

Intensities (HU), as real CT shows them. Soft tissue (subcutaneous fat, then a fat/muscle mix
with psoas, erector spinae and quadratus lumborum muscles, aorta and vena cava, plain or
contrast-enhanced, viscera in front, air behind the skin), CSF in the canal, discs, and bone: a
thin bright cortex (0.6-1.4 mm over the body, 1.2-2.5 mm over the slender posterior elements) over
cancellous bone of lower density with a trabecular-like texture (band-pass noise of 0.6-1.2 mm
grain). The anatomy is rendered analytically on the signed distance d: a layer boundary at depth
t contributes ``(I_in - I_out) * Phi((-d - t) / sigma)`` with ``sigma^2 = RENDER_BLUR_MM^2 +
spacing^2 / 12`` (exact for a locally flat surface), so a 2 mm phantom shows the same anatomy as a
0.5 mm one without staircase aliasing. Then the scanner (:func:`_scan`), randomised where real
scanners differ: calibration scale and offset, in-plane reconstruction kernel and slice thickness
(anisotropic blur), an acquisition grid of 0.5-1.5 mm in plane and 0.5-3 mm between slices with
spatially correlated noise of random level and grain added there, linear resampling to the output
spacing, and (half the cases) a circular reconstruction field of view with padding outside it,
always clear of the central vertebra by :data:`MARGIN_MM`.

Orientation. The scene is defined in world (RAS mm) coordinates; the voxel grid is a box of
:data:`FOV_MM` around the central vertebra, optionally tilted (``oblique_deg``) and stored in any
axis-code order (``orientation``), with the affine describing it, so world positions of every
structure do not depend on how the array is stored.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage
from scipy.special import ndtr

from data_modules.io import save_nifti
from data_modules.phantom_landmarks import central_landmarks, write_landmarks
from data_modules.phantom_warp import warp
from data_modules.records import VERSE_LABELS
from gnnreg import SUBREGIONS
from gnnreg.atomic import atomic_dir

GENERATOR_VERSION = "2"
log = logging.getLogger(__name__)
#: the levels the central vertebra can take (:data:`LUMBAR_MORPHOMETRY`'s)
LEVELS = ("L1", "L2", "L3", "L4", "L5")
#: the label of every level a scene can hold: VerSe's (:data:`data_modules.records.VERSE_LABELS`), and
#: VerSe's sacrum, 26, for the stand-in below L5 (T12 and S1: stand-ins, see above)
LEVEL_LABELS: dict[str, int] = {**{name: label for label, name in VERSE_LABELS.items() if name in ("T12", *LEVELS)},
                                "S1": 26}
#: the three vertebrae of a scene, top to bottom
ROLES = ("above", "central", "below")


def scene_levels(level: str) -> dict[str, str]:
    """The level of each of a scene's :data:`ROLES` around a central ``level``."""
    if level not in LEVELS:
        raise ValueError(f"phantom level: expected one of {list(LEVELS)}, got {level!r}")
    i = LEVELS.index(level)
    return {"above": LEVELS[i - 1] if i > 0 else "T12", "central": level,
            "below": LEVELS[i + 1] if i + 1 < len(LEVELS) else "S1"}


def _shape_level(level: str) -> str:
    """The morphometry a (possibly stand-in) level is shaped by."""
    return {"T12": "L1", "S1": "L5"}.get(level, level)


#: physical field of view (x, y, z) in mm, the same at every spacing
FOV_MM = (140.0, 140.0, 84.0)
#: minimal distance (mm) between the central vertebra and the image border
MARGIN_MM = 8.0
BLEND_MM = 2.0
#: blur (mm) of the analytic render; the scanner's kernel and slice profile are added on the voxel grid
RENDER_BLUR_MM = 0.3
#: padding (mm) of a part's evaluation box: more than the blend plus four render blurs at 5 mm
PART_PAD_MM = 8.0
_FAR = np.float32(1.0e3)
_CHUNK = 1 << 20  # voxels evaluated at once (bounds memory at fine spacing)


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


# ----------------------------------------------------------------------------------------------
# signed-distance primitives (points are (N, 3) float32 arrays in the vertebra-local frame)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: ``min(a, b) - h^2 k / 4`` with ``h = max(k - |a - b|, 0) / k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (k * 0.25)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


def _superellipse(x: np.ndarray, y: np.ndarray, a, b, n: float) -> np.ndarray:
    """Signed distance estimate ``F / |grad F|`` to the superellipse ``|x/a|^n + |y/b|^n = 1``
    (``F = (|x/a|^n + |y/b|^n)^(1/n) - 1``); first-order exact near the curve."""
    u = np.abs(x) / a + 1e-6
    v = np.abs(y) / b + 1e-6
    un, vn = u**n, v**n
    g = un + vn
    root = g ** (1.0 / n)
    common = root / g
    gx = common * un / u / a
    gy = common * vn / v / b
    d = (root - 1.0) / np.sqrt(gx * gx + gy * gy)
    return np.maximum(d, -np.minimum(a, b))


def _capped(d_xy: np.ndarray, d_z: np.ndarray, r: float) -> np.ndarray:
    """Intersection of a 2-D profile (distance ``d_xy``) and a slab (``d_z``), edges rounded by r."""
    qx = d_xy + r
    qz = d_z + r
    outside = np.sqrt(np.maximum(qx, 0.0) ** 2 + np.maximum(qz, 0.0) ** 2)
    return outside + np.minimum(np.maximum(qx, qz), 0.0) - r


def _body(q: np.ndarray, p: dict) -> np.ndarray:
    """Vertebral body: superelliptic cylinder with waisted (concave) sides and rounded rims."""
    x, y, z = q[:, 0], q[:, 1] - p["y"], q[:, 2]
    h = p["height"] / 2.0
    t = np.clip(z / h, -1.0, 1.0)
    s = 1.0 - p["waist"] * (1.0 - t * t)
    d_xy = _superellipse(x, y, p["width"] / 2.0 * s, p["depth"] / 2.0 * s, p["exponent"])
    return _capped(d_xy, np.abs(z) - h, p["rim"])


def _disc(q: np.ndarray, p: dict) -> np.ndarray:
    """Intervertebral disc: an elliptic cylinder of height ``height`` centred on the origin."""
    d_xy = _superellipse(q[:, 0], q[:, 1], p["width"] / 2.0, p["depth"] / 2.0, p["exponent"])
    return _capped(d_xy, np.abs(q[:, 2]) - p["height"] / 2.0, 1.0)


def _canal(q: np.ndarray, p: dict) -> np.ndarray:
    """Vertebral canal: an elliptic cylinder along z (unbounded)."""
    return _superellipse(q[:, 0], q[:, 1] - p["y"], p["half_width"], p["half_depth"], 2.0)


def _segment_box(q: np.ndarray, p: dict) -> np.ndarray:
    """Rounded box along the segment ``a -> b`` (half sizes ``half_up`` along the part of ``up``
    normal to the segment, ``half_side`` across), cross-section scaled linearly from 1 at ``a`` to
    ``taper`` at ``b``; exact rounded-box distance when ``taper == 1``."""
    a, b = np.asarray(p["a"], np.float32), np.asarray(p["b"], np.float32)
    axis = b - a
    length = float(np.linalg.norm(axis))
    u = axis / length
    up = np.asarray(p["up"], np.float32)
    w = up - up.dot(u) * u
    w /= np.linalg.norm(w)
    v = np.cross(u, w)
    rel = q - (a + b) / 2.0
    lu, lw, lv = rel @ u, rel @ w, rel @ v
    s = 1.0 + (p.get("taper", 1.0) - 1.0) * np.clip(lu / length + 0.5, 0.0, 1.0)
    r = p["round"] * s
    qu = np.abs(lu) - (length / 2.0)
    qw = np.abs(lw) - (p["half_up"] * s - r)
    qv = np.abs(lv) - (p["half_side"] * s - r)
    outside = np.sqrt(np.maximum(qu + r, 0.0) ** 2 + np.maximum(qw, 0.0) ** 2 + np.maximum(qv, 0.0) ** 2)
    return outside + np.minimum(np.maximum(np.maximum(qu + r, qw), qv), 0.0) - r


# ----------------------------------------------------------------------------------------------
# vertebra shape: published morphometry, parameters and the ten parts

#: Level means (mm) of lumbar morphometry, rounded: vertebral body width, depth and height
#: (mean of the upper and lower endplates; Zhou et al. 2000, "Geometrical dimensions of the lower
#: lumbar vertebrae", Eur Spine J 9:242), pedicle width and height, spinal-canal width and depth,
#: transverse-process span (tip to tip) and spinous-process length (Panjabi et al. 1992, "Human
#: lumbar vertebrae: quantitative three-dimensional anatomy", Spine 17:299). The spinous-process
#: length here runs from the laminar junction to the tip; with the rest it reproduces the
#: whole-vertebra extents measured on the real CTs (TotalSegmentator L1-L5, TPTBox L3).
LUMBAR_MORPHOMETRY: dict[str, dict[str, float]] = {
    "L1": {"body_width": 42.0, "body_depth": 32.5, "body_height": 25.5, "pedicle_width": 8.7,
           "pedicle_height": 15.9, "canal_width": 21.6, "canal_depth": 17.4, "tp_span": 71.0, "sp_length": 30.0},
    "L2": {"body_width": 44.0, "body_depth": 34.0, "body_height": 26.5, "pedicle_width": 8.9,
           "pedicle_height": 15.0, "canal_width": 22.0, "canal_depth": 16.5, "tp_span": 79.0, "sp_length": 32.0},
    "L3": {"body_width": 46.5, "body_depth": 35.0, "body_height": 27.0, "pedicle_width": 10.3,
           "pedicle_height": 14.9, "canal_width": 22.5, "canal_depth": 15.8, "tp_span": 88.0, "sp_length": 33.0},
    "L4": {"body_width": 48.5, "body_depth": 35.0, "body_height": 26.5, "pedicle_width": 12.9,
           "pedicle_height": 14.8, "canal_width": 23.3, "canal_depth": 16.3, "tp_span": 86.0, "sp_length": 31.0},
    "L5": {"body_width": 50.0, "body_depth": 34.5, "body_height": 26.0, "pedicle_width": 18.0,
           "pedicle_height": 14.0, "canal_width": 26.0, "canal_depth": 17.7, "tp_span": 93.0, "sp_length": 26.0},
}
#: range of the subject's overall size factor (uniform): the same for the three vertebrae of a case
SUBJECT_SCALE = (0.9, 1.1)
#: ranges of the extra factors (uniform) of the transverse-process span and of the spinous-process length
TP_SCALE = (0.9, 1.1)
SP_SCALE = (0.85, 1.05)
#: how far (mm, before the subject's scale) the superior articular processes rise above the upper
#: endplate and the inferior ones reach below the lower one: with the body height they give the
#: 42-54 mm superior-inferior extent of the real vertebrae
FACET_REACH_MM = (9.0, 11.0)


def _jitter(rng: np.random.Generator, sd: float, limit: float = 0.15) -> float:
    """A multiplicative size factor ``1 + N(0, sd)`` clipped to ``1 +- limit``."""
    return float(1.0 + np.clip(rng.normal(0.0, sd), -limit, limit))


def _sample_vertebra(rng: np.random.Generator, level: str, scale: float, sd: float) -> dict:
    """Sample one lumbar vertebra's part parameters (mm, local frame) around the level's
    :data:`LUMBAR_MORPHOMETRY` times the subject's ``scale``; ``sd`` is the relative spread of
    each part. The record ``morphometry`` holds the measures actually used."""
    m = {k: v * scale * _jitter(rng, sd) for k, v in LUMBAR_MORPHOMETRY[level].items()}
    m["tp_span"] *= rng.uniform(*TP_SCALE)
    m["sp_length"] *= rng.uniform(*SP_SCALE)

    def j(value: float) -> float:
        return value * scale * _jitter(rng, sd)

    def angle(mean_deg: float, sd_deg: float) -> float:
        return math.radians(mean_deg + float(np.clip(rng.normal(0.0, sd_deg), -2 * sd_deg, 2 * sd_deg)))

    height = m["body_height"]
    body = {"width": m["body_width"], "depth": m["body_depth"], "height": height,
            "waist": 0.08 * _jitter(rng, 2 * sd, 0.4), "exponent": 2.6 * _jitter(rng, sd / 2), "rim": 2.0}
    body["y"] = body["depth"] / 2.0  # origin on the posterior wall of the body
    canal = {"half_width": m["canal_width"] / 2.0, "half_depth": m["canal_depth"] / 2.0}
    canal["y"] = -canal["half_depth"]
    back = -m["canal_depth"]  # posterior border of the canal
    parts: dict = {"body": body, "canal": canal, "level": level, "morphometry": m}
    ped_half_w, ped_half_h = m["pedicle_width"] / 2.0, m["pedicle_height"] / 2.0
    px = canal["half_width"] + ped_half_w - 0.5  # pedicle axis: the pedicles are the canal's side walls
    pz = height / 2.0 - ped_half_h - 1.0 + rng.uniform(-1.0, 1.0)  # pedicles leave the upper body
    lam_mid = (0.0, back - j(5.0), pz - j(7.0))
    sap_rise, iap_drop = j(FACET_REACH_MM[0]), j(FACET_REACH_MM[1])  # facets above / below the endplates
    for side, s in (("R", 1.0), ("L", -1.0)):
        ped_end = back + 1.0
        parts[f"{side}P"] = {"a": (s * px, body["y"] * 0.6, pz), "b": (s * px, ped_end, pz), "up": (0, 0, 1),
                             "half_up": ped_half_h, "half_side": ped_half_w, "round": min(ped_half_w, 3.5)}
        # laminae: from the pedicles' posterior ends to the midline behind the canal (a V roof)
        parts[f"{side}L"] = {"a": (s * (px - 0.5), back + 3.0, pz - 2.0), "b": (s * lam_mid[0] + s * 1.0, lam_mid[1],
                             lam_mid[2]), "up": (0, 0, 1), "half_up": j(10.0), "half_side": j(3.0), "round": 2.5}
        # transverse process: from the pedicle-lamina junction, lateral and a little posterior
        sweep, elev = angle(8.0, 5.0), angle(3.0, 4.0)
        base = np.array([s * (px + ped_half_w - 1.0), back * 0.55, pz - 1.0])
        length = max(m["tp_span"] / 2.0 - abs(base[0]), 8.0)
        tip = base + length * np.array([s * math.cos(sweep) * math.cos(elev), -math.sin(sweep), math.sin(elev)])
        parts[f"{side}TP"] = {"a": tuple(base), "b": tuple(tip), "up": (0, 0, 1), "half_up": j(6.0),
                              "half_side": j(3.5), "round": 3.0, "taper": 0.6}
        # articular processes: the superior pair lateral, the inferior pair medial, so a vertebra's
        # inferior processes sit inside the superior ones of the vertebra below (facet joints)
        sap_tilt = angle(6.0, 4.0)
        sap_a = np.array([s * (px + 1.5), back - 1.0, pz])
        sap_top = height / 2.0 + sap_rise
        parts[f"{side}SAP"] = {"a": tuple(sap_a), "b": tuple(sap_a + (sap_top - pz) * np.array(
            [s * math.sin(sap_tilt), -math.sin(sap_tilt), 1.0])), "up": (1, 0, 0),
            "half_up": j(3.5), "half_side": j(6.5), "round": 2.5}
        iap_tilt = angle(6.0, 4.0)
        iap_a = np.array([s * (px - 5.0), back - 4.0, lam_mid[2] + 2.0])
        iap_bottom = -height / 2.0 - iap_drop
        parts[f"{side}IAP"] = {"a": tuple(iap_a), "b": tuple(iap_a + (iap_a[2] - iap_bottom) * np.array(
            [-s * math.sin(iap_tilt), -0.4 * math.sin(iap_tilt), -1.0])), "up": (1, 0, 0),
            "half_up": j(3.5), "half_side": j(5.5), "round": 2.5}
    sp_down = angle(12.0, 5.0)
    sp_a = np.array([0.0, lam_mid[1] + 2.0, lam_mid[2]])
    sp_b = sp_a + m["sp_length"] * np.array([0.0, -math.cos(sp_down), -math.sin(sp_down)])
    parts["SP"] = {"a": tuple(sp_a), "b": tuple(sp_b),
                   "up": (0, 0, 1), "half_up": j(10.5), "half_side": j(3.5), "round": 2.5, "taper": 1.05}
    return _plain(parts)


def _plain(obj):
    """Recursively convert numpy scalars / tuples to JSON-serialisable floats and lists."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.integer, int)) and not isinstance(obj, bool):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    return obj


#: the parts making up each sub-region, in :data:`gnnreg.SUBREGIONS` order
_REGION_PARTS = {"SP": ("SP",), "RL": ("RL",), "LL": ("LL",), "RTP": ("RTP",), "LTP": ("LTP",),
                 "RAP": ("RSAP", "RIAP"), "LAP": ("LSAP", "LIAP"), "RP": ("RP",), "LP": ("LP",), "VB": ("body",)}


def _in_box(q: np.ndarray, lo, hi) -> np.ndarray:
    """Indices of the points ``q`` whose first ``len(lo)`` coordinates lie in the box ``[lo, hi]`` (column by
    column: ``np.all(..., axis=1)`` over an (N, D) mask is several times slower)."""
    keep = (q[:, 0] >= lo[0]) & (q[:, 0] <= hi[0])
    for axis in range(1, len(lo)):
        keep &= (q[:, axis] >= lo[axis]) & (q[:, axis] <= hi[axis])
    return np.flatnonzero(keep)


def _part_bounds(part: str, p: dict, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned local box holding one part, padded by ``pad`` mm."""
    if part == "body":
        half = np.array([p["width"] / 2, p["depth"] / 2, p["height"] / 2])
        centre = np.array([0.0, p["y"], 0.0])
        return centre - half - pad, centre + half + pad
    ends = np.array([p["a"], p["b"]])
    reach = max(p["half_up"], p["half_side"]) * max(p.get("taper", 1.0), 1.0) + pad
    return ends.min(0) - reach, ends.max(0) + reach


def _vertebra(q: np.ndarray, shape: dict, *, regions: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Signed distance (mm, < 0 inside) of one vertebra at local points ``q``, and, when
    ``regions``, the sub-region id (1..10) of the most-inside part at each point. A part is
    evaluated only in its padded box (``PART_PAD_MM``: beyond the blend and the render's blur;
    elsewhere its distance is far and changes neither the union nor the most-inside part)."""
    region_d, union = [], None
    for name in SUBREGIONS:
        region = None
        for part in _REGION_PARTS[name]:
            near = _in_box(q, *_part_bounds(part, shape[part], PART_PAD_MM))
            d = np.full(len(q), _FAR, np.float32)
            d[near] = _body(q[near], shape["body"]) if part == "body" else _segment_box(q[near], shape[part])
            union = d if union is None else _smin(union, d, BLEND_MM)  # blend every part, facets too
            region = d if region is None else np.minimum(region, d)
        region_d.append(region)
    solid = _smax(union, -_canal(q, shape["canal"]), 1.0)
    region = (np.argmin(np.stack(region_d), axis=0) + 1).astype(np.uint8) if regions else None
    return solid, region


def _local_bounds(shape: dict, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned local-frame box containing the vertebra, padded by ``pad`` mm."""
    pts = [np.array(part[e]) for part in shape.values() if isinstance(part, dict) and "a" in part for e in ("a", "b")]
    b = shape["body"]
    pts += [np.array([sx * b["width"] / 2, y, sz * b["height"] / 2])
            for sx in (-1, 1) for y in (0.0, b["depth"]) for sz in (-1, 1)]
    pts = np.stack(pts)
    reach = 10.0 + pad
    return pts.min(0) - reach, pts.max(0) + reach


# ----------------------------------------------------------------------------------------------
# pose and non-rigid warp


def _rotation(deg: tuple[float, float, float]) -> np.ndarray:
    """Rotation ``Rz @ Ry @ Rx`` from angles (degrees) about the x, y and z axes."""
    ax, ay, az = np.radians(deg)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _sample_warp(rng: np.random.Generator, amplitude: float, modes: int = 4) -> list[dict]:
    """Random low-frequency displacement modes (wavelength 60-120 mm, per-component amplitude
    ``amplitude`` mm): RMS displacement about ``amplitude * sqrt(1.5 * modes)``/sqrt(2)."""
    out = []
    for _ in range(modes):
        direction = rng.normal(size=3)
        out.append({"k": (2 * math.pi / rng.uniform(60.0, 120.0) * direction / np.linalg.norm(direction)),
                    "phase": rng.uniform(0, 2 * math.pi), "amp": rng.normal(0.0, amplitude, 3)})
    return _plain(out)


def _warp_bound(modes: list[dict]) -> float:
    return float(sum(np.linalg.norm(m["amp"]) for m in modes))


# ----------------------------------------------------------------------------------------------
# the scene: three vertebrae, two discs, soft tissue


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
    scene["hu"] = {"cortical": rng.uniform(700, 1400), "cancellous": rng.uniform(40, 260),
                   "texture": rng.uniform(40, 130), "texture_mm": rng.uniform(0.6, 1.2),
                   "disc": rng.uniform(60, 110), "muscle": rng.uniform(30, 65), "fat": rng.uniform(-120, -70),
                   "tissue": rng.uniform(-90, 20), "viscera": rng.uniform(15, 45),
                   "vessel": rng.choice([rng.uniform(30, 60), rng.uniform(150, 320)]),
                   "csf": rng.uniform(0, 25), "air": -1000.0, "cortical_mm": rng.uniform(0.6, 1.4),
                   "posterior_cortical_mm": rng.uniform(1.2, 2.5)}
    scene["scanner"] = _sample_scanner(rng)
    return _plain(scene)


def _sample_tissue(rng: np.random.Generator, central: dict) -> dict:
    """Soft tissue around the vertebra (the central vertebra's frame, z-invariant elliptic cylinders): the skin
    envelope behind the spinous process, psoas beside the body, erector spinae behind the laminae,
    quadratus lumborum beyond the transverse processes, aorta and vena cava in front of the body,
    viscera further forward; fat between them."""
    body, m = central["body"], central["morphometry"]
    sp_tip = min(central["SP"]["b"][1], central["SP"]["a"][1])
    skin_y = sp_tip - rng.uniform(15.0, 60.0)
    half_depth = rng.uniform(90.0, 140.0)
    muscles = []
    for s in (1.0, -1.0):
        muscles.append({"center": [s * (body["width"] / 2 + rng.uniform(8, 16)), body["depth"] * rng.uniform(0.2, 0.6)],
                        "half": [rng.uniform(12, 20), rng.uniform(15, 24)]})  # psoas
        muscles.append({"center": [s * rng.uniform(20, 28), -m["canal_depth"] - rng.uniform(18, 28)],
                        "half": [rng.uniform(19, 28), rng.uniform(17, 26)]})  # erector spinae
        muscles.append({"center": [s * (m["tp_span"] / 2 + rng.uniform(0, 10)), rng.uniform(-12, 0)],
                        "half": [rng.uniform(8, 15), rng.uniform(6, 10)]})  # quadratus lumborum
    vessels = [{"center": [s * rng.uniform(10, 18), body["depth"] + rng.uniform(8, 14)],
                "half": [r, r]} for s, r in ((1.0, rng.uniform(9, 13)), (-1.0, rng.uniform(8, 12)))]
    return {"skin": {"center": [rng.normal(0, 5), skin_y + half_depth], "half_width": rng.uniform(120, 170),
                     "half_depth": half_depth}, "fat_mm": rng.uniform(5.0, 25.0),
            "muscles": muscles, "vessels": vessels, "viscera_y": body["depth"] + rng.uniform(20, 35)}


def _sample_scanner(rng: np.random.Generator) -> dict:
    """Where scanners differ: calibration (scale, offset), reconstruction kernel (in-plane blur),
    slice thickness, acquisition grid (resampled to the output spacing), noise level and texture,
    reconstruction field of view and its padding value."""
    in_plane, slice_spacing = rng.uniform(0.5, 1.5), rng.uniform(0.5, 3.0)
    return {"scale": rng.uniform(0.9, 1.1), "offset": rng.uniform(-30, 30),
            "kernel_mm": rng.uniform(0.3, 0.9), "acquisition_mm": [in_plane, in_plane, slice_spacing],
            "slice_thickness_mm": slice_spacing * rng.uniform(1.0, 1.5),
            "noise": rng.uniform(10, 90), "noise_grain": rng.uniform(0.2, 0.8),
            "fov_circle": bool(rng.random() < 0.5), "fov_radius_u": rng.uniform(0, 1),
            "padding": float(rng.choice([-1024.0, -2048.0]))}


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


# ----------------------------------------------------------------------------------------------
# public API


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


def _scan(image: np.ndarray, cancellous: np.ndarray, labels: np.ndarray, scene: dict, spacing: float,
          rng: np.random.Generator) -> np.ndarray:
    """The scanner applied to the ideal HU volume (voxel axes = scanner axes, axis 2 = slices):
    trabecular texture in the cancellous bone, calibration, anisotropic blur (kernel and slice
    thickness), sampling on the acquisition grid with correlated noise, resampling (linear) to the
    output grid, the reconstruction field of view; int16 HU."""
    hu, sc = scene["hu"], scene["scanner"]
    # trabecular texture: band-pass noise of grain ``texture_mm``, fading where voxels average it out
    grain = hu["texture_mm"] / spacing
    texture = ndimage.gaussian_filter(rng.standard_normal(image.shape, dtype=np.float32), max(grain, 0.35))
    texture = np.tanh(1.5 * texture / max(float(texture.std()), 1e-6))
    image += texture * cancellous * np.float32(hu["texture"] * min(1.0, grain) ** 1.5)
    image = image * np.float32(sc["scale"]) + np.float32(sc["offset"])
    acquisition = np.asarray(sc["acquisition_mm"], float)
    # blur beyond the render's own: kernel in plane, slice profile (FWHM = thickness) along axis 2
    # (a kernel no sharper than the acquisition grid, as reconstruction filters are)
    in_plane = max(sc["kernel_mm"], 0.42 * acquisition[0])
    kernel = np.array([in_plane, in_plane, math.hypot(in_plane, sc["slice_thickness_mm"] / 2.355)])
    extra = np.sqrt(np.maximum(kernel**2 - RENDER_BLUR_MM**2, 0.0))
    image = ndimage.gaussian_filter(image, extra / spacing, truncate=3.0)
    # sample on the acquisition grid (where coarser than the output), add noise there, resample back
    coarse = np.maximum(np.round(np.asarray(image.shape) * spacing / np.maximum(acquisition, spacing)), 2).astype(int)
    resampled = not np.array_equal(coarse, image.shape)
    if resampled:
        image = ndimage.zoom(image, coarse / np.asarray(image.shape), order=1, grid_mode=False)
    noise = ndimage.gaussian_filter(rng.standard_normal(image.shape, dtype=np.float32), sc["noise_grain"])
    image += noise * np.float32(sc["noise"] / max(float(noise.std()), 1e-6))
    if resampled:
        image = ndimage.zoom(image, np.asarray(labels.shape) / np.asarray(image.shape), order=1, grid_mode=False)
        image = image[tuple(slice(0, s) for s in labels.shape)]
    image = np.clip(np.rint(image), -1024, 3071).astype(np.int16)
    if sc["fov_circle"]:  # circular reconstruction FOV (in the slice plane) clear of the central vertebra
        ij = np.argwhere((labels == scene["labels"]["central"]).any(axis=2))
        centre = (np.asarray(image.shape[:2]) - 1) / 2.0
        near = np.sqrt(((ij - centre) ** 2).sum(1)).max() + MARGIN_MM / spacing
        far = np.linalg.norm(centre)
        if near < far:
            radius = near + sc["fov_radius_u"] * (far - near)
            gi, gj = np.ogrid[: image.shape[0], : image.shape[1]]
            outside = (gi - centre[0]) ** 2 + (gj - centre[1]) ** 2 > radius**2
            image[outside] = np.int16(sc["padding"])
    return image


def vertebra_sizes(mask: np.ndarray, affine: np.ndarray, morphometry: dict | None = None) -> dict:
    """Measured size of one vertebra mask (mm, world axes as the affine gives them, voxel
    extents): left-right / anterior-posterior / superior-inferior extents, how far the most
    posterior voxel (spinous-process tip) lies behind the mask centroid and the most lateral one
    (transverse-process tip) beside it; ``morphometry`` (the sampled measures) is added as is."""
    ijk = np.argwhere(mask).astype(float)
    world = ijk @ np.asarray(affine)[:3, :3].T + np.asarray(affine)[:3, 3]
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


def dataset_levels(levels) -> tuple[str, ...]:
    """``levels`` (a level name or a sequence of them) checked, as a tuple."""
    levels = (levels,) if isinstance(levels, str) else tuple(levels)
    if not levels:
        raise ValueError(f"phantom levels: need at least one of {list(LEVELS)}")
    for level in levels:
        scene_levels(level)
    return levels


def case_level(levels: tuple[str, ...], index: int) -> str:
    """The central level of case ``index`` of a dataset of ``levels``: they take turns."""
    return levels[index % len(levels)]


def dataset_metadata(seed: int, spacing: float, orientation: str, cases: list[str],
                     levels: tuple[str, ...] = ("L3",)) -> dict:
    """The ``dataset.json`` of a phantom dataset whose central vertebrae are ``levels``."""
    names = {LEVEL_LABELS[lv]: lv for level in levels for lv in scene_levels(level).values()}
    return {"name": "gnnreg-phantoms", "labels": {str(k): names[k] for k in sorted(names)},
            "subregions": {str(i + 1): s for i, s in enumerate(SUBREGIONS)},
            "cases": cases,
            "generator": {"module": __name__, "version": GENERATOR_VERSION, "seed": seed, "spacing": spacing,
                          "orientation": orientation, "levels": list(levels),
                          "case_seeds": {c: case_seed(seed, i) for i, c in enumerate(cases)},
                          "case_levels": {c: case_level(levels, i) for i, c in enumerate(cases)}}}


def case_seed(seed: int, index: int) -> int:
    """Seed of case ``index`` of a dataset generated with ``seed``."""
    return seed * 1000 + index


def _write_case(job: tuple) -> tuple[str, dict]:
    """One case of :func:`write_phantom_dataset` (a worker process's unit): build, save, return
    its name and parameters."""
    i, seed, spacing, orientation, name, folder, level = job
    case = make_phantom(case_seed(seed, i), spacing, orientation=orientation, name=name, level=level)
    for sub, array in (("images", case.image), ("labels", case.labels), ("subregions", case.subregions)):
        save_nifti(array, case.affine, Path(folder) / sub / f"{case.name}.nii.gz")
    write_landmarks(Path(folder) / "landmarks" / f"{case.name}.mrk.json", level, central_landmarks(case.params))
    return case.name, case.params


def write_phantom_dataset(out: str | Path, cases: int, seed: int, spacing: float = 2.0, *,
                          orientation: str = "RAS", progress: bool = False, workers: int | None = None,
                          levels=("L3",)) -> list[str]:
    """Write ``cases`` phantoms as a folder dataset (``dataset.json``, ``images/``, ``labels/``,
    ``subregions/``, ``landmarks/`` (:mod:`data_modules.phantom_landmarks`); see
    :mod:`data_modules.datasets.folder`; plus ``params.json``, every case's
    generator parameters, and ``sizes.csv``, the measured size of each central vertebra
    (:func:`vertebra_sizes`), also logged per case) atomically: everything is built in
    a temporary sibling folder renamed to ``out`` at the end. Case i uses seed
    :func:`case_seed` (seed, i), so the files do not depend on ``workers``: the number of processes
    building cases (``None``: one per CPU, at most ``cases``; 1: in this process). The central
    vertebrae's ``levels`` take turns (:func:`case_level`; the default: every case an L3). Returns the
    case names. Refuses an existing non-empty ``out``."""
    out = Path(out)
    levels = dataset_levels(levels)
    if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
        raise ValueError(f"write_phantom_dataset: cases must be a positive integer, got {cases!r}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out}: output folder exists and is not empty; choose a new folder")
    names = [f"phantom_{i:03d}" for i in range(cases)]
    workers = min(cases, os.cpu_count() or 1) if workers is None else max(1, int(workers))
    with atomic_dir(out) as tmp, contextlib.ExitStack() as stack:
        for sub in ("images", "labels", "subregions", "landmarks"):
            (tmp / sub).mkdir()
        jobs = [(i, seed, spacing, orientation, names[i], str(tmp), case_level(levels, i)) for i in range(cases)]
        if workers > 1:  # spawned, not forked: the parent may hold OpenMP / BLAS thread pools
            pool = stack.enter_context(ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")))
            results = pool.map(_write_case, jobs)
        else:
            results = map(_write_case, jobs)
        if progress:
            from gnnreg.progress import bar as tqdm

            results = tqdm(results, total=cases, desc="phantoms", unit="case")
        all_params, sizes = {}, []
        for name, params in results:
            all_params[name] = params
            size = params["sizes"]
            sizes.append({"case": name, **size})
            level = params["levels"]["central"]
            log.info("%s: %s %.0f x %.0f x %.0f mm (LR x AP x SI), spinous tip %.0f mm behind the centroid, "
                     "transverse tip %.0f mm beside it", name, level, size["width_lr"], size["depth_ap"],
                     size["height_si"], size["sp_tip_posterior"], size["tp_tip_lateral"])
            if progress:
                results.set_postfix_str(
                    f"{level} {size['width_lr']:.0f}x{size['depth_ap']:.0f}x{size['height_si']:.0f} mm")
        meta = dataset_metadata(seed, spacing, orientation, names, levels)
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=1) + "\n")
        (tmp / "params.json").write_text(json.dumps(all_params) + "\n")
        with open(tmp / "sizes.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(sizes[0]))
            writer.writeheader()
            writer.writerows(sizes)
    return names
