"""Mapping the TPTBox / VerSe voxel sub-region scheme onto the paper's ten sub-regions.

TPTBox (``TPTBox/core/vert_constants.py``) labels: 41 Arcus_Vertebrae (vertebral arch),
42 Spinosus_Process, 43/44 Costal_Process_Left/Right (the lumbar transverse processes),
45/46 Superior_Articular_Left/Right, 47/48 Inferior_Articular_Left/Right, 49 Vertebra_Corpus_border,
50 Vertebra_Corpus. "Left"/"Right" are patient sides (checked on a real file: 43 lies at lower
RAS x, the patient's left, than 44).

Direct mapping (:data:`TPTBOX_TO_PAPER`): 42 -> SP, 43 -> LTP, 44 -> RTP, 45 and 47 -> LAP, 46 and 48
-> RAP (the paper's articular process joins the superior and inferior facets of one side),
49 and 50 -> VB.

The arch, 41, covers BOTH pedicles and BOTH laminae, which the paper separates (RP, LP, RL, LL).
:func:`tptbox_to_paper` splits it per vertebra in a vertebra frame built from the labels:

* origin ``o`` = the body (49+50) centroid; posterior axis ``p`` = unit vector from ``o`` to the
  spinous process (42) centroid; lateral axis ``r`` = the right-minus-left centroid difference of
  the paired parts (44, 46, 48 minus 43, 45, 47), made orthogonal to ``p`` -- so the split follows
  the vertebra's own rotation. Without a pair on both sides ``r`` falls back to world +x (RAS
  right), and without a spinous process ``p`` falls back to world -y (posterior).
* side: an arch voxel ``v`` is RIGHT when ``(v - o) . r > 0`` (the mid-sagittal plane contains
  ``o`` and ``p``).
* pedicle vs lamina: ``v`` is PEDICLE when ``(v - o) . p`` is less than that of the articular
  processes' (45-48) centroid -- the pedicles join the body to the articular pillar, the laminae
  run from it to the spinous process -- otherwise LAMINA. Without articular labels the threshold
  is half the spinous process distance.

This is a geometric heuristic: the pedicle-lamina boundary (the pars region) is not annotated in
TPTBox, so RP/LP/RL/LL near the articular pillar are approximate. ``split_arch=False`` leaves the
arch unmapped (0) instead.
"""

from __future__ import annotations

import numpy as np

from data_modules.records import PAPER_SUBREGIONS
from gnnreg.mesh.frames import voxel_to_world

PAPER_IDS: dict[str, int] = {name: value for value, name in PAPER_SUBREGIONS.items()}

TPTBOX_SUBREGIONS: dict[int, str] = {
    41: "Arcus_Vertebrae", 42: "Spinosus_Process", 43: "Costal_Process_Left",
    44: "Costal_Process_Right", 45: "Superior_Articular_Left", 46: "Superior_Articular_Right",
    47: "Inferior_Articular_Left", 48: "Inferior_Articular_Right", 49: "Vertebra_Corpus_border",
    50: "Vertebra_Corpus",
}
TPTBOX_ARCH = 41
#: TPTBox labels with a direct paper counterpart (the arch, 41, is split by :func:`tptbox_to_paper`).
TPTBOX_TO_PAPER: dict[int, str] = {42: "SP", 43: "LTP", 44: "RTP", 45: "LAP", 46: "RAP",
                                   47: "LAP", 48: "RAP", 49: "VB", 50: "VB"}
_LEFT, _RIGHT, _BODY, _ARTICULAR = (43, 45, 47), (44, 46, 48), (49, 50), (45, 46, 47, 48)


def _centroid(points: np.ndarray, sub: np.ndarray, values) -> np.ndarray | None:
    sel = np.isin(sub, values)
    return points[sel].mean(axis=0) if sel.any() else None


def arch_frame(points: np.ndarray, sub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(o, p, r)`` of the module docstring from world ``points`` (N, 3) and their TPTBox
    labels ``sub`` (N,) of one vertebra."""
    body = _centroid(points, sub, _BODY)
    o = body if body is not None else points.mean(axis=0)
    spinous = _centroid(points, sub, (42,))
    p = spinous - o if spinous is not None else np.array([0.0, -1.0, 0.0])
    p = p / np.linalg.norm(p)
    left, right = _centroid(points, sub, _LEFT), _centroid(points, sub, _RIGHT)
    r = right - left if left is not None and right is not None else np.array([1.0, 0.0, 0.0])
    r = r - (r @ p) * p
    return o, p, r / np.linalg.norm(r)


def split_arch_points(points: np.ndarray, sub: np.ndarray) -> np.ndarray:
    """Paper ids (RP/LP/RL/LL) for the arch points (``sub == 41``) of one vertebra; other
    points get 0."""
    o, p, r = arch_frame(points, sub)
    depth = (points - o) @ p
    articular = np.isin(sub, _ARTICULAR)
    spinous = sub == 42
    if articular.any():
        threshold = depth[articular].mean()
    else:
        threshold = depth[spinous].mean() / 2 if spinous.any() else np.median(depth[sub == TPTBOX_ARCH])
    right = (points - o) @ r > 0
    pedicle = depth < threshold
    ids = np.where(pedicle, np.where(right, PAPER_IDS["RP"], PAPER_IDS["LP"]),
                   np.where(right, PAPER_IDS["RL"], PAPER_IDS["LL"]))
    return np.where(sub == TPTBOX_ARCH, ids, 0).astype(np.uint8)


def tptbox_to_paper(subregions: np.ndarray, affine: np.ndarray, vertebrae: np.ndarray | None = None,
                    *, split_arch: bool = True) -> np.ndarray:
    """Convert a TPTBox sub-region map (values 41..50) to the paper's ids 1..10
    (:data:`~data_modules.records.PAPER_SUBREGIONS`), 0 elsewhere and for unknown values.
    ``vertebrae`` (same grid, one label per vertebra) makes the arch split per vertebra;
    without it the whole map is treated as one vertebra."""
    subregions = np.asarray(subregions)
    out = np.zeros(subregions.shape, dtype=np.uint8)
    for value, name in TPTBOX_TO_PAPER.items():
        out[subregions == value] = PAPER_IDS[name]
    if not split_arch or not (subregions == TPTBOX_ARCH).any():
        return out
    groups = np.ones(subregions.shape, dtype=np.int64) if vertebrae is None else np.asarray(vertebrae)
    if groups.shape != subregions.shape:
        raise ValueError(f"vertebrae shape {groups.shape} differs from subregions {subregions.shape}")
    for vertebra in np.unique(groups[subregions == TPTBOX_ARCH]):
        idx = np.argwhere((groups == vertebra) & (subregions > 0))
        sub = subregions[tuple(idx.T)]
        ids = split_arch_points(voxel_to_world(affine, idx), sub)
        arch = sub == TPTBOX_ARCH
        out[tuple(idx[arch].T)] = ids[arch]
    return out
