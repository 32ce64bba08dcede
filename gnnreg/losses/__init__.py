"""gnnreg.losses: one pure torch function per loss equation of the paper's appendix, the arctan
weight schedules of Section 3, and the composite training loss."""

from gnnreg.losses.chamfer import curvature_weighted_chamfer, nearest_index, nearest_neighbours
from gnnreg.losses.composite import CompositeLoss, LossNaNError
from gnnreg.losses.displacement import displacement_regularisation, neighbour_weights
from gnnreg.losses.edge import edge_length
from gnnreg.losses.normals import inter_normal_distance, intra_normal_consistency
from gnnreg.losses.schedules import Schedule, lambda_decay, lambda_delay
from gnnreg.losses.segmentation import bce_segmentation

__all__ = [
    "CompositeLoss",
    "LossNaNError",
    "Schedule",
    "bce_segmentation",
    "curvature_weighted_chamfer",
    "displacement_regularisation",
    "edge_length",
    "inter_normal_distance",
    "intra_normal_consistency",
    "lambda_decay",
    "lambda_delay",
    "nearest_index",
    "nearest_neighbours",
    "neighbour_weights",
]
