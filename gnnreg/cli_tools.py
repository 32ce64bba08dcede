"""``gnnreg segment`` and ``gnnreg transfer``: a trained model on the user's own CTs.

``segment`` deforms the reference vertebra onto one CT and writes the vertebra mask on the CT's
own grid (same shape and affine) and the deformed mesh in world mm with its sub-region labels.
``transfer`` carries landmarks or planned trajectories (CSV ``name,x,y,z`` in world mm RAS, or a 3D
Slicer markups ``.mrk.json``) from one CT to another through the reference (Sec. 2:
``v_t2 = v_t1 - d_t1 + d_t2``), or from the reference vertebra's own world frame (an atlas,
``--source reference``) into a CT. See :mod:`gnnreg.registration.inference` for how a CT is
prepared and :mod:`gnnreg.registration.points_io` for the file formats.

A vertebra is located by a label map and its name (``--labels L.nii.gz --vertebra L3``, VerSe
numbering or ``--label-names totalseg``) or by a world point (``--center x,y,z``, mm RAS; a
negative first value works, e.g. ``--center -12.5,30,4``).

Bad input. Missing files, an unknown vertebra name, a vertebra absent from or cut off by its label
map, a points file that is empty, malformed or holds non-point markups (ROI, Plane) raise an error
naming the file or argument, before anything is written. Source points outside the source image's
field of view are an ERROR (a landmark of a CT lies in it; a point outside is almost always a
coordinate-system mix-up such as LPS read as RAS). Transferred points are FLAGGED, never dropped:
``outside_hull`` (outside the convex hull of the source correspondences, so extrapolated by the
interpolator's inverse-distance fallback) and ``outside_image`` (outside the target image's field
of view grown by ``--image-margin-mm``); each flagged point is also named in a warning on stderr.
Outputs are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

TOOLS = {
    "segment": "segment one vertebra of a CT with a trained model: mask on the CT's grid and labelled mesh",
    "transfer": "carry points (CSV or Slicer markups) from one CT (or the reference) to another through the reference",
}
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
    p.add_argument("--checkpoint", required=True, type=Path, help="a trained gnnreg model (.ckpt)")
    p.add_argument("--label-names", default="verse", choices=["verse", "totalseg", "totalseg-v1"],
                   help="vertebra numbering of the label maps (default: verse = VerSe/TPTBox, L3 = 22)")
    p.add_argument("--hu-window", nargs=2, type=float, metavar=("LO", "HI"), default=None,
                   help="HU window of the model's data (default: from the run's config.yaml, else -1000 2000)")
    p.add_argument("--image-order", type=int, default=None, help="image interpolation order of the model's data")
    p.add_argument("--hu-offset", type=float, default=0.0, help="added to stored intensities to get HU (default 0)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--no-mask", action="store_true",
                   help="image only: do not give a mask-conditioned model the label map's vertebra mask")


def _load_model(args):
    from gnnreg.registration.inference import load_model

    return load_model(args.checkpoint, hu_window=args.hu_window, image_order=args.image_order,
                      hu_offset=args.hu_offset, device=args.device)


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


def _mode_line(seg, mask, args) -> str:
    """What the network was given, said once per image."""
    if seg.mode != "image":
        return f"mode {seg.mode}: the given label map's vertebra mask was used"
    if mask is not None and not args.no_mask:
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
def segment_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gnnreg segment", description=TOOLS["segment"])
    _model_options(p)
    p.add_argument("--image", required=True, type=Path, help="the CT (NIfTI, MetaImage or NRRD)")
    p.add_argument("--labels", type=Path, help="a vertebra label map on the CT's grid")
    p.add_argument("--vertebra", help="the vertebra to segment, e.g. L3 (with --labels)")
    p.add_argument("--center", help="or: the vertebra centre x,y,z in world mm RAS")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    return p


def cmd_segment(argv: list[str]) -> int:
    """Writes ``OUT/<stem>_mask.nii.gz`` (uint8 mask on the CT's grid and affine) and
    ``OUT/<stem>_mesh.ply`` (deformed reference mesh, world mm, per-vertex ``label`` and colours)."""
    from data_modules.io import save_nifti
    from gnnreg.mesh.io import labels_to_colors, write_ply
    from gnnreg.registration.inference import segment

    args = segment_parser().parse_args(_glue(argv))
    if not args.checkpoint.is_file():
        raise FileNotFoundError(f"{args.checkpoint}: checkpoint not found")
    model = _load_model(args)
    volume, centre, how, given = _locate(args.image, args.labels, args.vertebra, args.center, args.label_names, "",
                                         model)
    seg = segment(model, volume, centre, None if args.no_mask else given)
    mask = seg.mask(volume)
    stem = _stem(args.image)
    mask_path, mesh_path = args.out / f"{stem}_mask.nii.gz", args.out / f"{stem}_mesh.ply"
    args.out.mkdir(parents=True, exist_ok=True)
    save_nifti(mask, volume.affine, mask_path)
    try:
        labels = None if seg.subregion is None else np.asarray(seg.subregion, dtype=np.int32)
        write_ply(mesh_path, seg.verts_world, seg.faces, labels=labels,
                  colors=None if labels is None else labels_to_colors(labels))
    except BaseException:
        mask_path.unlink(missing_ok=True)  # both outputs or none
        raise
    voxel_ml = abs(np.linalg.det(volume.affine[:3, :3])) / 1000.0
    print(f"segmented {args.image.name} around {_fmt(centre)} ({how}); preprocessing from {model.config.source}")
    print(f"  {_mode_line(seg, given, args)}")
    print(f"  mesh: {len(seg.verts_world)} vertices, centroid {_fmt(seg.verts_world.mean(axis=0))}")
    if seg.pose:
        print(f"  {seg.pose}")
    print(f"  mask: {int(mask.sum())} voxels ({mask.sum() * voxel_ml:.1f} ml) on the image grid {volume.array.shape}")
    print(f"  wrote {mask_path} and {mesh_path}")
    return 0


# ------------------------------------------------------------------------------------ transfer
def transfer_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gnnreg transfer", description=TOOLS["transfer"])
    _model_options(p)
    p.add_argument("--source", required=True,
                   help="the source CT, or the word 'reference': points are in the reference vertebra's world frame")
    p.add_argument("--source-labels", type=Path)
    p.add_argument("--source-vertebra")
    p.add_argument("--source-center", help="x,y,z world mm RAS")
    p.add_argument("--target", required=True, type=Path, help="the target CT")
    p.add_argument("--target-labels", type=Path)
    p.add_argument("--target-vertebra")
    p.add_argument("--target-center", help="x,y,z world mm RAS")
    p.add_argument("--points", required=True, type=Path, help="points to carry: .csv (name,x,y,z RAS) or .mrk.json")
    p.add_argument("--out", required=True, type=Path, help="output points file; its suffix picks the format")
    p.add_argument("--image-margin-mm", type=float, default=0.0,
                   help="transferred points farther than this outside the target image are flagged (default 0)")
    return p


def cmd_transfer(argv: list[str]) -> int:
    """Carry the points of ``--points`` into ``--target`` and write ``--out`` with per-point flags."""
    from gnnreg.registration.inference import carry_points, inside_image, segment
    from gnnreg.registration.points_io import PointsFileError, points_format, read_points, write_points

    args = transfer_parser().parse_args(_glue(argv))
    from_reference = args.source == "reference"
    points_format(args.out)  # a bad output name fails before any work
    if not args.checkpoint.is_file():
        raise FileNotFoundError(f"{args.checkpoint}: checkpoint not found")
    points = read_points(args.points)
    model = _load_model(args)
    source = None
    if from_reference:
        given = [o for o in ("source_labels", "source_vertebra", "source_center") if getattr(args, o) is not None]
        if given:
            raise ValueError(f"--{given[0].replace('_', '-')}: not used with --source reference")
    else:
        src_volume, src_centre, src_how, src_mask = _locate(Path(args.source), args.source_labels,
                                                            args.source_vertebra, args.source_center,
                                                            args.label_names, "source-", model)
        outside = ~inside_image(points.points, src_volume)
        if outside.any():
            names = [points.names[i] for i in np.flatnonzero(outside)]
            raise PointsFileError(args.points, f"{len(names)} point(s) lie outside the source image {args.source} "
                                               f"({', '.join(names[:10])}); are they in world mm RAS of that image?")
    tgt_volume, tgt_centre, tgt_how, tgt_mask = _locate(args.target, args.target_labels, args.target_vertebra,
                                                        args.target_center, args.label_names, "target-", model)
    reference_world = model.landmark_frame()  # the reference mesh, or the network's view of its image
    target = segment(model, tgt_volume, tgt_centre, None if args.no_mask else tgt_mask)
    modes = {"target": _mode_line(target, tgt_mask, args)}
    if not from_reference:
        source = segment(model, src_volume, src_centre, None if args.no_mask else src_mask)
        modes["source"] = _mode_line(source, src_mask, args)
    moved = carry_points(points.points, reference_world, target, source, model.phi)
    flags = {"outside_hull": moved.outside_hull,
             "outside_image": ~inside_image(moved.points, tgt_volume, args.image_margin_mm)}
    summary = {"source": str(args.source), "target": str(args.target), "checkpoint": str(args.checkpoint),
               "method": "reference -> target" if from_reference else "source -> reference -> target (Sec. 2)",
               "interpolator": dataclasses.asdict(model.phi)}
    summary["mode"] = {side: (target if side == "target" else source).mode for side in modes}
    poses = {"target": target.pose} | ({} if from_reference else {"source": source.pose})
    if any(poses.values()):
        summary["pose_stage"] = poses
    write_points(args.out, points.moved(moved.points), flags, summary)
    shift = np.linalg.norm(moved.points - points.points, axis=1)
    where = "the reference frame" if from_reference else f"{Path(args.source).name} ({src_how})"
    print(f"transferred {len(points)} point(s) from {where} to {args.target.name} ({tgt_how}); "
          f"mean shift {shift.mean():.1f} mm")
    for side, text in modes.items():
        print(f"  {side} {text}")
    for side, text in poses.items():
        if text:
            print(f"  {side} {text}")
    for key, flag in flags.items():
        if flag.any():
            names = ", ".join(points.names[i] for i in np.flatnonzero(flag))
            print(f"warning: {int(flag.sum())} point(s) flagged {key}: {names}", file=sys.stderr)
    print(f"  wrote {args.out}")
    return 0
