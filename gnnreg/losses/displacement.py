"""Displacement regularisation loss L_disp (appendix Eqs. loss-displacement and loss-disp-w)."""

from __future__ import annotations

from typing import Literal

import torch

from gnnreg.losses.chamfer import check_points
from gnnreg.losses.edge import check_indices

Weighting = Literal["inverse_length", "uniform"]
WEIGHTINGS = ("inverse_length", "uniform")


def neighbour_weights(
    verts: torch.Tensor, edges: torch.Tensor, weighting: Weighting = "inverse_length", eps: float = 1e-12
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Directed neighbour pairs and their weights w(v, v_nbr), Eq. (loss-disp-w).

    Returns ``(src, dst, w)``: for every directed pair, vertex ``src`` has neighbour ``dst`` with
    weight ``w`` (shape (2E,) or (B, 2E)), and the weights of each vertex sum to one:

    * ``"inverse_length"``: w = (1/||v - v_nbr||) / sum_{v' in N(v)} 1/||v - v'|| (the paper);
      lengths are clamped below at ``eps``.
    * ``"uniform"``: w = 1/|N(v)| (the paper's "Laplacian" ablation, uniform Laplacian smoothing).

    Raises ValueError if a vertex has no neighbour (its weights would be 0/0).
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting: expected one of {WEIGHTINGS}, got {weighting!r}")
    num_verts = verts.shape[-2]
    src = torch.cat([edges[:, 0], edges[:, 1]])
    dst = torch.cat([edges[:, 1], edges[:, 0]])
    degree = torch.bincount(src, minlength=num_verts)
    if bool((degree == 0).any()):
        isolated = torch.nonzero(degree == 0).flatten()
        raise ValueError(
            f"edges: {isolated.numel()} vertices have no neighbour (first: {int(isolated[0])}); "
            "the displacement regulariser needs every vertex on an edge"
        )
    if weighting == "uniform":
        w = (1.0 / degree.to(verts.dtype))[src].expand(*verts.shape[:-2], src.shape[0])
        return src, dst, w
    inv_len = 1.0 / (verts[..., src, :] - verts[..., dst, :]).norm(dim=-1).clamp_min(eps)
    total = torch.zeros(*verts.shape[:-2], num_verts, dtype=verts.dtype, device=verts.device)
    total = total.index_add(-1, src, inv_len)
    return src, dst, inv_len / total[..., src]


def displacement_regularisation(
    displacements: torch.Tensor,
    verts: torch.Tensor,
    edges: torch.Tensor,
    weighting: Weighting = "inverse_length",
    detach_weights: bool = True,
) -> torch.Tensor:
    """Displacement regularisation, Eq. (loss-displacement):

        L_disp = 1/|V| sum_v || d(v) - sum_{v_nbr in N(v)} w(v, v_nbr) d(v_nbr) ||^2,

    the mean squared difference between each vertex's displacement and the weighted average of
    its neighbours' displacements (a discrete derivative of the displacement field). It is zero
    for a translation (constant field) under either weighting, since the weights sum to one.

    Args:
        displacements: predicted displacements D_p, (V, 3) or (B, V, 3).
        verts: positions the weights are computed from, same shape. The paper writes
            w on M_p^tgt, so callers pass the *predicted* (deformed) mesh the displacement leads
            to; with ``weighting="uniform"`` only their count matters.
        edges: (E, 2) unique undirected edges (:func:`gnnreg.mesh.topology.unique_edges`).
        weighting: ``"inverse_length"`` (Eq. loss-disp-w) or ``"uniform"`` (the "Laplacian" ablation).
        detach_weights: if True (default) no gradient flows through w, only through the
            displacements. As in Laplacian-smoothing losses with fixed weights (Vox2Cortex's
            uniform Laplacian; pytorch3d's ``mesh_laplacian_smoothing`` builds its operator under
            ``no_grad``) w is treated as the current discretisation of the smoothness operator:
            otherwise the network could lower the loss by moving vertices to re-weight neighbours
            instead of smoothing D_p, and d(1/l)/dl = -1/l^2 is unbounded for short edges.
    """
    check_points("displacements", displacements)
    check_points("verts", verts)
    if displacements.shape != verts.shape:
        raise ValueError(f"displacements {tuple(displacements.shape)} must match verts {tuple(verts.shape)}")
    check_indices("edges", edges, 2, verts.shape[-2])
    src, dst, w = neighbour_weights(verts.detach() if detach_weights else verts, edges, weighting)
    neighbour_mean = torch.zeros_like(displacements).index_add(
        -2, src, w.unsqueeze(-1) * displacements[..., dst, :]
    )
    return ((displacements - neighbour_mean) ** 2).sum(-1).mean()
