"""A trained model on an arbitrary CT: the crop preprocessing makes, the network, and the results
in world millimetres of the user's ORIGINAL image (the rule for everything that leaves
the project).

Crop. Exactly what :func:`data_modules.preprocess.prepare_case` plus the evaluation crop of
:func:`data_modules.dataset.crop_item` give a network: a RAS-aligned isotropic grid of the
checkpoint's ``spacing_mm`` and ``crop_size`` centred on the vertebra (its label voxels' bounding-box
centre or centroid, as the model's data were centred, or a world point the user gives), sampled from
the source in one interpolation (any orientation, spacing or oblique direction cosines), padded by
``margin`` voxels and cut back as the dataset does (so a cubic ``image_order`` prefilters the same
block), HU clipped to ``hu_window`` and scaled to [0, 1]. The checkpoint stores spacing and crop
size; the HU window, interpolation order, margin and crop centre belong to the data config, so they
are read from the run folder's ``config.yaml`` next to the checkpoint (``<run>/checkpoints/x.ckpt``
-> ``<run>/config.yaml``) when it is there, else :class:`~data_modules.preprocess.PreprocessConfig`'s
defaults; explicit arguments override both. A run config without ``crop_centre`` predates that key,
when crops were centred on the centroid.

Mask. The predicted vertebra mask is the deformed reference mesh voxelised DIRECTLY on the
original image grid (:func:`mesh_mask`: a voxel is in the mask when its centre lies inside the
closed surface, ray parity along the grid's last axis, which an affine map preserves). No mask is
resampled, so there is no second interpolation and no choice between nearest and linear: each
original voxel gets the exact inside/outside answer of the predicted surface.

Points. The model's Phi (:mod:`gnnreg.registration.phi`: the paper's piecewise linear interpolator,
or the smoothing thin-plate spline) over the paper's correspondences (Sec. 2,
:mod:`gnnreg.registration.correspondence`):
reference -> image ``(v_ref, v_ref + d)``, image 1 -> image 2 through the reference
``(v_t1, v_t1 - d_t1 + d_t2)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from data_modules.datasets.totalseg import TOTALSEG_V1_SPINE, TOTALSEG_V2_SPINE
from data_modules.errors import DataError
from data_modules.io import Volume
from data_modules.preprocess import (
    FieldOfViewCut,
    PreprocessConfig,
    completed_centre,
    crop_centre_world,
    crop_grid,
    hu_of,
    normalise_hu,
    resample_to_grid,
    scan_coverage,
)
from data_modules.records import VERSE_LABELS
from gnnreg.mesh import frames
from gnnreg.mesh.voxelize import mesh_to_mask
from gnnreg.registration.checkpoint import load_module
from gnnreg.registration.correspondence import pairwise_through_reference, reference_to_target
from gnnreg.registration.interpolator import TransferResult
from gnnreg.registration.phi import Phi

__all__ = ["LABEL_NAMES", "InferenceConfig", "LocatedVertebra", "Segmentation", "TrainedModel", "carry_points",
           "inside_image", "load_model", "locate_vertebra", "mesh_mask", "prepare_crop", "segment",
           "vertebra_centre", "vertebra_label"]

#: vertebra numbering schemes of label maps: VerSe/TPTBox (the project's default) and
#: TotalSegmentator's "total" class map (v2; v1)
LABEL_NAMES: dict[str, dict[int, str]] = {"verse": VERSE_LABELS, "totalseg": TOTALSEG_V2_SPINE,
                                          "totalseg-v1": TOTALSEG_V1_SPINE}
_DEFAULTS = PreprocessConfig()
#: (prefix, suffix) of OpenBLAS's thread-count functions: numpy's and scipy's wheels, plain builds


@dataclass(frozen=True)
class InferenceConfig:
    """How an image is turned into the network's input (see the module docstring)."""

    spacing: float
    crop_size: tuple[int, int, int]
    hu_window: tuple[float, float] = _DEFAULTS.hu_window
    image_order: int = _DEFAULTS.image_order
    margin: int = _DEFAULTS.margin
    #: added to the stored intensities to obtain HU (0: the CT is in HU)
    hu_offset: float = 0.0
    #: where hu_window/image_order/margin/crop_centre came from ("run config <path>" or "defaults")
    source: str = "defaults"
    #: how the model's crops were centred on a vertebra ("bbox" or "centroid")
    crop_centre: str = _DEFAULTS.crop_centre

    def preprocess(self) -> PreprocessConfig:
        """The preprocessing that prepares ground truth exactly as the model's data were."""
        return PreprocessConfig(spacing=self.spacing, crop_size=self.crop_size, margin=self.margin,
                                hu_window=self.hu_window, image_order=self.image_order,
                                crop_centre=self.crop_centre)


@dataclass
class TrainedModel:
    """A checkpoint's module (eval mode) and the preprocessing its data used."""

    module: torch.nn.Module
    config: InferenceConfig
    checkpoint: Path
    _landmark_frame: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def reference(self):
        return self.module.reference

    def landmark_frame(self) -> np.ndarray:
        """World vertices that carry the reference's own points (the module's ``reference_landmarks``),
        computed once per loaded model: with ``reference_landmarks: image`` it is a forward pass."""
        if self._landmark_frame is None:
            frame = getattr(self.module, "landmark_frame", None)
            self._landmark_frame = self.module.reference.verts_world if frame is None else frame()
        return self._landmark_frame

    @property
    def uses_mask(self) -> bool:
        """Whether the model takes a given vertebra mask (its ``input_mode``)."""
        return bool(getattr(self.module, "uses_mask", False))

    def vertebra_extent(self) -> np.ndarray:
        """The reference vertebra's world extent (R, A, S mm): the prior that places the crop of a
        vertebra the image border cuts."""
        verts = np.asarray(self.module.reference.verts_world, dtype=np.float64)
        return verts.max(axis=0) - verts.min(axis=0)

    @property
    def phi(self) -> Phi:
        """The module's ``Phi`` (its ``interpolator``; the paper's piecewise linear one if it has none)."""
        return getattr(self.module, "phi", None) or Phi()


def _run_data_settings(checkpoint: Path, spacing: float) -> tuple[dict, str]:
    """hu_window / image_order / margin from the run folder's config.yaml, if it is there and
    describes data at the checkpoint's spacing."""
    import yaml

    for config in (checkpoint.parent / "config.yaml", checkpoint.parent.parent / "config.yaml"):
        if not config.is_file():
            continue
        try:
            data = (yaml.safe_load(config.read_text()) or {}).get("data") or {}
        except (yaml.YAMLError, OSError, AttributeError):
            continue
        data = data.get("init_args", data) if isinstance(data, dict) else {}
        if not isinstance(data, dict) or abs(float(data.get("spacing", spacing)) - spacing) > 1e-9:
            continue
        keys = {k: data[k] for k in ("hu_window", "image_order", "margin") if data.get(k) is not None}
        keys["crop_centre"] = data.get("crop_centre") or "centroid"  # runs before the key: centroid
        return keys, f"run config {config}"
    return {}, "defaults"


def load_model(checkpoint: str | Path, *, hu_window=None, image_order: int | None = None, margin: int | None = None,
               hu_offset: float = 0.0, device: str = "cpu") -> TrainedModel:
    """Rebuild a trained model from its checkpoint (:func:`gnnreg.registration.checkpoint.load_module`)
    and settle its preprocessing; raises ``ValueError``/``FileNotFoundError`` naming the file."""
    checkpoint = Path(checkpoint)
    module = load_module(checkpoint)
    ref = getattr(module, "reference", None)
    if ref is None or ref.verts_world is None:
        raise ValueError(f"{checkpoint}: checkpoint holds no reference mesh in world mm (not a gnnreg GNN model)")
    if getattr(module, "crop_size", None) is None or getattr(module.hparams, "spacing_mm", None) is None:
        raise ValueError(f"{checkpoint}: checkpoint records no crop size / spacing (not a trained gnnreg model)")
    spacing = float(module.hparams.spacing_mm)
    found, source = _run_data_settings(checkpoint, spacing)
    chosen = {"hu_window": hu_window, "image_order": image_order, "margin": margin}
    settings = {k: found.get(k, getattr(_DEFAULTS, k)) if v is None else v for k, v in chosen.items()}
    lo, hi = (float(h) for h in settings["hu_window"])
    if not hi > lo:
        raise ValueError(f"hu_window: the upper bound must exceed the lower one, got ({lo}, {hi})")
    if int(settings["image_order"]) not in range(6) or int(settings["margin"]) < 0:
        raise ValueError(f"image_order must be 0..5 and margin >= 0, got {settings['image_order']}, "
                         f"{settings['margin']}")
    if any(v is not None for v in chosen.values()):
        source = f"{source} + overrides"
    config = InferenceConfig(spacing, tuple(int(c) for c in module.crop_size), (lo, hi),
                             int(settings["image_order"]), int(settings["margin"]), float(hu_offset), source,
                             str(found.get("crop_centre", _DEFAULTS.crop_centre)))
    module = module.to(device).eval()
    module.reference.to(device)
    return TrainedModel(module, config, checkpoint)


# ----------------------------------------------------------------------------------- the crop
def vertebra_label(vertebra: str, label_names: str = "verse") -> int:
    """The label value of a vertebra name in a numbering scheme of :data:`LABEL_NAMES`;
    ``ValueError`` for an unknown scheme or name."""
    try:
        names = LABEL_NAMES[label_names]
    except KeyError:
        raise ValueError(f"label names {label_names!r}: unknown scheme (known: {sorted(LABEL_NAMES)})") from None
    for value, name in names.items():
        if name == vertebra:
            return value
    raise ValueError(f"vertebra {vertebra!r}: not a vertebra name of the {label_names} labels "
                     f"(known: {', '.join(names.values())})")


@dataclass
class LocatedVertebra:
    """A vertebra found in a label map: its crop centre (world mm), its binary mask on the label
    map's grid, and how the image border cuts it (``None``: it does not)."""

    centre: np.ndarray
    mask: Volume
    cut: FieldOfViewCut | None = None


#: the U-Net's mask of a vertebra lies on bone: its median CT value is above water's (cancellous
#: bone reads 40-300 HU on real CTs, fat and air below 0), else the segmentation is warned about
BONE_EVIDENCE_HU = 0.0
#: a vertebra the image border cuts is refused beyond this estimated fraction of its bounding box
#: outside the image: too little of it is there to place the reference
MAX_OUTSIDE_FRACTION = 0.5


def locate_vertebra(labels: Volume, vertebra: str, label_names: str = "verse", crop_centre: str = "bbox",
                    extent_mm=None, max_outside: float = MAX_OUTSIDE_FRACTION) -> LocatedVertebra:
    """Find ``vertebra`` in a label map, centred as preprocessing centres its crops
    (``crop_centre``: its voxels' bounding-box centre or centroid,
    :func:`data_modules.preprocess.crop_centre_world`). A vertebra the image border cuts is
    accepted with one warning naming the file, the vertebra, the sides and the fraction of its
    bounding box outside the image; its centre is completed from the visible part and
    ``extent_mm`` (the model's reference vertebra, :func:`data_modules.preprocess.completed_centre`).
    Raises ``ValueError`` for an unknown name and :class:`DataError` (naming the label file) for
    an absent vertebra or one more than ``max_outside`` outside the image."""
    import logging

    value = vertebra_label(vertebra, label_names)
    mask = labels.array == value
    if not mask.any():
        raise DataError(labels.path, f"vertebra {vertebra} (label {value}) is absent from the label map")
    binary = Volume(mask.astype(np.uint8), labels.affine, labels.path)
    cut = completed_centre(labels.affine, mask, _DEFAULTS.vertebra_extent_mm if extent_mm is None else extent_mm,
                           crop_centre)
    if cut is None:
        return LocatedVertebra(crop_centre_world(labels.affine, np.argwhere(mask), crop_centre), binary)
    if cut.outside_fraction > max_outside:
        raise DataError(labels.path, f"vertebra {vertebra} is cut off by the image border (about "
                                     f"{cut.outside_fraction:.0%} of its bounding box lies outside the image, "
                                     f"more than {max_outside:.0%})")
    logging.getLogger(__name__).warning(cut.describe(labels.path, vertebra))
    return LocatedVertebra(cut.centre, binary, cut)


def vertebra_centre(labels: Volume, vertebra: str, label_names: str = "verse", crop_centre: str = "bbox",
                    extent_mm=None) -> np.ndarray:
    """World centre (mm RAS) of ``vertebra`` in a label map (:func:`locate_vertebra`'s)."""
    return locate_vertebra(labels, vertebra, label_names, crop_centre, extent_mm).centre


def inside_image(points: np.ndarray, volume: Volume, margin_mm: float = 0.0) -> np.ndarray:
    """(N,) True where a world point lies inside the image's field of view (the union of its voxel
    boxes, i.e. voxel coordinates in [-0.5, n - 0.5]) grown by ``margin_mm``."""
    vox = frames.world_to_voxel(volume.affine, np.asarray(points, dtype=np.float64).reshape(-1, 3))
    slack = 0.5 + margin_mm / frames.voxel_spacing(volume.affine)
    shape = np.asarray(volume.array.shape)
    return np.all((vox >= -slack) & (vox <= shape - 1 + slack), axis=1)


def prepare_crop(image: Volume, centre: np.ndarray, config: InferenceConfig) -> tuple[np.ndarray, np.ndarray]:
    """The network's input crop (X, Y, Z) float32 in [0, 1] centred on ``centre`` (world mm) and
    its crop-voxel -> world affine, made as preprocessing + the evaluation crop make it."""
    m = config.margin
    padded = tuple(int(c) + 2 * m for c in config.crop_size)
    padded_to_world = crop_grid(np.asarray(centre, np.float64), padded, config.spacing)
    source = image if not config.hu_offset else Volume(image.array + np.float32(config.hu_offset), image.affine,
                                                      image.path)
    hu = resample_to_grid(source, padded_to_world, padded, config.image_order, cval=config.hu_window[0])
    crop = normalise_hu(hu, config.hu_window)[tuple(slice(m, m + int(c)) for c in config.crop_size)]
    shift = np.eye(4)
    shift[:3, 3] = m
    return np.ascontiguousarray(crop), padded_to_world @ shift


def crop_inputs(image: Volume | None, centre: np.ndarray, config: InferenceConfig,
                mask: Volume | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The network's input parts on the crop centred on ``centre`` (:mod:`gnnreg.model.inputs`):
    ``image`` (:func:`prepare_crop`; ``None`` without a CT), ``fov`` (1 where the CT holds the
    crop), and with a given ``mask`` (a binary vertebra mask on its label map's grid) ``mask`` and
    ``mask_known`` (1 where the label map holds the crop); and the crop's voxel -> world affine."""
    if image is None and mask is None:
        raise ValueError("crop_inputs: need an image, a mask, or both")
    shape = tuple(int(c) for c in config.crop_size)
    crop_to_world = crop_grid(np.asarray(centre, np.float64), shape, config.spacing)
    parts: dict[str, np.ndarray] = {}
    if image is not None:
        parts["image"], crop_to_world = prepare_crop(image, centre, config)
        parts["fov"] = scan_coverage(image.affine, image.array.shape, crop_to_world, shape).astype(np.float32)
    if mask is not None:
        parts["mask"] = (resample_to_grid(Volume(np.asarray(mask.array, np.float32), mask.affine, mask.path),
                                          crop_to_world, shape, order=1) > 0.5).astype(np.float32)
        parts["mask_known"] = scan_coverage(mask.affine, mask.array.shape, crop_to_world, shape).astype(np.float32)
    return parts, crop_to_world


# ------------------------------------------------------------------------------ segmentation
@dataclass
class Segmentation:
    """The reference mesh deformed onto one image, in that image's world mm."""

    verts_world: np.ndarray      # (V, 3)
    faces: np.ndarray            # (F, 3)
    subregion: np.ndarray | None  # (V,) ids 1..10 of the reference
    centre: np.ndarray           # crop centre, world mm
    crop_to_world: np.ndarray    # 4x4 of the network's crop
    seg_logits: np.ndarray = field(repr=False)  # the U-Net's vertebra logits on the crop grid
    #: the pose stage's account (accepted stage, residual, any fall-back); "" without one
    pose: str = ""
    #: what the network was given: "image", "image+mask" or "mask"
    mode: str = "image"
    #: the pose stage it reached ("centroid": every fitted stage was rejected; "none": there was
    #: no surface to fit); "" without a pose stage
    pose_stage: str = ""
    #: the median CT value (HU) under the U-Net's mask where the scan holds it (image only; NaN
    #: when the mask is empty or not known)
    mask_hu: float = float("nan")

    def pose_warning(self, image) -> str | None:
        """One warning line when the pose stage found no surface or rejected every fit (the
        vertebra surface it was given is missing or implausible), or when, image only, the U-Net's
        mask lies on no bone (its median below :data:`BONE_EVIDENCE_HU`: air or fat, where a U-Net
        can still draw a shape that some pose fits), so the result is unreliable; else ``None``."""
        no_bone = self.mode == "image" and self.mask_hu < BONE_EVIDENCE_HU
        if self.pose_stage not in ("centroid", "none") and not no_bone:
            return None
        surface = "the U-Net's mask" if self.mode == "image" else "the given mask"
        if no_bone:
            what = f"{surface} lies on no bone (its median is {self.mask_hu:.0f} HU)"
        else:
            what = (f"{surface} has no vertebra surface" if self.pose_stage == "none"
                    else f"every pose stage was rejected on {surface} (its surface is implausible)")
        hint = ("; give the vertebra's label map so that a mask-conditioned model uses its mask"
                if self.mode == "image" else "; check the label map")
        return f"warning: {image}: {what}, so the correspondence is unreliable{hint}"

    def mask(self, volume: Volume) -> np.ndarray:
        """The predicted vertebra mask (uint8) on ``volume``'s grid: see :func:`mesh_mask`."""
        return mesh_mask(self.verts_world, self.faces, volume.affine, volume.array.shape).astype(np.uint8)


@torch.inference_mode()
def segment(model: TrainedModel, image: Volume | None, centre: np.ndarray, mask: Volume | None = None) -> Segmentation:
    """Deform the reference onto ``image`` around ``centre`` (world mm RAS). With ``mask`` (the
    vertebra's binary mask on the image's grid) a mask-conditioned model is given it too, and with
    no ``image`` the mask alone; an image-only model ignores the mask (``mode`` says what was used)."""
    cfg = model.config
    use_mask = mask is not None and model.uses_mask
    if image is None and not use_mask:
        raise ValueError("segment: this model needs the CT (it is not mask-conditioned)" if mask is not None
                         else "segment: need an image or a mask")
    grid = image if image is not None else mask
    if not inside_image(centre, grid)[0]:
        raise DataError(grid.path, f"vertebra centre {np.round(centre, 2).tolist()} mm lies outside the image")
    parts, crop_to_world = crop_inputs(image, centre, cfg, mask if use_mask else None)
    device = model.module.device

    def tensor(key):
        return None if key not in parts else torch.from_numpy(parts[key])[None, None].to(device)

    out = model.module(tensor("image"), mask=tensor("mask"), fov=tensor("fov"), mask_known=tensor("mask_known"))
    model_to_world = crop_to_world @ np.linalg.inv(frames.model_frame(cfg.crop_size, cfg.spacing))
    verts = frames.apply_affine(model_to_world, out["meshes"][-1][0].double().cpu().numpy())
    ref = model.reference
    fits = out.get("pose_fits") or []
    pose = (fits[0].describe() if hasattr(fits[0], "describe") else str(fits[0])) if fits else ""
    mode = "mask" if image is None else ("image+mask" if use_mask else "image")
    logits = out["seg_logits"][0, 0].float().cpu().numpy()
    return Segmentation(verts, ref.faces.cpu().numpy(), ref.subregion, np.asarray(centre, np.float64),
                        crop_to_world, logits, pose, mode, str(getattr(fits[0], "stage", "none")) if fits else "",
                        mask_hu(parts, logits, cfg.hu_window))


def mask_hu(parts: dict[str, np.ndarray], logits: np.ndarray, hu_window) -> float:
    """The median CT value (HU) of the crop ``parts["image"]`` (normalised over ``hu_window``)
    under the U-Net's mask (``logits > 0``) where the scan holds it (``parts["fov"]``); NaN
    without a CT or with an empty mask."""
    if "image" not in parts:
        return float("nan")
    inside = (logits > 0) & (parts["fov"] > 0.5)
    if not inside.any():
        return float("nan")
    return float(hu_of(np.median(parts["image"][inside]), hu_window))


def mesh_mask(verts_world: np.ndarray, faces: np.ndarray, affine: np.ndarray, shape) -> np.ndarray:
    """Boolean mask on the grid (``affine``, ``shape``) of the voxels whose centres lie inside the
    closed mesh (world mm). Only the mesh's bounding block is voxelised."""
    shape = tuple(int(s) for s in shape)
    vox = frames.world_to_voxel(affine, verts_world)
    lo = np.clip(np.floor(vox.min(axis=0)).astype(int) - 1, 0, shape)
    hi = np.clip(np.ceil(vox.max(axis=0)).astype(int) + 2, 0, shape)
    out = np.zeros(shape, dtype=bool)
    if np.any(hi <= lo):
        return out
    out[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = mesh_to_mask(vox - lo, faces, tuple(hi - lo))
    return out


def carry_points(points: np.ndarray, reference_world: np.ndarray, target: Segmentation,
                 source: Segmentation | None = None, phi: Phi | None = None) -> TransferResult:
    """Carry world points into ``target``'s image with ``phi`` (a model's :class:`Phi`; default the
    paper's piecewise linear one): from the reference's world frame when ``source`` is None
    (``R = (v_ref, v_ref + d)``), else from ``source``'s image through the reference
    (``R = (v_t1, v_t1 - d_t1 + d_t2)``, Sec. 2). Points outside the source hull are extrapolated
    and flagged (``outside_hull``)."""
    d_t2 = target.verts_world - reference_world
    if source is None:
        src, dst = reference_to_target(reference_world, d_t2)
    else:
        src, dst = pairwise_through_reference(reference_world, source.verts_world - reference_world, d_t2)
    return (phi or Phi())(src, dst, faces=target.faces)(points)
