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
import sys
from pathlib import Path

import numpy as np

from gnnreg.cli.options import _centre, _fmt, _glue, _load_model, _locate, _mode_line, _model_options, _stem, _warn_pose  # noqa: F401

TOOLS = {
    "segment": "segment one vertebra of a CT with a trained model: mask on the CT's grid and labelled mesh",
    "transfer": "carry points (CSV or Slicer markups) from one CT (or the reference) to another through the reference",
}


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
    model = _load_model(args, labelled=args.labels is not None)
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
    _warn_pose([(args.image, seg)])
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
    p.add_argument("--target", required=True,
                   help="the target CT, or a list of them: a folder, a glob or a CSV (image,labels,vertebra[,center]); "
                        "with a list, --out is a folder (one points file per target, summary.csv) and the exit "
                        "status is the number of failed targets (at most 100)")
    p.add_argument("--target-labels", type=Path)
    p.add_argument("--target-vertebra")
    p.add_argument("--target-center", help="x,y,z world mm RAS")
    p.add_argument("--points", required=True, type=Path, help="points to carry: .csv (name,x,y,z RAS) or .mrk.json")
    p.add_argument("--out", required=True, type=Path, help="output points file; its suffix picks the format")
    p.add_argument("--image-margin-mm", type=float, default=0.0,
                   help="transferred points farther than this outside the target image are flagged (default 0)")
    p.add_argument("--qc", type=Path, default=None,
                   help="write a QC folder: per point the source's and target's slices through it, and index.html")
    from gnnreg.cli.options import _cache_options

    _cache_options(p)
    return p


def cmd_transfer(argv: list[str]) -> int:
    """Carry the points of ``--points`` into ``--target`` and write ``--out`` with per-point flags."""
    from gnnreg.cli import batch
    from gnnreg.registration.inference import inside_image, segment
    from gnnreg.registration.points_io import PointsFileError, points_format, read_points, write_points

    args = transfer_parser().parse_args(_glue(argv))
    from_reference = args.source == "reference"
    targets = batch.read_list(args.target, args.target_labels, args.target_vertebra, args.target_center) \
        if batch.is_list(args.target) else None
    if targets is None:
        args.target = Path(args.target)
        points_format(args.out)  # a bad output name fails before any work
    points = read_points(args.points)
    target_labels = (all(t.labels is not None for t in targets) if targets is not None
                     else args.target_labels is not None)
    model = _load_model(args, labelled=target_labels and (from_reference or args.source_labels is not None))
    if targets is not None:
        given = [o for o in ("source_labels", "source_vertebra", "source_center") if getattr(args, o) is not None]
        if from_reference and given:
            raise ValueError(f"--{given[0].replace('_', '-')}: not used with --source reference")
        source = None if from_reference else batch.CTSpec(Path(args.source), args.source_labels,
                                                          args.source_vertebra, args.source_center,
                                                          name=_stem(Path(args.source)))
        return batch.transfer_many(args, model, source, targets)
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
    target = segment(model, tgt_volume, tgt_centre, None if args.no_mask else tgt_mask)
    modes = {"target": _mode_line(target, tgt_mask, args)}
    if not from_reference:
        source = segment(model, src_volume, src_centre, None if args.no_mask else src_mask)
        modes["source"] = _mode_line(source, src_mask, args)
    moved, flags = batch.carry(points.points, model, tgt_volume, target, source, args.image_margin_mm)
    summary = batch.transfer_summary(str(args.source), str(args.target), args.checkpoint, model, source, target)
    poses = summary.get("pose_stage", {})
    write_points(args.out, points.moved(moved.points), flags, summary)
    if args.qc is not None:
        from gnnreg.qc import write_qc

        write_qc(args.qc, points, moved.points, flags, tgt_volume, target,
                 None if from_reference else src_volume, source, vertebra=args.target_vertebra or "",
                 source_frame=model.landmark_frame() if from_reference else None,
                 title=f"{'reference' if from_reference else _stem(Path(args.source))} -> {_stem(args.target)}")
    shift = np.linalg.norm(moved.points - points.points, axis=1)
    where = "the reference frame" if from_reference else f"{Path(args.source).name} ({src_how})"
    print(f"transferred {len(points)} point(s) from {where} to {args.target.name} ({tgt_how}); "
          f"mean shift {shift.mean():.1f} mm")
    for side, text in modes.items():
        print(f"  {side} {text}")
    for side, text in poses.items():
        if text:
            print(f"  {side} {text}")
    _warn_pose([(args.target, target), (args.source, source)])
    for key, flag in flags.items():
        if flag.any():
            names = ", ".join(points.names[i] for i in np.flatnonzero(flag))
            print(f"warning: {int(flag.sum())} point(s) flagged {key}: {names}", file=sys.stderr)
    print(f"  wrote {args.out}" + ("" if args.qc is None else f"; QC page {args.qc / 'index.html'}"))
    return 0
