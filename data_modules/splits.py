"""Subject-level splits: every vertebra of a subject lands in the same split (paper: 24 train /
11 test subjects of 35, no validation set)."""

from __future__ import annotations

import numpy as np


def split_subjects(subjects: list[str], fractions: dict[str, float], seed: int) -> dict[str, list[str]]:
    """Shuffle the unique subjects with ``seed`` and cut them by ``fractions`` (e.g.
    ``{"train": 0.7, "val": 0.1, "test": 0.2}``; normalised, rounded so counts add up, and every
    split with a positive fraction gets at least one subject when there are enough)."""
    unique = sorted(set(subjects))
    if not unique:
        raise ValueError("no subjects to split")
    names = [k for k, v in fractions.items() if v > 0]
    total = sum(fractions[k] for k in names)
    if total <= 0:
        raise ValueError(f"split fractions must be positive, got {fractions}")
    order = np.random.default_rng(seed).permutation(len(unique))
    n = len(unique)
    counts = [int(np.floor(fractions[k] / total * n)) for k in names]
    for i in np.argsort([-(fractions[k] / total * n) % 1 for k in names]):
        if sum(counts) < n:
            counts[i] += 1
    for i in range(len(counts)):  # keep every requested split non-empty where possible
        if counts[i] == 0 and n >= len(names):
            donor = int(np.argmax(counts))
            counts[donor] -= 1
            counts[i] += 1
    out, start = {}, 0
    for name, c in zip(names, counts, strict=True):
        out[name] = [unique[j] for j in order[start:start + c]]
        start += c
    for k in fractions:
        out.setdefault(k, [])
    return out
