"""gnnreg.registration: correspondences from predicted displacements and the interpolator Phi (Sec. 2)."""

from gnnreg.registration.correspondence import (
    direct_pairwise,
    pairwise_through_reference,
    reference_to_target,
)
from gnnreg.registration.interpolator import (
    DegenerateCorrespondenceError,
    PiecewiseLinearInterpolator,
    TransferResult,
)

__all__ = [
    "DegenerateCorrespondenceError",
    "PiecewiseLinearInterpolator",
    "TransferResult",
    "direct_pairwise",
    "pairwise_through_reference",
    "reference_to_target",
]
