"""Shared fixtures: small data the tests make themselves, and the optional real data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def niftyreg_binaries() -> dict[str, Path]:
    """The NiftyReg binaries; the test is skipped without them, or fails when the environment sets
    ``GNNREG_REQUIRE_NIFTYREG=1`` (``make test`` does, after building them: CI skips none)."""
    from gnnreg.baselines import niftyreg as nr

    try:
        return nr.find_binaries()
    except nr.NiftyRegNotFound as err:
        if os.environ.get("GNNREG_REQUIRE_NIFTYREG") == "1":
            pytest.fail(f"NiftyReg binaries required (GNNREG_REQUIRE_NIFTYREG=1) but not found: {err}")
        pytest.skip(f"NiftyReg binaries not installed: {err}")


def real_data(*parts: str) -> Path:
    """Path under ``../shared/data/real``; skips the test cleanly when it is absent."""
    path = REAL_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path}")
    return path


@pytest.fixture(scope="session")
def phantom_root(tmp_path_factory) -> Path:
    """Six 2 mm phantom cases written once per test session."""
    from data_modules.phantoms import write_phantom_dataset

    root = tmp_path_factory.mktemp("phantoms") / "ds"
    write_phantom_dataset(root, 6, seed=3, spacing=2.0)
    return root


def box_case(tmp_path: Path, affine: np.ndarray | None = None, shape=(40, 40, 30), name="box",
             box=((12, 28), (10, 30), (8, 22))):
    """A CT-like volume with one box-shaped 'vertebra' (label 22) split into two sub-regions
    along the first axis (ids 1 and 10 = SP and VB) -- geometry whose centroids are known."""
    from data_modules.io import save_nifti

    affine = np.diag([2.0, 2.0, 2.0, 1.0]) if affine is None else affine
    labels = np.zeros(shape, np.uint8)
    (a0, a1), (b0, b1), (c0, c1) = box
    labels[a0:a1, b0:b1, c0:c1] = 22
    sub = np.zeros(shape, np.uint8)
    mid = (a0 + a1) // 2
    sub[a0:mid, b0:b1, c0:c1] = 1
    sub[mid:a1, b0:b1, c0:c1] = 10
    image = np.where(labels > 0, 700.0, 40.0).astype(np.int16)
    for folder, arr in (("images", image), ("labels", labels), ("subregions", sub)):
        save_nifti(arr, affine, tmp_path / folder / f"{name}.nii.gz")
    return tmp_path


@pytest.fixture(scope="session")
def smoke_checkpoint(phantom_root, tmp_path_factory) -> Path:
    """A smoke model trained for 4 steps on ``phantom_root`` (no validation): a real checkpoint."""
    from gnnreg.cli import main

    tmp = tmp_path_factory.mktemp("smoke_fit")
    config = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"
    assert main(["fit", "--config", str(config), "--data.root", str(phantom_root), "--data.cache_dir",
                 str(tmp / "cache"), "--run_dir", str(tmp / "run"), "--wandb", "false",
                 "--trainer.enable_progress_bar", "false", "--trainer.max_steps", "4",
                 "--trainer.limit_val_batches", "0"]) == 0
    return tmp / "run" / "checkpoints" / "last.ckpt"
