"""Per-vertex agreement of the automatic sub-region planes (:mod:`data_modules.subregion_planes`) with
known sub-regions: the phantoms' voxel parts (:mod:`data_modules.phantoms`) and the real TPTBox
L3 (its map converted by :mod:`data_modules.tptbox_subregions`).

    python benchmarks/subregion_agreement.py [--phantoms 8] [--spacing 1.5]

For each case: marching-cubes mesh of the vertebra (:func:`gnnreg.mesh.surface.mask_to_mesh`),
true vertex labels = nearest labelled voxel (:func:`gnnreg.mesh.labels.vertex_labels_from_volume`),
proposed labels = :func:`data_modules.subregion_planes.propose_labels`; prints the recall of every true
category and the overall accuracy.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from data_modules.subregion_planes import agreement, propose_labels
from gnnreg import SUBREGIONS
from gnnreg.mesh.frames import world_to_voxel
from gnnreg.mesh.labels import vertex_labels_from_volume
from gnnreg.mesh.surface import mask_to_mesh

TPTBOX = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "tptbox"


def case_agreement(mask: np.ndarray, subregions: np.ndarray, affine: np.ndarray, name: str) -> dict:
    """Agreement on the surface of one vertebra ``mask`` whose voxel ``subregions`` (paper ids,
    same grid) are known."""
    mesh = mask_to_mesh(mask, affine, smoothing_iterations=10, name=name)
    verts = np.asarray(mesh.vertices)
    true = vertex_labels_from_volume(world_to_voxel(affine, verts), np.where(mask, subregions, 0))
    return agreement(propose_labels(mask, affine, verts, name=name), true)


def phantom_agreements(n: int = 8, spacing: float = 1.5, seed: int = 100) -> list[dict]:
    from data_modules.phantoms import make_phantom

    out = []
    for i in range(n):
        case = make_phantom(seed + i, spacing)
        out.append(case_agreement(case.labels == case.central_label, case.subregions, case.affine, case.name))
    return out


def tptbox_agreement(folder: Path = TPTBOX) -> dict | None:
    """Agreement on the real TPTBox L3, or None when the files are absent."""
    from data_modules.io import load_volume
    from data_modules.tptbox_subregions import tptbox_to_paper

    vert = folder / "sub-ct_seg-vert_label-22_msk.nii.gz"
    sub = folder / "sub-ct_seg-subreg_label-22_msk.nii.gz"
    if not (vert.is_file() and sub.is_file()):
        return None
    labels, subreg = load_volume(vert, labels=True), load_volume(sub, labels=True)
    paper = tptbox_to_paper(subreg.array, subreg.affine, labels.array)
    return case_agreement(labels.array == 22, paper, labels.affine, str(vert))


def pooled(results: list[dict]) -> dict:
    """Vertex-weighted pooled recall and accuracy over several cases."""
    n = sum(r["n"] for r in results)
    recall = {}
    for cat in SUBREGIONS:
        c = sum(r["count"][cat] for r in results)
        hits = sum(r["recall"][cat] * r["count"][cat] for r in results if r["count"][cat])
        recall[cat] = hits / c if c else float("nan")
    return {"overall": sum(r["overall"] * r["n"] for r in results) / n, "recall": recall, "n": n,
            "min_overall": min(r["overall"] for r in results)}


def table(rows: dict[str, dict]) -> str:
    head = f"| {'data':<22} | " + " | ".join(f"{c:>4}" for c in SUBREGIONS) + " | overall | min case |"
    lines = [head, "|" + "|".join("-" * (len(p) + 0) for p in head.split("|")[1:-1]) + "|"]
    for label, r in rows.items():
        cells = " | ".join(f"{r['recall'][c]:4.2f}" for c in SUBREGIONS)
        lines.append(f"| {label:<22} | {cells} | {r['overall']:7.3f} | {r.get('min_overall', r['overall']):8.3f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--phantoms", type=int, default=8)
    p.add_argument("--spacing", type=float, default=1.5)
    p.add_argument("--seed", type=int, default=100)
    args = p.parse_args()
    t = time.perf_counter()
    phantoms = phantom_agreements(args.phantoms, args.spacing, args.seed)
    rows = {f"{args.phantoms} phantoms @ {args.spacing} mm": pooled(phantoms)}
    real = tptbox_agreement()
    if real is not None:
        rows["TPTBox L3 (real) 1.5 mm"] = real
    print(table(rows))
    print(f"recall per true category, overall = per-vertex accuracy; {time.perf_counter() - t:.1f} s")


if __name__ == "__main__":
    main()
