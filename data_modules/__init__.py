"""Data for gnnreg: readers per format and dataset, preprocessing (reorient, resample, crop,
meshes, cache), vertebra phantoms, sub-region labelling and Lightning DataModules."""

from data_modules.vertebra_datamodule import VertebraDataModule  # noqa: E402

__all__ = ["VertebraDataModule"]
