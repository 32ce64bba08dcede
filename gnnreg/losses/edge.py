"""Edge length loss L_edge (appendix "Edge Length Loss")."""

from __future__ import annotations

import torch

from gnnreg.losses.chamfer import check_points


def check_indices(name: str, index: torch.Tensor, columns: int, num_verts: int) -> None:
    """Raise ValueError unless ``index`` is a non-empty integer (N, columns) tensor of vertex
    indices in [0, num_verts) (faces: columns=3, edges and pairs: columns=2)."""
    if not isinstance(index, torch.Tensor) or index.ndim != 2 or index.shape[1] != columns or not len(index):
        shape = tuple(index.shape) if isinstance(index, torch.Tensor) else type(index).__name__
        raise ValueError(f"{name}: expected an (N, {columns}) tensor with N > 0, got {shape}")
    if index.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"{name}: expected an integer (long) tensor, got {index.dtype}")
    low, high = (int(x) for x in torch.aminmax(index))
    if low < 0 or high >= num_verts:
        raise ValueError(f"{name}: indices must lie in [0, {num_verts}), got [{low}, {high}]")


def edge_length(pred_verts: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Mean squared edge length, L_edge = 1/|E| sum_{(v1, v2) in E} ||v1 - v2||^2.

    ``pred_verts`` (V, 3) or (B, V, 3); ``edges`` (E, 2) unique undirected edges
    (:func:`gnnreg.mesh.topology.unique_edges`), shared by the batch.
    """
    check_points("pred_verts", pred_verts)
    check_indices("edges", edges, 2, pred_verts.shape[-2])
    d = pred_verts[..., edges[:, 0], :] - pred_verts[..., edges[:, 1], :]
    return (d**2).sum(-1).mean()
