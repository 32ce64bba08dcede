"""A DataModule from configs, as ``gnnreg prepare`` / ``evaluate`` and the experiment runner build
it: the ``data`` sections of one or more gnnreg/LightningCLI YAML files (each after its bases, applied in order, as in
LightningCLI; a section without ``class_path`` is a :class:`data_modules.VertebraDataModule`),
then ``--data.KEY VALUE`` overrides."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["build_datamodule"]


def _data_parser(prog: str, description: str):
    import lightning as L
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", type=str, default=None,
                        help="a gnnreg/LightningCLI YAML config; only its 'data' section is used")
    parser.add_subclass_arguments(L.LightningDataModule, "data", required=False)
    return parser


def build_datamodule(argv: list[str], prog: str, description: str):
    """Parse ``--config CFG`` + ``--data.*`` overrides into an instantiated DataModule; a config's
    ``base`` files (:mod:`gnnreg.config_files`) are read before it."""
    import yaml

    from gnnreg.config_files import config_chain

    parser = _data_parser(prog, description)
    configs, rest = [], []
    it = iter(argv)
    for arg in it:
        if arg == "--config":
            path = next(it, None)
            if path is None:
                parser.error("--config needs a file")
            configs.append(Path(path))
        else:
            rest.append(arg)
    # the data sections of several --config files (each after its bases) apply in order, as in LightningCLI
    sections = []
    for config in [c for given in configs for c in config_chain(given)]:
        loaded = yaml.safe_load(config.read_text()) or {}
        section = loaded.get("data")
        if section is not None:
            if "class_path" not in section:  # init_args of the class so far (the first: a VertebraDataModule)
                section = {"init_args": section.get("init_args", {}) if set(section) <= {"init_args"} else section}
                if not sections:
                    section["class_path"] = "data_modules.VertebraDataModule"
            sections.append(section)
    if not sections:
        sections = [{"class_path": "data_modules.VertebraDataModule"}]
    data_args = [a for s in sections for a in ("--data", json.dumps(s))]
    cfg = parser.parse_args([*data_args, *rest])
    return parser.instantiate_classes(cfg).data
