"""Benchmarks that print figures (``python -m bench.NAME [--quick]``) and the experiments mirroring the paper.

Every bench writes its results under ``bench/results/``; a ``--quick`` run writes them under
``bench/results/quick/`` instead (:func:`results_name`; ignored by git), so it never changes a committed file."""

from pathlib import Path

QUICK_RESULTS = Path(__file__).parent / "results" / "quick"
"""Where quick runs write (git ignores it)."""


def results_name(stem: str, quick: bool) -> str:
    """The file stem, relative to ``bench/results/``, a bench writes its results under: ``stem`` for a full run,
    ``quick/stem`` for a quick one (the folder is made here)."""
    if not quick:
        return stem
    QUICK_RESULTS.mkdir(parents=True, exist_ok=True)
    return f"quick/{stem}"
