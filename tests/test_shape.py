"""The code's shape: no function over 80 lines and no class over 20 methods in app/, pipeline/, sim/, bench/.

Counted on the AST: a function's lines from its ``def`` to its last line, a class's methods defined in its own body.
None is over today; the lists below are where an exception would be named, with its size, to shrink and go.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("app", "pipeline", "sim", "bench")
MAX_FUNCTION_LINES = 80
MAX_CLASS_METHODS = 20

KNOWN_LONG_FUNCTIONS: dict[str, int] = {}
"""Over MAX_FUNCTION_LINES today, with their length (none: the controller's _admittance, 109 lines, was the last)."""
KNOWN_BIG_CLASSES: dict[str, int] = {}
"""Over MAX_CLASS_METHODS today, with their method counts (none since issue 33's second round)."""


def shape(paths: list[Path], root: Path) -> tuple[dict[str, int], dict[str, int]]:
    """({"file:Qualified.name": lines} of every function, {"file:Class": methods} of every class) in ``paths``."""
    functions, classes = {}, {}

    def visit(node: ast.AST, where: str, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                functions[f"{where}:{prefix}{child.name}"] = child.end_lineno - child.lineno + 1
                visit(child, where, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                methods = [b for b in child.body if isinstance(b, (ast.FunctionDef, ast.AsyncFunctionDef))]
                classes[f"{where}:{prefix}{child.name}"] = len(methods)
                visit(child, where, f"{prefix}{child.name}.")
            else:
                visit(child, where, prefix)

    for path in paths:
        visit(ast.parse(path.read_text()), path.relative_to(root).as_posix(), "")
    return functions, classes


def _sources() -> list[Path]:
    return sorted(p for layer in LAYERS for p in (REPO / layer).rglob("*.py"))


def test_no_function_grows_over_80_lines():
    functions, _ = shape(_sources(), REPO)
    over = {name: n for name, n in functions.items() if n > MAX_FUNCTION_LINES}
    grown = {name: n for name, n in over.items() if n > KNOWN_LONG_FUNCTIONS.get(name, MAX_FUNCTION_LINES)}
    assert not grown, f"functions over {MAX_FUNCTION_LINES} lines (split them): {grown}"


def test_no_class_grows_over_20_methods():
    _, classes = shape(_sources(), REPO)
    over = {name: n for name, n in classes.items() if n > MAX_CLASS_METHODS}
    grown = {name: n for name, n in over.items() if n > KNOWN_BIG_CLASSES.get(name, MAX_CLASS_METHODS)}
    assert not grown, f"classes over {MAX_CLASS_METHODS} methods (cut them by concept): {grown}"


def test_the_known_oversized_ones_are_still_there_at_their_size():
    """An entry of the lists above whose code shrank or went is lowered or dropped, so the lists stay the truth."""
    functions, classes = shape(_sources(), REPO)
    for known, found in ((KNOWN_LONG_FUNCTIONS, functions), (KNOWN_BIG_CLASSES, classes)):
        for name, size in known.items():
            assert found.get(name) == size, f"{name} is {found.get(name)} now, listed as {size}: update the list"


@pytest.mark.parametrize("lines, over", [(80, False), (81, True)])
def test_the_count_runs_from_def_to_the_last_line(tmp_path, lines, over):
    body = "".join(f"        x{i} = {i}\n" for i in range(lines - 1))  # the def line, then lines - 1 of body
    (tmp_path / "m.py").write_text(f"class A:\n    def f(self):\n{body}")
    functions, classes = shape([tmp_path / "m.py"], tmp_path)
    assert functions == {"m.py:A.f": lines} and classes == {"m.py:A": 1}
    assert (functions["m.py:A.f"] > MAX_FUNCTION_LINES) == over
