"""The LightningModule of the paper's "Ours": its training, validation and prediction steps and its
optimiser, over the parts a config composes (network, loss, pose stage, Phi, optimisation).

Each part is a ``class_path`` / ``init_args`` object with its own defaults (:mod:`gnnreg.parts`); the
module stores them as such in its hyperparameters and the reference mesh travels inside the
checkpoint, so a checkpoint alone rebuilds the model.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch

from gnnreg.evaluation.validation import to_world, validation_rows
from gnnreg.flat_hparams import parts_from_flat
from gnnreg.losses import CompositeLoss
from gnnreg.losses.target import TargetTerm
from gnnreg.mesh import frames
from gnnreg.model import CNNGNN
from gnnreg.model.inputs import assemble, given_mask, uses_mask
from gnnreg.model.pose_stage import PoseResult, PoseStage
from gnnreg.model.reference_state import ReferenceState
from gnnreg.model.surface_fit import SurfaceFit
from gnnreg.optimisation import Optimisation
from gnnreg.parts import build, spec
from gnnreg.registration.phi import BasisCache, Phi

__all__ = ["REFERENCE_LANDMARKS", "GNNRegModule", "to_world"]

#: what carries the reference's own points to a target (see ``reference_landmarks``)
REFERENCE_LANDMARKS = ("mesh", "image")


def _inside_scan(batch: dict) -> dict:
    """The batch with the ground-truth surface vertices outside the scan removed (with their
    normals, curvature and labels): where a vertebra was cut by the field of view its surface there
    is the crop's closing cap, not bone, so the mesh terms ignore it as L_seg ignores the voxels
    (``scan``). A batch without ``scan`` or fully inside it is returned unchanged."""
    scan = batch.get("scan")
    if scan is None or bool(scan.all()):
        return batch
    keys = [k for k in ("verts", "normals", "curvature", "subregion") if k in batch]
    out = dict(batch) | {k: list(batch[k]) for k in keys}
    for b, verts in enumerate(batch["verts"]):
        keep = _scan_at(scan[b, 0], verts)
        for key in keys:
            out[key][b] = batch[key][b][keep]
    return out


def _partial_scan(batch: dict) -> torch.Tensor | None:
    """The batch's ``scan`` where some voxel lies outside it, else ``None`` (L_seg's plain mean)."""
    scan = batch.get("scan")
    return None if scan is None or bool(scan.all()) else scan


def _scan_at(scan: torch.Tensor, verts_model: torch.Tensor) -> torch.Tensor:
    """(V,) True where model-frame points fall in a voxel of ``scan`` (D, H, W) that the scan
    holds, and whose neighbours it holds too (the cap closing a cut lies on the scan's edge)."""
    vox = torch.as_tensor(frames.nearest_voxel(tuple(scan.shape), verts_model.detach().double().cpu().numpy()),
                          device=scan.device)
    inner = -torch.nn.functional.max_pool3d(-scan[None, None].float(), 3, stride=1, padding=1)[0, 0]
    return inner[vox[:, 0], vox[:, 1], vox[:, 2]] > 0.5


class GNNRegModule(L.LightningModule):
    """CNN-GNN registration-by-segmentation (the paper's "Ours").

    Args:
        network: the CNN-GNN (:class:`gnnreg.model.CNNGNN`); its ``spacing_mm`` is the module's.
        loss: the composite loss with its weights and schedules (:class:`gnnreg.losses.CompositeLoss`),
            including the weight of the landmark term (:class:`gnnreg.losses.target.TargetTerm`).
        pose_stage: the classical pose stage before the GNN (our addition,
            :class:`gnnreg.model.pose_stage.PoseStage`); its mode ``none`` is the paper's path.
        phi: the ``Phi`` that carries points over the correspondence
            (:class:`gnnreg.registration.phi.Phi`): the validation TRE, ``evaluate`` and ``transfer``.
        optimisation: learning rates and weight decay (:class:`gnnreg.optimisation.Optimisation`).
        surface_fit: at inference with a given mask, the fit of the network's mesh onto that mask's
            surface (our addition, :class:`gnnreg.model.surface_fit.SurfaceFit`); off by default.
        predicted_fit: at inference without a given mask, the same fit onto the U-Net's own mask's
            surface (:meth:`PoseStage.predicted_targets`, grown by its ``grow_to``); off by default.
            Where the U-Net reaches a part the GNN's mesh falls short of (a real vertebra's long
            spinous process), the mesh follows the mask by up to its ``trim_mm``.
        spacing_mm: the data's voxel spacing (linked from the data config); None: the network's.
        reference_landmarks: what carries the reference's own points (its atlas landmarks, its
            sub-region centroids) to a target (our addition). ``"mesh"`` (the paper, Sec. 2): the
            pairs (v_ref, v_ref + d) from the smoothed reference mesh. ``"image"``: the pairs
            (D_ref, D_target), D_ref the network's deformation of the reference vertebra's own crop
            (kept in the checkpoint): the reference treated as one more image on the pairwise path,
            so the map of the reference onto itself is the identity, while the network does not map
            the smoothed mesh onto its own vertebra exactly.
        variable_reference: train with a random training vertebra's mesh as input each step (the
            "Variable ref." ablation; needs ``data.reference_pool: true``).
        **flat_hparams: the flat keys of earlier versions (``lambda_edge``, ``pose_init``,
            ``interpolator``, ...), as old checkpoints hold them; mapped onto the parts
            (:func:`gnnreg.flat_hparams.parts_from_flat`) and not to be combined with them.
    """

    def __init__(
        self,
        network: CNNGNN | None = None,
        loss: CompositeLoss | None = None,
        pose_stage: PoseStage | None = None,
        phi: Phi | None = None,
        optimisation: Optimisation | None = None,
        spacing_mm: float | None = None,
        reference_landmarks: str = "mesh",
        variable_reference: bool = False,
        surface_fit: SurfaceFit | None = None,
        predicted_fit: SurfaceFit | None = None,
        **flat_hparams,
    ):
        super().__init__()
        if flat_hparams:
            given = [n for n, v in (("network", network), ("loss", loss), ("pose_stage", pose_stage), ("phi", phi),
                                    ("optimisation", optimisation)) if v is not None]
            if given:
                raise ValueError(f"GNNRegModule: flat hyperparameters {sorted(flat_hparams)} given with the parts "
                                 f"{given}: give each setting inside its part")
            parts = parts_from_flat(flat_hparams)
            network, loss, pose_stage, phi, optimisation = (parts[k] for k in ("network", "loss", "pose_stage",
                                                                               "phi", "optimisation"))
            spacing_mm = parts.get("spacing_mm", spacing_mm)
            reference_landmarks = parts.get("reference_landmarks", reference_landmarks)
            variable_reference = parts.get("variable_reference", variable_reference)
        self.network = build(network, CNNGNN, "network")
        self.loss = build(loss, CompositeLoss, "loss")
        self.pose_stage = build(pose_stage, PoseStage, "pose_stage")
        self.phi = build(phi, Phi, "phi")
        self.optimisation = build(optimisation, Optimisation, "optimisation")
        self.surface_fit = build(surface_fit, SurfaceFit, "surface_fit")
        self.predicted_fit = build(predicted_fit, SurfaceFit, "predicted_fit")
        if spacing_mm is None:
            spacing_mm = self.network.spacing_mm if self.network.spacing_mm is not None else 0.5
        if self.network.spacing_mm is None:
            self.network.spacing_mm = float(spacing_mm)
        elif abs(self.network.spacing_mm - spacing_mm) > 1e-9:
            raise ValueError(f"spacing_mm={spacing_mm} differs from the network's spacing_mm={self.network.spacing_mm}")
        if reference_landmarks not in REFERENCE_LANDMARKS:
            raise ValueError(f"reference_landmarks: expected one of {REFERENCE_LANDMARKS}, got {reference_landmarks!r}")
        self.pose_stage.set_geometry(None, spacing_mm)
        self.save_hyperparameters({
            "network": spec(self.network), "loss": spec(self.loss), "pose_stage": spec(self.pose_stage),
            "phi": spec(self.phi), "optimisation": spec(self.optimisation), "spacing_mm": float(spacing_mm),
            "reference_landmarks": reference_landmarks, "variable_reference": bool(variable_reference),
            "surface_fit": spec(self.surface_fit), "predicted_fit": spec(self.predicted_fit)})
        self.reference: ReferenceState | None = None
        self.reference_pool: list[ReferenceState] = []
        self.crop_size: tuple[int, int, int] | None = None
        self.target_term = TargetTerm()
        self.reference_bases = BasisCache()  # the Phi bases of the reference mesh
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
        self.pose_stage.set_geometry(self.crop_size)
        if self.reference is None:  # a checkpoint's reference wins over the data's
            self.reference = ReferenceState.from_mesh(dm.reference_mesh, self.crop_size, spacing)
        if self.hparams.variable_reference:
            if not dm.reference_pool:
                raise ValueError("variable_reference=True needs data.reference_pool: true")
            self.reference_pool = [ReferenceState.from_mesh(r, self.crop_size, spacing)
                                   for r in dm.reference_pool]
        lambda_part = self.loss.lambdas["part"]
        if lambda_part > 0 and self.reference.subregion is None:
            raise ValueError(f"lambda_part={lambda_part} (the part-aware Chamfer) needs sub-region "
                             f"labels, and the data under {getattr(dm, 'root', '?')} has no sub-region map "
                             "for the reference vertebra: add the maps (see `gnnreg subregions`) or set "
                             "--model.init_args.loss.init_args.lambda_part 0")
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
        self.pose_stage.set_geometry(self.crop_size)

    # ----------------------------------------------------------------- forward / loss
    @property
    def uses_mask(self) -> bool:
        """Whether this model takes a given vertebra mask (its network's ``input_mode``)."""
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
        scan holds the crop, ``mask_known`` where the mask is known (:mod:`gnnreg.model.inputs`).
        ``batch`` gives the ground-truth surfaces for a training step with ``pose_target: gt``;
        otherwise the pose is fitted to the given mask's surface where a mask is given, and to
        the U-Net's mask elsewhere."""
        x = self.network_input(image, mask, fov, mask_known)
        ref = reference or self.reference
        verts = ref.verts_model.to(x.device)
        given = given_mask(self.network.input_mode, x)
        made: dict[str, list] = {}  # the given masks' surfaces, made once for the pose stage and the fit

        def given_surfaces() -> list:
            if "surfaces" not in made:
                made["surfaces"] = self.pose_stage.given_targets(*given)
            return made["surfaces"]

        result: list[PoseResult] = []
        pose = None
        if self.pose_stage.enabled:

            def pose(logits):
                if batch is not None and self.training and self.pose_stage.target == "gt":
                    result.append(self.pose_stage.ground_truth_poses(ref, batch))
                else:
                    # the given mask's surface where there is one, the U-Net's elsewhere (made only there)
                    targets = given_surfaces() if given is not None else [None] * len(logits)
                    # where each target's surface is known: the given mask's region, else the scan's
                    known = [given[1][b] if t is not None else None if fov is None else fov[b]
                             for b, t in enumerate(targets)]
                    if any(t is None for t in targets):
                        predicted = self.pose_stage.predicted_targets(logits, known=fov)
                        targets = [t if t is not None else p for t, p in zip(targets, predicted, strict=True)]
                    result.append(self.pose_stage(verts, targets, known))
                return result[-1].affine

        out = self.network(x, verts, ref.faces.to(x.device), ref.edge_index.to(x.device), pose=pose)
        if result:
            out["pose_fits"] = result[-1].fits
        if not self.training and (self.surface_fit.enabled and given is not None or self.predicted_fit.enabled):
            out["meshes"] = [*out["meshes"][:-1], self.fit_final(out["meshes"][-1], out["seg_logits"], given,
                                                                 given_surfaces, fov, ref)]
        return out

    def fit_final(self, meshes: torch.Tensor, seg_logits: torch.Tensor, given, given_surfaces, fov,
                  ref: ReferenceState) -> torch.Tensor:
        """The batch's final meshes (B, V, 3, model frame) fitted onto a mask's surface: an item with
        a given mask onto that mask's (:attr:`surface_fit`, :meth:`PoseStage.given_targets`), one
        without onto the U-Net's own (:attr:`predicted_fit`, :meth:`PoseStage.predicted_targets`);
        an item whose fit is off keeps its mesh. ``given`` is the (mask, mask_known) pair or None,
        ``given_surfaces`` makes the given masks' surfaces, ``fov`` where the scan holds each crop."""
        surfaces = given_surfaces() if given is not None else [None] * len(meshes)
        jobs = [(self.surface_fit, found, given[1][b, 0] > 0.5) if found is not None and self.surface_fit.enabled
                else None for b, found in enumerate(surfaces)]
        if self.predicted_fit.enabled and any(found is None for found in surfaces):
            predicted = self.pose_stage.predicted_targets(seg_logits, known=fov, grow_to=self.predicted_fit.grow_to)
            for b, (found, own) in enumerate(zip(surfaces, predicted, strict=True)):
                if found is None and own is not None:
                    scan = fov[b, 0] > 0.5 if fov is not None else torch.ones(
                        seg_logits.shape[-3:], dtype=torch.bool, device=meshes.device)
                    jobs[b] = (self.predicted_fit, own, scan)
        return self._fitted(meshes, jobs, ref)

    def _fitted(self, meshes: torch.Tensor, jobs: list, ref: ReferenceState) -> torch.Tensor:
        """Per item, ``None`` (the mesh as it is) or (fit, (surface points, normals), known region):
        the mesh fitted onto that surface; vertices outside the known region (where the scan or the
        mask says nothing) follow the fit of the others. The fit runs in mm (the model frame scaled
        by the crop's half extent), where its ``trim_mm`` is meant."""
        faces = ref.faces.cpu().numpy()
        edges = ref.edge_index.cpu().numpy().T
        fitted = []
        for b, job in enumerate(jobs):
            verts = meshes[b].detach().double().cpu().numpy()
            if job is None:
                fitted.append(verts)
                continue
            fit, found, known = job
            mm = frames.half_extent_mm(tuple(known.shape), float(self.network.spacing_mm))
            inside = _scan_at(known, meshes[b]).cpu().numpy()
            fitted.append(fit(verts * mm, faces, edges, np.asarray(found[0]) * mm, found[1], inside) / mm)
        return torch.as_tensor(np.stack(fitted), dtype=meshes.dtype, device=meshes.device)

    @staticmethod
    def batch_inputs(batch: dict) -> dict:
        """The given-mask parts of a batch (``forward``'s keyword arguments): the data module's
        ``given_mask``, ``fov`` and ``mask_known`` where it made them."""
        return {"mask": batch.get("given_mask"), "fov": batch.get("fov"), "mask_known": batch.get("mask_known")}

    def _input_reference(self) -> ReferenceState:
        if self.hparams.variable_reference and self.training and self.reference_pool:
            i = int(torch.randint(len(self.reference_pool), (1,)))
            return self.reference_pool[i]
        return self.reference

    def compute_loss(self, batch: dict, ref: ReferenceState, out: dict):
        batch = _inside_scan(batch)
        # kappa(u | kappa_max) = min(1 + |mean curvature|, kappa_max), as gnnreg.mesh.curvature.curvature_weights
        gt_weights = [torch.clamp(1.0 + k.abs(), max=self.loss.kappa_max) for k in batch["curvature"]]
        meshes = out["meshes"]
        # D_p regularised on the local (GNN) part: the pose and global affine stages, when on, are
        # smooth by construction and would otherwise be penalised by the graph Laplacian
        disp = meshes[-1] - out["gnn_start"]
        # sub-region labels for the part-aware Chamfer; the loss refuses their absence when it needs them
        pred_labels = None if ref.subregion is None else torch.as_tensor(ref.subregion, dtype=torch.long)
        total, terms, weights = self.loss(int(self.global_step), out["seg_logits"], batch["mask"], meshes, ref.faces,
                                          ref.edges, ref.face_pairs, disp, batch["verts"], batch["normals"],
                                          gt_weights, pred_labels=pred_labels, gt_labels=batch.get("subregion"),
                                          seg_known=_partial_scan(batch))
        if self.loss.lambda_target > 0:
            triangulation = self.reference_bases(Phi(), id(ref), ref.verts_world, ref.faces.cpu().numpy())
            terms["target"] = self.target_term(batch, ref, meshes[-1], triangulation)
            weights["target"] = self.loss.lambda_target
            total = total + self.loss.lambda_target * terms["target"]
        return total, terms, weights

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
        """Per-vertebra Dice, ASSD and mean TRE-reference (:func:`gnnreg.evaluation.validation.validation_rows`)."""
        return validation_rows(self(batch["image"]), batch, self.reference, self.phi, self._landmarks)

    def _landmarks(self):
        """(the landmark frame, its ``Phi`` basis) that carry the reference's target points in
        :meth:`evaluate_batch`, as the evaluation does (``reference_landmarks``, ``interpolator``);
        with ``"image"`` computed once per validation / test epoch, since it depends on the weights."""
        if self.hparams.reference_landmarks == "mesh":
            ref = self.reference
            return ref.verts_world, self.reference_bases(self.phi, id(ref), ref.verts_world, ref.faces.cpu().numpy())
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
        return self.optimisation.optimizer(self.network)
