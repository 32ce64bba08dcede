"""Options and argument handling shared by the commands that run a trained model on CTs
(``segment``, ``transfer``, ``correspond``): the model options, locating a vertebra from a label map
or a centre, and the inference cache's options."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

_VALUE_OPTIONS = ("--center", "--source-center", "--target-center")


def _glue(argv: list[str]) -> list[str]:
    """``--center -1,2,3`` -> ``--center=-1,2,3``: argparse would take a value starting with '-'
    (that is no plain negative number) for an option."""
    out, it = [], iter(argv)
    for arg in it:
        if arg in _VALUE_OPTIONS:
            value = next(it, None)
            out.append(arg if value is None else f"{arg}={value}")
        else:
            out.append(arg)
    return out


def _centre(text: str, option: str) -> np.ndarray:
    try:
        xyz = np.asarray([float(v) for v in text.replace(" ", "").split(",")], dtype=np.float64)
    except ValueError:
        xyz = np.empty(0)
    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        raise ValueError(f"{option}: expected three numbers x,y,z (world mm RAS), got {text!r}")
    return xyz


def _model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="a trained gnnreg model (.ckpt); default: the shipped model (gnnreg/models/MODEL_CARD.md)")
    p.add_argument("--label-names", default="verse", choices=["verse", "totalseg", "totalseg-v1"],
                   help="vertebra numbering of the label maps (default: verse = VerSe/TPTBox, L3 = 22)")
    p.add_argument("--hu-window", nargs=2, type=float, metavar=("LO", "HI"), default=None,
                   help="HU window of the model's data (default: from the run's config.yaml, else -1000 2000)")
    p.add_argument("--image-order", type=int, default=None, help="image interpolation order of the model's data")
    p.add_argument("--hu-offset", type=float, default=0.0, help="added to stored intensities to get HU (default 0)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--no-mask", action="store_true",
                   help="image only: do not give a mask-conditioned model the label map's vertebra mask")
    p.add_argument("--no-fit", action="store_true",
                   help="keep the network's mesh instead of fitting it onto the given mask's surface (for masks "
                        "you trust less than the model: the fit follows a mask's errors) or, image only, onto "
                        "the U-Net's mask")


def _load_model(args, labelled: bool = False):
    """The model of ``--checkpoint``, else a shipped one: the mask-conditioned one when every CT of
    the job has a label map (``labelled``) and ``--no-mask`` is not given, the default otherwise."""
    from gnnreg.models import resolve_checkpoint
    from gnnreg.registration.inference import load_model

    args.checkpoint = resolve_checkpoint(args.checkpoint, masks=labelled and not args.no_mask)
    if not args.checkpoint.is_file():
        raise FileNotFoundError(f"{args.checkpoint}: checkpoint not found")

    model = load_model(args.checkpoint, hu_window=args.hu_window, image_order=args.image_order,
                       hu_offset=args.hu_offset, device=args.device)
    if getattr(args, "no_fit", False):
        from gnnreg.model.surface_fit import SurfaceFit

        model.module.surface_fit = SurfaceFit(iterations=0)
        model.module.predicted_fit = SurfaceFit(iterations=0)
    return model


def _locate(image: Path, labels: Path | None, vertebra: str | None, centre: str | None, label_names: str,
            prefix: str, model):
    """(image volume, vertebra centre world mm, how it was found, the vertebra's mask or None) for
    one image's arguments; ``prefix`` names the options ('' or 'source-'/'target-'); a labelled
    vertebra is centred as the model's crops were (its ``crop_centre``), one the image border cuts
    with the model's reference vertebra as the prior of its extent."""
    from data_modules.io import load_volume
    from data_modules.preprocess import check_pair
    from gnnreg.registration.inference import inside_image, locate_vertebra, vertebra_label

    by_label = labels is not None or vertebra is not None
    if by_label == (centre is not None):
        raise ValueError(f"--{prefix}labels/--{prefix}vertebra: give a label map and a vertebra name, "
                         f"or --{prefix}center x,y,z (exactly one of the two)")
    if by_label and (labels is None or vertebra is None):
        missing = f"--{prefix}labels" if labels is None else f"--{prefix}vertebra"
        raise ValueError(f"{missing}: needed with --{prefix}{'vertebra' if labels is None else 'labels'}")
    if by_label:
        try:
            vertebra_label(vertebra, label_names)  # an unknown name fails before any volume is read
        except ValueError as exc:
            raise ValueError(f"--{prefix}vertebra: {exc}") from None
    volume = load_volume(image)
    if not by_label:
        xyz = _centre(centre, f"--{prefix}center")
        if not inside_image(xyz, volume)[0]:
            raise ValueError(f"--{prefix}center: {centre} lies outside the image {image} (world mm RAS expected)")
        return volume, xyz, "given centre", None
    label_map = load_volume(labels, labels=True)
    check_pair(volume, label_map)
    found = locate_vertebra(label_map, vertebra, label_names, model.config.crop_centre, model.vertebra_extent())
    return volume, found.centre, f"{vertebra} of {labels.name}", found.mask


def _warn_pose(sides, said: set | None = None) -> None:
    """Print on stderr the pose warning (:meth:`Segmentation.pose_warning`) of each (image,
    segmentation or None) of ``sides``; with ``said`` (the images already warned about, updated)
    once per image."""
    for image, seg in sides:
        if seg is None or (said is not None and image in said):
            continue
        if warning := seg.pose_warning(image):
            if said is not None:
                said.add(image)
            print(warning, file=sys.stderr, flush=True)


def _mode_line(seg, mask, args) -> str:
    """What the network was given, said once per image."""
    if seg.mode != "image":
        return f"mode {seg.mode}: the given label map's vertebra mask was used"
    if mask is not None and not getattr(args, "no_mask", False):
        return "mode image only: this checkpoint is not mask-conditioned, the label map only located the vertebra"
    return "mode image only"

def _stem(path: Path) -> str:
    from data_modules.io import ITK_SUFFIXES, NIFTI_SUFFIXES

    name = path.name
    for suffix in NIFTI_SUFFIXES[::-1] + ITK_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _fmt(xyz) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in xyz) + ") mm"


# ------------------------------------------------------------------------------------- segment


def _cache_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache-dir", type=Path, default=Path(".cache/gnnreg/inference"),
                   help="on-disk inference cache keyed by content (default .cache/gnnreg/inference)")
    p.add_argument("--no-cache", action="store_true", help="keep the inference cache in memory only")
