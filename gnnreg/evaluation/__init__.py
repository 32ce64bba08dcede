"""gnnreg.evaluation: the paper's metrics (TRE, Dice, HD, ASSD), paired tests and result tables."""

from gnnreg.evaluation.metrics import (
    assd,
    dice,
    hausdorff,
    point_set_assd,
    point_set_hausdorff,
    subregion_hausdorff,
    tre,
)
from gnnreg.evaluation.stats import paired_tests
from gnnreg.evaluation.tables import (
    Table,
    table_ablation,
    table_subregion_hd,
    table_tre,
    table_vertebra_segmentation,
    write_table,
)

__all__ = [
    "Table",
    "assd",
    "dice",
    "hausdorff",
    "paired_tests",
    "point_set_assd",
    "point_set_hausdorff",
    "subregion_hausdorff",
    "table_ablation",
    "table_subregion_hd",
    "table_tre",
    "table_vertebra_segmentation",
    "tre",
    "write_table",
]
