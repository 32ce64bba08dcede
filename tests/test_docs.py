"""The writing rules a test can check: code comments, docstrings and YAML comments say what and why,
never a measured figure, a commit or a file or tracker a user does not have (figures and history
belong in ``docs/``); and the README's links lead to files that exist."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("gnnreg", "data_modules", "configs", "benchmarks")

#: A number with a unit of measurement: a figure someone measured, not a definition. A decimal
#: number or a range (``1.44 mm``, ``5-8 s``, ``40 %``, ``3.2x``) reads as a measurement; a bare
#: integer with a unit (``3 mm`` as a threshold) is a setting and passes.
_NUMBER = r"(?<![\w.])\d+(?:\.\d+)?"
_UNIT = r"(?:mm|ms|s|min|GiB|MiB|GB|MB|GFLOPS|%|x|×)(?![\w/])"
FIGURE = re.compile(rf"{_NUMBER}\.\d+\s?{_UNIT}|(?<![\w.])\d+\.\d+\s?(?:-|–|to)\s?\d+(?:\.\d+)?\s?{_UNIT}"
                    rf"|{_NUMBER}\s?(?:-|–|->|→)\s?{_NUMBER}\s?{_UNIT}|{_NUMBER}\s?%|\d+(?:\.\d+)?\s?[x×]-?fold"
                    rf"|{_NUMBER}(?:\.\d+)?\s?(?:x|×)\s(?:faster|slower|speed)")
#: A git commit: 7 to 40 hex digits with at least one digit and one letter (not an English word).
COMMIT = re.compile(r"(?<![\w])(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}(?![\w])")
TRACKER = re.compile(r"\bissues?\s+#?\d+|\bDESIGN\b|#\d{1,4}\b")
RULES = (("a measured figure", FIGURE), ("a commit hash", COMMIT), ("a tracker or file users lack", TRACKER))


def _python_texts(path: Path):
    """``(line, text)`` of every comment and docstring of a Python file."""
    source = path.read_text()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string
    for node in ast.walk(ast.parse(source, filename=str(path))):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):
                for k, line in enumerate(first.value.value.splitlines()):
                    yield first.lineno + k, line


def _hash_comments(path: Path):
    """``(line, text)`` of every ``#`` comment of a YAML or shell file (a ``#`` outside quotes that
    starts the line or follows a blank)."""
    for n, line in enumerate(path.read_text().splitlines(), 1):
        quote = None
        for i, ch in enumerate(line):
            if quote:
                quote = None if ch == quote else quote
            elif ch in "'\"":
                quote = ch
            elif ch == "#" and (i == 0 or line[i - 1].isspace()):
                if not (n == 1 and line.startswith("#!")):
                    yield n, line[i:]
                break


def offences(root: Path = ROOT, folders=SCANNED) -> list[str]:
    """``file:line: <rule>: <text>`` for every comment or docstring line that breaks a rule."""
    out = []
    for folder in folders:
        base = root / folder
        for path in [base] if base.is_file() else sorted(base.rglob("*")):
            if path.suffix == ".py":
                texts = _python_texts(path)
            elif path.suffix in (".yaml", ".yml", ".sh") or path.name == "Makefile":
                texts = _hash_comments(path)
            else:
                continue
            for line, text in texts:
                for rule, pattern in RULES:
                    if pattern.search(text):
                        out.append(f"{path.relative_to(root)}:{line}: {rule}: {text.strip()[:100]}")
    return out


def test_comments_and_docstrings_carry_no_figures_commits_or_trackers():
    bad = offences()
    print("\n".join(bad))
    assert not bad, f"{len(bad)} comment/docstring lines break the writing rules:\n" + "\n".join(bad)


def test_makefile_comments_say_what_and_why_only():
    bad = offences(ROOT, ("Makefile",))
    assert not bad, "Makefile comments carrying figures, commits or trackers:\n" + "\n".join(bad)


@pytest.mark.parametrize("text, rule", [
    ("# the step takes 0.155 s on this machine", "a measured figure"),
    ("# TRE 1.44 / 1.41 mm", "a measured figure"),
    ("# 40 % slower", "a measured figure"),
    ("# 5-8 s per case", "a measured figure"),
    ("# measured at d686971", "a commit hash"),
    ("# see issue 11", "a tracker or file users lack"),
    ("# the DESIGN's rule", "a tracker or file users lack"),
])
def test_each_rule_catches_its_case(tmp_path, text, rule):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text(f'"""Doc."""\n\nx = 1  {text}\n')
    (tmp_path / "pkg" / "b.yaml").write_text(f"key: 'a # b'  {text}\n")
    found = offences(tmp_path, ("pkg",))
    assert f"pkg/a.py:3: {rule}: {text}" in found
    assert f"pkg/b.yaml:1: {rule}: {text}" in found


@pytest.mark.parametrize("text", [
    "# overlap within 3 mm of the other surface",   # a setting, not a measurement
    "# (N, 3) points, a 4x4 affine",
    "# seed 0 and the default",
    "# the 'added' flag",
    "# decoded as utf-8",
])
def test_settings_and_shapes_pass(tmp_path, text):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text(f'"""{text[2:]}"""\n\nx = 1  {text}\n')
    assert offences(tmp_path, ("pkg",)) == []


def _links(markdown: str) -> list[str]:
    """Relative link targets of Markdown ``[text](target)`` and ``![alt](target)``, anchors dropped."""
    targets = re.findall(r"\]\(([^)\s]+)\)", markdown)
    return [t.split("#")[0] for t in targets if not re.match(r"[a-z]+:", t) and t.split("#")[0]]


def test_readme_and_docs_link_to_files_that_exist():
    files = [ROOT / name for name in ("README.md", "CHANGELOG.md", "CONTRIBUTING.md")]
    files += sorted((ROOT / "docs").rglob("*.md"))
    missing = [f"{md.relative_to(ROOT)}: {t}" for md in files if md.is_file()
               for t in _links(md.read_text()) if not (md.parent / t).exists()]
    assert not missing, "links to missing files: " + "; ".join(missing)
    readme = (ROOT / "README.md").read_text()
    for doc in ("docs/architecture.md", "docs/data-formats.md", "docs/results/", "docs/notes/", "CHANGELOG.md"):
        assert doc in readme, f"the README does not point to {doc}"


def test_readme_is_a_users_document():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 320
    assert "make demo" in readme and "make test" in readme and "gnnreg transfer" in readme
    assert readme.count("<!-- results:begin -->") == 1 and readme.count("<!-- results:end -->") == 1
    assert not COMMIT.search(readme.split("<!-- results:begin -->")[0]), "a commit hash outside the results block"
    assert not TRACKER.search(readme), "the README cites a tracker or file users do not have"


@pytest.mark.parametrize("message, ok", [
    ("Short subject\n\nThe why.\n", True),
    ("x" * 72 + "\n", True),
    ("x" * 73 + "\n\nbody\n", False),
    ("Subject\nno blank line\n", False),
    ("# only a comment\n", False),
])
def test_commit_msg_hook_keeps_subjects_short(tmp_path, message, ok):
    import subprocess

    msg = tmp_path / "COMMIT_EDITMSG"
    msg.write_text(message)
    res = subprocess.run([str(ROOT / ".githooks" / "commit-msg"), str(msg)], capture_output=True, text=True)
    assert (res.returncode == 0) == ok, res.stderr
    if not ok:
        assert res.returncode == 2 and res.stderr.startswith("error: ") and len(res.stderr.splitlines()) == 1
