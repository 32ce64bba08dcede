"""The preprocessing cache: one ``.npz`` per prepared vertebra, keyed by content.

An entry's key hashes the preprocessing config, ``PREPROCESS_VERSION`` and the bytes of every
source file it was built from, so a changed config or source file never reuses a stale entry.
Entries are written atomically (temporary name, then rename), so a killed ``prepare`` leaves
only complete entries behind.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from data_modules.preprocess import PreprocessConfig, VertebraSample
from data_modules.records import CaseRecord
from gnnreg.atomic import atomic_write

_FILE_HASHES: dict[tuple[str, int, int], str] = {}


def file_digest(path: Path) -> str:
    """blake2b of a file's bytes (memoised per path, size and mtime within a process)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        h = hashlib.blake2b(digest_size=16)
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
        _FILE_HASHES[key] = h.hexdigest()
    return _FILE_HASHES[key]


def digest(obj) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True, default=str).encode(), digest_size=8).hexdigest()


def case_key(record: CaseRecord, cfg: PreprocessConfig, vertebrae: list[str] | None) -> str:
    sources = [record.image, record.labels, record.subregions, record.planes]
    return digest({
        "cfg": cfg.as_dict(),
        "files": [file_digest(p) if p is not None else None for p in sources],
        "labels": {str(k): v for k, v in sorted(record.label_names.items())},
        "subregions": {str(k): v for k, v in sorted(record.subregion_names.items())},
        "hu_offset": record.hu_offset, "vertebrae": vertebrae, "subject": record.subject,
    })


class SampleCache:
    def __init__(self, root: str | Path):
        self.root = Path(root)

    def _index_path(self, record: CaseRecord, key: str) -> Path:
        return self.root / "cases" / f"{record.case}.{key}.json"

    def index(self, record: CaseRecord, key: str) -> dict | None:
        """A case's index entry: ``samples`` (file names), ``skipped`` (the problem of every
        vertebra that could not be prepared), ``cut`` (vertebra -> fraction outside the crop) and
        ``outside_scan`` (the vertebrae the image border cuts)."""
        index = self._index_path(record, key)
        return json.loads(index.read_text()) if index.is_file() else None

    def get(self, record: CaseRecord, key: str) -> list[Path] | None:
        index = self.index(record, key)
        if index is None:
            return None
        files = [self.root / "samples" / f for f in index["samples"]]
        return files if all(f.is_file() for f in files) else None

    def put(self, record: CaseRecord, key: str, samples: list[VertebraSample]) -> list[Path]:
        paths = []
        for s in samples:
            path = self.root / "samples" / f"{s.case}__{s.vertebra}.{key}.npz"
            with atomic_write(path) as tmp:
                with open(tmp, "wb") as f:
                    np.savez_compressed(f, **s.to_npz_dict())
            paths.append(path)
        index = self._index_path(record, key)
        with atomic_write(index) as tmp:
            tmp.write_text(json.dumps({
                "case": record.case, "samples": [p.name for p in paths],
                "skipped": [str(err) for err in getattr(samples, "skipped", [])],
                "cut": {s.vertebra: s.cut_fraction for s in samples if s.cut_fraction > 0},
                "outside_scan": sorted(s.vertebra for s in samples if s.scan is not None)}))
        return paths


def load_sample(path: str | Path) -> VertebraSample:
    with np.load(path, allow_pickle=False) as data:
        return VertebraSample.from_npz(data)
