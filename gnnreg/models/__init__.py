"""The shipped models: trained checkpoints inside the package, so that ``segment``, ``transfer``
and ``evaluate`` run without training and without a download. ``default.ckpt`` is the default
profile's (image only); ``with_masks/with_masks.ckpt`` is the mask-conditioned model
(``configs/ablations/with_masks.yaml`` over the default profile), which the commands use instead
when a label map gives the vertebra's mask.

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
#: the shipped mask-conditioned model, in its own folder (its card and data settings beside it)
MASKS_CHECKPOINT = MODELS / "with_masks" / "with_masks.ckpt"
#: what inference needs from a Lightning checkpoint (weights, hyper-parameters, the reference)
KEEP_KEYS = ("state_dict", "hyper_parameters", "module_class", "reference_mesh", "crop_size",
             "pytorch-lightning_version", "epoch", "global_step")


def default_checkpoint() -> Path:
    """The shipped checkpoint; ``FileNotFoundError`` when the package holds none."""
    if not DEFAULT_CHECKPOINT.is_file():
        raise FileNotFoundError(f"{DEFAULT_CHECKPOINT}: no shipped model in this installation "
                                "(build it with `make model`, or give --checkpoint)")
    return DEFAULT_CHECKPOINT


def resolve_checkpoint(given: str | Path | None, stream=None, masks: bool = False) -> Path:
    """``given`` when set, else a shipped model, announced in one line on ``stream`` (stderr):
    with ``masks`` (a label map gives the vertebra's mask) the mask-conditioned one where the
    package holds it, otherwise the default one."""
    if given is not None:
        return Path(given)
    if masks and MASKS_CHECKPOINT.is_file():
        print(f"using the shipped mask-conditioned model {MASKS_CHECKPOINT} (no --checkpoint given, a label map "
              f"gives the vertebra's mask; card: {MASKS_CHECKPOINT.parent / MODEL_CARD.name})",
              file=stream or sys.stderr)
        return MASKS_CHECKPOINT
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


def reference_tre(checkpoint: str | Path, seeds: tuple[int, int], spacing: float, folder: str | Path,
                  masks: bool = False) -> float:
    """Mean TRE (mm) of the ten true sub-region centroids carried by ``checkpoint`` from the phantom
    of ``seeds[0]`` to that of ``seeds[1]`` (generated at ``spacing`` mm into ``folder``, L3 located
    by its label, and with ``masks`` its mask given to a mask-conditioned model), through the
    reference (Sec. 2): the card's small reproducible case."""
    import numpy as np

    from data_modules.io import load_volume, save_nifti
    from data_modules.phantoms import make_phantom
    from gnnreg.mesh import frames
    from gnnreg.registration.inference import carry_points, load_model, locate_vertebra, segment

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
        located = locate_vertebra(load_volume(labels, labels=True), "L3", "verse", model.config.crop_centre,
                                  model.vertebra_extent())
        segs.append(segment(model, load_volume(image), located.centre, located.mask if masks else None))
    moved = carry_points(truths[0], model.landmark_frame(), segs[1], segs[0], model.phi)
    return float(np.linalg.norm(moved.points - truths[1], axis=1).mean())
