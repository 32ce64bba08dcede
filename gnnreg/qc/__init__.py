"""Pictures to check every transfer: per point, three orthogonal slices of the source and of the
target through it, with the point, the deformed mesh's contour and the vertebra's name (PNG), and
one self-contained HTML page with them all, the points' table and their flags.

Slices are resampled in world RAS, centred on the point (:func:`slice_through`): axial (x right,
y up the panel), coronal (x right, z up), sagittal (y right, z up), each ``field_mm`` wide at
``pixels`` pixels, linear interpolation, whatever the image's orientation and spacing. So the point
is at the centre of each panel (:func:`panel_centre` gives its pixel), where a filled marker of
:data:`MARKER_RGB` is drawn. A panel shows the mesh's intersection with the slice plane as its
contour. The page embeds its images as ``data:`` URIs: it needs no network and no other file.

Flags shown beside the transfer's own (``outside_hull``, ``outside_image``): ``far_from_surface``,
a point whose distance to the target's deformed mesh (nearest vertex) exceeds its distance to the
source's mesh by more than :data:`FAR_MM` (a point on the bone left it).
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np

from gnnreg.atomic import atomic_write

__all__ = ["FAR_MM", "MARKER_RGB", "PANEL_PIXELS", "panel_centre", "render_point", "slice_through", "write_qc"]

#: a transferred point farther than this (mm) from the target surface than from the source's is flagged
FAR_MM = 5.0
#: the point's marker colour (pure red: a pixel test finds it)
MARKER_RGB = (255, 0, 0)
#: the grey window of the slices (HU): soft tissue dark, bone bright
HU_WINDOW = (-250.0, 1250.0)
#: pixels per panel side
PANEL_PIXELS = 192
#: (name, the two world axes of the panel: horizontal, vertical; the plane's normal axis)
PLANES = (("axial", (0, 1), 2), ("coronal", (0, 2), 1), ("sagittal", (1, 2), 0))
_AXES = "xyz"


def slice_through(volume, point: np.ndarray, plane: int, field_mm: float = 96.0,
                  pixels: int = PANEL_PIXELS) -> np.ndarray:
    """The image on the plane ``PLANES[plane]`` through ``point`` (world mm RAS): a (pixels, pixels)
    array indexed [horizontal, vertical], pixel centres from -field/2 to +field/2 around the point."""
    from scipy.ndimage import map_coordinates

    from gnnreg.mesh import frames

    _, (a, b), _ = PLANES[plane]
    step = field_mm / pixels
    u = (np.arange(pixels) + 0.5) * step - field_mm / 2
    uu, vv = np.meshgrid(u, u, indexing="ij")
    world = np.repeat(np.asarray(point, np.float64)[None], uu.size, axis=0)
    world[:, a] += uu.ravel()
    world[:, b] += vv.ravel()
    vox = frames.world_to_voxel(volume.affine, world)
    arr = np.asarray(volume.array, np.float32)
    values = map_coordinates(arr, vox.T, order=1, mode="constant", cval=float(arr.min()))
    return values.reshape(pixels, pixels)


def _contour(verts: np.ndarray, faces: np.ndarray, point: np.ndarray, plane: int) -> np.ndarray:
    """(K, 2, 2) segments of the mesh cut by the plane, in the panel's mm around ``point``."""
    import trimesh

    _, (a, b), n = PLANES[plane]
    normal = np.zeros(3)
    normal[n] = 1.0
    mesh = trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces), process=False)
    try:
        segments = trimesh.intersections.mesh_plane(mesh, normal, np.asarray(point, np.float64))
    except (ValueError, IndexError):
        return np.zeros((0, 2, 2))
    if len(segments) == 0:
        return np.zeros((0, 2, 2))
    return segments[:, :, [a, b]] - np.asarray(point, np.float64)[[a, b]]


def panel_centre(row: int, column: int, pixels: int = PANEL_PIXELS) -> tuple[int, int]:
    """(image row, image column) of the point in panel (``row``: 0 source, 1 target; ``column``:
    axial, coronal, sagittal) of a PNG of :func:`render_point`."""
    return row * pixels + pixels // 2, column * pixels + pixels // 2


def render_point(path: str | Path, rows: list[dict], name: str, field_mm: float = 96.0,
                 pixels: int = PANEL_PIXELS) -> None:
    """One PNG: a row of three panels per entry of ``rows`` (dicts with ``label``, ``volume``,
    ``point``, ``verts``, ``faces``, ``vertebra``); written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dpi = 100
    fig = plt.figure(figsize=(3 * pixels / dpi, len(rows) * pixels / dpi), dpi=dpi, facecolor="black")
    half = field_mm / 2
    for r, entry in enumerate(rows):
        point = np.asarray(entry["point"], np.float64)
        for c, (plane_name, _, n) in enumerate(PLANES):
            ax = fig.add_axes((c / 3, 1 - (r + 1) / len(rows), 1 / 3, 1 / len(rows)))
            ax.set_axis_off()
            img = slice_through(entry["volume"], point, c, field_mm, pixels) if entry["volume"] is not None \
                else np.zeros((pixels, pixels))
            ax.imshow(img.T, origin="lower", extent=(-half, half, -half, half), cmap="gray", vmin=HU_WINDOW[0],
                      vmax=HU_WINDOW[1], interpolation="bilinear")
            if entry.get("verts") is not None:
                for seg in _contour(entry["verts"], entry["faces"], point, c):
                    ax.plot(seg[:, 0], seg[:, 1], color="#ffd400", linewidth=1.0)
            ax.plot([0], [0], marker="o", markersize=7, color=np.asarray(MARKER_RGB) / 255, markeredgewidth=0,
                    linestyle="none")
            ax.set_xlim(-half, half)
            ax.set_ylim(-half, half)
            ax.text(0.02, 0.98, f"{entry['label']} {plane_name} {_AXES[n]}={point[n]:.1f}",
                    transform=ax.transAxes, color="white", fontsize=7, va="top")
            ax.text(0.02, 0.02, f"{name} · {entry.get('vertebra') or 'vertebra'}", transform=ax.transAxes,
                    color="#7fdbff", fontsize=7, va="bottom")
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, facecolor="black")
    plt.close(fig)


def _distance(points: np.ndarray, verts: np.ndarray | None) -> np.ndarray:
    from scipy.spatial import cKDTree

    if verts is None:
        return np.full(len(points), np.nan)
    return cKDTree(np.asarray(verts, np.float64)).query(np.asarray(points, np.float64))[0]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "point"


def write_qc(folder: str | Path, points, moved: np.ndarray, flags: dict[str, np.ndarray], target_volume, target_seg,
             source_volume=None, source_seg=None, *, vertebra: str = "", source_frame: np.ndarray | None = None,
             title: str = "transfer") -> Path:
    """The QC folder of one transfer: ``<k>_<name>.png`` per point and ``index.html``; returns the
    page. ``points``: the source :class:`~gnnreg.registration.points_io.PointSet`; ``moved``: their
    carried positions; a transfer from the reference frame has no source image (``source_frame``:
    the reference vertices, for the surface distance)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    moved = np.asarray(moved, np.float64)
    src_verts = source_seg.verts_world if source_seg is not None else source_frame
    d_src, d_tgt = _distance(points.points, src_verts), _distance(moved, target_seg.verts_world)
    far = np.nan_to_num(d_tgt - d_src, nan=0.0) > FAR_MM
    all_flags = {**{k: np.asarray(v, bool) for k, v in flags.items()}, "far_from_surface": far}
    rows, images = [], []
    for k, name in enumerate(points.names):
        panels = []
        if source_volume is not None:
            panels.append({"label": "source", "volume": source_volume, "point": points.points[k],
                           "verts": source_seg.verts_world, "faces": source_seg.faces, "vertebra": vertebra})
        panels.append({"label": "target", "volume": target_volume, "point": moved[k],
                       "verts": target_seg.verts_world, "faces": target_seg.faces, "vertebra": vertebra})
        png = folder / f"{k:03d}_{_safe(name)}.png"
        render_point(png, panels, name)
        images.append((name, png))
        marks = [f for f, v in all_flags.items() if v[k]]
        rows.append((k, name, points.points[k], moved[k], float(np.linalg.norm(moved[k] - points.points[k])),
                     d_tgt[k], marks))
    page = folder / "index.html"
    with atomic_write(page) as tmp:
        tmp.write_text(_page(title, rows, images, source_volume is not None))
    return page


def _xyz(p) -> str:
    return ", ".join(f"{v:.1f}" for v in p)


def _page(title: str, rows, images, has_source: bool) -> str:
    esc = html.escape
    table = "\n".join(
        f"<tr class=\"{'flagged' if marks else 'ok'}\"><td>{k}</td><td><a href=\"#p{k}\">{esc(name)}</a></td>"
        f"<td>{_xyz(src)}</td><td>{_xyz(dst)}</td><td>{shift:.1f}</td><td>{dist:.1f}</td>"
        f"<td>{esc(', '.join(marks)) or '-'}</td></tr>"
        for k, name, src, dst, shift, dist, marks in rows)
    sections = "\n".join(
        f"<section id=\"p{k}\"><h2>{k}: {esc(name)}</h2>"
        f"<img alt=\"{esc(name)}\" src=\"data:image/png;base64,{base64.b64encode(png.read_bytes()).decode()}\">"
        f"</section>" for k, (name, png) in enumerate(images))
    rows_note = "top row: source, bottom row: target" if has_source else "target (points from the reference frame)"
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>gnnreg QC: {esc(title)}</title>
<style>
body {{ font-family: sans-serif; background: #111; color: #eee; margin: 1.5em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #555; padding: 2px 8px; text-align: right; }}
tr.flagged td {{ background: #5a1e1e; }} a {{ color: #7fdbff; }} img {{ display: block; }}
</style></head>
<body>
<h1>gnnreg QC: {esc(title)}</h1>
<p>World mm RAS. Each picture: axial, coronal and sagittal slices through the point (red), the deformed
mesh's contour (yellow); {rows_note}. Flags: outside_hull (extrapolated), outside_image (outside the target
scan), far_from_surface (more than {FAR_MM:g} mm farther from the target surface than from the source's).</p>
<table id="points"><tr><th>#</th><th>name</th><th>source x, y, z</th><th>target x, y, z</th><th>shift mm</th>
<th>to target surface mm</th><th>flags</th></tr>
{table}
</table>
{sections}
<pre id="qc-check"></pre>
<script>
window.addEventListener("load", function () {{
  var widths = [];
  for (var i = 0; i < document.images.length; i++) {{
    var img = document.images[i];
    widths.push(img.complete ? img.naturalWidth : 0);
  }}
  document.getElementById("qc-check").textContent = "loaded:" + JSON.stringify(widths);
}});
</script>
</body></html>
"""
