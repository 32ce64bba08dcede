"""gnnreg: image registration through template-deforming GNN segmentation (Li et al., MIDL 2023)."""

__version__ = "0.1.0"

#: The paper's ten vertebral sub-regions, in the paper's order; ids are 1..10.
SUBREGIONS: tuple[str, ...] = ("SP", "RL", "LL", "RTP", "LTP", "RAP", "LAP", "RP", "LP", "VB")
