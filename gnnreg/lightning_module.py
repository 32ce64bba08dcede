"""The LightningModule: the CNN-GNN network, the paper's composite loss with its schedules, the
optimisers of Vox2Cortex, and validation on the paper's metrics (Dice, ASSD, mean TRE-reference).

All network and loss settings are flat constructor arguments so an ablation config overrides
exactly one key (``configs/ablations/*.yaml``); ``save_hyperparameters`` stores them and the
reference mesh travels inside the checkpoint, so a checkpoint alone rebuilds the model.
"""

from __future__ import annotations

import inspect

import lightning as L
import numpy as np
import torch

from gnnreg.evaluation.metrics import dice, point_set_assd
from gnnreg.losses import CompositeLoss
from gnnreg.model import CNNGNN
from gnnreg.model.inputs import assemble, given_mask, uses_mask
from gnnreg.model.pose_stage import PoseResult, PoseStage
from gnnreg.model.reference import ReferenceState
from gnnreg.registration.interpolator import PiecewiseLinearInterpolator
from gnnreg.registration.phi import Phi

#: what carries the reference's own points to a target (see ``reference_landmarks``)
REFERENCE_LANDMARKS = ("mesh", "image")


def _arguments_of(cls, hparams) -> dict:
    names = inspect.signature(cls).parameters
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in hparams.items() if k in names}


def to_world(model_to_world: torch.Tensor, verts: torch.Tensor) -> np.ndarray:
    m = model_to_world.detach().double().cpu().numpy()
    v = verts.detach().double().cpu().numpy()
    return v @ m[:3, :3].T + m[:3, 3]


def _inside_scan(batch: dict) -> dict:
    """The batch with the ground-truth surface vertices outside the scan removed (with their
    normals, curvature and labels): where a vertebra was cut by the field of view its surface there
    is the crop's closing cap, not bone, so the mesh terms ignore it as L_seg ignores the voxels
    (``scan``). A batch without ``scan`` or fully inside it is returned unchanged."""
    scan = batch.get("scan")
    if scan is None or bool(scan.all()):
        return batch
    out = dict(batch)
    for key in ("verts", "normals", "curvature", "subregion"):
        if key in batch:
            out[key] = list(batch[key])
    for b, verts in enumerate(batch["verts"]):
        keep = _scan_at(scan[b, 0], verts)
        for key in ("verts", "normals", "curvature", "subregion"):
            if key in batch:
                out[key][b] = batch[key][b][keep]
    return out


def _scan_at(scan: torch.Tensor, verts_model: torch.Tensor) -> torch.Tensor:
    """(V,) True where model-frame points fall in a voxel of ``scan`` (D, H, W) that the scan
    holds, and whose neighbours it holds too (the cap closing a cut lies on the scan's edge)."""
    shape = torch.tensor(scan.shape, dtype=verts_model.dtype, device=verts_model.device)
    # the model frame is isotropic, scaled by the crop's longest side (gnnreg.mesh.frames.model_frame)
    vox = torch.round(verts_model * (shape.max() - 1) / 2 + (shape - 1) / 2).long()
    vox = torch.minimum(torch.maximum(vox, torch.zeros_like(vox)), (shape - 1).long())
    inner = -torch.nn.functional.max_pool3d(-scan[None, None].float(), 3, stride=1, padding=1)[0, 0]
    return inner[vox[:, 0], vox[:, 1], vox[:, 2]] > 0.5


class GNNRegModule(L.LightningModule):
    """CNN-GNN registration-by-segmentation (the paper's "Ours").

    Network (see :class:`gnnreg.model.CNNGNN`): ``encoder_channels``, ``gnn_hidden``,
    ``gnn_layers_per_step``, ``steps`` (M), ``alphas`` (mm along the normal, Eq. 3),
    ``feature_levels``, ``global_pose`` ("none" = the paper; "affine"/"similarity" = ours + global).
    ``spacing_mm`` is linked from the data config.

    Loss (see :class:`gnnreg.losses.CompositeLoss`): ``lambda_*``, the three schedules,
    ``use_curvature``, ``kappa_max``, ``displacement_weighting``, ``disp_reg``.

    Pose stage (our addition, :mod:`gnnreg.model.pose_stage`): ``pose_init`` ("none" = the paper;
    "rigid" / "similarity" / "affine" = ICP of the reference to the target surface before the GNN);
    ``pose_target``: the training-time target surface, "gt" (the ground-truth mesh) or
    "predicted" (the U-Net's mask, as at inference, which always uses the prediction);
    ``pose_trim``: the ICP's trimmed fraction.

    ``lambda_part`` (our addition): weight of the part-aware Chamfer
    (:func:`gnnreg.losses.chamfer.part_chamfer`); 0 = the paper's loss.
    ``lambda_target`` (our addition): weight of the landmark term (:meth:`target_term`): the
    reference's sub-region centroids carried by Phi onto each training vertebra against that
    vertebra's own centroids; 0 = the paper's loss.

    ``reference_landmarks`` (our addition): what carries the reference's own points (its atlas
    landmarks, its sub-region centroids) to a target. ``"mesh"`` (the paper, Sec. 2): the pairs
    (v_ref, v_ref + d) from the smoothed reference mesh. ``"image"``: the pairs (D_ref, D_target),
    D_ref the network's deformation of the reference vertebra's own crop (kept in the checkpoint),
    i.e. the reference treated as one more image on the pairwise path. The network does not map
    the smoothed mesh onto its own vertebra exactly (applied to the reference image it moves the
    reference's sub-region centroids by 0.4-2.6 mm on the phantoms: the vertices slide within the
    parts), and the same shift then biases every reference -> target map; with ``"image"`` the map
    of the reference onto itself is the identity. Measured on the validation split, four
    trained models: TRE-reference 2.08 -> 1.91, 2.27 -> 1.92, 2.11 -> 1.95, 2.05 -> 2.02 mm with
    the former reference target points (the mesh's centroids), 2.03 -> 1.81 mm for the first with
    the vertebra's own (:mod:`data_modules.reference`); pairs are unchanged (they never use the
    reference mesh's points).

    ``residual`` (our addition): ``"free"`` (the paper) or ``"normal"``, each GNN step's
    displacement projected onto the vertex normals (:class:`gnnreg.model.CNNGNN`).

    ``unet_precision``: the U-Net's arithmetic, ``"32"`` (float32, the default), ``"bf16"``
    (bfloat16 autocast) or ``"auto"`` (bfloat16 where the hardware computes it natively), in
    training and inference alike (:class:`gnnreg.model.unet.ResidualUNet3D`); ``unet_memory_format``
    its weights' and activations' layout, ``"contiguous"`` or ``"channels_last"`` (which is faster
    depends on the sizes).

    ``input_mode``: what the network sees (:mod:`gnnreg.model.inputs`): ``"image"`` (the paper) or
    ``"image+mask"`` (the CT crop, its field of view and a given vertebra mask; the pose stage then
    fits the given mask's surface where one is given, and the data module's ``mask_input`` trains
    it with corrupted and dropped masks so that the same checkpoint also runs image-only).

    ``variable_reference``: train with a random training vertebra's mesh as input each step
    (the "Variable ref." ablation; needs ``data.reference_pool: true``).

    ``interpolator`` / ``interpolator_smoothing`` / ``interpolator_tangential_weight`` /
    ``interpolator_centres`` / ``interpolator_inverse_consistent``: the ``Phi`` that carries points over the
    correspondence (:class:`gnnreg.registration.phi.Phi`; inference only, stored in the checkpoint).
    """

    def __init__(
        self,
        encoder_channels: list[int] = (16, 32, 64, 128, 256),
        gnn_hidden: int = 64,
        gnn_layers_per_step: int = 3,
        steps: int = 4,
        alphas: list[float] = (-2.0, -1.0, 0.0, 1.0, 2.0),
        feature_levels: list[int] | None = None,
        global_pose: str = "none",
        spacing_mm: float = 0.5,
        lambda_seg: float = 1.0,
        lambda_chamfer: float = 1.0,
        lambda_norm_inter: float = 0.01,
        lambda_norm_intra: float = 0.001,
        lambda_edge: float = 5.0,
        lambda_disp: float = 0.1,
        seg_schedule: dict | float | None = None,
        delay_schedule: dict | float | None = None,
        edge_schedule: dict | float | None = None,
        use_curvature: bool = True,
        kappa_max: float = 5.0,
        displacement_weighting: str = "inverse_length",
        disp_reg: bool = True,
        lr_cnn: float = 1e-4,
        lr_gnn: float = 5e-5,
        weight_decay: float = 0.0,
        variable_reference: bool = False,
        pose_init: str = "none",
        pose_target: str = "gt",
        pose_trim: float = 0.1,
        lambda_part: float = 0.0,
        lambda_target: float = 0.0,
        reference_landmarks: str = "mesh",
        residual: str = "free",
        unet_precision: str = "32",
        unet_memory_format: str = "contiguous",
        interpolator: str = "piecewise_linear",
        interpolator_smoothing: float = 0.0,
        interpolator_tangential_weight: float = 1.0,
        interpolator_centres: int = 0,
        interpolator_inverse_consistent: bool = False,
        input_mode: str = "image",
    ):
        super().__init__()
        self.save_hyperparameters()
        # how points ride on the correspondence
        self.phi = Phi(interpolator, interpolator_smoothing, interpolator_tangential_weight, interpolator_centres,
                       interpolator_inverse_consistent)
        if reference_landmarks not in REFERENCE_LANDMARKS:
            raise ValueError(f"reference_landmarks: expected one of {REFERENCE_LANDMARKS}, got {reference_landmarks!r}")
        if pose_target not in ("gt", "predicted"):
            raise ValueError(f"pose_target: expected 'gt' or 'predicted', got {pose_target!r}")
        self.pose_stage = PoseStage(pose_init, None, spacing_mm, pose_trim)
        # the flat hyperparameters feed the network and the loss by name (one key per ablation)
        self.network = CNNGNN(**_arguments_of(CNNGNN, self.hparams))
        self.loss = CompositeLoss(**_arguments_of(CompositeLoss, self.hparams))
        self.reference: ReferenceState | None = None
        self.reference_pool: list[ReferenceState] = []
        self.crop_size: tuple[int, int, int] | None = None
        # (case, vertebra, reference) -> (world-frame pose, PoseFit): see _gt_poses
        self._pose_cache: dict[tuple, tuple[np.ndarray, object]] = {}
        self._target_weights: dict[int, tuple] = {}  # per reference: Phi's corners and weights of its targets
        # per (reference, Phi): the basis every Phi out of the reference mesh shares (Phi.basis)
        self._reference_bases: dict[tuple, object] = {}
        self._epoch_landmarks: tuple | None = None  # this evaluation epoch's landmark frame (reference_landmarks)

    # ----------------------------------------------------------------- reference mesh
    def setup(self, stage: str) -> None:
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is None or getattr(dm, "reference_mesh", None) is None:
            if self.reference is None:
                raise RuntimeError("GNNRegModule needs a DataModule with a reference_mesh (or a checkpoint)")
            return
        self.set_data(dm)

    def set_data(self, dm) -> None:
        """Take the reference mesh (and pool) and the crop geometry from a set-up DataModule."""
        spacing = dm.preprocess.spacing
        if abs(spacing - self.hparams.spacing_mm) > 1e-9:
            raise ValueError(f"model spacing_mm={self.hparams.spacing_mm} differs from the data's spacing "
                             f"{spacing}: a checkpoint from an incompatible config")
        self.crop_size = tuple(dm.preprocess.crop_size)
        self.pose_stage.crop_size = self.crop_size
        if self.reference is None:  # a checkpoint's reference wins over the data's
            self.reference = ReferenceState.from_mesh(dm.reference_mesh, self.crop_size, spacing)
        if self.hparams.variable_reference:
            if not dm.reference_pool:
                raise ValueError("variable_reference=True needs data.reference_pool: true")
            self.reference_pool = [ReferenceState.from_mesh(r, self.crop_size, spacing)
                                   for r in dm.reference_pool]
        if self.hparams.lambda_part > 0 and self.reference.subregion is None:
            raise ValueError(f"lambda_part={self.hparams.lambda_part} (the part-aware Chamfer) needs sub-region "
                             f"labels, and the data under {getattr(dm, 'root', '?')} has no sub-region map "
                             "for the reference vertebra: add the maps (see `gnnreg subregions`) or set "
                             "--model.init_args.lambda_part 0")
        if self.hparams.reference_landmarks == "image" and self.reference.image is None:
            item = dm.reference_item()
            self.reference.image, self.reference.image_to_world = item["image"], item["model_to_world"]
        self.reference.to(self.device)
        for r in self.reference_pool:
            r.to(self.device)

    @torch.inference_mode()
    def landmark_frame(self) -> np.ndarray:
        """World vertices (V, 3) that carry the reference's own points, row for row with every
        deformed mesh (``reference_landmarks``): the reference mesh's (``"mesh"``) or this network's
        deformation of the reference vertebra's crop (``"image"``)."""
        ref = self.reference
        if self.hparams.reference_landmarks == "mesh":
            return ref.verts_world
        if ref.image is None:
            raise ValueError("reference_landmarks='image' needs the reference vertebra's crop, and this model has "
                             "none: set it up with its DataModule (set_data) or load a checkpoint that kept it")
        was_training = self.training
        self.eval()
        try:
            out = self(ref.image[None].to(self.device))
        finally:
            self.train(was_training)
        return to_world(ref.image_to_world, out["meshes"][-1][0])

    def registration_method(self, datamodule, name: str | None = None, use_masks: bool = False):
        """This model as an evaluation method (:mod:`gnnreg.registration.ours`). A model trained
        with a variable reference is tested without the fixed reference in pairwise registration
        (the paper's protocol for that ablation). ``use_masks``: the given-masks track (a
        mask-conditioned model; its name gains " (given masks)")."""
        from gnnreg.registration.ours import DirectPairwiseMethod, GNNRegMethod

        crop, spacing = datamodule.preprocess.crop_size, datamodule.preprocess.spacing
        name = (name or "Ours") + (" (given masks)" if use_masks else "")
        if self.hparams.variable_reference:
            if use_masks:
                raise ValueError("the given-masks track is not defined for a variable-reference model")
            return DirectPairwiseMethod(self, crop, spacing, datamodule.reference_vertices,
                                        datamodule.reference_smoothing, name=name)
        return GNNRegMethod(self, crop, spacing, name=name, use_masks=use_masks)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["module_class"] = f"{type(self).__module__}.{type(self).__qualname__}"
        checkpoint["reference_mesh"] = self.reference.state() if self.reference is not None else None
        checkpoint["crop_size"] = None if self.crop_size is None else list(self.crop_size)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint.get("reference_mesh")
        if state is not None:
            self.reference = ReferenceState(**state)
        crop = checkpoint.get("crop_size")
        self.crop_size = None if crop is None else tuple(crop)
        self.pose_stage.crop_size = self.crop_size

    # ----------------------------------------------------------------- forward / loss
    @property
    def uses_mask(self) -> bool:
        """Whether this model takes a given vertebra mask (its ``input_mode``)."""
        return uses_mask(self.network.input_mode)

    def network_input(self, image: torch.Tensor | None, mask: torch.Tensor | None = None,
                      fov: torch.Tensor | None = None, mask_known: torch.Tensor | None = None) -> torch.Tensor:
        """The network's input of this model's ``input_mode`` (:func:`gnnreg.model.inputs.assemble`);
        an image-only model ignores ``mask``, ``fov`` and ``mask_known``."""
        return assemble(self.network.input_mode, image, fov, mask, mask_known)

    def forward(self, image: torch.Tensor | None, reference: ReferenceState | None = None, batch: dict | None = None,
                mask: torch.Tensor | None = None, fov: torch.Tensor | None = None,
                mask_known: torch.Tensor | None = None) -> dict:
        """The network's output; with the pose stage on, ``out["pose_fits"]`` says per item which
        stage was accepted (or why it fell back). ``image`` is the CT crop (B, 1, D, H, W) or
        ``None`` (mask only); ``mask`` a given vertebra mask on the same grid, ``fov`` where the
        scan holds the crop, ``mask_known`` where the mask is known (see :mod:`gnnreg.model.inputs`).
        ``batch`` gives the ground-truth surfaces for a training step with ``pose_target: gt``;
        otherwise the pose is fitted to the given mask's surface where a mask is given, and to
        the U-Net's mask elsewhere."""
        x = self.network_input(image, mask, fov, mask_known)
        ref = reference or self.reference
        verts = ref.verts_model.to(x.device)
        result: list[PoseResult] = []
        pose = None
        if self.pose_stage.enabled:
            given = given_mask(self.network.input_mode, x)

            def pose(logits):
                if batch is not None and self.training and self.hparams.pose_target == "gt":
                    result.append(self._gt_poses(ref, batch))
                else:
                    targets = self.pose_stage.predicted_targets(logits)
                    if given is not None:
                        targets = self.pose_stage.given_targets(*given, fallback=targets)
                    result.append(self.pose_stage(verts, targets))
                return result[-1].affine

        out = self.network(x, verts, ref.faces.to(x.device), ref.edge_index.to(x.device), pose=pose)
        if result:
            out["pose_fits"] = result[-1].fits
        return out

    @staticmethod
    def batch_inputs(batch: dict) -> dict:
        """The given-mask parts of a batch (``forward``'s keyword arguments): the data module's
        ``given_mask``, ``fov`` and ``mask_known`` where it made them."""
        return {"mask": batch.get("given_mask"), "fov": batch.get("fov"), "mask_known": batch.get("mask_known")}

    def _gt_poses(self, ref: ReferenceState, batch: dict) -> PoseResult:
        """Training-time poses to the ground-truth surfaces (``pose_target: gt``).

        The ground truth of a vertebra does not change between steps, only the crop around it (the
        random offset and augmentation), so each vertebra is fitted once, the accepted pose kept
        in world mm, and carried into every later crop's model frame:
        ``P_model = model_to_world_item^-1 . P_world . model_to_world_ref``. A fit that fell back
        to centre alignment is not kept (its identity belongs to that one crop)."""
        ref_m2w = ref.model_to_world()
        verts = ref.verts_model
        poses, fits = [], []
        for b in range(len(batch["verts"])):
            key = (batch["case"][b], batch["vertebra"][b], id(ref))
            m2w = batch["model_to_world"][b].detach().double().cpu().numpy()
            if key not in self._pose_cache:
                fitted = self.pose_stage(verts, [(batch["verts"][b], batch["normals"][b])])
                pose_model, fit = fitted.affine[0].detach().double().cpu().numpy(), fitted.fits[0]
                if fit.stage == "centroid":
                    poses.append(pose_model)
                    fits.append(fit)
                    continue
                self._pose_cache[key] = (m2w @ pose_model @ np.linalg.inv(ref_m2w), fit)
            pose_world, fit = self._pose_cache[key]
            poses.append(np.linalg.inv(m2w) @ pose_world @ ref_m2w)
            fits.append(fit)
        affine = torch.as_tensor(np.stack(poses), dtype=verts.dtype, device=verts.device)
        return PoseResult(affine, fits)

    def _reference_basis(self, ref: ReferenceState, phi: Phi):
        key = (id(ref), phi)
        if key not in self._reference_bases:
            self._reference_bases[key] = phi.basis(ref.verts_world, ref.faces.cpu().numpy())
        return self._reference_bases[key]

    def _input_reference(self) -> ReferenceState:
        if self.hparams.variable_reference and self.training and self.reference_pool:
            i = int(torch.randint(len(self.reference_pool), (1,)))
            return self.reference_pool[i]
        return self.reference

    def compute_loss(self, batch: dict, ref: ReferenceState, out: dict):
        batch = _inside_scan(batch)
        # kappa(u | kappa_max) = min(1 + |mean curvature|, kappa_max), as gnnreg.mesh.curvature.curvature_weights
        gt_weights = [torch.clamp(1.0 + k.abs(), max=self.hparams.kappa_max) for k in batch["curvature"]]
        meshes = out["meshes"]
        # D_p regularised on the local (GNN) part: the pose and global affine stages, when on, are
        # smooth by construction and would otherwise be penalised by the graph Laplacian
        disp = meshes[-1] - out["gnn_start"]
        # sub-region labels for the part-aware Chamfer; the loss refuses their absence when it needs them
        pred_labels = None if ref.subregion is None else torch.as_tensor(ref.subregion, dtype=torch.long)
        total, terms, weights = self.loss(int(self.global_step), out["seg_logits"], batch["mask"], meshes, ref.faces,
                                          ref.edges, ref.face_pairs, disp, batch["verts"], batch["normals"],
                                          gt_weights, pred_labels=pred_labels, gt_labels=batch.get("subregion"),
                                          seg_known=batch.get("scan"))
        if self.hparams.lambda_target > 0:
            terms["target"] = self.target_term(batch, ref, meshes[-1])
            weights["target"] = float(self.hparams.lambda_target)
            total = total + self.hparams.lambda_target * terms["target"]
        return total, terms, weights

    def target_term(self, batch: dict, ref: ReferenceState, verts: torch.Tensor) -> torch.Tensor:
        """Landmark term (our addition, not in the paper): the mean squared distance, in the model
        frame, between the reference's targets carried by Phi onto the predicted mesh and the
        vertebra's own targets (the sub-region centroids, Sec. 3),
        ``L_target = 1/K sum_k || sum_j lam_kj v_pred[c_kj] - t_k ||^2``,
        with the corners ``c`` and barycentric coordinates ``lam`` of each reference target in the
        reference's tetrahedralisation (fixed, so Phi is linear in ``v_pred``). It trains with the
        labels the evaluation measures: the sub-region maps of the training data."""
        if ref.targets_world is None or "targets" not in batch:
            raise ValueError("lambda_target > 0 needs target points (sub-region maps) on the reference and on "
                             "every training vertebra")
        key = id(ref)
        if key not in self._target_weights:
            phi = PiecewiseLinearInterpolator(ref.verts_world, ref.verts_world,
                                              triangulation=self._reference_basis(ref, Phi()))
            corners, lam, inside = phi.barycentric_weights(ref.targets_world)
            self._target_weights[key] = (torch.as_tensor(corners), torch.as_tensor(lam, dtype=verts.dtype), inside)
        corners, lam, inside = self._target_weights[key]
        losses = []
        for b in range(verts.shape[0]):
            names = list(batch["target_names"][b])
            rows = [(k, names.index(n)) for k, n in enumerate(ref.target_names) if inside[k] and n in names]
            if not rows:
                continue
            k_ref, k_item = (torch.as_tensor(r) for r in zip(*rows, strict=True))
            carried = (lam[k_ref, :, None].to(verts.device) * verts[b][corners[k_ref].to(verts.device)]).sum(1)
            w2m = torch.linalg.inv(batch["model_to_world"][b].double())
            truth = batch["targets"][b][k_item].double().to(w2m.device)
            truth = (truth @ w2m[:3, :3].T + w2m[:3, 3]).to(verts.dtype).to(verts.device)
            losses.append((carried - truth).square().sum(-1).mean())
        if not losses:
            raise ValueError("lambda_target > 0: no training vertebra shares a target with the reference")
        return torch.stack(losses).mean()

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        ref = self._input_reference()
        out = self(batch.get("image"), ref, batch=batch, **self.batch_inputs(batch))
        total, terms, weights = self.compute_loss(batch, ref, out)
        bs = batch["image"].shape[0]
        self.log("train/loss", total, prog_bar=True, batch_size=bs)
        for name, value in terms.items():
            self.log(f"train/{name}", value, batch_size=bs)
        for name, value in weights.items():
            self.log(f"weight/{name}", float(value), batch_size=bs)
        return total

    # ----------------------------------------------------------------- evaluation
    def evaluate_batch(self, batch: dict) -> list[dict]:
        """Per-vertebra Dice (voxel), ASSD (predicted vs ground-truth mesh vertices, mm) and the
        mean TRE-reference over the sub-region target points (mm), as the paper measures them."""
        out = self(batch["image"])
        rows = []
        for b in range(batch["image"].shape[0]):
            pred_mask = (out["seg_logits"][b, 0] > 0).cpu().numpy()
            m2w = batch["model_to_world"][b]
            pred_world = to_world(m2w, out["meshes"][-1][b])
            gt_world = to_world(m2w, batch["verts"][b])
            row = {"case": batch["case"][b], "vertebra": batch["vertebra"][b],
                   "dice": dice(pred_mask, batch["mask"][b, 0].cpu().numpy() > 0.5),
                   "assd": point_set_assd(pred_world, gt_world)}
            ref = self.reference
            if ref.targets_world is not None and "targets" in batch:
                src, basis = self._landmarks()
                moved = self.phi(src, pred_world, basis, faces=ref.faces.cpu().numpy())(ref.targets_world).points
                names = batch["target_names"][b]
                truth = batch["targets"][b].numpy()
                errors = [np.linalg.norm(moved[ref.target_names.index(n)] - truth[i])
                          for i, n in enumerate(names) if n in ref.target_names]
                row["tre_reference"] = float(np.mean(errors))
            rows.append(row)
        return rows

    def _landmarks(self):
        """(the landmark frame, its ``Phi`` basis) that carry the reference's target points in
        :meth:`evaluate_batch`, as the evaluation does (``reference_landmarks``, ``interpolator``);
        with ``"image"`` computed once per validation / test epoch, since it depends on the weights."""
        if self.hparams.reference_landmarks == "mesh":
            return self.reference.verts_world, self._reference_basis(self.reference, self.phi)
        if self._epoch_landmarks is None:
            src = self.landmark_frame()
            self._epoch_landmarks = (src, self.phi.basis(src, self.reference.faces.cpu().numpy()))
        return self._epoch_landmarks

    def on_validation_epoch_start(self) -> None:
        self._epoch_landmarks = None

    def on_test_epoch_start(self) -> None:
        self._epoch_landmarks = None

    def _eval_step(self, batch: dict, prefix: str) -> None:
        for row in self.evaluate_batch(batch):
            for key in ("dice", "assd", "tre_reference"):
                if key in row:
                    self.log(f"{prefix}/{key}", float(row[key]), batch_size=1, prog_bar=key != "assd")

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        out = self(batch["image"])
        return {"case": batch["case"], "vertebra": batch["vertebra"],
                "displacements": out["displacements"].detach().cpu(),
                "seg_logits": out["seg_logits"].detach().cpu()}

    def configure_optimizers(self):
        cnn = list(self.network.unet.parameters())
        cnn_ids = {id(p) for p in cnn}
        gnn = [p for p in self.network.parameters() if id(p) not in cnn_ids]
        return torch.optim.Adam([{"params": cnn, "lr": self.hparams.lr_cnn},
                                 {"params": gnn, "lr": self.hparams.lr_gnn}],
                                weight_decay=self.hparams.weight_decay,
                                fused=True)  # one kernel per parameter: 2.5 -> 0.6 ms a step on a CPU
