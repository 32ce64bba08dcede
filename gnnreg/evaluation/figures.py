"""The paper's figures: TRE box plots per sub-region and method (Fig. 3), a deformed mesh coloured
by sub-region (Fig. 2a) and one coloured by surface error (Fig. 2b / appendix). PNG, written
atomically; matplotlib with the non-interactive Agg backend."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from gnnreg import SUBREGIONS  # noqa: E402
from gnnreg.atomic import atomic_write  # noqa: E402
from gnnreg.mesh.io import SUBREGION_COLORS  # noqa: E402


def _save(fig, path: Path) -> Path:
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    return path


def tre_boxplot(tre: pd.DataFrame, path: str | Path, title: str) -> Path:
    """Box plots of TRE (mm) per sub-region, one box per method side by side (Fig. 3)."""
    methods = list(pd.unique(tre["method"]))
    regions = [r for r in SUBREGIONS if r in set(tre["metric"])]
    fig, ax = plt.subplots(figsize=(max(8, 1.1 * len(regions) * max(1, len(methods)) / 2), 4))
    width = 0.8 / max(1, len(methods))
    cmap = plt.get_cmap("tab10")
    for m, method in enumerate(methods):
        data = [tre[(tre["method"] == method) & (tre["metric"] == r)]["value"].to_numpy() for r in regions]
        pos = np.arange(len(regions)) + (m - (len(methods) - 1) / 2) * width
        bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, showfliers=False)
        for box in bp["boxes"]:
            box.set_facecolor(cmap(m % 10))
        ax.plot([], [], color=cmap(m % 10), lw=6, label=method)
    ax.set_xticks(np.arange(len(regions)), regions)
    ax.set_ylabel("TRE (mm)")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=min(4, len(methods)))
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, Path(path))


def render_mesh(verts: np.ndarray, faces: np.ndarray, face_colors: np.ndarray, path: str | Path, title: str,
                colorbar: tuple | None = None) -> Path:
    """Two views (posterior-superior and lateral) of a mesh with per-face RGB(A) colours."""
    fig = plt.figure(figsize=(10, 5))
    c = verts.mean(axis=0)
    r = np.abs(verts - c).max()
    for k, (elev, azim) in enumerate(((35, -90), (10, 0))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(verts[faces], facecolors=face_colors, edgecolor="none", shade=True))
        for set_lim, i in ((ax.set_xlim, 0), (ax.set_ylim, 1), (ax.set_zlim, 2)):
            set_lim(c[i] - r, c[i] + r)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_axis_off()
    fig.suptitle(title)
    if colorbar is not None:
        mappable, label = colorbar
        fig.colorbar(mappable, ax=fig.axes, shrink=0.6, label=label)
    return _save(fig, Path(path))


def mesh_subregions(verts, faces, labels, path, title="Deformed reference mesh, sub-regions") -> Path:
    face_labels = np.asarray(labels)[np.asarray(faces)[:, 0]]
    colors = np.asarray(SUBREGION_COLORS, dtype=float)[np.clip(face_labels - 1, 0, 9)] / 255.0
    return render_mesh(np.asarray(verts), np.asarray(faces), colors, path, title)


def mesh_error(verts, faces, errors, path, title="Surface distance error (mm)", vmax: float | None = None) -> Path:
    face_err = np.asarray(errors)[np.asarray(faces)].mean(axis=1)
    vmax = float(vmax or max(np.percentile(face_err, 99), 1e-6))
    norm = matplotlib.colors.Normalize(0.0, vmax)
    cmap = plt.get_cmap("Reds")
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    return render_mesh(np.asarray(verts), np.asarray(faces), cmap(norm(face_err)), path, title,
                       colorbar=(mappable, "mm"))


def convergence(curves: pd.DataFrame, path: str | Path, title: str,
                reference: dict[str, float] | None = None) -> Path:
    """Validation Dice (%) and TRE-reference (mm) against the training step, one line per ``seed``
    (``curves``: columns ``seed``, ``step``, ``dice`` (a fraction), ``tre_reference``);
    ``reference`` = ``{label: (dice, tre)}`` draws a dashed horizontal line in each panel (e.g. centre
    alignment on the same validation crops)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for seed, df in curves.groupby("seed"):
        df = df.sort_values("step")
        for ax, key, scale in ((axes[0], "dice", 100.0), (axes[1], "tre_reference", 1.0)):
            if key in df and df[key].notna().any():
                ok = df[key].notna()
                ax.plot(df["step"][ok], scale * df[key][ok], marker="o", ms=3, label=f"seed {seed}")
    for label, (ref_dice, ref_tre) in (reference or {}).items():
        axes[0].axhline(100.0 * ref_dice, color="grey", ls="--", lw=1, label=label)
        axes[1].axhline(ref_tre, color="grey", ls="--", lw=1, label=label)
    for ax, ylabel in ((axes[0], "validation Dice (%)"), (axes[1], "validation TRE-reference (mm)")):
        ax.set_xlabel("training step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, Path(path))
