"""Many CTs in one run: one plan onto a list of targets (``gnnreg transfer --target LIST``) and
every ordered pair of a list (``gnnreg correspond``).

Lists. A folder (its images, or those of its ``images/`` sub-folder), a glob pattern, or a CSV with
a header and the columns ``image`` and, per row, ``labels`` + ``vertebra`` or ``center`` (``x,y,z``
world mm RAS), optionally ``points`` (``correspond``: that CT's points file); relative paths are read
from the CSV's folder. For a folder or a glob, an image's label map is the same file name in the
``--labels`` folder, else in the ``labels/`` folder beside ``images/`` (the layout ``gnnreg phantom``
writes); the vertebra is ``--vertebra``.

Cost. Each CT's inference (crop, U-Net, pose stage, deformed mesh) is computed once per run and kept
in :class:`InferenceCache` under a content hash of the image's and label map's bytes, the vertebra
(or centre), the label numbering and the model (checkpoint bytes and preprocessing), in memory and,
unless disabled, on disk; so N targets cost N inferences plus N point carries, a second run costs
only the carries, and a changed file is recomputed.

Failures. A target that fails (unreadable, vertebra absent, points outside, ...) is reported by name
on stderr and in the summary table; the others go on. The exit status is the number of failed
targets (pairs for ``correspond``), at most :data:`MAX_STATUS`; 0 when all succeeded.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import glob
import hashlib
import io
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gnnreg.atomic import atomic_write
from gnnreg.cli.options import _warn_pose

__all__ = ["MAX_STATUS", "CTSpec", "InferenceCache", "carry", "cmd_correspond", "is_list", "read_list",
           "transfer_many"]

#: the largest exit status a batch returns (the number of failures, capped)
MAX_STATUS = 100
#: part of every inference cache key: raised when the same checkpoint and settings segment
#: differently (the CHANGELOG says when and why)
CACHE_VERSION = 3
SUMMARY_COLUMNS = ("source", "target", "status", "points", "mean_shift_mm", "outside_hull", "outside_image",
                   "seconds", "output", "qc", "error")


@dataclass(frozen=True)
class CTSpec:
    """One CT of a list: its image and how its vertebra is found (label map + name, or a centre)."""

    image: Path
    labels: Path | None = None
    vertebra: str | None = None
    centre: str | None = None
    points: Path | None = None
    name: str = ""


def _image_stem(path: Path) -> str:
    from data_modules.io import ITK_SUFFIXES, NIFTI_SUFFIXES

    for suffix in NIFTI_SUFFIXES[::-1] + ITK_SUFFIXES:
        if path.name.lower().endswith(suffix):
            return path.name[: -len(suffix)]
    return path.stem


def _is_image(path: Path) -> bool:
    from data_modules.io import ITK_SUFFIXES, NIFTI_SUFFIXES

    return path.is_file() and path.name.lower().endswith(NIFTI_SUFFIXES + ITK_SUFFIXES) \
        and not path.name.lower().endswith(".raw")


def is_list(text: str) -> bool:
    """True when ``text`` names a list of CTs (a folder, a CSV or a glob), not one image."""
    path = Path(text)
    return path.is_dir() or path.suffix.lower() == ".csv" or any(c in text for c in "*?[")


def _labels_for(image: Path, labels_dir: Path | None) -> Path | None:
    if labels_dir is not None:
        return labels_dir / image.name
    if image.parent.name == "images" and (image.parent.parent / "labels").is_dir():
        return image.parent.parent / "labels" / image.name
    return None


def _unique_names(specs: list[CTSpec]) -> list[CTSpec]:
    """Name each CT by its image stem, made unique with its parent folder's name (then a number)."""
    stems = [_image_stem(s.image) for s in specs]
    names, seen = [], set()
    for spec, stem in zip(specs, stems, strict=True):
        name = stem if stems.count(stem) == 1 else f"{spec.image.parent.name}_{stem}"
        base, k = name, 1
        while name in seen:
            k += 1
            name = f"{base}_{k}"
        seen.add(name)
        names.append(name)
    return [dataclasses.replace(s, name=n) for s, n in zip(specs, names, strict=True)]


def read_list(text: str, labels: Path | None = None, vertebra: str | None = None,
              centre: str | None = None) -> list[CTSpec]:
    """The CTs of a folder, glob or CSV (see the module docstring); ``ValueError`` naming the list
    when it is empty or malformed."""
    path = Path(text)
    if path.suffix.lower() == ".csv" and path.is_file():
        specs = _read_csv(path)
    else:
        if path.is_dir():
            folder = path / "images" if (path / "images").is_dir() else path
            images = sorted(p for p in folder.iterdir() if _is_image(p))
        elif path.suffix.lower() == ".csv":
            raise FileNotFoundError(f"{path}: list not found")
        else:
            images = sorted(Path(p) for p in glob.glob(text) if _is_image(Path(p)))
        if labels is not None and not labels.is_dir():
            raise ValueError(f"{labels}: with a list of CTs, the labels option names a folder")
        specs = [CTSpec(img, None if centre else _labels_for(img, labels), None if centre else vertebra, centre)
                 for img in images]
    if not specs:
        raise ValueError(f"{text}: the list holds no CT images")
    return _unique_names(specs)


def _read_csv(path: Path) -> list[CTSpec]:
    from gnnreg.registration.points_io import PointsFileError

    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    if not rows or "image" not in rows[0]:
        raise PointsFileError(path, "a CT list needs a header with an 'image' column (and labels,vertebra or center)")

    def opt(row, key):
        value = (row.get(key) or "").strip()
        return value or None

    specs = []
    for k, row in enumerate(rows, start=2):
        image = opt(row, "image")
        if image is None:
            raise PointsFileError(path, f"line {k}: no image")
        rel = [None if opt(row, c) is None else (path.parent / opt(row, c)) for c in ("labels", "points")]
        specs.append(CTSpec(path.parent / image, rel[0], opt(row, "vertebra"), opt(row, "center"), rel[1]))
    return specs


# --------------------------------------------------------------------------------- the cache
@dataclass
class Inferred:
    """One CT's inference and what the carries need from it."""

    volume: object  # data_modules.io.Volume
    seg: object     # gnnreg.registration.inference.Segmentation
    how: str
    cached: bool


class InferenceCache:
    """Each CT's :class:`~gnnreg.registration.inference.Segmentation`, computed once per content
    (see the module docstring); ``folder`` None keeps it in memory only. ``computed`` counts the
    inferences actually run. ``use_masks``: give a mask-conditioned model each CT's vertebra mask
    from its label map (part of the cache key)."""

    #: images kept in memory (the last read)
    VOLUMES = 4

    def __init__(self, model, label_names: str = "verse", folder: str | Path | None = None, use_masks: bool = True):
        from gnnreg.models import file_digest

        self.model, self.label_names = model, label_names
        self.use_masks = bool(use_masks) and model.uses_mask
        self.folder = None if folder is None else Path(folder)
        from gnnreg.parts import spec

        config = json.dumps(dataclasses.asdict(model.config), sort_keys=True, default=str)
        fit = json.dumps([spec(model.module.surface_fit), spec(model.module.predicted_fit)], sort_keys=True,
                         default=str)
        self.model_id = hashlib.sha256(
            f"{CACHE_VERSION}|{file_digest(model.checkpoint)}|{config}|{fit}".encode()).hexdigest()
        self.memory: dict[str, object] = {}
        self.computed = 0
        self._digests: dict[tuple, str] = {}
        self._volumes: dict[str, object] = {}

    def _digest(self, path: Path) -> str:
        from gnnreg.models import file_digest

        stat = path.stat()
        key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
        if key not in self._digests:
            self._digests[key] = file_digest(path)
        return self._digests[key]

    def key(self, spec: CTSpec) -> str:
        parts = [self.model_id, self.label_names, "mask" if self.use_masks else "image", self._digest(spec.image),
                 "" if spec.labels is None else self._digest(spec.labels), spec.vertebra or "", spec.centre or ""]
        return hashlib.sha256("|".join(parts).encode()).hexdigest()

    def get(self, spec: CTSpec) -> Inferred:
        """The CT's volume and segmentation (from the cache when its content was seen)."""
        from data_modules.io import load_volume

        for p in (spec.image, spec.labels):
            if p is not None and not p.is_file():
                raise FileNotFoundError(f"{p}: not found")
        key = self.key(spec)
        stored = self.memory.get(key) or self._load(key)
        if stored is not None:
            self.memory[key] = stored
            return Inferred(self._volume(key, lambda: load_volume(spec.image)), *stored, True)
        from gnnreg.cli.options import _locate
        from gnnreg.registration.inference import segment

        volume, centre, how, mask = _locate(spec.image, spec.labels, spec.vertebra, spec.centre, self.label_names,
                                            "", self.model)
        seg = segment(self.model, volume, centre, mask if self.use_masks else None)
        self._volume(key, lambda: volume)
        self.computed += 1
        self.memory[key] = (seg, how)
        self._store(key, seg, how)
        return Inferred(volume, seg, how, False)

    def _volume(self, key: str, load):
        """The image of ``key``, from the few last read (a pair list reads each source many times)."""
        if key not in self._volumes:
            self._volumes[key] = load()
            while len(self._volumes) > self.VOLUMES:
                self._volumes.pop(next(iter(self._volumes)))
        return self._volumes[key]

    def _path(self, key: str) -> Path | None:
        return None if self.folder is None else self.folder / f"{key}.npz"

    def _load(self, key: str):
        from gnnreg.registration.inference import Segmentation

        path = self._path(key)
        if path is None or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                sub = z["subregion"]
                seg = Segmentation(z["verts_world"], z["faces"], None if sub.size == 0 else sub, z["centre"],
                                   z["crop_to_world"], z["seg_logits"], str(z["pose"]), str(z["mode"]),
                                   str(z["pose_stage"]) if "pose_stage" in z else "",
                                   float(z["mask_hu"]) if "mask_hu" in z else float("nan"))
                return seg, str(z["how"])
        except (OSError, KeyError, ValueError):
            return None  # an unreadable entry is recomputed

    def _store(self, key: str, seg, how: str) -> None:
        path = self._path(key)
        if path is None:
            return
        with atomic_write(path) as tmp:
            np.savez(tmp, verts_world=seg.verts_world, faces=seg.faces,
                     subregion=np.zeros(0) if seg.subregion is None else np.asarray(seg.subregion),
                     centre=seg.centre, crop_to_world=seg.crop_to_world, seg_logits=seg.seg_logits,
                     pose=np.str_(seg.pose), mode=np.str_(seg.mode), how=np.str_(how), mask_hu=seg.mask_hu,
                     pose_stage=np.str_(seg.pose_stage))


# ---------------------------------------------------------------------------------- carrying
def carry(points: np.ndarray, model, target_volume, target_seg, source_seg=None, margin_mm: float = 0.0):
    """The carried points and their flags (``outside_hull``, ``outside_image``: outside the target
    image grown by ``margin_mm``): :func:`gnnreg.registration.inference.carry_points` with the
    model's reference and Phi."""
    from gnnreg.registration.inference import carry_points, inside_image

    moved = carry_points(points, model.landmark_frame(), target_seg, source_seg, model.phi)
    flags = {"outside_hull": moved.outside_hull,
             "outside_image": ~inside_image(moved.points, target_volume, margin_mm)}
    return moved, flags


def transfer_summary(source: str, target: str, checkpoint, model, source_seg=None, target_seg=None) -> dict:
    """The provenance a transferred points file records (the markups' ``gnnreg`` block)."""
    summary = {"source": source, "target": target, "checkpoint": str(checkpoint),
               "method": "reference -> target" if source_seg is None else "source -> reference -> target (Sec. 2)",
               "interpolator": dataclasses.asdict(model.phi),
               "mode": {side: seg.mode for side, seg in (("source", source_seg), ("target", target_seg))
                        if seg is not None}}
    poses = {"target": getattr(target_seg, "pose", "")} | ({} if source_seg is None else {"source": source_seg.pose})
    if any(poses.values()):
        summary["pose_stage"] = poses
    return summary


def _check_inside(points, volume, points_path, image) -> None:
    from gnnreg.registration.inference import inside_image
    from gnnreg.registration.points_io import PointsFileError

    outside = ~inside_image(points.points, volume)
    if outside.any():
        names = [points.names[i] for i in np.flatnonzero(outside)]
        raise PointsFileError(points_path, f"{len(names)} point(s) lie outside the source image {image} "
                                           f"({', '.join(names[:10])}); are they in world mm RAS of that image?")


def _write_summary(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_write(path) as tmp:
        tmp.write_text(buf.getvalue())


def _error_text(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text if isinstance(exc, (ValueError, FileNotFoundError, OSError)) else f"{type(exc).__name__}: {text}"


@dataclass
class Job:
    """One carry: the points of ``source`` (a CT, or None for the reference frame) into ``target``."""

    source: CTSpec | None
    target: CTSpec
    points_path: Path
    out: Path
    qc: Path | None = None


def run_jobs(jobs: list[Job], model, cache: InferenceCache, checkpoint, margin_mm: float, summary_path: Path,
             desc: str = "transfer") -> tuple[list[dict], int]:
    """Run every job (failures recorded, not raised); write the summary table; (rows, failures)."""
    from gnnreg.progress import bar, say
    from gnnreg.registration.points_io import read_points, write_points

    rows, failures = [], 0
    points_cache: dict[Path, object] = {}
    warned: set[Path] = set()  # a CT whose pose stage found no plausible surface is said once, not per pair
    for job in bar(jobs, desc=desc, unit="target"):
        t0 = time.perf_counter()
        row = {"source": "reference" if job.source is None else job.source.name, "target": job.target.name}
        try:
            if job.points_path not in points_cache:
                points_cache[job.points_path] = read_points(job.points_path)
            points = points_cache[job.points_path]
            src = None
            if job.source is not None:
                src = cache.get(job.source)
                _check_inside(points, src.volume, job.points_path, job.source.image)
            tgt = cache.get(job.target)
            _warn_pose([(spec.image, entry.seg) for spec, entry in ((job.target, tgt), (job.source, src))
                        if entry is not None], warned)
            moved, flags = carry(points.points, model, tgt.volume, tgt.seg, None if src is None else src.seg,
                                 margin_mm)
            summary = transfer_summary(str(job.source.image) if src else "reference", str(job.target.image),
                                       checkpoint, model, None if src is None else src.seg, tgt.seg)
            write_points(job.out, points.moved(moved.points), flags, summary)
            if job.qc is not None:
                from gnnreg.qc import write_qc

                write_qc(job.qc, points, moved.points, flags, tgt.volume, tgt.seg,
                         None if src is None else src.volume, None if src is None else src.seg,
                         vertebra=job.target.vertebra or "", source_frame=None if src else model.landmark_frame(),
                         title=f"{row['source']} -> {row['target']}")
                row["qc"] = str(job.qc / "index.html")
            shift = np.linalg.norm(moved.points - points.points, axis=1)
            row |= {"status": "ok", "points": len(points), "mean_shift_mm": round(float(shift.mean()), 3),
                    "outside_hull": int(flags["outside_hull"].sum()),
                    "outside_image": int(flags["outside_image"].sum()), "output": str(job.out)}
            flagged = ", ".join(f"{int(v.sum())} {k}" for k, v in flags.items() if v.any())
            say(f"ok     {row['source']} -> {row['target']}: {len(points)} point(s), mean shift "
                f"{shift.mean():.1f} mm{'; flagged ' + flagged if flagged else ''}"
                f"{' (cached)' if tgt.cached else ''}")
        except Exception as exc:  # noqa: BLE001 -- one failing target is reported and skipped
            failures += 1
            row |= {"status": "failed", "error": _error_text(exc)}
            print(f"failed {row['source']} -> {row['target']}: {row['error']}", file=sys.stderr, flush=True)
        row["seconds"] = round(time.perf_counter() - t0, 3)
        rows.append(row)
    _write_summary(summary_path, rows)
    return rows, failures


def _suffix(points: Path) -> str:
    return ".mrk.json" if points.name.lower().endswith(".mrk.json") else ".csv"


def _status(rows: list[dict], failures: int, summary: Path, inferences: int) -> int:
    ok = len(rows) - failures
    print(f"{ok} of {len(rows)} succeeded, {failures} failed; {inferences} inference(s) run; summary {summary}")
    return min(failures, MAX_STATUS)


def transfer_many(args, model, source: CTSpec | None, targets: list[CTSpec]) -> int:
    """``gnnreg transfer --target LIST``: ``args.out`` is a folder receiving ``<target><suffix>``
    per target and ``summary.csv``; ``args.qc`` (optional) a folder receiving ``<target>/index.html``."""
    out: Path = args.out
    if out.suffix.lower() in (".csv", ".json"):
        raise ValueError(f"--out {out}: with a list of targets, --out names a folder")
    cache = InferenceCache(model, args.label_names, None if args.no_cache else args.cache_dir,
                           use_masks=not args.no_mask)
    if source is not None:  # a bad source is bad input for every target: one error, status 2
        from gnnreg.registration.points_io import read_points

        _check_inside(read_points(args.points), cache.get(source).volume, args.points, source.image)
    suffix = _suffix(args.points)
    jobs = [Job(source, t, args.points, out / f"{t.name}{suffix}", None if args.qc is None else args.qc / t.name)
            for t in targets]
    rows, failures = run_jobs(jobs, model, cache, args.checkpoint, args.image_margin_mm, out / "summary.csv")
    return _status(rows, failures, out / "summary.csv", cache.computed)


# ------------------------------------------------------------------------------- correspond
def correspond_parser() -> argparse.ArgumentParser:
    from gnnreg.cli.options import _cache_options, _model_options

    p = argparse.ArgumentParser(prog="gnnreg correspond",
                                description="carry each CT's points to every other CT of a list (all ordered "
                                            "pairs), each CT's inference computed once",
                                epilog=f"exit status: the number of failed pairs (at most {MAX_STATUS}); "
                                       "2 with one error line for bad arguments")
    _model_options(p)
    p.add_argument("--images", required=True, help="the CTs: a folder, a glob or a CSV (image,labels,vertebra"
                                                   "[,center][,points])")
    p.add_argument("--labels", type=Path, help="folder of the label maps (same file names), for a folder or glob")
    p.add_argument("--vertebra", help="the vertebra name, for a folder or glob")
    p.add_argument("--points", type=Path,
                   help="each CT's points: a folder with <image stem>.csv or .mrk.json (or the CSV list's points "
                        "column)")
    p.add_argument("--out", required=True, type=Path, help="output folder: <source>__<target>.csv, summary.csv")
    p.add_argument("--image-margin-mm", type=float, default=0.0)
    _cache_options(p)
    return p


def _points_of(spec: CTSpec, folder: Path | None) -> Path:
    if spec.points is not None:
        return spec.points
    if folder is None:
        raise ValueError("--points: give a folder of points files (or a points column in the CSV list)")
    for suffix in (".csv", ".mrk.json"):
        for stem in (spec.name, _image_stem(spec.image)):
            if (folder / f"{stem}{suffix}").is_file():
                return folder / f"{stem}{suffix}"
    return folder / f"{spec.name}.csv"  # missing: that source's pairs fail, naming it


def cmd_correspond(argv: list[str]) -> int:
    from gnnreg.cli.options import _glue, _load_model

    args = correspond_parser().parse_args(_glue(argv))
    if args.points is not None and not args.points.is_dir():
        raise ValueError(f"--points {args.points}: a folder of points files, one per CT")
    specs = read_list(args.images, args.labels, args.vertebra)
    if len(specs) < 2:
        raise ValueError(f"{args.images}: all pairs need at least two CTs")
    model = _load_model(args, labelled=all(s.labels is not None for s in specs))
    cache = InferenceCache(model, args.label_names, None if args.no_cache else args.cache_dir,
                           use_masks=not args.no_mask)
    jobs = []
    for s in specs:
        pts = _points_of(s, args.points)
        jobs += [Job(s, t, pts, args.out / f"{s.name}__{t.name}{_suffix(pts)}") for t in specs if t is not s]
    rows, failures = run_jobs(jobs, model, cache, args.checkpoint, args.image_margin_mm, args.out / "summary.csv",
                              desc="correspond")
    return _status(rows, failures, args.out / "summary.csv", cache.computed)
