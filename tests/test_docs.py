"""The docs site's configuration (mkdocs.yml) against docs/: every page in the nav, every API page's module real.

CI builds the site with ``mkdocs build --strict`` (.ci/run); these checks say the same without building it."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _nav_pages(nav) -> list[str]:
    """The page paths in an MkDocs nav: a list of paths, ``{title: path}`` and ``{section: [...]}`` entries."""
    pages = []
    for entry in nav:
        for value in entry.values() if isinstance(entry, dict) else [entry]:
            pages.extend(_nav_pages(value) if isinstance(value, list) else [value])
    return pages


def _config() -> dict:
    return yaml.safe_load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))


def test_every_docs_page_is_in_the_nav_once_and_every_nav_page_exists():
    nav = _nav_pages(_config()["nav"])
    on_disk = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
    assert sorted(set(nav)) == on_disk, "docs/ pages and mkdocs.yml's nav differ"
    assert len(nav) == len(set(nav)), "a page is in the nav twice"


def test_every_api_directive_names_a_module_in_the_repository():
    directives = [
        (page.name, m[1])
        for page in sorted((DOCS / "api").glob("*.md"))
        for m in re.finditer(r"^::: ([\w.]+)\s*$", page.read_text(encoding="utf-8"), re.MULTILINE)
    ]
    assert directives, "docs/api/ has no ::: directives"
    for page, module in directives:
        path = ROOT.joinpath(*module.split("."))
        assert path.with_suffix(".py").is_file() or (path / "__init__.py").is_file(), f"{page}: no module {module}"
