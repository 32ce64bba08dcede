"""PLY files with per-vertex sub-region labels, colours and extra attributes.

Binary little-endian PLY written and read with numpy structured arrays. trimesh can *write*
custom vertex attributes (``mesh.vertex_attributes``) but stores positions as float32 and does
not load them back into ``vertex_attributes`` (they only reach a private ``metadata["_ply_raw"]``),
so we own both directions here. The files open in trimesh, MeshLab and 3D Slicer:

    element vertex V: double x, y, z [, int label] [, uchar red, green, blue] [, <extra> ...]
    element face F:   list uchar int vertex_indices   (triangles)

Writes are atomic: a temporary file in the destination folder, then ``os.replace``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gnnreg.atomic import atomic_write

#: One colour per sub-region id 1..10 (row ``id - 1``), in :data:`gnnreg.SUBREGIONS` order
#: (SP, RL, LL, RTP, LTP, RAP, LAP, RP, LP, VB): matplotlib's ``tab10`` palette.
SUBREGION_COLORS = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)
#: Colour of unlabelled vertices (label 0).
UNLABELLED_COLOR = np.array([220, 220, 220], dtype=np.uint8)

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
                 "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip
_RESERVED = {"x", "y", "z", "label", "red", "green", "blue", "verts", "faces", "labels", "colors"}


def labels_to_colors(labels: np.ndarray) -> np.ndarray:
    """RGB colours (V, 3) uint8 for sub-region ids 1..10 (0 = unlabelled, light grey)."""
    labels = np.asarray(labels)
    n = len(SUBREGION_COLORS)
    if labels.size and (labels.min() < 0 or labels.max() > n):
        raise ValueError(f"labels must lie in 0..{n}, got range {labels.min()}..{labels.max()}")
    palette = np.vstack([UNLABELLED_COLOR, SUBREGION_COLORS])
    return palette[labels.astype(np.int64)]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`gnnreg.atomic.atomic_write`): readers see the
    old file or the whole new one."""
    with atomic_write(Path(path)) as tmp:
        tmp.write_bytes(data)


def write_ply(
    path: str | os.PathLike,
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    labels: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a triangle mesh as binary little-endian PLY (see module docstring).

    Args:
        verts: (V, 3) vertex positions, stored as double.
        faces: (F, 3) vertex indices.
        labels: (V,) integer per-vertex labels (property ``int label``).
        colors: (V, 3) RGB in 0..255 (``uchar red, green, blue``).
        extra: further 1-D per-vertex properties, stored with their numpy dtype (bool as uchar).
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"{path}: verts must have shape (V, 3), got {verts.shape}")
    n = len(verts)
    if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and not np.issubdtype(faces.dtype, np.integer)):
        raise ValueError(f"{path}: faces must be integer (F, 3), got {faces.dtype} {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"{path}: face indices must lie in 0..{n - 1}")

    columns: list[tuple[str, np.ndarray]] = [(c, verts[:, i].astype("<f8")) for i, c in enumerate("xyz")]
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != (n,) or not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"{path}: labels must be integer of shape ({n},), got {labels.dtype} {labels.shape}")
        columns.append(("label", labels.astype("<i4")))
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3) or colors.min(initial=0) < 0 or colors.max(initial=0) > 255:
            raise ValueError(f"{path}: colors must be (V, 3) = ({n}, 3) in 0..255, got shape {colors.shape}")
        columns += [(c, colors[:, i].astype("u1")) for i, c in enumerate(("red", "green", "blue"))]
    for key, value in (extra or {}).items():
        value = np.asarray(value)
        if value.dtype == bool:
            value = value.astype("u1")
        if not key.isidentifier() or key in _RESERVED:
            raise ValueError(f"{path}: extra property name {key!r} is not allowed")
        if value.shape != (n,) or value.dtype.kind not in "iuf":
            raise ValueError(f"{path}: extra property {key!r} must be numeric of shape ({n},)")
        if value.dtype.str[1:] not in _NUMPY_TO_PLY:  # 64-bit integers, float16: PLY has no such type
            if value.dtype.kind in "iu" and value.size and (value.min() < -(2**31) or value.max() >= 2**31):
                raise ValueError(f"{path}: extra property {key!r} does not fit PLY's 32-bit int")
            value = value.astype("f8" if value.dtype.kind == "f" else "i4")
        columns.append((key, value.astype(value.dtype.newbyteorder("<"))))

    vertex = np.empty(n, dtype=[(k, v.dtype) for k, v in columns])
    for key, value in columns:
        vertex[key] = value
    face = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = faces

    header = ["ply", "format binary_little_endian 1.0", "comment gnnreg", f"element vertex {n}"]
    header += [f"property {_NUMPY_TO_PLY[vertex.dtype[k].str[1:]]} {k}" for k, _ in columns]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header", ""]
    atomic_write_bytes(path, "\n".join(header).encode("ascii") + vertex.tobytes() + face.tobytes())


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a binary little-endian triangle PLY.

    Returns ``verts`` (V, 3) float64 and ``faces`` (F, 3) int64, ``labels`` (V,) int64 when the
    file has a ``label`` property, ``colors`` (V, 3) uint8 when it has red/green/blue, and every
    other vertex property under its own name.
    """
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    elements: list[tuple[str, int, list[list[str]]]] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if words[1:2] != ["binary_little_endian"]:
                raise ValueError(f"{path}: only binary_little_endian PLY is supported, got {line!r}")
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
        else:
            raise ValueError(f"{path}: malformed PLY header line {line!r}")
    names = [e[0] for e in elements]
    if names != ["vertex", "face"]:
        raise ValueError(f"{path}: expected elements ['vertex', 'face'], found {names}")

    (_, n_verts, vprops), (_, n_faces, fprops) = elements
    try:
        vdtype = np.dtype([(p[1], "<" + _PLY_TYPES[p[0]]) for p in vprops])
        if len(fprops) != 1 or fprops[0][0] != "list":
            raise KeyError("face element must hold exactly one list property")
        count_t, index_t = (_PLY_TYPES[t] for t in fprops[0][1:3])
    except (KeyError, IndexError) as err:
        raise ValueError(f"{path}: unsupported PLY property in header ({err})") from None
    fdtype = np.dtype([("n", "<" + count_t), ("idx", "<" + index_t, (3,))])
    need = body_start + n_verts * vdtype.itemsize + n_faces * fdtype.itemsize
    if len(raw) < need:
        raise ValueError(f"{path}: truncated PLY ({len(raw)} bytes, header promises {need})")
    vertex = np.frombuffer(raw, dtype=vdtype, count=n_verts, offset=body_start)
    face = np.frombuffer(raw, dtype=fdtype, count=n_faces, offset=body_start + n_verts * vdtype.itemsize)
    if n_faces and not np.all(face["n"] == 3):
        raise ValueError(f"{path}: only triangle faces are supported")

    fields = list(vdtype.names)
    if fields[:3] != ["x", "y", "z"]:
        raise ValueError(f"{path}: the first vertex properties must be x, y, z, got {fields[:3]}")
    out = {
        "verts": np.column_stack([vertex[c].astype(np.float64) for c in "xyz"]),
        "faces": face["idx"].astype(np.int64),
    }
    if "label" in fields:
        out["labels"] = vertex["label"].astype(np.int64)
    if all(c in fields for c in ("red", "green", "blue")):
        out["colors"] = np.column_stack([vertex[c] for c in ("red", "green", "blue")]).astype(np.uint8)
    for key in fields:
        if key not in _RESERVED:
            out[key] = vertex[key].copy()
    return out
