"""Every bench takes --quick, and a quick run writes under bench/results/quick/ (git-ignored), never over the
committed full-run results the README quotes."""

from __future__ import annotations

import dataclasses
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from bench import QUICK_RESULTS, results_name

ROOT = Path(__file__).resolve().parent.parent
BENCHES = sorted(p.stem for p in (ROOT / "bench").glob("*.py") if p.stem not in ("__init__", "synthetic"))


@pytest.mark.parametrize("name", BENCHES)
def test_every_bench_takes_quick(name):
    args = importlib.import_module(f"bench.{name}").Args
    assert "quick" in {f.name for f in dataclasses.fields(args)}, f"bench.{name} has no --quick"


def test_a_quick_name_is_under_the_ignored_quick_folder():
    assert results_name("estimator", False) == "estimator"
    assert results_name("estimator", True) == "quick/estimator" and QUICK_RESULTS.is_dir()
    ignored = subprocess.run(["git", "check-ignore", "-q", "bench/results/quick/estimator.md"], cwd=ROOT)
    assert ignored.returncode == 0, "bench/results/quick/ must be ignored by git"


def _tracked_results() -> dict[str, bytes]:
    files = subprocess.run(["git", "ls-files", "bench/results"], cwd=ROOT, capture_output=True, text=True).stdout
    return {name: (ROOT / name).read_bytes() for name in files.split() if (ROOT / name).exists()}


@pytest.mark.slow
def test_a_quick_run_changes_no_committed_result():
    before = _tracked_results()
    assert before, "no committed results found"
    (QUICK_RESULTS / "estimator.md").unlink(missing_ok=True)
    run = subprocess.run([sys.executable, "-m", "bench.estimator", "--quick"], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert (QUICK_RESULTS / "estimator.md").exists() and (QUICK_RESULTS / "estimator_hand_guiding.png").exists()
    assert _tracked_results() == before
