"""Config files that extend one another: a YAML config may name, in its top-level ``base`` key, the
config(s) it changes (a path relative to its own folder, or a list of them). ``--config FILE``
then reads the bases first, in order, and FILE last, exactly as ``--config BASE --config FILE``
would, so a profile is a base plus a small delta and is still given as one ``--config``."""

from __future__ import annotations

from pathlib import Path

import yaml

__all__ = ["BASE_KEY", "config_chain", "expand_config_args", "merged_config"]

BASE_KEY = "base"


def _read(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: config file not found")
    try:
        loaded = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not a YAML file ({err})") from None
    if loaded is not None and not isinstance(loaded, dict):
        raise ValueError(f"{path}: a config must be a YAML mapping")
    return loaded or {}


def config_chain(path: str | Path, _seen: tuple[Path, ...] = ()) -> list[Path]:
    """``path``'s bases (theirs first, recursively), then ``path``; a circle is refused."""
    path = Path(path)
    resolved = path.resolve()
    if resolved in _seen:
        raise ValueError(f"{path}: its {BASE_KEY} chain comes back to it")
    bases = _read(path).get(BASE_KEY) or []
    bases = [bases] if isinstance(bases, str) else bases
    if not isinstance(bases, list) or not all(isinstance(b, str) for b in bases):
        raise ValueError(f"{path}: '{BASE_KEY}' must be a path or a list of paths")
    chain: list[Path] = []
    for base in bases:
        chain += config_chain(path.parent / base, (*_seen, resolved))
    return [*chain, path]


def expand_config_args(args: list[str]) -> list[str]:
    """Command-line arguments with every ``--config FILE`` (or ``--config=FILE``) preceded by its bases."""
    out: list[str] = []
    it = iter(args)
    for arg in it:
        if arg == "--config" or arg.startswith("--config="):
            value = arg.partition("=")[2] if "=" in arg else next(it, None)
            if value is None:
                out.append(arg)
                break
            if Path(value).is_file():
                for path in config_chain(value):
                    out += ["--config", str(path)]
            else:  # not a file (an inline YAML string, or missing): the parser says what is wrong
                out += ["--config", value]
        else:
            out.append(arg)
    return out


def _merge(into: dict, update: dict) -> dict:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value
    return into


def merged_config(path: str | Path) -> dict:
    """The mapping ``path`` and its bases give together (nested mappings merged, other values
    replaced; without the ``base`` key)."""
    out: dict = {}
    for part in config_chain(path):
        _merge(out, {k: v for k, v in _read(part).items() if k != BASE_KEY})
    return out
