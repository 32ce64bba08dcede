"""Real CT as a validation check (never as training data): a phantom-trained checkpoint applied to
the real lumbar vertebrae in ``../shared/data/real`` (TotalSegmentator L1-L5, TPTBox L3, the VerSe
mask; see each folder's ``SOURCE.md``).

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

Tracks. Every pair table keeps apart what sees only the CTs (the image-only track: Ours, Affine ICP
of the two U-Net masks' surfaces, NiftyReg) from what is given the vertebra masks (the given-mask
track: Ours with the given masks, Affine ICP of the two given masks' surfaces). Ours with the given
masks runs where the installed :func:`gnnreg.registration.inference.segment` takes a ``mask`` and the
checkpoint's model was trained to use one (its ``input_mode`` is not ``image``); otherwise its column
is ``-`` with a note. Centre alignment is the floor of both: the translation between the two given
masks' centroids (inter-level pairs) or between the two crop centres, where every method starts
(cross-patient pairs, whose cut vertebrae have biased centroids).

Inter-level pairs (TotalSegmentator L1 -> L2, ..., L4 -> L5 and TPTBox L3 -> TotalSegmentator L3):
TRE-pair (mm, mean over the 10 sub-region centroids) of Ours (pairwise through the reference,
Sec. 2), of Affine ICP of the two U-Net masks' surfaces and of the two given masks', of aligning
the two given masks' centroids, and, where the NiftyReg binaries are installed (``make
install-baselines``), of NiftyReg ``reg_f3d`` with SSD and with NMI between the two network crops
(centres aligned, :class:`gnnreg.baselines.methods.NiftyRegMethod`, as in the evaluation;
``--no-niftyreg`` leaves them out). Each vertebra's 10 target points are the centroids of its
ground-truth surface's vertices per sub-region, as for the phantoms; the labels come from the planes
that ``gnnreg subregions propose`` proposes (:func:`data_modules.subregion_planes.propose_labels`,
unreviewed) on every vertebra alike, so the pairs compare like with like.

Cross-patient pairs: every ordered pair of the same level in two patients (TotalSegmentator L1-L5,
TPTBox L2-L4, of which L2 and L4 are cut by the scan, and VerSe L1-L5, a mask without its CT), the
case the tool exists for: a plan carried from one patient's vertebra to the same vertebra of
another. The target points are anatomical landmarks that no sub-region proposal decides
(:mod:`data_modules.anatomical_landmarks`: vertebral-body centre, spinous-process tip, right and left
transverse-process tips) from the given masks; body centres from TotalSegmentator's vertebral-body
class, TPTBox's corpus sub-regions and VerSe's centroid file. A pair's TRE is the mean over the
landmarks both vertebrae hold. A vertebra the image border cuts keeps the landmarks the scan holds;
its crop is centred by :func:`gnnreg.registration.inference.vertebra_centre` where that accepts it,
else (:func:`visible_centre`) from its visible part and the reference's extent. Pairs with a vertebra
without a CT (VerSe) have only the given-mask track. The given masks' surfaces for Affine ICP are
the whole masks resampled to the checkpoint's spacing, as preparation makes ground truth.

Exits 0 with a note when the real data are absent.
"""

from __future__ import annotations

import argparse
import inspect
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
LUMBAR = ("L1", "L2", "L3", "L4", "L5")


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


#: the inter-level real pairs (source, target) as (case name, vertebra)
PAIRS = [(("TotalSegmentator", f"L{i}"), ("TotalSegmentator", f"L{i + 1}")) for i in range(1, 5)] + [
    (("TPTBox", "L3"), ("TotalSegmentator", "L3"))]


@dataclass
class RealVertebra:
    """One real vertebra: its ground-truth surface (world mm), target points, mask centroid, and
    the model's segmentations of it (image-only, and with the given mask where the model can)."""

    verts: np.ndarray
    normals: np.ndarray
    points: np.ndarray        # (10, 3) sub-region centroids, SUBREGIONS order
    centroid: np.ndarray      # of the given mask, world mm
    seg: object               # gnnreg.registration.inference.Segmentation
    unet_surface: tuple[np.ndarray, np.ndarray] | None  # the U-Net mask's (verts, normals), world mm
    item: dict | None = None  # the network crop (data_modules.dataset.crop_item), for the image baselines
    seg_mask: object = None   # the Segmentation with the given mask, or None


def input_mode(model) -> str:
    """What the checkpoint's network reads: ``image`` (the paper), ``image+mask`` or ``mask``."""
    return str(model.module.hparams.get("input_mode", "image"))


def given_mask_mode(model) -> str | None:
    """Why Ours cannot run with the given masks (this gnnreg's ``segment`` takes none, or the
    checkpoint's model reads the CT only), or None when it can."""
    from gnnreg.registration.inference import segment

    if "mask" not in inspect.signature(segment).parameters:
        return "this gnnreg's segment() takes no given mask"
    if not getattr(model, "uses_mask", input_mode(model) != "image"):
        return f"the checkpoint's model reads the CT only (input_mode {input_mode(model)!r})"
    return None


def image_mode(model) -> str | None:
    """Why Ours cannot run on the CT alone (a model that reads only masks), or None when it can."""
    mode = input_mode(model)
    return f"the checkpoint's model reads masks only (input_mode {mode!r})" if mode == "mask" else None


def segment_given_mask(model, image, centre: np.ndarray, mask) -> tuple[object, str]:
    """Ours with the given ``mask`` (a binary :class:`data_modules.io.Volume`; ``image`` None for a
    mask without its CT): the segmentation, or None and why it failed."""
    from data_modules.errors import DataError
    from gnnreg.registration.inference import segment

    try:
        return segment(model, image, centre, mask=mask), ""
    except (DataError, ValueError) as err:
        return None, str(err)


def evaluate_case(model, case: RealCase, vertebrae: dict | None = None) -> list[dict]:
    """One row per vertebra of ``case`` (see the module docstring); with ``vertebrae`` (a dict)
    also records each one's :class:`RealVertebra` there, keyed by (case name, vertebra)."""
    from data_modules.io import Volume, load_volume
    from data_modules.preprocess import prepare_case
    from gnnreg.evaluation.metrics import dice, point_set_assd
    from gnnreg.registration.inference import segment

    record = case_record(case)
    image, labels = load_volume(case.image), load_volume(case.labels, labels=True)
    with_masks = given_mask_mode(model) is None
    rows = []
    for sample in prepare_case(record, model.config.preprocess(), list(case.vertebrae)):
        seg = segment(model, image, sample.crop_centre)
        m = sample.margin
        truth = sample.mask[tuple(slice(m, m + c) for c in model.config.crop_size)] > 0
        if vertebrae is not None:
            vertebra = real_vertebra(model, labels, sample, seg)
            if with_masks:
                binary = Volume((labels.array == sample.label).astype(np.uint8), labels.affine, labels.path)
                vertebra.seg_mask = segment_given_mask(model, image, sample.crop_centre, binary)[0]
            vertebrae[(case.name, sample.vertebra)] = vertebra
        rows.append({
            "case": case.name, "vertebra": sample.vertebra,
            "unet_dice": dice(seg.seg_logits > 0, truth),
            "mesh_dice": dice(seg.mask(image) > 0, labels.array == sample.label),
            "assd_mm": point_set_assd(seg.verts_world, sample.verts),
            "cut": sample.cut_fraction,
        })
    return rows


def unet_surface(model, seg) -> tuple[np.ndarray, np.ndarray] | None:
    """The U-Net mask's surface of a segmentation: (verts, unit normals) in world mm, or None
    for an empty mask."""
    from gnnreg.mesh import frames
    from gnnreg.model.pose_stage import surface_from_logits

    cfg = model.config
    found = surface_from_logits(seg.seg_logits, cfg.crop_size, cfg.spacing)
    if found is None:
        return None
    m2w = seg.crop_to_world @ np.linalg.inv(frames.model_frame(cfg.crop_size, cfg.spacing))
    normals = found[1] @ m2w[:3, :3].T  # a similarity: normals rotate
    return frames.apply_affine(m2w, found[0]), normals / np.linalg.norm(normals, axis=1, keepdims=True)


def real_vertebra(model, labels, sample, seg) -> RealVertebra:
    """The ground truth and the model's outputs of one prepared real vertebra."""
    from data_modules.dataset import crop_item
    from data_modules.preprocess import SUBREGIONS, available_targets
    from data_modules.subregion_planes import propose_labels
    from gnnreg.mesh import frames

    mask = labels.array == sample.label
    name = f"{labels.path} {sample.vertebra}"
    targets = available_targets(sample.verts, propose_labels(mask, labels.affine, sample.verts, name))
    missing = [n for n in SUBREGIONS if n not in targets]
    if missing:
        raise ValueError(f"{name}: no vertices proposed for sub-regions {missing}")
    ijk = np.argwhere(mask)
    centroid = frames.apply_affine(labels.affine, ijk.mean(axis=0))
    cfg = model.config
    return RealVertebra(np.asarray(sample.verts, np.float64), np.asarray(sample.normals, np.float64),
                        np.stack([targets[n] for n in SUBREGIONS]), centroid, seg, unet_surface(model, seg),
                        crop_item(sample, cfg.crop_size, cfg.spacing))


def tre(mapped: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance (mm) between carried points and their true positions."""
    return float(np.linalg.norm(mapped - truth, axis=1).mean())


def ours_transfer(source, target, points: np.ndarray, phi=None) -> np.ndarray:
    """Ours: ``points`` carried from ``source``'s image to ``target``'s through the reference
    (Sec. 2; ``R = (v_t1, v_t2)``, the reference's own position cancels) with ``phi`` (default the
    paper's)."""
    from gnnreg.registration.correspondence import pairwise_through_reference
    from gnnreg.registration.phi import Phi

    zero = np.zeros_like(source.verts_world)
    src, dst = pairwise_through_reference(zero, source.verts_world, target.verts_world)
    return (phi or Phi())(src, dst, faces=source.faces)(points).points


def icp_transfer(source: tuple, target: tuple, points: np.ndarray) -> np.ndarray:
    """Affine ICP of the surface ``source`` (verts, normals) onto ``target``, applied to ``points``."""
    from gnnreg.mesh import frames, icp

    fit = icp.fit_pose(source[0], target[0], "affine", target_normals=target[1])
    return frames.apply_affine(fit.affine, points)


def pair_tre(vertebrae: dict, image_methods: tuple = (), phi=None) -> list[dict]:
    """TRE-pair (mm, mean over the sub-regions) of each method on each of :data:`PAIRS` present;
    ``image_methods``: pairwise :class:`gnnreg.registration.methods.RegistrationMethod` s run on
    the two network crops (a column each, under the method's ``name``); ``phi``: Ours' interpolator
    (the model's :class:`gnnreg.registration.phi.Phi`; default the paper's)."""
    rows = []
    for s_key, t_key in PAIRS:
        if s_key not in vertebrae or t_key not in vertebrae:
            continue
        s, t = vertebrae[s_key], vertebrae[t_key]
        row = {"pair": f"{s_key[0]} {s_key[1]} -> {t_key[0]} {t_key[1]}",
               "Ours": tre(ours_transfer(s.seg, t.seg, s.points, phi), t.points)}
        if s.unet_surface is not None and t.unet_surface is not None:
            row["Affine ICP"] = tre(icp_transfer(s.unet_surface, t.unet_surface, s.points), t.points)
        if s.seg_mask is not None and t.seg_mask is not None:
            row["Ours (given masks)"] = tre(ours_transfer(s.seg_mask, t.seg_mask, s.points, phi), t.points)
        row["Affine ICP (GT masks)"] = tre(icp_transfer((s.verts, s.normals), (t.verts, t.normals), s.points),
                                           t.points)
        row["centre alignment"] = tre(s.points + (t.centroid - s.centroid), t.points)
        for method in image_methods:
            row[method.name] = tre(method.pairwise(s.item, t.item)(s.points).points, t.points)
        rows.append(row)
    return rows


#: the inter-level table's columns: the image-only track, then the given-mask track, then the floor;
#: the image-only methods found in the rows (NiftyReg, Ours with other Phis) go after IMAGE_METHODS
IMAGE_METHODS = ("Ours", "Affine ICP")
MASK_METHODS = ("Ours (given masks)", "Affine ICP (GT masks)")
PAIR_METHODS = (*IMAGE_METHODS, *MASK_METHODS, "centre alignment")
#: the text columns a pair row may hold (not methods)
NOTE_COLUMNS = ("pair", "landmarks", "cut", "by landmark")


def format_pairs(rows: list[dict], methods: tuple | None = None, notes: tuple = ()) -> str:
    """A pair table: one row per pair (its ``notes`` columns, then a TRE per method, ``-`` where a
    method did not run), then the mean and the worst pair of each method (and, with a ``cut``
    column, the mean over the pairs it leaves empty). ``methods`` default:
    :data:`PAIR_METHODS` in track order with the rows' other methods among the image-only ones."""
    if methods is None:
        extra = [m for r in rows for m in r if m not in PAIR_METHODS and m not in NOTE_COLUMNS]
        methods = (*IMAGE_METHODS, *dict.fromkeys(extra), *MASK_METHODS, "centre alignment")
    methods = tuple(methods)
    head = ("pair", *notes, *methods)
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---|" * (len(head) - 1)]
    for r in rows:
        cells = [str(r.get(n) or "-") for n in ("pair", *notes)]
        cells += [f"{r[m]:.2f}" if m in r else "-" for m in methods]
        lines.append("| " + " | ".join(cells) + " |")
    summaries = [("mean", rows, np.mean), ("worst", rows, np.max)]
    uncut = [r for r in rows if not r.get("cut")]
    if "cut" in notes and len(uncut) < len(rows):
        summaries.append(("mean without cut vertebrae", uncut, np.mean))
    blank = [""] * len(notes)
    for label, subset, reduce in summaries if rows else ():
        values = [f"{reduce([r[m] for r in subset if m in r]):.2f}" if any(m in r for r in subset) else "-"
                  for m in methods]
        lines.append("| " + " | ".join([label, *blank, *values]) + " |")
    return "\n".join(lines)


def worst_pairs(rows: list[dict], methods: tuple) -> str:
    """One line naming each method's worst pair."""
    out = []
    for m in methods:
        ran = [r for r in rows if m in r]
        if ran:
            worst = max(ran, key=lambda r: r[m])
            out.append(f"{m}: {worst['pair']} ({worst[m]:.2f} mm)")
    return "worst pair: " + ("; ".join(out) if out else "-")


# ---------------------------------------------------------------------------- cross-patient pairs
@dataclass(frozen=True)
class RealPatient:
    """One patient of the cross-patient pairs: its label map (numbered by ``label_names``, a scheme
    of :data:`gnnreg.registration.inference.LABEL_NAMES`), its CT (None: the mask alone), and where
    its vertebral-body centres come from: the voxels of ``body_values`` in ``body_labels``, or a
    VerSe centroid JSON (``centroids``)."""

    name: str
    labels: Path
    label_names: str
    vertebrae: tuple[str, ...]
    image: Path | None = None
    body_labels: Path | None = None
    body_values: tuple[int, ...] = ()
    centroids: Path | None = None

    def files(self) -> list[Path]:
        return [p for p in (self.labels, self.image, self.body_labels, self.centroids) if p is not None]


def real_patients(root: Path = REAL) -> list[RealPatient]:
    """The patients of the cross-patient pairs whose files are present under ``root``."""
    ts, tpt, verse = root / "totalsegmentator", root / "tptbox", root / "verse"
    report = ts / "spine_report" / "example_ct_report"
    patients = [
        RealPatient("TotalSegmentator", report / "totalseg.nii.gz", "totalseg", LUMBAR, ts / "example_ct.nii.gz",
                    report / "totalseg_vertebrae_body.nii.gz", (1,)),  # 1: vertebrae_body (2: discs)
        RealPatient("TPTBox", tpt / "sub-ct_seg-vert_label-22_msk.nii.gz", "verse", ("L2", "L3", "L4"),
                    tpt / "sub-ct_label-22_ct.nii.gz", tpt / "sub-ct_seg-subreg_label-22_msk.nii.gz",
                    (49, 50)),  # Vertebra_Corpus_border, Vertebra_Corpus
        RealPatient("VerSe", verse / "sub-verse004_seg-vert_msk.nii.gz", "verse", LUMBAR,
                    centroids=verse / "sub-verse004_seg-subreg_ctd.json"),
    ]
    return [p for p in patients if all(f.is_file() for f in p.files())]


def patient_landmarks(patient: RealPatient, labels=None) -> dict[str, object]:
    """Vertebra name -> :class:`data_modules.anatomical_landmarks.VertebraLandmarks` of each of the
    patient's vertebrae present in its label map (``labels``: the loaded map, else read)."""
    from data_modules.anatomical_landmarks import vertebra_landmarks
    from data_modules.datasets.verse import read_verse_centroids
    from data_modules.io import load_volume
    from data_modules.preprocess import check_pair
    from gnnreg.registration.inference import vertebra_label

    labels = load_volume(patient.labels, labels=True) if labels is None else labels
    body = centroids = None
    if patient.body_labels is not None:
        body = load_volume(patient.body_labels, labels=True)
        check_pair(labels, body)
        body = np.isin(body.array, patient.body_values)
    if patient.centroids is not None:
        centroids = read_verse_centroids(patient.centroids, labels.affine, labels.array.shape)
    out = {}
    for name in patient.vertebrae:
        mask = labels.array == vertebra_label(name, patient.label_names)
        if not mask.any():
            continue
        given = {"body_centre": centroids[name]} if centroids and name in centroids else {"body_mask": body}
        out[name] = vertebra_landmarks(mask, labels.affine, **given)
    return out


def visible_centre(mask: np.ndarray, affine: np.ndarray, landmarks, extent: np.ndarray) -> np.ndarray:
    """A crop centre (world mm) for a vertebra the image border cuts: its visible bounding box's
    centre, except along a world axis cut on one side (the visible end plus half ``extent``, the
    reference's size along it) or on both (the body centre, ``landmarks.origin``)."""
    from data_modules.anatomical_landmarks import SIDES
    from gnnreg.mesh import frames

    world = frames.apply_affine(affine, np.argwhere(mask).astype(np.float64))
    lo, hi = world.min(axis=0), world.max(axis=0)
    centre = (lo + hi) / 2.0
    for axis in range(3):
        low, high = (SIDES[(axis, sign)] in landmarks.cut_sides for sign in (-1, 1))
        if low and high:
            centre[axis] = landmarks.origin[axis]
        elif high:
            centre[axis] = lo[axis] + extent[axis] / 2.0
        elif low:
            centre[axis] = hi[axis] - extent[axis] / 2.0
    return centre


def given_surface(binary, cfg) -> tuple[np.ndarray, np.ndarray]:
    """The given mask's surface (verts, unit normals; world mm) as preparation makes ground truth:
    the whole mask resampled (linear, > 0.5) to the checkpoint's spacing on a RAS grid around it,
    marching cubes and the preprocessing's smoothing."""
    from data_modules.preprocess import crop_grid, resample_to_grid
    from gnnreg.mesh import frames
    from gnnreg.mesh.surface import mask_to_mesh

    world = frames.apply_affine(binary.affine, np.argwhere(binary.array > 0).astype(np.float64))
    lo, hi = world.min(axis=0), world.max(axis=0)
    shape = tuple(int(np.ceil(d / cfg.spacing)) + 4 for d in hi - lo)
    grid = crop_grid((lo + hi) / 2.0, shape, cfg.spacing)
    mask = resample_to_grid(binary, grid, shape, order=1) > 0.5
    mesh = mask_to_mesh(mask, grid, smoothing_iterations=cfg.preprocess().mesh_smoothing, name="given mask")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.vertex_normals, np.float64)


@dataclass
class PatientVertebra:
    """One vertebra of the cross-patient pairs: its landmarks, crop centre (and how it was found),
    the given mask's surface, and the model's outputs (None where that mode did not run)."""

    landmarks: object          # data_modules.anatomical_landmarks.VertebraLandmarks
    centre: np.ndarray         # the crop centre, world mm
    surface: tuple[np.ndarray, np.ndarray]
    centre_note: str = ""
    ct: bool = False           # whether the patient has a CT
    seg: object = None         # Ours on the CT alone
    unet_surface: tuple[np.ndarray, np.ndarray] | None = None
    item: dict | None = None   # the network crop, for the image baselines
    seg_mask: object = None    # Ours with the given mask
    notes: list[str] = field(default_factory=list)


def crop_centre(model, labels, patient: RealPatient, name: str, landmarks) -> tuple[np.ndarray, str]:
    """The crop centre of a vertebra as ``transfer`` finds it (``vertebra_centre``, given the
    reference's extent where it takes one), or, for a cut vertebra that the installed
    ``vertebra_centre`` refuses, :func:`visible_centre`; with a note saying which."""
    from data_modules.errors import DataError
    from gnnreg.registration.inference import vertebra_centre, vertebra_label

    extent = np.ptp(model.reference.verts_world, axis=0)
    prior = {"extent_mm": extent} if "extent_mm" in inspect.signature(vertebra_centre).parameters else {}
    try:
        centre = vertebra_centre(labels, name, patient.label_names, model.config.crop_centre, **prior)
        return centre, "vertebra_centre, completing the cut vertebra" if landmarks.cut_sides else ""
    except DataError:
        if not landmarks.cut_sides:
            raise
    mask = labels.array == vertebra_label(name, patient.label_names)
    return visible_centre(mask, labels.affine, landmarks, extent), "from its visible part and the reference's extent"


def patient_vertebrae(model, patient: RealPatient) -> dict[str, PatientVertebra]:
    """Every vertebra of ``patient`` that holds a landmark, with Ours run in the modes the model
    and the patient's data allow (the CT alone; the given mask, with the CT where there is one)."""
    import torch

    from data_modules.hu import detect_hu_offset
    from data_modules.io import Volume, load_volume
    from data_modules.preprocess import check_pair
    from gnnreg.registration.inference import prepare_crop, segment, vertebra_label

    labels = load_volume(patient.labels, labels=True)
    image = None
    if patient.image is not None:
        image = load_volume(patient.image)
        check_pair(image, labels)
        offset = detect_hu_offset(image.array)
        if offset:
            image = Volume(image.array + np.float32(offset), image.affine, image.path)
    with_masks, image_only = given_mask_mode(model) is None, image is not None and image_mode(model) is None
    out = {}
    for name, landmarks in patient_landmarks(patient, labels).items():
        if not landmarks.points:
            continue
        binary = Volume((labels.array == vertebra_label(name, patient.label_names)).astype(np.uint8),
                        labels.affine, labels.path)
        centre, note = crop_centre(model, labels, patient, name, landmarks)
        v = PatientVertebra(landmarks, centre, given_surface(binary, model.config), note, image is not None)
        if image_only:
            v.seg = segment(model, image, centre)
            v.unet_surface = unet_surface(model, v.seg)
            crop, crop_to_world = prepare_crop(image, centre, model.config)
            v.item = {"image": torch.from_numpy(crop)[None], "crop_to_world": crop_to_world}
        if with_masks:
            v.seg_mask, why = segment_given_mask(model, image, centre, binary)
            if why:
                v.notes.append(f"Ours with the given mask failed: {why}")
        out[name] = v
    return out


def cross_pairs(keys) -> list[tuple]:
    """Every ordered pair (source, target) of (patient, vertebra) keys of the same vertebra in two
    patients, by level (in :data:`LUMBAR` order), then source, then target, in ``keys``' order."""
    keys = list(keys)
    level = {k: LUMBAR.index(k[1]) if k[1] in LUMBAR else len(LUMBAR) for k in keys}
    return sorted(((s, t) for s in keys for t in keys if s[0] != t[0] and s[1] == t[1]),
                  key=lambda p: (level[p[0]], keys.index(p[0]), keys.index(p[1])))


#: the cross-patient tables' columns
IMAGE_TRACK = ("Ours", "Affine ICP (U-Net masks)", "NiftyReg-NMI", "NiftyReg-SSD", "centre alignment")
MASK_TRACK = ("Ours (given masks)", "Affine ICP (given masks)", "centre alignment")
#: a landmark's letter in the tables
LANDMARK_LETTERS = {"body centre": "B", "spinous tip": "S", "right TP tip": "R", "left TP tip": "L"}


def cross_pair_tre(vertebrae: dict, image_methods: tuple = (), phi=None) -> tuple[list[dict], list[dict]]:
    """The image-only and the given-mask rows of every :func:`cross_pairs` pair of ``vertebrae``
    ((patient, vertebra) -> :class:`PatientVertebra`): TRE (mm, mean over the landmarks both
    hold) per method, and under ``"by landmark"`` each method's error per landmark; a pair without
    a common landmark has no row. Image-only rows only where both vertebrae were segmented from
    their CTs; ``image_methods`` run on the two network crops."""
    from data_modules.anatomical_landmarks import LANDMARKS

    image_rows, mask_rows = [], []
    for s_key, t_key in cross_pairs(vertebrae):
        s, t = vertebrae[s_key], vertebrae[t_key]
        names = [n for n in LANDMARKS if n in s.landmarks.points and n in t.landmarks.points]
        if not names:
            continue
        src = np.stack([s.landmarks.points[n] for n in names])
        dst = np.stack([t.landmarks.points[n] for n in names])
        cut = [f"{k[0]} {k[1]} {''.join(v.landmarks.cut_sides)}" for k, v in ((s_key, s), (t_key, t))
               if v.landmarks.cut_sides]
        head = {"pair": f"{s_key[0]} {s_key[1]} -> {t_key[0]} {t_key[1]}",
                "landmarks": "".join(LANDMARK_LETTERS[n] for n in names), "cut": ", ".join(cut)}
        mapped = {"centre alignment": src + (t.centre - s.centre),
                  "Affine ICP (given masks)": icp_transfer(s.surface, t.surface, src)}
        if s.seg_mask is not None and t.seg_mask is not None:
            mapped["Ours (given masks)"] = ours_transfer(s.seg_mask, t.seg_mask, src, phi)
        mask_rows.append(landmark_row(head, names, mapped, dst))
        if s.seg is None or t.seg is None:
            continue
        mapped = {"centre alignment": mapped["centre alignment"], "Ours": ours_transfer(s.seg, t.seg, src, phi)}
        if s.unet_surface is not None and t.unet_surface is not None:
            mapped["Affine ICP (U-Net masks)"] = icp_transfer(s.unet_surface, t.unet_surface, src)
        for method in image_methods:
            mapped[method.name] = method.pairwise(s.item, t.item)(src).points
        image_rows.append(landmark_row(head, names, mapped, dst))
    return image_rows, mask_rows


def same_pairs(image_rows: list[dict], mask_rows: list[dict]) -> str:
    """The two tracks on the pairs they share (both vertebrae with a CT), so that Ours with the
    given masks meets NiftyReg on the same pairs: each method's mean TRE (mm) over them."""
    shared = {r["pair"]: r for r in image_rows}
    rows = [(shared[m["pair"]], m) for m in mask_rows if m["pair"] in shared]
    if not rows:
        return ""
    cells = []
    for method in dict.fromkeys([*MASK_TRACK, *IMAGE_TRACK]):
        values = [(given if method in given else image).get(method) for image, given in rows]
        if all(v is not None for v in values):
            cells.append(f"{method} {np.mean(values):.2f}")
    return f"On the {len(rows)} pairs of both tracks (both vertebrae with a CT), mean TRE (mm): " + "; ".join(cells)


def landmark_row(head: dict, names: list[str], mapped: dict, truth: np.ndarray) -> dict:
    """A pair row: ``head``'s notes, each method's TRE (mm) from its ``mapped`` points, and under
    ``"by landmark"`` each method's error per landmark ``names``."""
    errors = {m: np.linalg.norm(p - truth, axis=1) for m, p in mapped.items()}
    return {**head, **{m: float(e.mean()) for m, e in errors.items()},
            "by landmark": {m: dict(zip(names, e.tolist(), strict=True)) for m, e in errors.items()}}


def format_by_landmark(rows: list[dict], methods: tuple) -> str:
    """Each method's mean error (mm) per landmark over the pairs that hold it."""
    from data_modules.anatomical_landmarks import LANDMARKS

    lines = ["| landmark | pairs | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for name in LANDMARKS:
        held = [r["by landmark"] for r in rows if name in next(iter(r["by landmark"].values()))]
        if not held:
            continue
        cells = [f"{np.mean([h[m][name] for h in held if m in h]):.2f}" if any(m in h for h in held) else "-"
                 for m in methods]
        lines.append(f"| {name} | {len(held)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def landmark_reach(points: dict[str, np.ndarray], surface: tuple[np.ndarray, np.ndarray] | None) -> str:
    """How far (mm) each landmark lies from a mask's surface (its nearest vertex), by letter, e.g.
    ``"B 1, S 4, R 17"``; ``"-"`` without a surface. A landmark the U-Net's mask does not reach
    (a process tip it did not segment) reads tens of mm; the given mask's own surface gives the
    floor (the landmark's depth below it, a few mm)."""
    from scipy.spatial import cKDTree

    if surface is None or not points:
        return "-"
    tree = cKDTree(surface[0])
    return ", ".join(f"{LANDMARK_LETTERS[n]} {tree.query(p)[0]:.0f}" for n, p in points.items())


def format_vertebrae(vertebrae: dict) -> str:
    """The cross-patient vertebrae: CT or not, sides cut by the image border, landmarks held and
    those left out (why), how the crop centre was found, the modes Ours ran in, and how far each
    landmark lies from the given mask's and from the U-Net's mask's surface (:func:`landmark_reach`)."""
    lines = ["| patient | vertebra | CT | cut by the image border | landmarks | left out | crop centre | Ours ran "
             "| landmarks to the given mask (mm) | to the U-Net's mask (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for (patient, name), v in vertebrae.items():
        lm = v.landmarks
        held = "".join(LANDMARK_LETTERS[n] for n in lm.points)
        left = "; ".join(f"{n}: {why}" for n, why in lm.missing.items()) or "-"
        modes = [getattr(seg, "mode", default) for seg, default in ((v.seg, "image"), (v.seg_mask, "with mask"))
                 if seg is not None]
        lines.append(f"| {patient} | {name} | {'yes' if v.ct else 'no'} | "
                     f"{''.join(lm.cut_sides) or '-'} | {held} | {left} | {v.centre_note or 'vertebra_centre'} | "
                     f"{', '.join(modes) or '-'} | {landmark_reach(lm.points, v.surface)} | "
                     f"{landmark_reach(lm.points, v.unet_surface)} |")
    notes = [f"{patient} {name}: {n}" for (patient, name), v in vertebrae.items() for n in v.notes]
    return "\n".join(lines + notes)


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
                   help="also Ours with the thin-plate Phi at each of these smoothings (a column each, "
                        "inter-level pairs)")
    p.add_argument("--tangential-weight", type=float, default=1.0,
                   help="those columns' tangential weight (gnnreg.registration.thin_plate; default 1)")
    p.add_argument("--centres", type=int, default=0, help="those columns' kernel centres (default 0: all)")
    p.add_argument("--inverse-consistent", action="store_true", help="those columns' Phi inverse-consistent")
    p.add_argument("--surface-fit", nargs="+", metavar="FIELD=VALUE", default=None,
                   help="with the given masks, fit Ours' mesh onto the mask this way instead of the checkpoint's "
                        "own setting (gnnreg.model.surface_fit.SurfaceFit fields; iterations=0: off)")
    p.add_argument("--predicted-fit", nargs="+", metavar="FIELD=VALUE", default=None,
                   help="image only, fit Ours' mesh onto the U-Net's mask this way instead of the checkpoint's own "
                        "setting (gnnreg.model.surface_fit.SurfaceFit fields over its own, e.g. grow_to=0.3)")
    args = p.parse_args(argv)
    cases, patients = real_cases(args.real), real_patients(args.real)
    if not cases and not patients:
        print(f"skipped: no real CTs under {args.real}")
        return 0
    from gnnreg.model.surface_fit import SurfaceFit
    from gnnreg.parts import from_fields
    from gnnreg.registration.inference import load_model
    from gnnreg.registration.phi import Phi

    model = load_model(args.checkpoint)
    if args.surface_fit is not None:
        model.module.surface_fit = from_fields(SurfaceFit, args.surface_fit)
    if args.predicted_fit is not None:
        model.module.predicted_fit = from_fields(SurfaceFit, args.predicted_fit, base=model.module.predicted_fit)
    cfg = model.config
    print(f"{args.checkpoint}: {cfg.spacing} mm, crop {'x'.join(map(str, cfg.crop_size))} voxels, "
          f"centred on the {cfg.crop_centre}; preprocessing from {cfg.source}")
    print(f"Ours' Phi: {model.phi}")
    print(f"Ours' fit onto a given mask: {model.module.surface_fit}")
    print(f"Ours' fit onto the U-Net's mask: {model.module.predicted_fit}")
    no_masks = given_mask_mode(model)
    if no_masks:
        print(f"Ours (given masks): not run, {no_masks}")
    methods = () if args.no_niftyreg else niftyreg_methods(args.threads)
    vertebrae: dict = {}
    rows = [row for case in cases for row in evaluate_case(model, case, vertebrae)]
    if rows:
        print(format_table(rows))
        print("\nInter-level pairs, TRE-pair (mm, mean of the 10 sub-region centroids; proposed sub-region "
              "labels).\nTracks: image-only = Ours, Affine ICP (of the U-Net masks), NiftyReg, Ours with other "
              "Phis; given-mask = Ours (given masks), Affine ICP (GT masks); centre alignment (of the given "
              "masks' centroids) is the floor.")
        rows = pair_tre(vertebrae, methods, model.phi)
        for smoothing in args.smoothing:
            phi = Phi("thin_plate", smoothing, args.tangential_weight, args.centres, args.inverse_consistent)
            for row, other in zip(rows, pair_tre(vertebrae, (), phi), strict=True):
                row[f"Ours, thin-plate s={smoothing:g} w_t={phi.tangential_weight:g} centres={phi.centres}"
                    + (" inverse-consistent" if phi.inverse_consistent else "")] = other["Ours"]
        print(format_pairs(rows))
    if patients:
        print("\nCross-patient pairs (the same level in two patients, both directions): TRE (mm, mean over "
              "the anatomical landmarks both vertebrae hold: B body centre, S spinous tip, R/L right/left "
              "transverse-process tip); cut: a vertebra of the pair and the sides (R L A P S I) where the "
              "image border cuts it.")
        cross = {(patient.name, name): v for patient in patients
                 for name, v in patient_vertebrae(model, patient).items()}
        print(format_vertebrae(cross))
        image_rows, mask_rows = cross_pair_tre(cross, methods, model.phi)
        for title, track, track_rows in (("Image-only track (both vertebrae with their CTs)", IMAGE_TRACK,
                                          image_rows),
                                         ("Given-mask track (every pair)", MASK_TRACK, mask_rows)):
            track = tuple(m for m in track if not m.startswith("NiftyReg") or any(m in r for r in track_rows))
            print(f"\n{title}; centre alignment: of the two crop centres")
            print(format_pairs(track_rows, track, ("landmarks", "cut")))
            print(worst_pairs(track_rows, track))
            print(format_by_landmark(track_rows, track))
        line = same_pairs(image_rows, mask_rows)
        if line:
            print(f"\n{line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
