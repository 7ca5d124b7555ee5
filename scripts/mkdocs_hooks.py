"""MkDocs hooks (mkdocs.yml ``hooks:``): the figures under bench/results/ that the docs/ pages show.

A page links its figures as ``../bench/results/NAME.png`` so that they also show on GitHub, but MkDocs builds only
what lies in docs/ and, with ``--strict``, fails on a link to anything else. Here each figure a page links is copied
into the site as ``bench-results/NAME.png`` and the link is rewritten to that copy. A link to a figure that does not
exist, or one with the wrong number of ``../``, is left as it is, so that strict mode still fails on it.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SITE_FOLDER = "bench-results"
FIGURE_LINK = re.compile(r"\]\((?P<up>(?:\.\./)+)bench/results/(?P<name>[\w.-]+\.(?:png|jpe?g|gif|svg))")


def on_files(files, config):
    names = set()
    for page in files.documentation_pages():
        names.update(m["name"] for m in FIGURE_LINK.finditer(page.content_string))
    for name in sorted(names):
        if (RESULTS / name).is_file():
            files.append(File.generated(config, f"{SITE_FOLDER}/{name}", abs_src_path=str(RESULTS / name)))
    return files


def on_page_markdown(markdown, page, config, files):
    depth = page.file.src_uri.count("/")  # how many folders below docs/ the page is

    def rewrite(m: re.Match) -> str:
        copied = files.get_file_from_path(f"{SITE_FOLDER}/{m['name']}")
        if copied is None or m["up"].count("../") != depth + 1:
            return m[0]
        return "](" + "../" * depth + f"{SITE_FOLDER}/{m['name']}"

    return FIGURE_LINK.sub(rewrite, markdown)
