"""The classical pose stage before the GNN steps (our addition; ``pose_stage`` in the configs): the
reference mesh is fitted to the target surface by trimmed ICP
(:func:`gnnreg.mesh.icp.fit_pose`, rigid -> similarity -> affine), and the GNN deforms the posed
reference. The correspondence is the composed map v -> A v + d(v), so everything downstream (Phi,
transfer, evaluation) carries it unchanged.

The target surface is the U-Net's own mask at inference (the model still needs only the CT) and,
in training, the ground-truth surface or the prediction (its ``target``). All of it runs in the
isotropic model frame (:mod:`gnnreg.mesh.frames`); the fit itself is done in millimetres so the
plausibility checks (:class:`gnnreg.mesh.icp.PoseChecks`) read in mm. ``none`` skips the stage:
exactly the paper's path.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from gnnreg.mesh import frames, icp
from gnnreg.mesh.surface import mask_to_mesh
from gnnreg.parts import Part

log = logging.getLogger(__name__)

MODES = icp.MODES
TARGETS = ("gt", "predicted")
#: points the ICP iterates on, the polishing iterations on every scored point after them, and the
#: points the rotation starts are fitted on (:func:`gnnreg.mesh.icp.fit_pose`): chosen on validation
#: phantoms, where they keep the TRE of iterating on every point at a fraction of the time
#: (benchmarks/registration_speed.py)
ICP_POINTS: int | None = 700
POLISH_ITERATIONS = 3
START_POINTS = 300


@dataclass
class PoseResult:
    """Model-frame poses (B, 4, 4) and, per item, the :class:`gnnreg.mesh.icp.PoseFit` (or the
    reason there was no surface to fit)."""

    affine: torch.Tensor
    fits: list

    def describe(self) -> list[str]:
        return [f.describe() if isinstance(f, icp.PoseFit) else str(f) for f in self.fits]


def check_grow_to(grow_to: float) -> float:
    """``grow_to`` (:func:`grown_mask`) as a float, or ``ValueError``."""
    if not 0.0 < grow_to <= 0.5:
        raise ValueError(f"grow_to: a probability in (0, 0.5], got {grow_to}")
    return float(grow_to)


def grown_mask(logits: np.ndarray, grow_to: float = 0.5, within: np.ndarray | None = None) -> np.ndarray:
    """The U-Net's mask ``logits > 0`` (probability above 0.5), grown by hysteresis through the
    voxels connected to it whose probability exceeds ``grow_to`` (0.5: not grown), and only
    ``within`` (bool, the crop's shape: where the scan holds the crop; ``None``: everywhere). A
    phantom-trained U-Net is under-confident on a real vertebra's thin, faint bone (its transverse
    and spinous processes): there it reads between ``grow_to`` and 0.5, while the voxels it is sure
    of seed the growth, so a faint blob that touches no confident bone is not taken. Beyond the
    scan's end it is unsure for want of evidence, and nothing grows there."""
    from scipy import ndimage

    logits = np.asarray(logits)
    core = logits > 0
    if check_grow_to(grow_to) == 0.5:
        return core
    low = logits > np.log(grow_to / (1.0 - grow_to))
    if within is not None:
        low &= within | core
    parts, _ = ndimage.label(low)
    seeds = np.unique(parts[core])
    return np.isin(parts, seeds[seeds > 0])


def surface_from_logits(logits: np.ndarray, crop_size, spacing: float, grow_to: float = 0.5,
                        within: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """The predicted vertebra's surface (largest component of :func:`grown_mask`): model-frame
    vertices and outward unit vertex normals, or ``None`` for an empty mask. A poor mask (an
    untrained network, a real CT unlike the training data) may give a non-manifold surface; the
    ICP needs only its points and normals, so that is not an error here."""
    mask = grown_mask(logits, grow_to, within)
    if mask.sum() < 8:
        return None
    mesh = mask_to_mesh(mask, frames.model_frame(tuple(crop_size), spacing), smoothing_iterations=5,
                        name="predicted mask", check=False)
    return np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)


def _within_known(inside: np.ndarray):
    """A callable that says which model-frame points lie inside the known region ``inside`` (bool,
    the crop's shape) and off its edge (the region eroded by a voxel: the cap that closes a mask
    the scan cuts lies on that edge)."""
    from scipy import ndimage

    inner = ndimage.binary_erosion(inside, iterations=1, border_value=1)

    def within(points_model: np.ndarray) -> np.ndarray:
        vox = frames.nearest_voxel(inner.shape, points_model)
        return inner[vox[:, 0], vox[:, 1], vox[:, 2]]

    return within


def _scan_holds(inside: np.ndarray | None, half: float):
    """For :func:`gnnreg.mesh.icp.fit_pose`'s ``source_known``: :func:`_within_known` on points in mm
    (the model frame times ``half``); ``None`` where the scan holds the whole crop."""
    if inside is None or inside.all():
        return None
    within = _within_known(inside)
    return lambda points_mm: within(np.asarray(points_mm) / half)


def _in_known(found: tuple[np.ndarray, np.ndarray], inside: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """A surface's (vertices, normals) without those outside the known region ``inside`` (bool,
    the crop's shape) or on its edge (:func:`_within_known`); ``None`` when fewer than 8 are left."""
    verts, normals = found
    if inside.all():
        return found
    keep = _within_known(inside)(verts)
    return (verts[keep], normals[keep]) if keep.sum() >= 8 else None


class PoseStage(Part):
    """Fits the reference (model frame) to target surfaces; ``mode`` is ``none`` | ``rigid`` |
    ``similarity`` | ``affine``; ``target`` the training-time target surface, ``gt`` (the
    ground-truth mesh) or ``predicted`` (the U-Net's mask, as at inference, which always uses the
    prediction); ``trim`` the ICP's outlier fraction. The crop geometry (:meth:`set_geometry`)
    comes from the data, not from the config."""

    def __init__(self, mode: str = "none", target: str = "gt", trim: float = 0.1,
                 checks: icp.PoseChecks | None = None, icp_points: int | None = ICP_POINTS,
                 polish_iterations: int = POLISH_ITERATIONS, start_points: int = START_POINTS):
        if mode not in MODES:
            raise ValueError(f"pose_init: expected one of {MODES}, got {mode!r}")
        if target not in TARGETS:
            raise ValueError(f"pose_target: expected 'gt' or 'predicted', got {target!r}")
        self.mode, self.target = mode, target
        self.crop_size: tuple[int, int, int] | None = None
        self.spacing = 1.0
        self.trim = float(trim)
        self.checks = checks or icp.PoseChecks()
        self.icp_points, self.start_points = icp_points, int(start_points)
        self.polish_iterations = int(polish_iterations)
        # (case, vertebra, reference) -> (world-frame pose, PoseFit): see ground_truth_poses
        self._ground_truth: dict[tuple, tuple[np.ndarray, object]] = {}

    def set_geometry(self, crop_size, spacing: float | None = None) -> PoseStage:
        """The crops' size (voxels) and spacing (mm); ``spacing`` None keeps the current one."""
        self.crop_size = None if crop_size is None else tuple(int(c) for c in crop_size)
        if spacing is not None:
            self.spacing = float(spacing)
        return self

    @property
    def enabled(self) -> bool:
        return self.mode != "none"

    def _half(self) -> float:
        if self.crop_size is None:
            raise RuntimeError("PoseStage: the crop size is not set (no DataModule or checkpoint)")
        return frames.half_extent_mm(self.crop_size, self.spacing)

    def fit(self, reference_model: np.ndarray, target_model: np.ndarray, target_normals: np.ndarray | None,
            inside: np.ndarray | None = None):
        """One item: (4x4 model-frame pose, PoseFit). When no stage passes its checks the pose is
        the identity: the crop is centred on the vertebra, so that is centre alignment, and it
        does not trust the centroid of a surface that just failed every check. ``inside`` (bool,
        the crop's shape): where the scan holds the crop, for a target the scan cuts; only the
        reference's part there is fitted (``source_known`` of :func:`gnnreg.mesh.icp.fit_pose`)."""
        half = self._half()
        fit = icp.fit_pose(np.asarray(reference_model, dtype=np.float64) * half,
                           np.asarray(target_model, dtype=np.float64) * half, self.mode,
                           target_normals=target_normals, trim=self.trim, checks=self.checks,
                           icp_points=self.icp_points, polish_iterations=self.polish_iterations,
                           start_points=self.start_points, source_known=_scan_holds(inside, half))
        # model = mm / half: the linear part is unchanged, the translation scales
        pose = fit.affine.copy() if fit.stage != "centroid" else np.eye(4)
        pose[:3, 3] /= half
        return pose, fit

    def __call__(self, reference_model: torch.Tensor, targets: list, known: list | None = None) -> PoseResult:
        """Poses for a batch: ``targets`` holds, per item, (vertices, normals) in the model frame
        or ``None`` (no surface: the identity, which is centroid alignment of the crops);
        ``known`` per item where the scan (or the given mask) holds the crop (a tensor of the
        crop's shape, or ``None``: all of it), for targets the field of view cuts."""
        ref = reference_model.detach().double().cpu().numpy()
        poses, fits = [], []
        known = known or [None] * len(targets)
        for target, inside in zip(targets, known, strict=True):
            if target is None:
                poses.append(np.eye(4))
                fits.append("pose none (no predicted surface)")
                continue
            verts, normals = (np.asarray(t.detach().cpu() if torch.is_tensor(t) else t, dtype=np.float64)
                              for t in target)
            inside = None if inside is None else inside.detach().float().cpu().numpy().reshape(self.crop_size) > 0.5
            pose, fit = self.fit(ref, verts, normals, inside)
            if fit.fell_back:
                log.info("pose stage fell back: %s", fit.describe())
            poses.append(pose)
            fits.append(fit)
        affine = torch.as_tensor(np.stack(poses), dtype=reference_model.dtype, device=reference_model.device)
        return PoseResult(affine, fits)

    def given_targets(self, mask: torch.Tensor, known: torch.Tensor) -> list:
        """The given masks' surfaces for a batch (B, 1, D, H, W each): per item the surface of
        ``mask`` where the mask is known, or ``None`` where no mask is given (or too little of it
        is known). Vertices outside the known region or on its edge (the cap that closes a mask
        cut by the field of view) are left out: they are not the vertebra's surface."""
        masks = mask.detach().float().cpu().numpy()
        knowns = known.detach().float().cpu().numpy() > 0.5
        out = []
        for b in range(len(masks)):
            inside = knowns[b, 0]
            found = None
            if inside.sum() >= 8 and (masks[b, 0] * inside).sum() >= 8:
                found = surface_from_logits(np.where(inside, masks[b, 0], 0.0) - 0.5, self.crop_size, self.spacing)
            out.append(None if found is None else _in_known(found, inside))
        return out

    def predicted_targets(self, seg_logits: torch.Tensor, known: torch.Tensor | None = None,
                          grow_to: float = 0.5) -> list:
        """The U-Net's surfaces for a batch of logits (B, 1, D, H, W); with ``known`` (where the
        scan holds the crop, the same shape) the cap that closes a mask the scan cuts is left out,
        as for a given mask: it is the scan's edge, not the vertebra's surface. ``grow_to``: the
        mask grown into the U-Net's less certain voxels within the scan (:func:`grown_mask`)."""
        logits = seg_logits.detach().float().cpu().numpy()
        inside = None if known is None else known.detach().float().cpu().numpy() > 0.5
        out = []
        for b in range(len(logits)):
            within = None if inside is None else inside[b, 0]
            found = surface_from_logits(logits[b, 0], self.crop_size, self.spacing, grow_to, within)
            out.append(found if found is None or inside is None else _in_known(found, within))
        return out

    def ground_truth_poses(self, reference, batch: dict) -> PoseResult:
        """Training-time poses to the ground-truth surfaces (``target: gt``) of the
        :class:`gnnreg.model.reference_state.ReferenceState` ``reference``.

        The ground truth of a vertebra does not change between steps, only the crop around it (the
        random offset and augmentation), so each vertebra is fitted once, the accepted pose kept
        in world mm, and carried into every later crop's model frame:
        ``P_model = model_to_world_item^-1 . P_world . model_to_world_ref``. A fit that fell back
        to centre alignment is not kept (its identity belongs to that one crop)."""
        ref_m2w = reference.model_to_world()
        verts = reference.verts_model
        poses, fits = [], []
        for b in range(len(batch["verts"])):
            key = (batch["case"][b], batch["vertebra"][b], id(reference))
            m2w = batch["model_to_world"][b].detach().double().cpu().numpy()
            if key not in self._ground_truth:
                fitted = self(verts, [(batch["verts"][b], batch["normals"][b])])
                pose_model, fit = fitted.affine[0].detach().double().cpu().numpy(), fitted.fits[0]
                if fit.stage == "centroid":
                    poses.append(pose_model)
                    fits.append(fit)
                    continue
                self._ground_truth[key] = (m2w @ pose_model @ np.linalg.inv(ref_m2w), fit)
            pose_world, fit = self._ground_truth[key]
            poses.append(np.linalg.inv(m2w) @ pose_world @ ref_m2w)
            fits.append(fit)
        affine = torch.as_tensor(np.stack(poses), dtype=verts.dtype, device=verts.device)
        return PoseResult(affine, fits)
