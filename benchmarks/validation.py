"""Validation on held-out phantoms of another seed: the split every setting is chosen on.

    python benchmarks/validation.py --config configs/cpu.yaml --train-data data/phantoms \\
        --val-data data/val7 CKPT [CKPT ...] [--names A B ...] [--niftyreg]

The checkpoints were trained on ``--train-data`` (its reference vertebra travels in each
checkpoint and in that data's cache); every prepared vertebra of ``--val-data`` (phantoms of
another generator seed, ``gnnreg phantom --seed 7``) is a target. It reports the evaluation's
TRE-reference, TRE-pair (``--n-pairs`` ordered pairs) and the landmark TREs
(:func:`gnnreg.evaluation.protocol.evaluate`), for each checkpoint on the image-only track and, for
a mask-conditioned one, on the given-masks track too, beside Affine ICP of the first model's
U-Net masks and of the label masks, and the centre alignment floor (and NiftyReg with
``--niftyreg``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def corrupt_given(items: list[dict], kinds: list[str], spacing: float, seed: int = 0) -> None:
    """Replace each item's ``given_mask`` by its corruption (:class:`data_modules.mask_corruption.MaskInput`
    with each of ``kinds``, ``KIND`` at probability 1 or ``KIND=P`` at P, the others at 0), kept
    inside the field of view; one generator seeded ``seed`` over the items in order."""
    import dataclasses

    import torch

    from data_modules.mask_corruption import KINDS, MaskInput

    chosen = {k.partition("=")[0]: float(k.partition("=")[2] or 1.0) for k in kinds}
    unknown = sorted(set(chosen) - set(KINDS))
    if unknown:
        raise ValueError(f"--corrupt-given: unknown kinds {unknown}; expected some of {KINDS}")
    draw = MaskInput(**{f.name: chosen.get(f.name, 0.0) for f in dataclasses.fields(MaskInput)})
    rng = np.random.default_rng(seed)
    for it in items:
        given = it["given_mask"][0].numpy() > 0.5
        out = draw.corrupt(given, it["image"][0].numpy(), spacing, rng) & (it["fov"][0].numpy() > 0)
        it["given_mask"] = torch.from_numpy(out.astype(np.float32))[None]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--names", nargs="*", default=None)
    p.add_argument("--config", type=Path, default=Path("configs/cpu.yaml"))
    p.add_argument("--train-data", type=Path, required=True)
    p.add_argument("--val-data", type=Path, required=True)
    p.add_argument("--cache-dir", default=".cache/gnnreg")
    p.add_argument("--n-pairs", type=int, default=30)
    p.add_argument("--niftyreg", action="store_true")
    p.add_argument("--fov-cut-mm", type=float, default=None,
                   help="also every target as a scan this wide left-right would give it (the Ours rows only)")
    p.add_argument("--scan-end-mm", type=float, default=None,
                   help="also every target as a scan ending this far above the crop centre would give it (a "
                        "cranio-caudal cut; the Ours rows only)")
    p.add_argument("--surface-fit", nargs="+", metavar="FIELD=VALUE", action="append", default=None,
                   help="with the given masks, also each mask-conditioned model with this fit of its mesh onto "
                        "the mask (gnnreg.model.surface_fit.SurfaceFit fields, e.g. iterations=5); repeatable")
    p.add_argument("--predicted-fit", nargs="+", metavar="FIELD=VALUE", action="append", default=None,
                   help="image only, also each model with this fit of its mesh onto the U-Net's mask "
                        "(gnnreg.model.surface_fit.SurfaceFit fields over its own, e.g. grow_to=0.3); repeatable")
    p.add_argument("--phi", nargs="+", metavar="FIELD=VALUE", action="append", default=None,
                   help="also each model with this interpolator instead of its own, on each track it runs on "
                        "(gnnreg.registration.phi.Phi fields over the model's own, e.g. smoothing=1); repeatable")
    p.add_argument("--corrupt-given", nargs="+", metavar="KIND", default=None,
                   help="give the given-mask rows each target's mask corrupted as a real segmenter errs: each KIND "
                        "(data_modules.mask_corruption.KINDS) applied once, or KIND=P with probability P (seeded); "
                        "the Affine ICP and evaluation masks stay the true ones")
    args = p.parse_args(argv)

    from data_modules.config import build_datamodule
    from data_modules.dataset import VertebraDataset
    from data_modules.field_of_view import left_right_field_of_view, scan_end_field_of_view, with_field_of_view
    from gnnreg.evaluation.protocol import Reference, evaluate
    from gnnreg.evaluation.report import summary
    from gnnreg.model.surface_fit import SurfaceFit
    from gnnreg.parts import from_fields
    from gnnreg.registration.affine_icp import AffineICPMethod
    from gnnreg.registration.checkpoint import load_module
    from gnnreg.registration.identity import CentreAlignment
    from gnnreg.registration.ours import GNNRegMethod
    from gnnreg.registration.phi import Phi

    common = ["--config", str(args.config), "--data.cache_dir", args.cache_dir]
    train = build_datamodule([*common, "--data.root", str(args.train_data)], "validation", "training data")
    train.prepare_data(progress=False)
    train.setup()
    val = build_datamodule([*common, "--data.root", str(args.val_data), "--data.split", "{train: 1.0}"],
                           "validation", "validation data")
    val.prepare_data(progress=False)
    val.setup()
    paths = val.whole_samples("train")
    items = [VertebraDataset(paths, train.preprocess.crop_size, train.preprocess.spacing)[i] for i in range(len(paths))]
    if args.corrupt_given:
        corrupt_given(items, args.corrupt_given, train.preprocess.spacing)
        print(f"given masks corrupted by {', '.join(args.corrupt_given)} (seed 0; a kind without =P: every mask)")
    ref = train.reference_mesh
    methods, segmenter = [], None
    for k, ckpt in enumerate(args.checkpoints):
        module = load_module(ckpt)
        name = args.names[k] if args.names else ckpt.parent.parent.name
        methods.append(module.registration_method(train, name=name))
        for fields in args.phi or []:
            other = load_module(ckpt)
            other.phi = from_fields(Phi, fields, base=module.phi)
            label = f"{name} Phi {' '.join(fields)}"
            methods.append(other.registration_method(train, name=label))
            if getattr(other, "uses_mask", False):
                methods.append(other.registration_method(train, name=label, use_masks=True))
        for fields in args.predicted_fit or []:
            fitted = load_module(ckpt)
            fitted.predicted_fit = from_fields(SurfaceFit, fields, base=module.predicted_fit)
            methods.append(fitted.registration_method(train, name=f"{name} U-Net fit {' '.join(fields)}"))
        if getattr(module, "uses_mask", False):
            methods.append(module.registration_method(train, name=name, use_masks=True))
            for fields in args.surface_fit or []:
                fitted = load_module(ckpt)
                fitted.surface_fit = from_fields(SurfaceFit, fields)
                methods.append(fitted.registration_method(train, name=f"{name} fit {' '.join(fields)}",
                                                          use_masks=True))
        segmenter = segmenter or module
    crop, spacing = train.preprocess.crop_size, train.preprocess.spacing
    methods += [AffineICPMethod(ref.verts, ref.faces, crop, spacing, "unet", module=segmenter),
                AffineICPMethod(ref.verts, ref.faces, crop, spacing, "gt"),
                CentreAlignment(ref.verts, ref.faces, ref.crop_to_world, crop, spacing)]
    if args.niftyreg:
        from gnnreg.baselines.methods import NiftyRegMethod

        methods += [NiftyRegMethod.from_datamodule(train, similarity=s, threads=2) for s in ("nmi", "ssd")]
    landmarks = {f"{it['case']}:{it['vertebra']}": val.landmarks(it["case"], it["vertebra"]) for it in items}
    results = evaluate(methods, items, Reference(np.asarray(ref.verts, np.float64), ref.subregion, ref.targets),
                       n_pairs=args.n_pairs, seed=0, landmarks=landmarks, progress=False,
                       reference_landmarks=train.landmarks(ref.case, ref.vertebra))
    table = summary(results)
    cols = ["method", "track"] + [c for c in table.columns
                                  if c.startswith(("tre", "landmark")) or c in ("Dice", "ASSD")]
    print(f"validation: {len(items)} vertebrae of {args.val_data}, {args.n_pairs} ordered pairs")
    print(table[[c for c in cols if c in table.columns]].to_markdown(index=False, floatfmt=".2f"))
    cuts = []
    if args.fov_cut_mm:
        cuts.append((f"cut to a {args.fov_cut_mm:g} mm left-right field of view",
                     left_right_field_of_view(crop, spacing, args.fov_cut_mm)))
    if args.scan_end_mm is not None:
        cuts.append((f"with the scan ending {args.scan_end_mm:g} mm above the crop centre",
                     scan_end_field_of_view(crop, spacing, args.scan_end_mm)))
    ours = [m for m in methods if isinstance(m, GNNRegMethod)]
    for title, fov in cuts:
        cut_items = [with_field_of_view(it, fov) for it in items]
        for m in ours:
            m._cache.clear()  # the deformed meshes of other crops, and their Phi bases
            m._bases = {k: v for k, v in m._bases.items() if k == "landmarks"}
        cut = evaluate(ours, cut_items, Reference(np.asarray(ref.verts, np.float64), ref.subregion, ref.targets),
                       n_pairs=args.n_pairs, seed=0, landmarks=landmarks, progress=False,
                       reference_landmarks=train.landmarks(ref.case, ref.vertebra))
        ct = summary(cut)
        print(f"\nthe same targets {title}:")
        print(ct[[c for c in cols if c in ct.columns]].to_markdown(index=False, floatfmt=".2f"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
