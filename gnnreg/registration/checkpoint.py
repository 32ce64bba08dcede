"""A trained model from its checkpoint alone: the checkpoint records its LightningModule class
(``module_class``), and the module carries its reference (mesh or image), crop size and spacing, so
no config is needed to rebuild it. Used by the evaluation and by inference on the user's CTs."""

from __future__ import annotations

import importlib
from pathlib import Path


def load_module(path: str | Path):
    """A LightningModule from a checkpoint alone (its class is recorded in the checkpoint); a missing
    file is a FileNotFoundError, an unreadable one a :class:`gnnreg.checkpoint_io.CheckpointError`."""
    from gnnreg.checkpoint_io import read_checkpoint

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    ckpt = read_checkpoint(path)
    cls_path = ckpt.get("module_class")
    if cls_path is None:
        raise ValueError(f"{path}: checkpoint has no 'module_class' (not written by gnnreg)")
    module_name, _, cls_name = cls_path.rpartition(".")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls.load_from_checkpoint(path, map_location="cpu")


def check_compatible(module, dm, path) -> None:
    """Refuse a checkpoint trained at another spacing or crop size than the DataModule's."""
    spacing = getattr(module.hparams, "spacing_mm", None)
    if spacing is not None and abs(float(spacing) - dm.preprocess.spacing) > 1e-9:
        raise ValueError(f"{path}: checkpoint was trained at {spacing} mm, the config's data is "
                         f"{dm.preprocess.spacing} mm (incompatible config)")
    crop = getattr(module, "crop_size", None)
    if crop is not None and tuple(crop) != tuple(dm.preprocess.crop_size):
        raise ValueError(f"{path}: checkpoint was trained on crops {tuple(crop)}, the config's data gives "
                         f"{tuple(dm.preprocess.crop_size)} (incompatible config)")
