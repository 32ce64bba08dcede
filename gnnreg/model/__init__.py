"""gnnreg.model: the CNN (residual U-Net), feature sampling along normals (Eq. 3), the graph
convolution (Eq. 1), deformation steps (Eq. 2) and the assembled network."""

from gnnreg.model.deformation import DeformationStep
from gnnreg.model.global_pose import GlobalAffine, params_to_matrix, transform_points
from gnnreg.model.graph_conv import GraphConvEq1
from gnnreg.model.network import CNNGNN, batched_vertex_normals
from gnnreg.model.sampling import alphas_to_model, model_to_norm_for, sample_features
from gnnreg.model.unet import ResidualUNet3D

__all__ = [
    "CNNGNN",
    "DeformationStep",
    "GlobalAffine",
    "GraphConvEq1",
    "ResidualUNet3D",
    "alphas_to_model",
    "batched_vertex_normals",
    "model_to_norm_for",
    "params_to_matrix",
    "sample_features",
    "transform_points",
]
