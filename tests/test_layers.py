"""The layers import downward only (docs/architecture.md): ``pipeline/`` is the method and runs on any robot, so it
imports nothing of the simulator, the app or the benches; ``sim/`` builds on ``pipeline/`` and imports neither the
app nor the benches; ``app/`` imports no bench. Checked on the source (every import statement, those inside functions
too), so a lazy import cannot hide an arrow running back up."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"pipeline": ("sim", "app", "bench"), "sim": ("app", "bench"), "app": ("bench",)}


def imported_packages(path: Path) -> set[str]:
    """The top-level package of every module ``path`` imports (absolute imports; relative ones stay in the layer)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_above_it(layer):
    wrong = {
        str(path.relative_to(ROOT)): sorted(imported_packages(path) & set(FORBIDDEN[layer]))
        for path in sorted((ROOT / layer).rglob("*.py"))
    }
    wrong = {k: v for k, v in wrong.items() if v}
    assert not wrong, f"{layer}/ must not import {FORBIDDEN[layer]}: {wrong}"


def test_the_check_sees_an_import_inside_a_function(tmp_path):
    source = tmp_path / "lazy.py"
    source.write_text("def f():\n    from bench.external_objects import external_objects\n    import app.server\n")
    assert imported_packages(source) == {"bench", "app"}
