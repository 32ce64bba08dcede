"""The phantoms' anatomy: the levels of a scene, signed-distance primitives of the ten parts, lumbar
morphometry, the pose and warp of each vertebra, and the sampled scene (three vertebrae, two discs,
soft tissue)."""

from __future__ import annotations

import math

import numpy as np

from data_modules.records import VERSE_LABELS
from gnnreg import SUBREGIONS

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


#: padding (mm) of a part's evaluation box: more than the blend plus four render blurs at 5 mm
PART_PAD_MM = 8.0


_FAR = np.float32(1.0e3)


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


#: Level means (mm) of lumbar morphometry, rounded: vertebral body width, depth and height
#: (mean of the upper and lower endplates; Zhou et al. 2000, "Geometrical dimensions of the lower
#: lumbar vertebrae", Eur Spine J 9:242), pedicle width and height, spinal-canal width and depth,
#: transverse-process span (tip to tip) and spinous-process length (Panjabi et al. 1992, "Human
#: lumbar vertebrae: quantitative three-dimensional anatomy", Spine 17:299). The spinous-process
#: length here runs from the laminar junction to the tip; with the rest it reproduces the
#: whole-vertebra extents of real lumbar CTs (tests/test_phantoms.py checks the range).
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

#: the transverse process's sweep behind the frontal plane (mean, sd; degrees, clipped at 2 sd)
#: and its thickness ranges (mm, uniform; superior-inferior, anterior-posterior): thin and swept
#: back as on the real label maps; generator version 2 drew thick bars nearly straight out (the
#: measurements: docs/notes/2026-12-22-real-processes.md)
TP_SWEEP_DEG = (12.0, 7.0)
TP_THICKNESS_MM = ((6.0, 12.0), (3.5, 7.0))


#: how far (mm, before the subject's scale) the superior articular processes rise above the upper
#: endplate and the inferior ones reach below the lower one: with the body height they give the
#: superior-inferior extent of real vertebrae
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
        # transverse process: from the pedicle-lamina junction, lateral and swept back (TP_SWEEP_DEG)
        sweep, elev = angle(*TP_SWEEP_DEG), angle(3.0, 4.0)
        base = np.array([s * (px + ped_half_w - 1.0), back * 0.55, pz - 1.0])
        # the span is tip to tip (left-right), so a process swept back is longer
        length = max(m["tp_span"] / 2.0 - abs(base[0]), 8.0) / (math.cos(sweep) * math.cos(elev))
        tip = base + length * np.array([s * math.cos(sweep) * math.cos(elev), -math.sin(sweep), math.sin(elev)])
        # its thickness: the size factors here, the sizes drawn last (below), so that this
        # vertebra's other parts keep the draws of generator version 2
        parts[f"{side}TP"] = {"a": tuple(base), "b": tuple(tip), "up": (0, 0, 1), "half_up": j(0.5),
                              "half_side": j(0.5), "taper": 0.6}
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
    for side in ("R", "L"):
        tp = parts[f"{side}TP"]
        height_tp, thick_tp = (rng.uniform(*r) for r in TP_THICKNESS_MM)
        tp.update(half_up=tp["half_up"] * height_tp, half_side=tp["half_side"] * thick_tp,
                  round=min(3.0, thick_tp / 2.0))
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


def _rotation(deg: tuple[float, float, float]) -> np.ndarray:
    """Rotation ``Rz @ Ry @ Rx`` from angles (degrees) about the x, y and z axes."""
    ax, ay, az = np.radians(deg)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _sample_warp(rng: np.random.Generator, amplitude: float, modes: int = 4) -> list[dict]:
    """Random low-frequency displacement modes (wavelengths of a vertebra's size or more, per-component amplitude
    ``amplitude`` mm): RMS displacement about ``amplitude * sqrt(1.5 * modes)``/sqrt(2)."""
    out = []
    for _ in range(modes):
        direction = rng.normal(size=3)
        out.append({"k": (2 * math.pi / rng.uniform(60.0, 120.0) * direction / np.linalg.norm(direction)),
                    "phase": rng.uniform(0, 2 * math.pi), "amp": rng.normal(0.0, amplitude, 3)})
    return _plain(out)


def _warp_bound(modes: list[dict]) -> float:
    return float(sum(np.linalg.norm(m["amp"]) for m in modes))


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
