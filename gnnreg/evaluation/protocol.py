"""The paper's evaluation protocol, the same code for every method (Sec. 4).

For every held-out target vertebra and every method: register the reference to it and measure
Dice (predicted vs true mask), HD / HD95 / ASSD (reference mesh vertices carried to the target vs
its true surface vertices), the sub-region HD of Table 2, and the TRE of the ten sub-region
centroids (reference -> target). Then ``n_pairs`` random ordered pairs of test vertebrae (seeded)
give the pairwise TRE. Results are long-format DataFrames (method, case/pair, metric, value) as
:mod:`gnnreg.evaluation.tables` consumes them.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from gnnreg import SUBREGIONS
from gnnreg.evaluation.metrics import dice, point_set_assd, point_set_hausdorff, subregion_hausdorff
from gnnreg.mesh import frames
from gnnreg.progress import bar as tqdm
from gnnreg.registration.methods import RegistrationMethod

log = logging.getLogger(__name__)


@dataclass
class Reference:
    """What evaluation needs of the reference: its world vertices, their labels and its targets."""

    verts_world: np.ndarray
    subregion: np.ndarray | None
    targets: dict[str, np.ndarray]


@dataclass
class EvaluationResults:
    vertebra: pd.DataFrame                   # Dice, HD, HD95, ASSD (+ extras) per (method, case)
    subregion_hd: pd.DataFrame               # SP..VB per (method, case)
    tre_reference: pd.DataFrame              # SP..VB per (method, case)
    tre_pair: pd.DataFrame                   # SP..VB per (method, pair)
    timings: pd.DataFrame                    # seconds per (method, task)
    meshes: dict = field(default_factory=dict)  # (method, case) -> predicted reference vertices (world)
    # TRE (mm) at each named landmark per (method, case) / (method, pair), where the data has landmarks
    landmark_reference: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=COLUMNS))
    landmark_pair: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=COLUMNS))
    #: method -> its track ("image only" or "given masks", RegistrationMethod.track)
    tracks: dict = field(default_factory=dict)

    def only(self, methods) -> EvaluationResults:
        """These results restricted to the rows of ``methods``."""
        keep = set(methods)

        def sub(df):
            return df[df["method"].isin(keep)] if "method" in df else df

        return EvaluationResults(sub(self.vertebra), sub(self.subregion_hd), sub(self.tre_reference),
                                 sub(self.tre_pair), sub(self.timings),
                                 {k: v for k, v in self.meshes.items() if k[0] in keep},
                                 sub(self.landmark_reference), sub(self.landmark_pair),
                                 {m: t for m, t in self.tracks.items() if m in keep})


COLUMNS = ["method", "case", "metric", "value"]


def item_world(item: dict, key: str = "verts") -> np.ndarray:
    return frames.apply_affine(item["model_to_world"].double().numpy(), item[key].double().numpy())


def item_targets(item: dict) -> dict[str, np.ndarray]:
    return {n: item["targets"][i].double().numpy() for i, n in enumerate(item.get("target_names", []))}


def sample_pairs(n_items: int, n_pairs: int, seed: int) -> list[tuple[int, int]]:
    """``n_pairs`` distinct ordered pairs (i != j), seeded; all of them if there are fewer."""
    pairs = list(itertools.permutations(range(n_items), 2))
    if len(pairs) <= n_pairs:
        return pairs
    idx = np.random.default_rng(seed).choice(len(pairs), size=n_pairs, replace=False)
    return [pairs[i] for i in sorted(idx)]


def _relabel(labels: np.ndarray, names: list[str]) -> np.ndarray:
    """Paper ids (1..10) -> positions in ``names`` (1..len(names)); other labels -> 0."""
    out = np.zeros_like(np.asarray(labels))
    for k, n in enumerate(names, start=1):
        out[np.asarray(labels) == SUBREGIONS.index(n) + 1] = k
    return out


def _tre_rows(method, key, moved, names, truth) -> list[dict]:
    return [{"method": method, "case": key, "metric": n, "value": float(np.linalg.norm(moved[i] - truth[n]))}
            for i, n in enumerate(names) if n in truth]


def _landmark_rows(method: str, key: str, transfer, source: dict, truth: dict) -> list[dict]:
    """TRE at the landmarks both ``source`` and ``truth`` (name -> world point) name, carried by
    ``transfer`` (points (M, 3) -> a result with ``.points``)."""
    names = [n for n in source if n in truth]
    if not names:
        return []
    return _tre_rows(method, key, transfer(np.stack([source[n] for n in names])).points, names, truth)


def evaluate(methods: list[RegistrationMethod], items: list[dict], reference: Reference, *,
             n_pairs: int = 100, seed: int = 0, pair_methods: dict[str, RegistrationMethod] | None = None,
             progress: bool = True, landmarks: dict[str, dict[str, np.ndarray]] | None = None,
             reference_landmarks: dict[str, np.ndarray] | None = None) -> EvaluationResults:
    """Run the protocol. ``pair_methods`` optionally replaces a method's pairwise registration
    (e.g. the direct pairwise of the "Variable ref." ablation) under the same row name.
    ``landmarks`` (``"case:vertebra"`` -> name -> world point) and ``reference_landmarks`` (the
    reference vertebra's) add the TRE at named anatomical points (e.g. the phantoms',
    :mod:`data_modules.phantom_landmarks`), carried by the same maps as the sub-region centroids."""
    vert, sub, tre_ref, tre_pair, times = [], [], [], [], []
    lm_ref, lm_pair = [], []
    landmarks = landmarks or {}
    meshes = {}
    ref_names = [n for n in SUBREGIONS if n in reference.targets]
    ref_points = np.stack([reference.targets[n] for n in ref_names]) if ref_names else np.zeros((0, 3))
    pairs = sample_pairs(len(items), n_pairs, seed)
    for method in methods:
        bar = tqdm(items, desc=f"{method.name}: reference->target", disable=not progress, unit="vertebra")
        for item in bar:
            key = f"{item['case']}:{item['vertebra']}"
            t0 = time.perf_counter()
            r = method.reference_to_target(item)
            times.append({"method": method.name, "task": "reference_to_target", "seconds": time.perf_counter() - t0})
            gt_world = item_world(item)
            gt_mask = item["mask"][0].numpy() > 0.5
            row = {"Dice": dice(r.mask, gt_mask), "HD": point_set_hausdorff(r.reference_vertices, gt_world),
                   "HD95": point_set_hausdorff(r.reference_vertices, gt_world, percentile=95),
                   "ASSD": point_set_assd(r.reference_vertices, gt_world), **(r.extras or {})}
            vert += [{"method": method.name, "case": key, "metric": k, "value": float(v)} for k, v in row.items()]
            meshes[(method.name, key)] = r.reference_vertices
            if reference.subregion is not None and "subregion" in item:
                labels = item["subregion"].numpy()
                names = [n for i, n in enumerate(SUBREGIONS)
                         if np.any(labels == i + 1) and np.any(reference.subregion == i + 1)]
                hd = subregion_hausdorff(r.reference_vertices, _relabel(reference.subregion, names), gt_world,
                                         _relabel(labels, names), names)
                sub += [{"method": method.name, "case": key, "metric": n, "value": float(v)} for n, v in hd.items()]
            if ref_names and "targets" in item:
                moved = r.transfer(ref_points).points
                tre_ref += _tre_rows(method.name, key, moved, ref_names, item_targets(item))
            if reference_landmarks:
                lm_ref += _landmark_rows(method.name, key, r.transfer, reference_landmarks, landmarks.get(key, {}))
        pair_method = (pair_methods or {}).get(method.name, method)
        bar = tqdm(pairs, desc=f"{method.name}: pairwise", disable=not progress or not pairs, unit="pair")
        for i, j in bar:
            src, dst = items[i], items[j]
            truth_src, truth_dst = item_targets(src), item_targets(dst)
            names = [n for n in SUBREGIONS if n in truth_src and n in truth_dst]
            src_key, dst_key = f"{src['case']}:{src['vertebra']}", f"{dst['case']}:{dst['vertebra']}"
            lm_src, lm_dst = landmarks.get(src_key, {}), landmarks.get(dst_key, {})
            if not names and not any(n in lm_dst for n in lm_src):
                continue
            key = f"{src_key}->{dst_key}"
            t0 = time.perf_counter()
            transfer = pair_method.pairwise(src, dst)
            if names:
                moved = transfer(np.stack([truth_src[n] for n in names])).points
                times.append({"method": method.name, "task": "pairwise", "seconds": time.perf_counter() - t0})
                tre_pair += _tre_rows(method.name, key, moved, names, truth_dst)
            lm_pair += _landmark_rows(method.name, key, transfer, lm_src, lm_dst)
    return EvaluationResults(_frame(vert), _frame(sub), _frame(tre_ref), _frame(tre_pair),
                             pd.DataFrame(times, columns=["method", "task", "seconds"]), meshes,
                             _frame(lm_ref), _frame(lm_pair),
                             {m.name: getattr(m, "track", "image only") for m in methods})


def _frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=COLUMNS)
