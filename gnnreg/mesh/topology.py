"""Differentiable (torch) mesh quantities shared by the model and the losses.

A mesh is ``verts`` (V, 3) float and ``faces`` (F, 3) long, counter-clockwise seen from outside
(outward normals). Topology-only tensors (edges, face pairs) are built once per mesh topology
and reused for every deformed copy of it.
"""

from __future__ import annotations

import torch


def face_normals(verts: torch.Tensor, faces: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """Per-face normals (F, 3); un-normalised they have length twice the face area."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-12) if normalize else n


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit vertex normals (V, 3): the (area-weighted) average of the normals of the faces a
    vertex belongs to, as the paper's appendix defines n(v)."""
    fn = face_normals(verts, faces, normalize=False)
    vn = torch.zeros_like(verts)
    for c in range(3):
        vn = vn.index_add(0, faces[:, c], fn)
    return torch.nn.functional.normalize(vn, dim=-1, eps=1e-12)


def unique_edges(faces: torch.Tensor) -> torch.Tensor:
    """Undirected edges (E, 2) with ``e[:, 0] < e[:, 1]``, each once."""
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], dim=0)
    e = torch.sort(e, dim=1).values
    n = int(faces.max()) + 1 if faces.numel() else 0
    key = torch.unique(e[:, 0] * n + e[:, 1])  # 1-D keys: much faster than unique(dim=0)
    return torch.stack([key // n, key % n], dim=1)


def edge_index(faces: torch.Tensor) -> torch.Tensor:
    """Directed graph connectivity (2, 2E) for torch-geometric message passing (both ways)."""
    e = unique_edges(faces)
    return torch.cat([e.T, e.flip(1).T], dim=1).contiguous()


def face_pairs(faces: torch.Tensor) -> torch.Tensor:
    """Pairs of faces (P, 2) sharing an edge. On a closed manifold P equals the edge count."""
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], dim=0)
    e = torch.sort(e, dim=1).values
    face_id = torch.arange(faces.shape[0], device=faces.device).repeat(3)
    n = int(faces.max()) + 1 if faces.numel() else 0
    key = e[:, 0] * n + e[:, 1]
    order = torch.argsort(key, stable=True)
    key, face_id = key[order], face_id[order]
    same = key[1:] == key[:-1]
    return torch.stack([face_id[:-1][same], face_id[1:][same]], dim=1)
