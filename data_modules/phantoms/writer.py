"""Writing a phantom data set: a folder dataset of cases built in parallel worker processes,
with every case's generator parameters and measured sizes, written atomically."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from data_modules.io import save_nifti
from data_modules.phantom_landmarks import central_landmarks, write_landmarks
from data_modules.phantoms.anatomy import LEVEL_LABELS, LEVELS, scene_levels
from data_modules.phantoms.case import GENERATOR_VERSION, make_phantom
from gnnreg import SUBREGIONS
from gnnreg.atomic import atomic_dir

log = logging.getLogger(__name__)


def dataset_levels(levels) -> tuple[str, ...]:
    """``levels`` (a level name or a sequence of them) checked, as a tuple."""
    levels = (levels,) if isinstance(levels, str) else tuple(levels)
    if not levels:
        raise ValueError(f"phantom levels: need at least one of {list(LEVELS)}")
    for level in levels:
        scene_levels(level)
    return levels


def case_level(levels: tuple[str, ...], index: int) -> str:
    """The central level of case ``index`` of a dataset of ``levels``: they take turns."""
    return levels[index % len(levels)]


def dataset_metadata(seed: int, spacing: float, orientation: str, cases: list[str],
                     levels: tuple[str, ...] = ("L3",)) -> dict:
    """The ``dataset.json`` of a phantom dataset whose central vertebrae are ``levels``."""
    names = {LEVEL_LABELS[lv]: lv for level in levels for lv in scene_levels(level).values()}
    return {"name": "gnnreg-phantoms", "labels": {str(k): names[k] for k in sorted(names)},
            "subregions": {str(i + 1): s for i, s in enumerate(SUBREGIONS)},
            "cases": cases,
            "generator": {"module": __package__, "version": GENERATOR_VERSION, "seed": seed, "spacing": spacing,
                          "orientation": orientation, "levels": list(levels),
                          "case_seeds": {c: case_seed(seed, i) for i, c in enumerate(cases)},
                          "case_levels": {c: case_level(levels, i) for i, c in enumerate(cases)}}}


def case_seed(seed: int, index: int) -> int:
    """Seed of case ``index`` of a dataset generated with ``seed``."""
    return seed * 1000 + index


def _write_case(job: tuple) -> tuple[str, dict]:
    """One case of :func:`write_phantom_dataset` (a worker process's unit): build, save, return
    its name and parameters."""
    i, seed, spacing, orientation, name, folder, level = job
    case = make_phantom(case_seed(seed, i), spacing, orientation=orientation, name=name, level=level)
    for sub, array in (("images", case.image), ("labels", case.labels), ("subregions", case.subregions)):
        save_nifti(array, case.affine, Path(folder) / sub / f"{case.name}.nii.gz")
    write_landmarks(Path(folder) / "landmarks" / f"{case.name}.mrk.json", level, central_landmarks(case.params))
    return case.name, case.params


def write_phantom_dataset(out: str | Path, cases: int, seed: int, spacing: float = 2.0, *,
                          orientation: str = "RAS", progress: bool = False, workers: int | None = None,
                          levels=("L3",)) -> list[str]:
    """Write ``cases`` phantoms as a folder dataset (``dataset.json``, ``images/``, ``labels/``,
    ``subregions/``, ``landmarks/`` (:mod:`data_modules.phantom_landmarks`); see
    :mod:`data_modules.datasets.folder`; plus ``params.json``, every case's
    generator parameters, and ``sizes.csv``, the measured size of each central vertebra
    (:func:`vertebra_sizes`), also logged per case) atomically: everything is built in
    a temporary sibling folder renamed to ``out`` at the end. Case i uses seed
    :func:`case_seed` (seed, i), so the files do not depend on ``workers``: the number of processes
    building cases (``None``: one per CPU, at most ``cases``; 1: in this process). The central
    vertebrae's ``levels`` take turns (:func:`case_level`; the default: every case an L3). Returns the
    case names. Refuses an existing non-empty ``out``."""
    out = Path(out)
    levels = dataset_levels(levels)
    if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
        raise ValueError(f"write_phantom_dataset: cases must be a positive integer, got {cases!r}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out}: output folder exists and is not empty; choose a new folder")
    names = [f"phantom_{i:03d}" for i in range(cases)]
    workers = min(cases, os.cpu_count() or 1) if workers is None else max(1, int(workers))
    with atomic_dir(out) as tmp, contextlib.ExitStack() as stack:
        for sub in ("images", "labels", "subregions", "landmarks"):
            (tmp / sub).mkdir()
        jobs = [(i, seed, spacing, orientation, names[i], str(tmp), case_level(levels, i)) for i in range(cases)]
        if workers > 1:  # spawned, not forked: the parent may hold OpenMP / BLAS thread pools
            pool = stack.enter_context(ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")))
            results = pool.map(_write_case, jobs)
        else:
            results = map(_write_case, jobs)
        if progress:
            from gnnreg.progress import bar as tqdm

            results = tqdm(results, total=cases, desc="phantoms", unit="case")
        all_params, sizes = {}, []
        for name, params in results:
            all_params[name] = params
            size = params["sizes"]
            sizes.append({"case": name, **size})
            level = params["levels"]["central"]
            log.info("%s: %s %.0f x %.0f x %.0f mm (LR x AP x SI), spinous tip %.0f mm behind the centroid, "
                     "transverse tip %.0f mm beside it", name, level, size["width_lr"], size["depth_ap"],
                     size["height_si"], size["sp_tip_posterior"], size["tp_tip_lateral"])
            if progress:
                results.set_postfix_str(
                    f"{level} {size['width_lr']:.0f}x{size['depth_ap']:.0f}x{size['height_si']:.0f} mm")
        meta = dataset_metadata(seed, spacing, orientation, names, levels)
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=1) + "\n")
        (tmp / "params.json").write_text(json.dumps(all_params) + "\n")
        with open(tmp / "sizes.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(sizes[0]))
            writer.writeheader()
            writer.writerows(sizes)
    return names
