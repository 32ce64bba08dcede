"""Normal losses: inter-mesh normal distance L_norm,inter and intra-mesh normal consistency
L_norm,intra (appendix "Inter-mesh / Intra-mesh Normal Distance Loss").

Normals come from :mod:`gnnreg.mesh.topology` (vertex normal = area-weighted average of the
normals of the faces a vertex belongs to). Vertices are (V, 3) or (B, V, 3) sharing one ``faces``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from gnnreg.losses.chamfer import check_point_pair, check_points, gather_points, nearest_neighbours
from gnnreg.losses.edge import check_indices
from gnnreg.mesh.topology import face_normals, vertex_normals
from gnnreg.mesh.topology import face_pairs as make_face_pairs


def _per_sample(fn: Callable[[torch.Tensor], torch.Tensor], verts: torch.Tensor) -> torch.Tensor:
    """Apply an unbatched topology function to (V, 3) or to every sample of (B, V, 3)."""
    return fn(verts) if verts.ndim == 2 else torch.stack([fn(v) for v in verts])


def inter_normal_distance(
    pred_verts: torch.Tensor,
    pred_faces: torch.Tensor,
    gt_verts: torch.Tensor,
    gt_normals: torch.Tensor,
    nearest: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Inter-mesh normal distance (appendix):

        L = 1/|V_gt| sum_u [1 - cos(n(u), n(v~))]  +  1/|V_p| sum_v [1 - cos(n(v), n(u~))],

    v~ the predicted vertex nearest to u, u~ the ground-truth vertex nearest to v.

    Args:
        pred_verts: (V, 3) or (B, V, 3); predicted normals are recomputed from them with
            :func:`gnnreg.mesh.topology.vertex_normals`, so the loss is differentiable w.r.t. them.
        pred_faces: (F, 3) long, shared by the batch.
        gt_verts, gt_normals: (U, 3) or (B, U, 3); normals need not be unit length.
        nearest: optional ``(gt_to_pred, pred_to_gt)`` from :func:`nearest_neighbours`.
    """
    check_point_pair("pred_verts", pred_verts, "gt_verts", gt_verts)
    check_points("gt_normals", gt_normals)
    if gt_normals.shape != gt_verts.shape:
        raise ValueError(f"gt_normals {tuple(gt_normals.shape)} must match gt_verts {tuple(gt_verts.shape)}")
    check_indices("pred_faces", pred_faces, 3, pred_verts.shape[-2])
    gt_to_pred, pred_to_gt = nearest if nearest is not None else nearest_neighbours(pred_verts, gt_verts)
    pred_normals = _per_sample(lambda v: vertex_normals(v, pred_faces), pred_verts)
    gt_normals = gt_normals.to(pred_verts.dtype)
    gt_term = 1.0 - F.cosine_similarity(gt_normals, gather_points(pred_normals, gt_to_pred), dim=-1)
    pred_term = 1.0 - F.cosine_similarity(pred_normals, gather_points(gt_normals, pred_to_gt), dim=-1)
    return gt_term.mean() + pred_term.mean()


def intra_normal_consistency(
    pred_verts: torch.Tensor, pred_faces: torch.Tensor, face_pairs: torch.Tensor | None = None
) -> torch.Tensor:
    """Intra-mesh normal consistency (appendix):

        L = 1/|E| sum_{f1 ∩ f2 = e} [1 - cos(n(f1), n(f2))],

    the mean over pairs of faces sharing an edge (on a closed manifold mesh the pairs are in
    one-to-one correspondence with the edges). ``face_pairs`` (P, 2) from
    :func:`gnnreg.mesh.topology.face_pairs`; computed from ``pred_faces`` when None (pass it in
    to build it once per topology).
    """
    check_points("pred_verts", pred_verts)
    check_indices("pred_faces", pred_faces, 3, pred_verts.shape[-2])
    pairs = make_face_pairs(pred_faces) if face_pairs is None else face_pairs
    check_indices("face_pairs", pairs, 2, pred_faces.shape[0])
    normals = _per_sample(lambda v: face_normals(v, pred_faces), pred_verts)
    cos = (normals[..., pairs[:, 0], :] * normals[..., pairs[:, 1], :]).sum(-1)
    return (1.0 - cos).mean()
