"""One mesh deformation step: Vox2Cortex's "GNN block" built from Eq. 1 and Eq. 2."""

from __future__ import annotations

import torch
from torch import nn

from gnnreg.model.graph_conv import GraphConvEq1


class DeformationStep(nn.Module):
    """Eq. 2 then ``layers`` graph convolutions of Eq. 1 (with ReLU), and a displacement head.

    Input per vertex ``f_i = concat[f_i,CNN, f^_i,GNN]`` (Eq. 2): the features sampled from the
    CNN (Eq. 3) and the previous step's GNN features. The head is one more Eq. 1 layer without
    activation, predicting a (3,) displacement per vertex in model-frame units; it is
    zero-initialised, so before training every step leaves the mesh exactly where it was.

    Args:
        cnn_channels: width of ``f_CNN``.
        gnn_channels: width of the previous GNN features ``f^_GNN``.
        hidden: width of the new GNN features.
        layers: number of Eq. 1 layers before the head (>= 1).
    """

    def __init__(self, cnn_channels: int, gnn_channels: int, hidden: int, layers: int = 3):
        super().__init__()
        if layers < 1 or hidden < 1:
            raise ValueError(f"DeformationStep: need layers >= 1 and hidden >= 1, got {layers}, {hidden}")
        self.cnn_channels = int(cnn_channels)
        self.gnn_channels = int(gnn_channels)
        widths = [self.cnn_channels + self.gnn_channels] + [int(hidden)] * int(layers)
        self.convs = nn.ModuleList(
            GraphConvEq1(a, b, activation=True) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.displacement_head = GraphConvEq1(int(hidden), 3, activation=False, zero_init=True)

    @property
    def out_channels(self) -> int:
        return self.convs[-1].out_channels

    def forward(
        self, f_cnn: torch.Tensor, f_gnn: torch.Tensor, edge_index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, V, cnn_channels), (B, V, gnn_channels) -> new GNN features (B, V, hidden) and the
        displacement (B, V, 3)."""
        if f_cnn.shape[-1] != self.cnn_channels or f_gnn.shape[-1] != self.gnn_channels:
            raise ValueError(
                f"DeformationStep: expected {self.cnn_channels} CNN and {self.gnn_channels} GNN features, "
                f"got {f_cnn.shape[-1]} and {f_gnn.shape[-1]}"
            )
        f = torch.cat([f_cnn, f_gnn], dim=-1)
        for conv in self.convs:
            f = conv(f, edge_index)
        return f, self.displacement_head(f, edge_index)
