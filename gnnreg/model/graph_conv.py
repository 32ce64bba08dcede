"""The graph convolution of Eq. 1."""

from __future__ import annotations

import warnings

import torch
from torch import nn
from torch_geometric.nn import MessagePassing
from torch_geometric.utils import degree


class _NeighbourSum(torch.autograd.Function):
    """``A @ x`` for a sparse CSR ``A``, its gradient ``A^T @ g`` from a prebuilt CSR ``A^T``:
    torch's own backward of a CSR product transposes ``A`` on every call (most of its time
    here)."""

    @staticmethod
    def forward(ctx, a, a_t, x):
        ctx.a_t = a_t
        return a @ x

    @staticmethod
    def backward(ctx, grad):
        return None, None, ctx.a_t @ grad


class NeighbourSum:
    """``sum_{j in N(i)} x_j`` over the edges ``(j -> i)`` of ``edge_index`` (2, E), as a sparse
    matrix product (a repeated edge counts as often as it occurs, as in the scatter sum), and each
    node's in-degree ``|N(i)|``. On the CPU this is faster than a scatter over the edges, forward
    and backward (``benchmarks/model_speed.py`` times the GNN stages). The last operator is kept per
    ``edge_index`` tensor (the reference mesh's, the same object every step)."""

    _last: tuple | None = None

    def __init__(self, edge_index: torch.Tensor, num_nodes: int, dtype: torch.dtype):
        ones = torch.ones(edge_index.shape[1], dtype=dtype, device=edge_index.device)
        shape = (num_nodes, num_nodes)
        with warnings.catch_warnings():  # torch calls its CSR layout beta; the product is plain here
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            self.a, self.a_t = (torch.sparse_coo_tensor(index, ones, shape, check_invariants=True).coalesce()
                                .to_sparse_csr() for index in (edge_index.flip(0), edge_index))
        self.degree = degree(edge_index[1], num_nodes=num_nodes, dtype=dtype)

    @classmethod
    def of(cls, edge_index: torch.Tensor, num_nodes: int, dtype: torch.dtype) -> NeighbourSum:
        # an inference tensor has no version counter; an operator built under inference mode is
        # made of inference tensors, which autograd outside it must not see
        version = None if edge_index.is_inference() else edge_index._version
        key = (edge_index, version, num_nodes, dtype, torch.is_inference_mode_enabled())
        last = cls._last
        if last is None or last[0] is not edge_index or last[1:5] != key[1:]:
            cls._last = last = (*key, cls(edge_index, num_nodes, dtype))
        return last[-1]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(V, F) or (B, V, F) -> the same shape."""
        if x.dim() == 2:
            return _NeighbourSum.apply(self.a, self.a_t, x)
        b, v, f = x.shape
        out = _NeighbourSum.apply(self.a, self.a_t, x.transpose(0, 1).reshape(v, b * f))
        return out.reshape(v, b, f).transpose(0, 1)


class GraphConvEq1(MessagePassing):
    """Eq. 1: ``f_i' = h( (W0 f_i + b0 + sum_{j in N(i)} (W1 f_j + b1)) / (1 + |N(i)|) )``.

    ``h`` is ReLU when ``activation`` is true, the identity otherwise (the displacement head).
    ``N(i)`` are the sources ``j`` of the edges ``(j -> i)`` in ``edge_index`` (2, E); a mesh's
    :func:`gnnreg.mesh.topology.edge_index` holds both directions. Node features are (V, F) or
    batched (B, V, F) sharing one graph (``node_dim=-2``).

    ``zero_init`` sets W0, b0, W1, b1 to zero, so the layer outputs exactly 0 until trained.

    The neighbour sum is PyG's message passing (a scatter over the edges), on the CPU the same sum
    as a sparse matrix product (:class:`NeighbourSum`, faster there); ``sparse=False`` forces the
    scatter.
    """

    sparse: bool = True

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
        if self.sparse and x.device.type == "cpu":
            neighbour_sum = NeighbourSum.of(edge_index, num_nodes, x.dtype)
            neighbours, deg = neighbour_sum(self.lin1(x)), neighbour_sum.degree
        else:
            neighbours = self.propagate(edge_index, x=self.lin1(x), size=(num_nodes, num_nodes))
            deg = degree(edge_index[1], num_nodes=num_nodes, dtype=x.dtype)
        out = (self.lin0(x) + neighbours) / (1.0 + deg)[:, None]
        return torch.relu(out) if self.activation else out

    def message(self, x_j: torch.Tensor) -> torch.Tensor:
        return x_j

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, activation={self.activation}"
