"""Benchmarks that print figures (``python -m bench.NAME [--quick]``) and the experiments mirroring the paper.

Every bench writes its results under ``bench/results/``; a ``--quick`` run writes them under a ``_quick`` name
(:func:`results_name`), so it never overwrites the committed full run's files."""


def results_name(stem: str, quick: bool) -> str:
    """The file stem a bench writes its results under: ``stem`` for a full run, ``stem_quick`` for a quick one."""
    return f"{stem}_quick" if quick else stem
