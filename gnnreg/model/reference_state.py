"""The reference mesh the network deforms (Sec. 2), in the tensors the network and the loss take:
model-frame vertices, faces, the graph's edges (Eq. 1) and, for evaluation, the mesh's world
vertices, sub-region labels and target points (and, optionally, the reference's own crop). Shared
by the LightningModule (training) and :mod:`gnnreg.registration.ours` (inference)."""

from __future__ import annotations

import numpy as np
import torch

from gnnreg.mesh import topology


class ReferenceState:
    """The reference mesh the network deforms: model-frame vertices, topology and, for
    evaluation, its world vertices, sub-region labels and target points."""

    def __init__(self, verts_model, faces, verts_world=None, subregion=None, target_names=(),
                 targets_world=None, image=None, image_to_world=None):
        self.verts_model = torch.as_tensor(np.asarray(verts_model), dtype=torch.float32)
        self.faces = torch.as_tensor(np.asarray(faces), dtype=torch.long)
        self.edge_index = topology.edge_index(self.faces)
        self.edges = topology.unique_edges(self.faces)
        self.face_pairs = topology.face_pairs(self.faces)
        self.verts_world = None if verts_world is None else np.asarray(verts_world, dtype=np.float64)
        self.subregion = None if subregion is None else np.asarray(subregion)
        self.target_names = list(target_names)
        self.targets_world = None if targets_world is None else np.asarray(targets_world, dtype=np.float64)
        # the reference vertebra's own crop (C, D, H, W) and its model -> world map, kept when the
        # reference's points are carried from the network's deformation of that image
        # (``reference_landmarks: image``, :meth:`gnnreg.lightning_module.GNNRegModule.landmark_frame`)
        self.image = None if image is None else torch.as_tensor(image, dtype=torch.float32).cpu()
        self.image_to_world = None if image_to_world is None else torch.as_tensor(image_to_world, dtype=torch.float64)

    @classmethod
    def from_mesh(cls, ref, crop_shape, spacing) -> ReferenceState:
        names = list(ref.targets)
        return cls(ref.model_verts(crop_shape, spacing), ref.faces, ref.verts, ref.subregion, names,
                   np.stack([ref.targets[n] for n in names]) if names else None)

    def model_to_world(self) -> np.ndarray:
        """The 4x4 map from the model-frame vertices to the world vertices (an exact affine:
        :meth:`data_modules.reference_mesh.ReferenceMesh.model_verts`), recovered by least squares."""
        if self.verts_world is None:
            raise ValueError("ReferenceState.model_to_world: this reference has no world vertices")
        src = np.c_[self.verts_model.detach().cpu().double().numpy(), np.ones(len(self.verts_world))]
        m = np.eye(4)
        m[:3] = np.linalg.lstsq(src, self.verts_world, rcond=None)[0].T
        return m

    def state(self) -> dict:
        """Plain tensors and lists only, so checkpoints load with ``weights_only=True``."""
        def t(x):
            return None if x is None else torch.as_tensor(np.asarray(x))

        return {"verts_model": self.verts_model.cpu(), "faces": self.faces.cpu(),
                "verts_world": t(self.verts_world), "subregion": t(self.subregion),
                "target_names": list(self.target_names), "targets_world": t(self.targets_world),
                "image": self.image, "image_to_world": self.image_to_world}

    def to(self, device) -> ReferenceState:
        for k in ("verts_model", "faces", "edge_index", "edges", "face_pairs"):
            setattr(self, k, getattr(self, k).to(device))
        return self
