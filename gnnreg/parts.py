"""The configurable parts of a model (its network, loss, pose stage, Phi and optimisation).

A config names each part as ``{class_path, init_args}`` (LightningCLI instantiates it); the model
stores every part as that same mapping (:func:`spec`) in its hyperparameters, so a checkpoint
rebuilds the model from itself alone (:func:`build`). A part is either a dataclass (its fields are
its arguments) or a class deriving from :class:`Part`, which keeps the arguments its constructor
was called with.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
from collections.abc import Mapping

__all__ = ["Part", "build", "from_fields", "spec"]


class Part:
    """Mixin of a part class: every instance keeps its constructor's arguments (defaults filled in)."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return
        signature = inspect.signature(init)

        @functools.wraps(init)
        def recording_init(self, *args, **kw):
            if "_part_arguments" not in self.__dict__:  # the most derived class's arguments
                bound = signature.bind(self, *args, **kw)
                bound.apply_defaults()
                object.__setattr__(self, "_part_arguments", dict(list(bound.arguments.items())[1:]))
            init(self, *args, **kw)

        cls.__init__ = recording_init


def _plain(value):
    """Tuples as lists, recursively: what a YAML or JSON config gives back."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def spec(part) -> dict:
    """``{"class_path": ..., "init_args": ...}`` that :func:`build` turns back into ``part``."""
    if dataclasses.is_dataclass(part):
        arguments = {f.name: getattr(part, f.name) for f in dataclasses.fields(part) if f.init}
    elif isinstance(part, Part):
        arguments = part._part_arguments
    else:
        raise TypeError(f"{type(part).__name__} is no configurable part (a dataclass or a gnnreg.parts.Part)")
    cls = type(part)
    return {"class_path": f"{cls.__module__}.{cls.__qualname__}", "init_args": _plain(arguments)}


def build(value, default: type, name: str):
    """The part ``name`` from ``value``: an instance (returned as is), a :func:`spec` mapping
    (``class_path`` optional: ``default``), or None (``default()``)."""
    if value is None:
        return default()
    if not isinstance(value, Mapping):
        if not isinstance(value, default):
            raise TypeError(f"{name}: expected a {default.__name__}, got {type(value).__name__}")
        return value
    unknown = set(value) - {"class_path", "init_args"}
    if unknown:
        raise ValueError(f"{name}: expected class_path and init_args, got {sorted(unknown)}")
    cls = default
    if "class_path" in value:
        module, _, qualname = value["class_path"].rpartition(".")
        cls = getattr(importlib.import_module(module), qualname)
        if not (isinstance(cls, type) and issubclass(cls, default)):
            raise TypeError(f"{name}: {value['class_path']} is not a {default.__name__}")
    return cls(**dict(value.get("init_args") or {}))


def from_fields(cls: type, fields: list[str], base=None):
    """A dataclass part ``cls`` from ``FIELD=VALUE`` strings (values read as YAML, so ``3``,
    ``true`` and ``[1, 2]`` are a number, a flag and a list), the other fields from ``base`` (an
    instance of ``cls``; default ``cls``'s defaults); ``ValueError`` names what is wrong."""
    import yaml

    known = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs = {}
    for item in fields:
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise ValueError(f"{item}: expected FIELD=VALUE with FIELD one of {known}")
        kwargs[name] = yaml.safe_load(value)
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(str(err)) from err
