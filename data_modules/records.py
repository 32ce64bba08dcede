"""The dataset-independent description of one case: what every reader produces and what the
preprocessing consumes. Readers of the public datasets (xVertSeg, SpiSeg, LumSeg, VerSe,
TotalSegmentator) and the folder format all reduce to a list of :class:`CaseRecord`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gnnreg import SUBREGIONS

#: VerSe / TPTBox vertebra numbering, the project's default (20..24 = L1..L5).
VERSE_LABELS: dict[int, str] = {
    **{i: f"C{i}" for i in range(1, 8)},
    **{i + 7: f"T{i}" for i in range(1, 13)},
    **{i + 19: f"L{i}" for i in range(1, 7)},
    28: "T13",
}
#: The paper's sub-region ids 1..10 (SP, RL, LL, RTP, LTP, RAP, LAP, RP, LP, VB).
PAPER_SUBREGIONS: dict[int, str] = {i + 1: name for i, name in enumerate(SUBREGIONS)}


@dataclass
class CaseRecord:
    """One image with its vertebra label map (and optional sub-region information)."""

    case: str
    subject: str
    image: Path
    labels: Path
    label_names: dict[int, str] = field(default_factory=lambda: dict(VERSE_LABELS))
    subregions: Path | None = None
    subregion_names: dict[int, str] = field(default_factory=lambda: dict(PAPER_SUBREGIONS))
    planes: Path | None = None
    #: named anatomical points, labelled ``<vertebra>/<landmark>`` (:func:`read_landmarks`)
    landmarks: Path | None = None
    #: added to stored intensities to obtain HU; ``None`` = detect from the image
    hu_offset: float | None = 0.0
    dataset: str = "folder"

    def label_of(self, vertebra: str) -> int:
        for value, name in self.label_names.items():
            if name == vertebra:
                return value
        raise KeyError(vertebra)

    def read_landmarks(self) -> dict[str, dict[str, np.ndarray]]:
        """Vertebra -> landmark name -> world point (mm, RAS) of :attr:`landmarks` (empty without a
        file); :class:`~gnnreg.registration.points_io.PointsFileError` naming the file for a point
        not labelled ``<vertebra>/<landmark>`` or a landmark given twice."""
        from gnnreg.registration.points_io import PointsFileError, read_points

        if self.landmarks is None:
            return {}
        points = read_points(self.landmarks)
        out: dict[str, dict[str, np.ndarray]] = {}
        for name, point in zip(points.names, points.points, strict=True):
            vertebra, sep, landmark = name.partition("/")
            if not sep or not vertebra or not landmark:
                raise PointsFileError(self.landmarks, f"point {name!r} is not labelled <vertebra>/<landmark>")
            if landmark in out.setdefault(vertebra, {}):
                raise PointsFileError(self.landmarks, f"landmark {name!r} is given twice")
            out[vertebra][landmark] = np.asarray(point, np.float64)
        return out
