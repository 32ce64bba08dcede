"""The import graph points one way: commands (the ``gnnreg/cli/`` package) on top, the library below, no
circles. Built from the source with :mod:`ast`, imports inside functions included."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gnnreg", "data_modules")


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_command(module: str) -> bool:
    """``gnnreg.cli`` and its modules: the console commands."""
    return module == "gnnreg.cli" or module.startswith("gnnreg.cli.")


def _resolve(name: str, modules: set[str]) -> str | None:
    """The longest prefix of a dotted name that is one of our modules."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[tuple[str, str], int]:
    """``{(module, imported module): line}`` over every import of ``packages``, at any depth of a file."""
    files = {_module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    modules = set(files)
    edges: dict[tuple[str, str], int] = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                # ``from pkg import sub`` imports the module pkg.sub when there is one
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in targets:
                hit = _resolve(target, modules)
                if hit is not None and hit != module:
                    edges.setdefault((module, hit), node.lineno)
    return edges


def find_cycle(edges) -> list[str] | None:
    """One import circle as ``[a, b, ..., a]``, or None."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as err:
        return list(reversed(err.args[1]))
    return None


def test_import_graph_has_no_cycle():
    edges = import_graph()
    cycle = find_cycle(edges)
    assert cycle is None, "import circle: " + "; ".join(
        f"{a} -> {b} (line {edges[a, b]})" for a, b in zip(cycle, cycle[1:], strict=False))


def command_imports(edges) -> list[str]:
    """Every import of a command by a module that is no command."""
    return [f"{a} -> {b} (line {line})" for (a, b), line in edges.items() if _is_command(b) and not _is_command(a)]


def test_no_library_module_imports_a_command():
    bad = command_imports(import_graph())
    assert not bad, "library modules importing a command: " + "; ".join(bad)


def test_a_library_module_importing_a_command_is_found(tmp_path):
    (tmp_path / "gnnreg" / "cli").mkdir(parents=True)
    files = {"__init__": "", "cli/__init__": "from gnnreg.cli import transfer\n", "cli/transfer": "import gnnreg.lib\n",
             "lib": "import gnnreg.client\ndef f():\n    from gnnreg.cli.transfer import x\n", "client": ""}
    for name, text in files.items():
        (tmp_path / "gnnreg" / f"{name}.py").write_text(text)
    edges = import_graph(tmp_path, ("gnnreg",))
    assert command_imports(edges) == ["gnnreg.lib -> gnnreg.cli.transfer (line 3)"]  # gnnreg.client is no command
    assert find_cycle(edges) in (["gnnreg.lib", "gnnreg.cli.transfer", "gnnreg.lib"],
                                 ["gnnreg.cli.transfer", "gnnreg.lib", "gnnreg.cli.transfer"])


@pytest.mark.parametrize("source, expected", [
    ("def f():\n    from pkg.b import x\n", ("pkg.a", "pkg.b")),       # inside a function
    ("from . import b\n", ("pkg.a", "pkg.b")),                         # relative, submodule
    ("from .b import x\n", ("pkg.a", "pkg.b")),
    ("import pkg.b.c\n", ("pkg.a", "pkg.b")),                           # longest known prefix
])
def test_import_graph_sees_every_form(tmp_path, source, expected):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "b.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "a.py").write_text(source)
    edges = import_graph(tmp_path, ("pkg",))
    assert expected in edges and tuple(reversed(expected)) not in edges
    assert find_cycle(edges) is None
    (tmp_path / "pkg" / "b.py").write_text("def g():\n    import pkg.a\n")
    assert find_cycle(import_graph(tmp_path, ("pkg",))) in (["pkg.a", "pkg.b", "pkg.a"], ["pkg.b", "pkg.a", "pkg.b"])


def _our_from_imports(roots=("gnnreg", "data_modules", "benchmarks")):
    """(file, line, module, name) of every ``from <ours> import name``, inside functions too."""
    for folder in roots:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                        and node.module.split(".")[0] in PACKAGES:
                    for alias in node.names:
                        yield path.relative_to(ROOT), node.lineno, node.module, alias.name


def test_every_import_of_ours_resolves():
    """An import inside a function runs only when the function does: a renamed module breaks it
    silently (``gnnreg model build`` once imported a module that had been renamed)."""
    import importlib

    missing = []
    for path, line, module, name in _our_from_imports():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as err:
            missing.append(f"{path}:{line}: {module} ({err})")
            continue
        if name != "*" and not hasattr(mod, name):
            try:
                importlib.import_module(f"{module}.{name}")
            except ModuleNotFoundError:
                missing.append(f"{path}:{line}: {module} has no {name}")
    assert not missing, "\n".join(missing)
