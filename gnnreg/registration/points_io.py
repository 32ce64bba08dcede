"""Point files of the user-facing tools: CSV and 3D Slicer markups JSON, in and out.

Inside the project every point is in world millimetres, RAS (the NIfTI convention); the files'
own coordinate systems are converted here, at the file boundary (:func:`gnnreg.mesh.frames.ras_to_lps`).

**CSV**: a header with (at least) ``name,x,y,z`` in world mm RAS; further columns are kept and
written back. Output columns: ``name,x,y,z``, the kept columns, then one ``0``/``1`` column per flag
(``outside_hull``, ``outside_image``; flag columns of an earlier gnnreg output are replaced).

**Markups** (``.mrk.json``, schema ``markups-schema-v1.0.3.json``): every markup must be a
point-based type (:data:`POINT_TYPES`: Fiducial, Line, Angle, Curve, ClosedCurve; ROI and Plane are
refused, their control points do not define the object alone). Positions are read in the
markup's ``coordinateSystem`` (``LPS`` when absent, as Slicer reads it) and units must be mm.
Control points whose ``positionStatus`` is ``undefined`` (or that have no position) are not points
to carry: they are written back unchanged. Output follows Slicer's writer: ``coordinateSystem``
``LPS``, ``coordinateUnits`` ``mm``, the orientation matrix converted as Slicer converts it (first
two rows negated; it is not deformed by the transfer), ``associatedNodeID`` cleared (it names a
node of the source scene), and the ``measurements`` dropped (their values described the source
positions; Slicer recomputes lengths/angles from the control points on load). Everything else
(names, labels, ids, display, lock/selection/visibility) is copied. The flags go into each
carried control point's ``description`` (``gnnreg: outside_hull=0 outside_image=1``, after the
user's own text) and into a top-level ``"gnnreg"`` object (the schema allows extra properties;
Slicer reads only ``markups``) holding the counts and the flagged labels.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gnnreg.atomic import atomic_write
from gnnreg.mesh.frames import lps_to_ras, ras_to_lps

__all__ = ["MARKUPS_SCHEMA", "POINT_TYPES", "PointSet", "PointsFileError", "points_format", "read_points",
           "write_points"]

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/main/Modules/Loadable/Markups/"
                  "Resources/Schema/markups-schema-v1.0.3.json#")
#: markups whose control points are plain points that a point transfer carries
POINT_TYPES = ("Fiducial", "Line", "Angle", "Curve", "ClosedCurve")
_SCHEMA_RE = re.compile(r"markups-schema-v1\.[0-9]+\.[0-9]+\.json#*$", re.IGNORECASE)
_TAG_RE = re.compile(r"\s*(;\s*)?gnnreg:[^;]*$")
CSV_COLUMNS = ("name", "x", "y", "z")
#: per-point flag columns gnnreg writes (replaced, not kept, when such a file is read again)
FLAG_COLUMNS = ("outside_hull", "outside_image")


class PointsFileError(ValueError):
    """A points file that cannot be used; ``str(err)`` is ``<file>: <problem>``."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")


@dataclass
class PointSet:
    """Named points (N, 3) in world mm RAS, and what is needed to write them back in kind.

    ``document`` is the markups JSON they came from (``None`` for CSV), ``locations`` the
    (markup index, control point index) of each point in it; ``columns`` the CSV's extra columns
    (name -> N strings)."""

    names: list[str]
    points: np.ndarray
    path: Path | None = None
    document: dict | None = None
    locations: list[tuple[int, int]] = field(default_factory=list)
    columns: dict[str, list[str]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    def moved(self, points: np.ndarray) -> PointSet:
        """The same named points at new positions (N, 3)."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape != self.points.shape:
            raise ValueError(f"moved: expected points of shape {self.points.shape}, got {points.shape}")
        return replace(self, points=points)


def points_format(path: str | Path) -> str:
    """``"csv"`` or ``"markups"`` from a file name (``.csv``; ``.mrk.json``/``.json``)."""
    name = Path(path).name.lower()
    if name.endswith(".csv"):
        return "csv"
    if name.endswith(".json"):
        return "markups"
    raise PointsFileError(path, "unknown points file type (expected .csv or a Slicer markups .mrk.json)")


# ------------------------------------------------------------------------------------------ read
def read_points(path: str | Path) -> PointSet:
    """Read a CSV or markups file (see the module docstring); raises :class:`PointsFileError`
    for a missing, malformed or empty file and :class:`FileNotFoundError` when it is absent."""
    path = Path(path)
    fmt = points_format(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: points file not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise PointsFileError(path, f"cannot read ({type(exc).__name__}: {exc})") from None
    points = _read_csv(path, text) if fmt == "csv" else _read_markups(path, text)
    if len(points) == 0:
        raise PointsFileError(path, "no points in the file (nothing to transfer)")
    return points


def _read_csv(path: Path, text: str) -> PointSet:
    rows = [r for r in csv.reader(io.StringIO(text)) if any(c.strip() for c in r)]
    if not rows:
        raise PointsFileError(path, "empty file (expected a header 'name,x,y,z')")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise PointsFileError(path, f"header {header} lacks column(s) {missing} (expected 'name,x,y,z', world mm RAS)")
    index = {c: header.index(c) for c in CSV_COLUMNS}
    extra = [c for c in header if c not in CSV_COLUMNS and c not in FLAG_COLUMNS]
    names, xyz, columns = [], [], {c: [] for c in extra}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise PointsFileError(path, f"line {line}: {len(row)} fields, the header has {len(header)}")
        try:
            p = [float(row[index[c]]) for c in "xyz"]
        except ValueError:
            raise PointsFileError(path, f"line {line}: x, y, z must be numbers, got "
                                        f"{[row[index[c]] for c in 'xyz']}") from None
        if not np.all(np.isfinite(p)):
            raise PointsFileError(path, f"line {line}: non-finite coordinate {p}")
        names.append(row[index["name"]].strip())
        xyz.append(p)
        for c in extra:
            columns[c].append(row[header.index(c)])
    return PointSet(names, np.asarray(xyz, dtype=np.float64).reshape(-1, 3), path, columns=columns)


def _read_markups(path: Path, text: str) -> PointSet:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PointsFileError(path, f"not a Slicer markups file (invalid JSON: {exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list):
        raise PointsFileError(path, "not a Slicer markups file (no 'markups' list)")
    schema = doc.get("@schema")
    if schema is not None and not (isinstance(schema, str) and _SCHEMA_RE.search(schema)):
        raise PointsFileError(path, f"not a Slicer markups file (@schema {schema!r})")
    names, xyz, locations = [], [], []
    for m, markup in enumerate(doc["markups"]):
        if not isinstance(markup, dict):
            raise PointsFileError(path, f"markups[{m}] is not an object")
        kind = markup.get("type")
        if kind not in POINT_TYPES:
            raise PointsFileError(path, f"markups[{m}] has type {kind!r}; only point markups "
                                        f"{list(POINT_TYPES)} can be transferred")
        system = markup.get("coordinateSystem", "LPS")
        if system not in ("LPS", "RAS"):
            raise PointsFileError(path, f"markups[{m}]: coordinateSystem {system!r} (expected 'LPS' or 'RAS')")
        units = markup.get("coordinateUnits", "mm")
        if (units[0] if isinstance(units, list) and units else units) != "mm":
            raise PointsFileError(path, f"markups[{m}]: coordinateUnits {units!r} (only mm is supported)")
        cps = markup.get("controlPoints", [])
        if not isinstance(cps, list):
            raise PointsFileError(path, f"markups[{m}]: 'controlPoints' is not a list")
        for c, cp in enumerate(cps):
            if not isinstance(cp, dict):
                raise PointsFileError(path, f"markups[{m}].controlPoints[{c}] is not an object")
            position = cp.get("position")
            if cp.get("positionStatus", "defined") == "undefined" or position in (None, ""):
                continue
            try:
                p = np.asarray(position, dtype=np.float64)
            except (TypeError, ValueError):
                p = np.empty(0)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise PointsFileError(path, f"markups[{m}].controlPoints[{c}]: position must be 3 finite "
                                            f"numbers, got {position!r}")
            names.append(str(cp.get("label") or cp.get("id") or f"{markup.get('name', 'F')}-{c + 1}"))
            xyz.append(lps_to_ras(p) if system == "LPS" else p)
            locations.append((m, c))
    return PointSet(names, np.asarray(xyz, dtype=np.float64).reshape(-1, 3), path, document=doc,
                    locations=locations)


# ----------------------------------------------------------------------------------------- write

def write_points(path: str | Path, points: PointSet, flags: dict[str, np.ndarray] | None = None,
                 summary: dict | None = None) -> Path:
    """Write ``points`` atomically as CSV or markups, chosen by ``path``'s suffix (see the module
    docstring). ``flags``: name -> (N,) bool per point; ``summary``: extra JSON-able facts for
    the markups' top-level ``"gnnreg"`` object (CSV ignores it)."""
    path = Path(path)
    fmt = points_format(path)
    flags = {k: np.asarray(v, dtype=bool) for k, v in (flags or {}).items()}
    for key, value in flags.items():
        if value.shape != (len(points),):
            raise ValueError(f"flag {key!r}: expected {len(points)} values, got shape {value.shape}")
    if fmt == "csv":
        data = _csv_text(points, flags)
    else:
        data = json.dumps(_markups_document(points, flags, summary or {}), indent=2) + "\n"
    with atomic_write(path) as tmp:
        tmp.write_text(data, encoding="utf-8")
    return path


def _csv_text(points: PointSet, flags: dict[str, np.ndarray]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([*CSV_COLUMNS, *points.columns, *flags])
    for i, name in enumerate(points.names):
        xyz = [repr(float(v)) for v in points.points[i]]
        writer.writerow([name, *xyz, *(points.columns[c][i] for c in points.columns),
                         *(int(flags[k][i]) for k in flags)])
    return buf.getvalue()


def _flag_text(flags: dict[str, np.ndarray], i: int) -> str:
    return "gnnreg: " + " ".join(f"{k}={int(v[i])}" for k, v in flags.items())


def _markups_document(points: PointSet, flags: dict[str, np.ndarray], summary: dict) -> dict:
    if points.document is None:  # from CSV: one new point list
        doc = {"@schema": MARKUPS_SCHEMA, "markups": [{
            "type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
            "controlPoints": [{"id": str(i + 1), "label": name, "description": ""}
                              for i, name in enumerate(points.names)]}]}
        locations = [(0, i) for i in range(len(points))]
    else:
        doc, locations = copy.deepcopy(points.document), points.locations
        doc.setdefault("@schema", MARKUPS_SCHEMA)
    for markup in doc["markups"]:
        source_system = markup.get("coordinateSystem", "LPS")
        markup["coordinateSystem"], markup["coordinateUnits"] = "LPS", "mm"
        markup.pop("measurements", None)
        for cp in markup.get("controlPoints", []):
            orientation = cp.get("orientation")
            if source_system == "RAS" and isinstance(orientation, list) and len(orientation) == 9:
                cp["orientation"] = [-v for v in orientation[:6]] + list(orientation[6:])
            position = cp.get("position")
            if source_system == "RAS" and isinstance(position, list) and len(position) == 3:
                cp["position"] = [float(v) for v in ras_to_lps(position)]  # points not carried, too
            if "associatedNodeID" in cp:
                cp["associatedNodeID"] = ""
    for i, (m, c) in enumerate(locations):
        cp = doc["markups"][m]["controlPoints"][c]
        cp["position"] = [float(v) for v in ras_to_lps(points.points[i])]
        cp["positionStatus"] = "defined"
        if flags:
            own = _TAG_RE.sub("", str(cp.get("description", "")))
            cp["description"] = f"{own}; {_flag_text(flags, i)}" if own else _flag_text(flags, i)
    doc["gnnreg"] = {"n_points": len(points), **summary,
                     **{k: {"count": int(v.sum()), "labels": [points.names[i] for i in np.flatnonzero(v)]}
                        for k, v in flags.items()}}
    return doc
