"""The registration network f_theta (Sec. 3): a residual U-Net (CNN module) and a GNN that
deforms the reference mesh in ``steps`` deformation steps, after Vox2Cortex (Bongratz et al.,
CVPR 2022)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from gnnreg.mesh import topology
from gnnreg.model.deformation import DeformationStep
from gnnreg.model.global_pose import MODES as POSE_MODES
from gnnreg.model.global_pose import GlobalAffine, transform_points
from gnnreg.model.inputs import input_channels
from gnnreg.model.sampling import alphas_to_model, model_to_norm_for, sample_features
from gnnreg.model.unet import ResidualUNet3D
from gnnreg.parts import Part


def batched_vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit vertex normals (B, V, 3) of meshes (B, V, 3) sharing ``faces``.

    :func:`gnnreg.mesh.topology.vertex_normals` indexes and accumulates along dim 0 only, so the
    batch is moved behind the vertex axis for the call.
    """
    return topology.vertex_normals(verts.transpose(0, 1), faces).transpose(0, 1)


#: the GNN step's displacement: as predicted (the paper) or along the vertex normals only
RESIDUALS = ("free", "normal")


class CNNGNN(Part, nn.Module):
    """CNN + GNN registration network.

    Args:
        encoder_channels: U-Net encoder channels, fine -> coarse (Vox2Cortex: 16-32-64-128-256).
        decoder_channels: U-Net decoder channels, coarse -> fine; ``None`` mirrors the encoder.
        norm: U-Net normalisation, ``"instance"``, ``"batch"`` or ``"none"``.
        gnn_hidden: width of the GNN features f_GNN.
        gnn_layers_per_step: Eq. 1 layers per deformation step (before the displacement head).
        steps: number of deformation steps M (Vox2Cortex: 4).
        alphas: the distances list of Eq. 3 in **millimetres** along the vertex normal
            (default 0, +-1, +-2 mm: 0, +-2, +-4 voxels at the paper's spacing); converted at
            each call to model-frame units from the image's shape and ``spacing_mm``. ``[0.0]``
            is the "w/o norm. feat." ablation.
        spacing_mm: the (isotropic) voxel spacing of the prepared crops; ``None`` until the owner sets
            it (:class:`gnnreg.lightning_module.GNNRegModule` gives its data's spacing).
        feature_levels: which U-Net feature maps are sampled, indices into its ``features``
            (coarse -> fine; 0 = bottleneck, -1 = full resolution); ``None`` takes all of them.
        global_pose: ``"none"``, ``"affine"`` or ``"similarity"`` -- an optional global transform
            (our addition) predicted from the bottleneck and applied before the GNN steps.
        propagate_coords: append the current vertex coordinates to the GNN features passed to the
            next step (Vox2Cortex's ``PROPAGATE_COORDS``). The first step's "previous GNN
            features" of Eq. 2 are always the vertex coordinates.
        deep_supervision: also return the U-Net's coarser logits (``seg_logits_aux``).
        residual: ``"free"`` (the paper: each step's displacement as the GNN predicts it) or
            ``"normal"`` (our addition: each step's displacement projected onto the
            current vertex normals, so the GNN moves the surface but cannot slide vertices along it;
            the correspondence along the surface is then the pose stage's).
        unet_precision: the U-Net's arithmetic, ``"32"``, ``"bf16"`` or ``"auto"``
            (:class:`gnnreg.model.unet.ResidualUNet3D`'s ``precision``); the GNN is float32.
        unet_memory_format: ``"contiguous"`` or ``"channels_last"`` (its ``memory_format``).
        input_mode: ``"image"`` (the paper: the CT crop alone) or ``"image+mask"`` (the CT crop,
            its field of view, a given vertebra mask and where that mask is known;
            :mod:`gnnreg.model.inputs`).

    ``forward(image, verts, faces, edge_index=None, pose=None)`` takes the input (B, C, D, H, W) of
    its ``input_mode`` (C = 1 for the CT alone, :func:`gnnreg.model.inputs.assemble` otherwise),
    the reference mesh in the model frame -- ``verts`` (V, 3) or (B, V, 3) -- and its ``faces`` (F, 3); any
    topology works (``edge_index`` (2, E) is built from ``faces`` when not given). ``pose`` is the
    classical pose stage (:mod:`gnnreg.model.pose_stage`): a (B, 4, 4) model-frame transform, or a
    callable taking the segmentation logits and returning one, applied to the reference before
    the GNN steps (and before the learnt global pose, when that is on too). It returns a dict:

    * ``seg_logits`` (B, 1, D, H, W);
    * ``meshes``: vertices (B, V, 3) after each stage -- the global pose (only when it is on), then
      each of the ``steps`` deformation steps; the last is the prediction M_p^tgt;
    * ``displacements``: D_p = final - input vertices (B, V, 3), including the pose stages;
    * ``global_affine``: (B, 4, 4) or ``None``; ``pose``: the pose stage's (B, 4, 4) or ``None``;
    * ``gnn_start``: the vertices the GNN steps start from (after the pose stages; the pose
      stage's own mesh is not in ``meshes``: it has no parameters to supervise);
    * ``seg_logits_aux`` (list) only with ``deep_supervision``.
    """

    def __init__(
        self,
        encoder_channels: Sequence[int] = (16, 32, 64, 128, 256),
        decoder_channels: Sequence[int] | None = None,
        norm: str = "instance",
        gnn_hidden: int = 64,
        gnn_layers_per_step: int = 3,
        steps: int = 4,
        alphas: Sequence[float] = (-2.0, -1.0, 0.0, 1.0, 2.0),
        spacing_mm: float | None = None,
        feature_levels: Sequence[int] | None = None,
        global_pose: str = "none",
        propagate_coords: bool = True,
        deep_supervision: bool = False,
        residual: str = "free",
        unet_precision: str = "32",
        unet_memory_format: str = "contiguous",
        input_mode: str = "image",
    ):
        super().__init__()
        self.input_mode = input_mode
        self.in_channels = input_channels(input_mode)
        if residual not in RESIDUALS:
            raise ValueError(f"residual: expected one of {RESIDUALS}, got {residual!r}")
        self.residual = residual
        if steps < 1:
            raise ValueError(f"steps: need at least one deformation step, got {steps}")
        if len(alphas) == 0:
            raise ValueError("alphas: need at least one distance (use [0.0] for on-surface sampling only)")
        if spacing_mm is not None and spacing_mm <= 0:
            raise ValueError(f"spacing_mm: must be positive, got {spacing_mm}")
        if global_pose not in ("none", *POSE_MODES):
            raise ValueError(f"global_pose: expected one of {('none', *POSE_MODES)}, got {global_pose!r}")
        self.unet = ResidualUNet3D(
            self.in_channels, 1, encoder_channels, decoder_channels, norm=norm, deep_supervision=deep_supervision,
            precision=unet_precision, memory_format=unet_memory_format,
        )
        channels = self.unet.feature_channels
        levels = range(len(channels)) if feature_levels is None else feature_levels
        try:
            self.feature_levels = sorted({range(len(channels))[int(level)] for level in levels})
        except IndexError:
            raise ValueError(
                f"feature_levels: indices must lie in [-{len(channels)}, {len(channels) - 1}] "
                f"({len(channels)} U-Net feature maps), got {list(levels)}"
            ) from None
        if not self.feature_levels:
            raise ValueError("feature_levels: need at least one level")
        self.alphas = [float(a) for a in alphas]
        self.spacing_mm = None if spacing_mm is None else float(spacing_mm)
        self.propagate_coords = bool(propagate_coords)
        cnn_channels = len(self.alphas) * sum(channels[level] for level in self.feature_levels)
        self.global_pose = None if global_pose == "none" else GlobalAffine(channels[0], mode=global_pose)
        later_gnn = gnn_hidden + (3 if self.propagate_coords else 0)
        self.steps = nn.ModuleList(
            DeformationStep(cnn_channels, 3 if m == 0 else later_gnn, gnn_hidden, gnn_layers_per_step)
            for m in range(int(steps))
        )

    def forward(
        self,
        image: torch.Tensor,
        verts: torch.Tensor,
        faces: torch.Tensor,
        edge_index: torch.Tensor | None = None,
        pose=None,
    ) -> dict:
        if image.dim() != 5 or image.shape[1] != self.in_channels:
            raise ValueError(f"image: expected (B, {self.in_channels}, D, H, W) for input_mode "
                             f"{self.input_mode!r}, got shape {tuple(image.shape)}")
        batch, shape = image.shape[0], tuple(image.shape[2:])
        if verts.dim() == 2:
            verts = verts[None]
        if verts.dim() != 3 or verts.shape[-1] != 3 or verts.shape[0] not in (1, batch):
            raise ValueError(f"verts: expected (V, 3) or (B={batch}, V, 3), got shape {tuple(verts.shape)}")
        verts = verts.to(image.dtype).expand(batch, -1, -1)
        if faces.dim() != 2 or faces.shape[1] != 3 or faces.numel() == 0:
            raise ValueError(f"faces: expected (F, 3) vertex indices, got shape {tuple(faces.shape)}")
        if int(faces.max()) >= verts.shape[1] or int(faces.min()) < 0:
            raise ValueError(f"faces: indices must lie in [0, {verts.shape[1] - 1}] (the vertex count)")
        faces = faces.long()
        if edge_index is None:
            edge_index = topology.edge_index(faces)
        elif edge_index.dim() != 2 or edge_index.shape[0] != 2:
            raise ValueError(f"edge_index: expected (2, E), got shape {tuple(edge_index.shape)}")

        logits, features, *aux = self.unet(image)
        maps = [features[level] for level in self.feature_levels]
        model_to_norm = model_to_norm_for(shape, verts)
        if self.spacing_mm is None:
            raise RuntimeError("CNNGNN: spacing_mm is not set (the voxel spacing of the crops it is given)")
        alphas = alphas_to_model(self.alphas, shape, self.spacing_mm)

        v, meshes, affine = verts, [], None
        if pose is not None:
            pose = pose(logits) if callable(pose) else pose
            v = transform_points(pose.to(v), v)
        if self.global_pose is not None:
            affine = self.global_pose(features[0])
            v = transform_points(affine, v)
            meshes.append(v)
        f_gnn = gnn_start = v
        for step in self.steps:
            normals = batched_vertex_normals(v, faces)
            f_cnn = sample_features(maps, v, normals, alphas, model_to_norm)
            h, displacement = step(f_cnn, f_gnn, edge_index)
            if self.residual == "normal":
                displacement = (displacement * normals).sum(dim=-1, keepdim=True) * normals
            v = v + displacement
            meshes.append(v)
            f_gnn = torch.cat([h, v], dim=-1) if self.propagate_coords else h

        out = {"seg_logits": logits, "meshes": meshes, "displacements": v - verts, "global_affine": affine,
               "pose": pose, "gnn_start": gnn_start}
        if aux:
            out["seg_logits_aux"] = aux[0]
        return out
