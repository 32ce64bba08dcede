"""The graph convolution of Eq. 1."""

from __future__ import annotations

import torch
from torch import nn
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import degree


class GraphConvEq1(MessagePassing):
    """Eq. 1: ``f_i' = h( (W0 f_i + b0 + sum_{j in N(i)} (W1 f_j + b1)) / (1 + |N(i)|) )``.

    ``h`` is ReLU when ``activation`` is true, the identity otherwise (the displacement head).
    ``N(i)`` are the sources ``j`` of the edges ``(j -> i)`` in ``edge_index`` (2, E); a mesh's
    :func:`gnnreg.mesh.topology.edge_index` holds both directions. Node features are (V, F) or
    batched (B, V, F) sharing one graph (``node_dim=-2``).

    ``zero_init`` sets W0, b0, W1, b1 to zero, so the layer outputs exactly 0 until trained.
    """

    def __init__(self, in_channels: int, out_channels: int, activation: bool = True, zero_init: bool = False):
        super().__init__(aggr="add", node_dim=-2)
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.activation = bool(activation)
        self.lin0 = nn.Linear(self.in_channels, self.out_channels)  # W0, b0
        self.lin1 = nn.Linear(self.in_channels, self.out_channels)  # W1, b1
        if zero_init:
            for lin in (self.lin0, self.lin1):
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.in_channels:
            raise ValueError(f"GraphConvEq1: expected {self.in_channels} input features, got {x.shape[-1]}")
        num_nodes = x.shape[-2]
        # W1 f_j + b1 is computed once per node, then summed over the neighbours (b1 counted |N(i)| times).
        neighbours = self.propagate(edge_index, x=self.lin1(x), size=(num_nodes, num_nodes))
        deg = degree(edge_index[1], num_nodes=num_nodes, dtype=x.dtype)
        out = (self.lin0(x) + neighbours) / (1.0 + deg)[:, None]
        return torch.relu(out) if self.activation else out

    def message(self, x_j: torch.Tensor) -> torch.Tensor:
        return x_j

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, activation={self.activation}"
