"""The shipped model: a trained checkpoint of the default profile inside the package, so that
``segment``, ``transfer`` and ``evaluate`` run without training and without a download.

Beside the checkpoint lie its model card (``MODEL_CARD.md``, how it was trained and what it
scores), the card's figures as data (``card.json``, with a small reference case that
:func:`reference_tre` recomputes) and the data settings of its training run (``config.yaml``:
HU window, interpolation order, margin, crop centre, which
:func:`gnnreg.registration.inference.load_model` reads from the checkpoint's folder). All four are
written by ``gnnreg model build`` (``make model``).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

MODELS = Path(__file__).resolve().parent
DEFAULT_CHECKPOINT = MODELS / "default.ckpt"
MODEL_CARD = MODELS / "MODEL_CARD.md"
CARD_DATA = MODELS / "card.json"
#: what inference needs from a Lightning checkpoint (weights, hyper-parameters, the reference)
KEEP_KEYS = ("state_dict", "hyper_parameters", "module_class", "reference_mesh", "crop_size",
             "pytorch-lightning_version", "epoch", "global_step")


def default_checkpoint() -> Path:
    """The shipped checkpoint; ``FileNotFoundError`` when the package holds none."""
    if not DEFAULT_CHECKPOINT.is_file():
        raise FileNotFoundError(f"{DEFAULT_CHECKPOINT}: no shipped model in this installation "
                                "(build it with `make model`, or give --checkpoint)")
    return DEFAULT_CHECKPOINT


def resolve_checkpoint(given: str | Path | None, stream=None) -> Path:
    """``given`` when set, else the shipped model, announced in one line on ``stream`` (stderr)."""
    if given is not None:
        return Path(given)
    path = default_checkpoint()
    print(f"using the shipped model {path} (no --checkpoint given; card: {MODEL_CARD})",
          file=stream or sys.stderr)
    return path


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def card_data(path: Path = CARD_DATA) -> dict:
    return json.loads(Path(path).read_text())


def strip_checkpoint(src: str | Path, dst: str | Path) -> None:
    """Copy of a Lightning checkpoint with only :data:`KEEP_KEYS` (no optimizer, scheduler, loop
    or callback state), written atomically."""
    import torch

    from gnnreg.atomic import atomic_write

    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    kept = {k: ckpt[k] for k in KEEP_KEYS if k in ckpt}
    with atomic_write(dst) as tmp:
        torch.save(kept, tmp)


def reference_tre(checkpoint: str | Path, seeds: tuple[int, int], spacing: float, folder: str | Path) -> float:
    """Mean TRE (mm) of the ten true sub-region centroids carried by ``checkpoint`` from the phantom
    of ``seeds[0]`` to that of ``seeds[1]`` (generated at ``spacing`` mm into ``folder``, L3 located
    by its label), through the reference (Sec. 2): the card's small reproducible case."""
    import numpy as np

    from data_modules.io import load_volume, save_nifti
    from data_modules.phantoms import make_phantom
    from gnnreg.mesh import frames
    from gnnreg.registration.inference import carry_points, load_model, segment, vertebra_centre

    model = load_model(checkpoint)
    folder = Path(folder)
    segs, truths = [], []
    for seed in seeds:
        case = make_phantom(int(seed), float(spacing))
        image, labels = folder / f"ref_{seed}.nii.gz", folder / f"ref_{seed}_labels.nii.gz"
        save_nifti(case.image, case.affine, image)
        save_nifti(case.labels, case.affine, labels)
        truths.append(np.stack([frames.apply_affine(case.affine, np.argwhere(case.subregions == i + 1).mean(axis=0))
                                for i in range(10)]))
        centre = vertebra_centre(load_volume(labels, labels=True), "L3", "verse", model.config.crop_centre)
        segs.append(segment(model, load_volume(image), centre))
    moved = carry_points(truths[0], model.landmark_frame(), segs[1], segs[0], model.phi)
    return float(np.linalg.norm(moved.points - truths[1], axis=1).mean())
