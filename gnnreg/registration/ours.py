""""Ours": registration through the GNN-deformed reference mesh (Sec. 2).

Reference -> target: the pairs (v_ref, v_ref + d_p) carried by Phi. Pairwise t1 -> t2 through
the reference: (v_t1, v_t1 - d_t1 + d_t2) = (v_ref + d_t1, v_ref + d_t2), i.e. the two deformed
meshes' vertices, so N images need N network passes and then one interpolator per pair.
:class:`DirectPairwiseMethod` is the paper's "without the intermediate reference" experiment
(and the test protocol of the "Variable ref." ablation): t1's own surface is the network's input
mesh for t2's image.
"""

from __future__ import annotations

import numpy as np
import torch

from data_modules.reference_mesh import reference_from_mask
from gnnreg.evaluation.metrics import dice
from gnnreg.mesh import frames
from gnnreg.model.reference_state import ReferenceState
from gnnreg.registration.methods import PointTransfer, ReferenceToTarget, RegistrationMethod, mesh_mask_on_crop


def _world(item: dict, verts_model: np.ndarray) -> np.ndarray:
    return frames.apply_affine(item["model_to_world"].double().numpy(), verts_model)


class GNNRegMethod(RegistrationMethod):
    """Wraps a trained :class:`gnnreg.lightning_module.GNNRegModule` (its reference travels in the
    checkpoint). With ``use_masks`` (a mask-conditioned model only) each item's mask is given to
    the network beside its image: the "given masks" track."""

    def __init__(self, module, crop_size, spacing: float, name: str = "Ours", use_masks: bool = False):
        if use_masks and not getattr(module, "uses_mask", False):
            raise ValueError(f"{name}: use_masks needs a mask-conditioned model (input_mode image+mask)")
        self.use_masks = bool(use_masks)
        self.track = "given masks" if use_masks else "image only"
        self.module = module.eval()
        self.reference = module.reference
        self.crop_size = tuple(int(c) for c in crop_size)
        self.spacing = float(spacing)
        self.name = name
        self._cache: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self.phi = module.phi  # the model's Phi (interpolator)
        # Phi's basis (Delaunay, or the factorised thin-plate system) of each deformed mesh (the
        # source of all its pairs) and of the reference: N of them for the N^2 pairs, not one per pair
        self._bases: dict[object, object] = {}
        self._landmarks: np.ndarray | None = None
        self._faces = module.reference.faces.cpu().numpy()  # every deformed mesh's (the reference's)

    @torch.inference_mode()
    def deform(self, item: dict, verts_model=None, faces=None) -> tuple[np.ndarray, np.ndarray]:
        """(deformed vertices in world mm, segmentation logits) for one item."""
        device = self.module.device
        image = item["image"][None].to(device)
        parts = {"fov": item["fov"][None].to(device)} if "fov" in item else {}  # where the scan holds the crop
        if self.use_masks:
            parts |= {"mask": item["given_mask"][None].to(device), "mask_known": item["mask_known"][None].to(device)}
        reference = None if verts_model is None else ReferenceState(verts_model, faces).to(device)
        out = self.module(image, reference, **parts)
        verts = out["meshes"][-1][0].double().cpu().numpy()
        return _world(item, verts), out["seg_logits"][0, 0].cpu().numpy()

    def _predict(self, item: dict) -> tuple[np.ndarray, np.ndarray]:
        key = (item["case"], item["vertebra"])
        if key not in self._cache:
            self._cache[key] = self.deform(item)
        return self._cache[key]

    def _basis(self, key, src: np.ndarray):
        if key not in self._bases:
            self._bases[key] = self.phi.basis(src, self._faces)
        return self._bases[key]

    def landmark_frame(self) -> np.ndarray:
        """The world vertices that carry the reference's points (the model's
        ``reference_landmarks``: the reference mesh, or the network's deformation of the
        reference's own image), computed once."""
        if self._landmarks is None:
            self._landmarks = np.asarray(self.module.landmark_frame(), dtype=np.float64)
        return self._landmarks

    def _map(self, src_key, src: np.ndarray, dst_key, dst: np.ndarray):
        """Phi from ``src`` to ``dst`` with the cached bases of both (the second only when Phi
        needs it: the inverse-consistent spline)."""
        dst_basis = self._basis(dst_key, dst) if self.phi.inverse_consistent else None
        return self.phi(src, dst, self._basis(src_key, src), dst_basis=dst_basis)

    def reference_to_target(self, target: dict) -> ReferenceToTarget:
        pred_world, logits = self._predict(target)
        phi = self._map("landmarks", self.landmark_frame(), (target["case"], target["vertebra"]), pred_world)
        mask = mesh_mask_on_crop(target, pred_world, self.reference.faces.cpu().numpy(), self.crop_size, self.spacing)
        gt = target["mask"][0].numpy() > 0.5
        return ReferenceToTarget(mask, pred_world, phi, {"dice_cnn": dice(logits > 0, gt)})

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        return self._map((source["case"], source["vertebra"]), self._predict(source)[0],
                         (target["case"], target["vertebra"]), self._predict(target)[0])


class DirectPairwiseMethod(GNNRegMethod):
    """Pairwise registration without the fixed reference: the source's own (smoothed, decimated)
    surface is deformed onto the target image."""

    def __init__(self, module, crop_size, spacing: float, n_vertices: int, smoothing: int,
                 name: str = "Ours (direct pairwise)"):
        super().__init__(module, crop_size, spacing, name)
        self.n_vertices, self.smoothing = int(n_vertices), int(smoothing)

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        crop_to_world = source["model_to_world"].double().numpy() @ frames.model_frame(self.crop_size, self.spacing)
        gt_world = _world(source, source["verts"].double().numpy())
        mesh, _ = reference_from_mask(source["mask"][0].numpy() > 0.5, crop_to_world, gt_world, None,
                                      self.n_vertices, self.smoothing, name=f"{source['case']} surface")
        src_world = np.asarray(mesh.vertices)
        # the source mesh enters the target's crop at the same model-frame position (both crops are
        # centred on their vertebra), exactly as the fixed reference does
        src_model = frames.apply_affine(np.linalg.inv(source["model_to_world"].double().numpy()), src_world)
        moved, _ = self.deform(target, torch.as_tensor(src_model, dtype=torch.float32),
                               torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long))
        return self.phi(src_world, moved, faces=np.asarray(mesh.faces))


class PredictedSurfacePairwiseMethod(GNNRegMethod):
    """Pairwise registration without the fixed reference in between, image-only (our variant,
    ours): the source's own predicted surface -- the reference deformed onto the source image
    -- is the network's input mesh for the target image (posed onto the target's U-Net mask first
    when the model has the pose stage), so a pair costs one network pass and carries one
    correspondence error instead of the two of the path through the reference."""

    def __init__(self, module, crop_size, spacing: float, name: str = "Ours (predicted-surface pairwise)"):
        super().__init__(module, crop_size, spacing, name)

    def pairwise(self, source: dict, target: dict) -> PointTransfer:
        src_world = self._predict(source)[0]
        src_model = frames.apply_affine(np.linalg.inv(source["model_to_world"].double().numpy()), src_world)
        moved, _ = self.deform(target, torch.as_tensor(src_model, dtype=torch.float32), self.reference.faces.cpu())
        return self.phi(src_world, moved, faces=self._faces)
