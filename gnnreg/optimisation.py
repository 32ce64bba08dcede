"""The optimiser of the CNN-GNN (Vox2Cortex's): Adam over two parameter groups, the U-Net's at
``lr_cnn`` and the GNN's at ``lr_gnn``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Optimisation"]


@dataclass(frozen=True)
class Optimisation:
    """Learning rates of the U-Net (``lr_cnn``) and of the GNN (``lr_gnn``), and Adam's weight decay."""

    lr_cnn: float = 1e-4
    lr_gnn: float = 5e-5
    weight_decay: float = 0.0

    def optimizer(self, network) -> torch.optim.Optimizer:
        """Adam over ``network.unet``'s parameters and every other parameter of ``network``; fused
        (one kernel per parameter group)."""
        cnn = list(network.unet.parameters())
        cnn_ids = {id(p) for p in cnn}
        gnn = [p for p in network.parameters() if id(p) not in cnn_ids]
        return torch.optim.Adam([{"params": cnn, "lr": self.lr_cnn}, {"params": gnn, "lr": self.lr_gnn}],
                                weight_decay=self.weight_decay, fused=True)
