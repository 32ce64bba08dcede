"""The paper's evaluation of trained models (and NiftyReg, Affine ICP, and the centre-alignment floor) on one
split of a config's data, written to a run folder: what ``gnnreg evaluate`` runs and what the
experiment runner runs after each fit.

The methods are built from checkpoints alone (:func:`gnnreg.registration.checkpoint.load_module`,
each model's :meth:`registration_method`), evaluated by :func:`gnnreg.evaluation.protocol.evaluate`
(TRE-reference, TRE-pair on ``n_pairs`` random ordered pairs drawn with ``seed``, Dice/HD/ASSD) and
written by :func:`gnnreg.evaluation.report.write_report`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["print_report", "run_evaluation"]


def run_evaluation(config: str | Path | Sequence[str | Path], out: str | Path, *,
                   checkpoints: Sequence[str | Path] = (),
                   names: Sequence[str] = (), niftyreg: Sequence[str] = (), niftyreg_threads: int = 1,
                   niftyreg_affine_init: bool = False, centre_alignment: bool = False,
                   affine_icp: Sequence[str] = (), split: str = "test",
                   n_pairs: int = 100, seed: int = 0, wandb: bool = False,
                   data_overrides: Sequence[str] = (), phi=None) -> dict:
    """Evaluate each checkpoint (row name ``names[k]``, default: the model's own), NiftyReg with each
    similarity in ``niftyreg``, Affine ICP on each surface in ``affine_icp`` (``unet``: the first
    checkpoint's U-Net masks; ``gt``: the label masks; :mod:`gnnreg.registration.affine_icp`) and,
    with ``centre_alignment``, the no-registration floor on the
    ``split`` of ``config``'s data (``data_overrides``: ``--data.KEY VALUE`` pairs), every CNN-GNN
    checkpoint with ``phi`` (a :class:`gnnreg.registration.phi.Phi`) instead of its own when given; write the run
    folder ``out`` and return :func:`~gnnreg.evaluation.report.write_report`'s dict. Raises
    ``ValueError``/``FileNotFoundError`` naming the file on bad input."""
    import numpy as np

    from data_modules.config import build_datamodule
    from gnnreg.evaluation.protocol import Reference, evaluate
    from gnnreg.evaluation.report import write_report
    from gnnreg.experiments.lightning_cli import run_info
    from gnnreg.registration.checkpoint import check_compatible, load_module

    out = Path(out)
    if names and len(names) != len(checkpoints):
        raise ValueError("give one name per checkpoint")
    configs = [config] if isinstance(config, str | Path) else list(config)  # a profile and presets over it
    config = " + ".join(str(c) for c in configs)
    dm = build_datamodule([*(a for c in configs for a in ("--config", str(c))), *data_overrides], "gnnreg evaluate",
                          "evaluation data")
    dm.prepare_data(progress=True)
    dm.setup()
    items = [dm.dataset_for(split)[i] for i in range(len(dm.samples.get(split, [])))]
    if len(items) == 0:
        raise ValueError(f"{config}: the '{split}' split has no vertebrae")
    methods, versions, segmenters = [], {}, []
    for k, ckpt in enumerate(checkpoints):
        module = load_module(ckpt)
        if phi is not None and hasattr(module, "phi"):
            module.phi = phi
        check_compatible(module, dm, ckpt)
        _check_same_reference(module, dm, ckpt)
        methods.append(module.registration_method(dm, name=names[k] if names else None))
        if getattr(module, "uses_mask", False):  # the same checkpoint on the given-masks track too
            methods.append(module.registration_method(dm, name=names[k] if names else None, use_masks=True))
        if hasattr(module, "pose_stage"):  # a CNN-GNN: its U-Net segments for Affine ICP
            segmenters.append(module)
    if niftyreg:
        from gnnreg.baselines.methods import NiftyRegMethod

        for sim in niftyreg:
            m = NiftyRegMethod.from_datamodule(dm, similarity=sim, threads=niftyreg_threads,
                                               affine_init=niftyreg_affine_init)
            versions[m.name] = m.version()
            methods.append(m)
    ref = dm.reference_mesh
    for surface in affine_icp:
        from gnnreg.registration.affine_icp import AffineICPMethod

        if surface == "unet" and not segmenters:
            raise ValueError("--affine-icp unet needs a --checkpoint of Ours (its U-Net gives the masks)")
        methods.append(AffineICPMethod(ref.verts, ref.faces, dm.preprocess.crop_size, dm.preprocess.spacing,
                                       surface, module=segmenters[0] if segmenters else None))
    if centre_alignment:
        from gnnreg.registration.identity import CentreAlignment

        methods.append(CentreAlignment(ref.verts, ref.faces, ref.crop_to_world, dm.preprocess.crop_size,
                                       dm.preprocess.spacing))
    reference = Reference(np.asarray(ref.verts, np.float64), ref.subregion, ref.targets)
    landmarks = {f"{it['case']}:{it['vertebra']}": dm.landmarks(it["case"], it["vertebra"]) for it in items}
    results = evaluate(methods, items, reference, n_pairs=n_pairs, seed=seed, landmarks=landmarks,
                       reference_landmarks=dm.landmarks(ref.case, ref.vertebra))
    run = None
    if wandb:
        import wandb as wandb_lib

        os.environ.setdefault("WANDB_MODE", "offline")
        run = wandb_lib.init(project="gnnreg", name=f"evaluate-{out.name}", dir=str(out), job_type="evaluate")
    info = run_info(seed) | {"checkpoints": [str(c) for c in checkpoints], "config": str(config), "split": split,
                             "n_items": len(items), "method_versions": versions,
                             "interpolator": None if phi is None else dataclasses.asdict(phi)}
    rep = write_report(results, out, items, reference, ref.faces, [m.name for m in methods], info, run)
    if run is not None:
        run.finish()
    return rep


def _check_same_reference(module, dm, ckpt) -> None:
    """Refuse a checkpoint whose reference mesh is not the data's: every row's TRE-reference is
    measured from the data's reference targets, which such a model's correspondence does not carry
    (a model trained on other data scores hundreds of mm there)."""
    import numpy as np

    ref = getattr(module, "reference", None)
    mine = None if ref is None else getattr(ref, "verts_world", None)
    if mine is None:
        return
    data = np.asarray(dm.reference_mesh.verts, np.float64)
    if mine.shape != data.shape or not np.allclose(mine, data, atol=1e-3):
        raise ValueError(f"{ckpt}: the checkpoint's reference mesh ({len(mine)} vertices) is not this data's "
                         f"reference ({len(data)} vertices, {dm.root}): TRE-reference would compare different "
                         "references. Add the training reference case to the data and set "
                         "--data.reference_case (and a split that keeps it in train); a model trained with "
                         "the other reference_choice than the config's needs --data.reference_choice random|medoid")


def print_report(rep: dict, out: str | Path) -> None:
    """The tables (Markdown) on stdout, the summary per method (JSON) on stderr."""
    import numpy as np

    for stem, table in rep["tables"].items():
        print(f"\n## {stem}\n\n{table.caption}\n\n{table.to_markdown()}")
    tests = rep.get("tre_tests")
    if tests is not None and not tests.empty:
        print("\n## tre_tests\n\nPaired t-tests (Bonferroni, alpha = 0.001) of each Ours row against each other row, "
              "on the mean TRE per vertebra / pair; mean_diff = other - Ours (> 0: Ours better).\n")
        print(tests.to_markdown(index=False, floatfmt=".3g"))
    tests = rep.get("landmark_tests")
    if tests is not None and not tests.empty:
        print("\n## landmark_tests\n\nThe same tests on the mean TRE at the anatomical landmarks per vertebra / pair "
              "(their own Bonferroni family).\n")
        print(tests.to_markdown(index=False, floatfmt=".3g"))
    print(f"\nwrote {out}/(metrics, tables, figures, meshes)")
    summ = rep["summary"].set_index("method").select_dtypes("number")  # the figures, not the track names
    print(json.dumps({m: {k: round(float(v), 3) for k, v in r.items() if np.isfinite(v)}
                      for m, r in summ.iterrows()}, indent=1), file=sys.stderr)
