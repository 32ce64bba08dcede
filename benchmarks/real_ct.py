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


def evaluate_case(model, case: RealCase) -> list[dict]:
    """One row per vertebra of ``case`` (see the module docstring)."""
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
        rows.append({
            "case": case.name, "vertebra": sample.vertebra,
            "unet_dice": dice(seg.seg_logits > 0, truth),
            "mesh_dice": dice(seg.mask(image) > 0, labels.array == sample.label),
            "assd_mm": point_set_assd(seg.verts_world, sample.verts),
            "cut": sample.cut_fraction,
        })
    return rows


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path, help="a phantom-trained gnnreg checkpoint (.ckpt)")
    p.add_argument("--real", type=Path, default=REAL, help=f"real data folder (default {REAL})")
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
    rows = [row for case in cases for row in evaluate_case(model, case)]
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
