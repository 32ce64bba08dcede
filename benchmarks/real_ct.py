"""Real CT as a validation check (never as training data): a phantom-trained checkpoint applied to
the real lumbar vertebrae in ``../shared/data/real`` (TotalSegmentator L1-L5 at 3 mm, TPTBox L3 at
1.5 mm; see each folder's ``SOURCE.md``).

    python benchmarks/real_ct.py CHECKPOINT

Every vertebra goes through the project's own code paths: the ground truth is what ``gnnreg
prepare`` makes of it with the checkpoint's preprocessing (:func:`data_modules.preprocess.prepare_case`:
spacing, crop size, margin, HU window and crop centre of the run's config), the prediction is what
``gnnreg segment`` makes (:func:`gnnreg.registration.inference.segment` around the same crop
centre). Per vertebra it prints

- ``U-Net Dice``: the U-Net's mask (logits > 0) against the given label, on the network's crop grid;
- ``mesh Dice``: the deformed reference mesh voxelised on the CT's own grid against the label there;
- ``ASSD``: average symmetric distance (mm) between the deformed mesh's vertices and the
  ground-truth surface's (:func:`gnnreg.evaluation.metrics.point_set_assd`, as the evaluation does);
- ``cut``: the fraction of the vertebra's voxels outside the network's crop (0 = whole vertebra inside).

The labels are not manual ground truth (TotalSegmentator's are its model's output; see SOURCE.md).

Then the real pairs (TotalSegmentator L1 -> L2, ..., L4 -> L5 and TPTBox L3 -> TotalSegmentator
L3): TRE-pair (mm, mean over the 10 sub-region centroids) of Ours (pairwise through the reference,
Sec. 2), of Affine ICP of the two U-Net masks' surfaces and of the two given masks' (the classical
floor), of aligning the two given masks' centroids, and, where the NiftyReg binaries are installed
(``make install-baselines``), of NiftyReg ``reg_f3d`` with SSD and with NMI between the two
network crops (centres aligned, :class:`gnnreg.baselines.methods.NiftyRegMethod`, as in the
evaluation; ``--no-niftyreg`` leaves them out). Each vertebra's 10 target points are the
centroids of its ground-truth surface's vertices per sub-region, as for the phantoms; the labels come
from the planes that ``gnnreg subregions propose`` proposes (:func:`data_modules.subregion_planes.propose_labels`,
unreviewed) on every vertebra alike, so the pairs compare like with like.
Exits 0 with a note when the real data are absent.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


@dataclass(frozen=True)
class RealCase:
    name: str
    image: Path
    labels: Path
    label_names: str          # numbering scheme of gnnreg.registration.inference.LABEL_NAMES
    vertebrae: tuple[str, ...]


def real_cases(root: Path = REAL) -> list[RealCase]:
    """The real lumbar cases whose files are present under ``root``."""
    ts, tpt = root / "totalsegmentator", root / "tptbox"
    cases = [
        RealCase("TotalSegmentator", ts / "example_ct.nii.gz",
                 ts / "spine_report" / "example_ct_report" / "totalseg.nii.gz", "totalseg",
                 ("L1", "L2", "L3", "L4", "L5")),
        RealCase("TPTBox", tpt / "sub-ct_label-22_ct.nii.gz", tpt / "sub-ct_seg-vert_label-22_msk.nii.gz", "verse",
                 ("L3",)),
    ]
    return [c for c in cases if c.image.is_file() and c.labels.is_file()]


def case_record(case: RealCase):
    from data_modules.records import CaseRecord
    from gnnreg.registration.inference import LABEL_NAMES

    return CaseRecord(case.name, case.name, case.image, case.labels, label_names=dict(LABEL_NAMES[case.label_names]))


#: the real pairs (source, target) as (case name, vertebra)
PAIRS = [(("TotalSegmentator", f"L{i}"), ("TotalSegmentator", f"L{i + 1}")) for i in range(1, 5)] + [
    (("TPTBox", "L3"), ("TotalSegmentator", "L3"))]


@dataclass
class RealVertebra:
    """One real vertebra: its ground-truth surface (world mm), target points, mask centroid, and
    the model's segmentation of it."""

    verts: np.ndarray
    normals: np.ndarray
    points: np.ndarray        # (10, 3) sub-region centroids, SUBREGIONS order
    centroid: np.ndarray      # of the given mask, world mm
    seg: object               # gnnreg.registration.inference.Segmentation
    unet_surface: tuple[np.ndarray, np.ndarray] | None  # the U-Net mask's (verts, normals), world mm
    item: dict | None = None  # the network's crop (data_modules.dataset.crop_item), for the image baselines


def evaluate_case(model, case: RealCase, vertebrae: dict | None = None) -> list[dict]:
    """One row per vertebra of ``case`` (see the module docstring); with ``vertebrae`` (a dict)
    also records each one's :class:`RealVertebra` there, keyed by (case name, vertebra)."""
    from data_modules.io import load_volume
    from data_modules.preprocess import prepare_case
    from gnnreg.evaluation.metrics import dice, point_set_assd
    from gnnreg.registration.inference import segment

    record = case_record(case)
    image, labels = load_volume(case.image), load_volume(case.labels, labels=True)
    rows = []
    for sample in prepare_case(record, model.config.preprocess(), list(case.vertebrae)):
        seg = segment(model, image, sample.crop_centre)
        m = sample.margin
        truth = sample.mask[tuple(slice(m, m + c) for c in model.config.crop_size)] > 0
        if vertebrae is not None:
            vertebrae[(case.name, sample.vertebra)] = real_vertebra(model, labels, sample, seg)
        rows.append({
            "case": case.name, "vertebra": sample.vertebra,
            "unet_dice": dice(seg.seg_logits > 0, truth),
            "mesh_dice": dice(seg.mask(image) > 0, labels.array == sample.label),
            "assd_mm": point_set_assd(seg.verts_world, sample.verts),
            "cut": sample.cut_fraction,
        })
    return rows


def real_vertebra(model, labels, sample, seg) -> RealVertebra:
    """The ground truth and the model's outputs of one prepared real vertebra."""
    from data_modules.dataset import crop_item
    from data_modules.preprocess import SUBREGIONS, available_targets
    from data_modules.subregion_planes import propose_labels
    from gnnreg.mesh import frames
    from gnnreg.model.pose_stage import surface_from_logits

    mask = labels.array == sample.label
    name = f"{labels.path} {sample.vertebra}"
    targets = available_targets(sample.verts, propose_labels(mask, labels.affine, sample.verts, name))
    missing = [n for n in SUBREGIONS if n not in targets]
    if missing:
        raise ValueError(f"{name}: no vertices proposed for sub-regions {missing}")
    ijk = np.argwhere(mask)
    centroid = frames.apply_affine(labels.affine, ijk.mean(axis=0))
    cfg = model.config
    found = surface_from_logits(seg.seg_logits, cfg.crop_size, cfg.spacing)
    unet = None
    if found is not None:
        m2w = seg.crop_to_world @ np.linalg.inv(frames.model_frame(cfg.crop_size, cfg.spacing))
        normals = found[1] @ m2w[:3, :3].T  # a similarity: normals rotate
        unet = frames.apply_affine(m2w, found[0]), normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return RealVertebra(np.asarray(sample.verts, np.float64), np.asarray(sample.normals, np.float64),
                        np.stack([targets[n] for n in SUBREGIONS]), centroid, seg, unet,
                        crop_item(sample, cfg.crop_size, cfg.spacing))


def pair_tre(vertebrae: dict, image_methods: tuple = (), phi=None) -> list[dict]:
    """TRE-pair (mm, mean over the sub-regions) of each method on each of :data:`PAIRS` present;
    ``image_methods``: pairwise :class:`gnnreg.registration.methods.RegistrationMethod` s run on
    the two network crops (a column each, under the method's ``name``); ``phi``: Ours' interpolator
    (the model's :class:`gnnreg.registration.phi.Phi`; default the paper's)."""
    from gnnreg.mesh import frames, icp
    from gnnreg.registration.correspondence import pairwise_through_reference
    from gnnreg.registration.phi import Phi

    def tre(mapped, truth):
        return float(np.linalg.norm(mapped - truth, axis=1).mean())

    rows = []
    for s_key, t_key in PAIRS:
        if s_key not in vertebrae or t_key not in vertebrae:
            continue
        s, t = vertebrae[s_key], vertebrae[t_key]
        zero = np.zeros_like(s.seg.verts_world)  # R = (v_t1, v_t2): the reference's position cancels
        src, dst = pairwise_through_reference(zero, s.seg.verts_world, t.seg.verts_world)
        row = {"pair": f"{s_key[0]} {s_key[1]} -> {t_key[0]} {t_key[1]}",
               "Ours": tre((phi or Phi())(src, dst, faces=s.seg.faces)(s.points).points, t.points)}
        if s.unet_surface is not None and t.unet_surface is not None:
            fit = icp.fit_pose(s.unet_surface[0], *t.unet_surface[:1], "affine", target_normals=t.unet_surface[1])
            row["Affine ICP"] = tre(frames.apply_affine(fit.affine, s.points), t.points)
        fit = icp.fit_pose(s.verts, t.verts, "affine", target_normals=t.normals)
        row["Affine ICP (GT masks)"] = tre(frames.apply_affine(fit.affine, s.points), t.points)
        row["centre alignment"] = tre(s.points + (t.centroid - s.centroid), t.points)
        for method in image_methods:
            row[method.name] = tre(method.pairwise(s.item, t.item)(s.points).points, t.points)
        rows.append(row)
    return rows


PAIR_METHODS = ("Ours", "Affine ICP", "Affine ICP (GT masks)", "centre alignment")


def format_pairs(rows: list[dict]) -> str:
    methods = list(PAIR_METHODS) + [m for r in rows for m in r if m not in PAIR_METHODS and m != "pair"]
    methods = list(dict.fromkeys(methods))
    lines = ["| pair | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for r in rows:
        lines.append(f"| {r['pair']} | " + " | ".join(f"{r[m]:.2f}" if m in r else "-" for m in methods) + " |")
    if rows:
        means = [np.mean([r[m] for r in rows if m in r]) if any(m in r for r in rows) else np.nan for m in methods]
        lines.append("| mean | " + " | ".join(f"{v:.2f}" for v in means) + " |")
    return "\n".join(lines)


def format_table(rows: list[dict]) -> str:
    lines = ["| case | vertebra | U-Net Dice | mesh Dice | ASSD (mm) | cut by the crop |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        cut = "no" if r["cut"] == 0 else f"yes ({r['cut']:.2%} of its voxels)"
        lines.append(f"| {r['case']} | {r['vertebra']} | {r['unet_dice']:.3f} | {r['mesh_dice']:.3f} | "
                     f"{r['assd_mm']:.2f} | {cut} |")
    if rows:
        lines.append(f"| mean | | {np.mean([r['unet_dice'] for r in rows]):.3f} | "
                     f"{np.mean([r['mesh_dice'] for r in rows]):.3f} | {np.mean([r['assd_mm'] for r in rows]):.2f} | |")
    return "\n".join(lines)


def niftyreg_methods(threads: int) -> tuple:
    """NiftyReg-SSD and -NMI as the evaluation runs them (pairwise only), or () with a note when
    the binaries are not installed."""
    from gnnreg.baselines import niftyreg as nr
    from gnnreg.baselines.methods import NiftyRegMethod

    try:
        nr.find_binaries()
    except nr.NiftyRegNotFound:
        print("NiftyReg columns left out: its binaries are not installed (make install-baselines)")
        return ()
    return tuple(NiftyRegMethod(None, similarity, threads=threads) for similarity in ("ssd", "nmi"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path, help="a phantom-trained gnnreg checkpoint (.ckpt)")
    p.add_argument("--real", type=Path, default=REAL, help=f"real data folder (default {REAL})")
    p.add_argument("--no-niftyreg", action="store_true", help="leave out the NiftyReg columns")
    p.add_argument("--threads", type=int, default=2, help="NiftyReg's OpenMP threads (default 2)")
    p.add_argument("--smoothing", type=float, nargs="+", default=(),
                   help="also Ours with the thin-plate Phi at each of these smoothings (a column each)")
    p.add_argument("--tangential-weight", type=float, default=1.0,
                   help="those columns' tangential weight (gnnreg.registration.thin_plate; default 1)")
    p.add_argument("--centres", type=int, default=0, help="those columns' kernel centres (default 0: all)")
    p.add_argument("--inverse-consistent", action="store_true", help="those columns' Phi inverse-consistent")
    args = p.parse_args(argv)
    cases = real_cases(args.real)
    if not cases:
        print(f"skipped: no real CTs under {args.real}")
        return 0
    from gnnreg.registration.inference import load_model

    model = load_model(args.checkpoint)
    cfg = model.config
    print(f"{args.checkpoint}: {cfg.spacing} mm, crop {'x'.join(map(str, cfg.crop_size))} voxels, "
          f"centred on the {cfg.crop_centre}; preprocessing from {cfg.source}")
    vertebrae: dict = {}
    rows = [row for case in cases for row in evaluate_case(model, case, vertebrae)]
    print(format_table(rows))
    print("\nTRE-pair (mm, mean of the 10 sub-region centroids; proposed sub-region labels):")
    print(f"Ours' Phi: {model.phi}")
    from gnnreg.registration.phi import Phi

    rows = pair_tre(vertebrae, () if args.no_niftyreg else niftyreg_methods(args.threads), model.phi)
    for smoothing in args.smoothing:
        phi = Phi("thin_plate", smoothing, args.tangential_weight, args.centres, args.inverse_consistent)
        for row, other in zip(rows, pair_tre(vertebrae, (), phi), strict=True):
            row[f"Ours, thin-plate s={smoothing:g} w_t={phi.tangential_weight:g} centres={phi.centres}"
                + (" inverse-consistent" if phi.inverse_consistent else "")] = other["Ours"]
    print(format_pairs(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
