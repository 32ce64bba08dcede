"""All dataset readers by name: ``read_dataset("xvertseg", root, **options)``.

Each reader lists the cases of one dataset, as distributed, as
:class:`~data_modules.records.CaseRecord`\\ s; its options are its keyword arguments.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path

from data_modules.datasets.folder import read_folder_dataset
from data_modules.datasets.lumseg import read_lumseg
from data_modules.datasets.spiseg import read_spiseg
from data_modules.datasets.totalseg import read_totalseg
from data_modules.datasets.verse import read_verse
from data_modules.datasets.xvertseg import read_xvertseg
from data_modules.records import CaseRecord

DATASET_READERS: dict[str, Callable[..., list[CaseRecord]]] = {
    "folder": read_folder_dataset,
    "xvertseg": read_xvertseg,
    "spiseg": read_spiseg,
    "lumseg": read_lumseg,
    "verse": read_verse,
    "totalseg": read_totalseg,
}


def read_dataset(kind: str, root: str | Path, **options) -> list[CaseRecord]:
    """Run the reader named ``kind`` on ``root``. Raises ValueError for an unknown reader or an
    option the reader does not take (naming the options it does take)."""
    try:
        reader = DATASET_READERS[kind]
    except KeyError:
        raise ValueError(f"unknown dataset kind {kind!r}; known: {sorted(DATASET_READERS)}") from None
    params = inspect.signature(reader).parameters
    unknown = sorted(set(options) - set(params) - {"root"})
    if unknown:
        accepted = sorted(n for n in params if n != "root")
        raise ValueError(f"dataset {kind!r} does not take option(s) {unknown}; it takes {accepted}")
    return reader(root, **options)
