"""Anatomical landmarks of a phantom's central vertebra, exact by construction: points that no
method is fitted to, for measuring a correspondence away from the sub-region centroids.

The paper's TRE is measured at the ten sub-region centroids, which are centroids of surface
vertices; a method can estimate those well (a part's mesh covers the part's surface) while carrying
other points badly. A phantom is built from part primitives (:mod:`data_modules.phantoms`), so
points fixed on them are known in every case:

* for each of the eleven segment parts (pedicles ``RP``/``LP``, laminae ``RL``/``LL``, transverse
  processes ``RTP``/``LTP``, superior and inferior articular processes ``RSAP``/``LSAP``/``RIAP``/``LIAP``,
  spinous process ``SP``) three points of its axis: ``base`` (the end it grows from: the pedicle's
  in the body, the lamina's at the pedicle, a process's at its root), ``mid`` and ``tip`` (the free
  end: a process tip, the pedicle's posterior end, the lamina's at the midline);
* four of the vertebral body: ``VB centre``, ``VB anterior`` (the middle of its anterior surface),
  ``VB superior`` and ``VB inferior`` (the endplate centres).

A part's primitive is evaluated at the warped local point ``w(q) = q + sum_m a_m sin(k_m . q + phi_m)``
(:func:`data_modules.phantom_warp.warp`, the generator's own), so a point ``x`` of the primitive lies at
the local ``q`` with ``w(q) = x`` (:func:`data_modules.phantom_warp.unwarp`), then carried to world by
the case's pose. The points are written with the
dataset (``landmarks/<case>.mrk.json``, a 3D Slicer markups file whose control points are labelled
``<vertebra>/<landmark>``; :mod:`data_modules.datasets.folder`), and evaluation reports the TRE at
them beside the paper's (:mod:`gnnreg.evaluation.protocol`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_modules.phantom_warp import unwarp

#: the phantom's segment parts with landmarks on their axes, and the points on each axis
SEGMENT_PARTS = ("SP", "RL", "LL", "RTP", "LTP", "RSAP", "LSAP", "RIAP", "LIAP", "RP", "LP")
AXIS_POINTS = {"base": 0.0, "mid": 0.5, "tip": 1.0}
BODY_POINTS = ("VB centre", "VB anterior", "VB superior", "VB inferior")
#: every landmark's name, in order
LANDMARKS = tuple(f"{part} {point}" for part in SEGMENT_PARTS for point in AXIS_POINTS) + BODY_POINTS


def landmark_part(name: str) -> str:
    """The part a landmark name belongs to (``"RTP tip"`` -> ``"RTP"``)."""
    return name.split(" ")[0]


def _shape_points(shape: dict) -> np.ndarray:
    """The landmarks (in :data:`LANDMARKS` order) in the primitives' (warped local) frame."""
    points = []
    for part in SEGMENT_PARTS:
        a, b = np.asarray(shape[part]["a"], np.float64), np.asarray(shape[part]["b"], np.float64)
        points += [a + t * (b - a) for t in AXIS_POINTS.values()]
    body = shape["body"]
    y, half_h = float(body["y"]), float(body["height"]) / 2.0
    points += [np.array([0.0, y, 0.0]), np.array([0.0, y + float(body["depth"]) / 2.0, 0.0]),
               np.array([0.0, y, half_h]), np.array([0.0, y, -half_h])]
    return np.stack(points)


def central_landmarks(params: dict) -> dict[str, np.ndarray]:
    """Name -> world point (mm, RAS) of each of :data:`LANDMARKS` of a phantom case's central
    vertebra, from the case's generator parameters (``PhantomCase.params``, or its entry in a
    dataset's ``params.json``)."""
    central, pose = params["central"], params["pose"]
    local = unwarp(_shape_points(central["shape"]), central["warp"])
    rotation = np.asarray(pose["central_rotation"], np.float64)
    origin = np.asarray(pose["central_origin"], np.float64)
    world = local @ rotation.T + origin  # the inverse of the frame's q = (p - c) R
    return dict(zip(LANDMARKS, world, strict=True))


def write_landmarks(path: str | Path, vertebra: str, landmarks: dict[str, np.ndarray]) -> Path:
    """Write one vertebra's landmarks as a markups file (labels ``<vertebra>/<landmark>``), atomically."""
    from gnnreg.registration.points_io import PointSet, write_points

    names = [f"{vertebra}/{name}" for name in landmarks]
    return write_points(path, PointSet(names, np.stack(list(landmarks.values()))))
