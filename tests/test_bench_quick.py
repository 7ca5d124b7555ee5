"""Every bench takes --quick, and a quick run writes under bench/results/quick/ (git-ignored), never over the
committed full-run results the README and docs/ quote."""

from __future__ import annotations

import dataclasses
import importlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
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


def _porcelain() -> str:
    """``git status --porcelain bench/results``: what differs from the commit under bench/results, untracked files
    included (the quick folder is ignored)."""
    return subprocess.run(["git", "status", "--porcelain", "bench/results"], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout  # fmt: skip


@pytest.mark.slow
@pytest.mark.timeout(3600)  # every bench's quick run: over the suite's 900 s a test
def test_every_benchs_quick_run_changes_no_committed_result():
    """Each bench's --quick, one after another: each ends 0, writes under bench/results/quick/, and leaves
    bench/results as committed (``git status --porcelain`` and every tracked file's bytes). Measured on this 2-core
    machine: about 27 minutes for the 13 (2026-12-25; bench.adversarial's 7.5 min the longest)."""
    before, status = _tracked_results(), _porcelain()
    assert before, "no committed results found"
    problems = []
    for name in BENCHES:
        started = time.time()
        run = subprocess.run([sys.executable, "-m", f"bench.{name}", "--quick"], cwd=ROOT, capture_output=True,
                             text=True, timeout=1800)  # fmt: skip
        wrote = [p for p in QUICK_RESULTS.rglob("*") if p.is_file() and p.stat().st_mtime >= started - 1]
        if run.returncode != 0:
            problems.append(f"bench.{name} --quick exited {run.returncode}: {run.stderr[-800:]}")
        elif not wrote:
            problems.append(f"bench.{name} --quick wrote nothing under {QUICK_RESULTS}")
        if _porcelain() != status or _tracked_results() != before:
            problems.append(f"bench.{name} --quick changed bench/results: {_porcelain()}")
            before, status = _tracked_results(), _porcelain()
    assert not problems, "\n".join(problems)


def test_segment_front_clicks_lie_inside_the_part_and_away_from_the_handle():
    from bench.segment import FRONT_HANDLE_GAP, FRONT_INSET, front_pixels  # bench.segment loads SAPIEN: import here

    truth = np.zeros((100, 120), dtype=bool)
    truth[20:80, 30:90] = True  # a 60 x 60 px front
    handle = [(60.0, 50.0)]
    clicks = front_pixels(truth, handle, 50, np.random.default_rng(0))
    assert len(clicks) == 50
    for u, v in clicks:
        assert 30 + FRONT_INSET - 1 <= u <= 89 - FRONT_INSET + 1 and 20 + FRONT_INSET - 1 <= v <= 79 - FRONT_INSET + 1
        assert np.hypot(u - 60, v - 50) >= FRONT_HANDLE_GAP
    thin = np.zeros_like(truth)
    thin[20:80, 30:38] = True  # 8 px wide: no pixel 6 px inside
    assert front_pixels(thin, handle, 2, np.random.default_rng(0)) == []


def test_segment_floor_clicks_lie_on_the_floor_away_from_the_part_and_the_robot():
    from bench.segment import FLOOR_INSET, inset_pixels

    h, w = 120, 160
    floor = np.zeros((h, w), bool)
    floor[70:, :] = True  # the floor: the image's lower part
    exclude, truth = np.zeros((h, w), bool), np.zeros((h, w), bool)
    exclude[:, :40] = True  # the robot on the left
    truth[90:, 100:] = True  # the part, standing on the floor bottom right
    clicks = inset_pixels(floor, exclude, truth, 30, np.random.default_rng(0))
    assert len(clicks) == 30
    for u, v in clicks:
        assert v >= 70 + FLOOR_INSET - 1 and u >= 40 + FLOOR_INSET - 1, "on the floor, away from the robot"
        assert not (u >= 100 - FLOOR_INSET + 1 and v >= 90 - FLOOR_INSET + 1), "away from the part"
    assert inset_pixels(floor, np.ones((h, w), bool), truth, 3, np.random.default_rng(0)) == []


@pytest.mark.slow
def test_quick_segment_bench_scores_outside_objects_per_source():
    pytest.importorskip("scene_synthesizer")
    pytest.importorskip("mujoco")
    from pipeline.perception.segment import SEGMENTERS

    before = _tracked_results()
    command = [sys.executable, "-m", "bench.segment", "--source", "external", "--quick", "--handle-clicks", "1",
               "--front-clicks", "1", "--segmenters", "geometric"]  # fmt: skip
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert list(summary["segmenters"]) == ["geometric"] and summary["top_level"] == "geometric"
    assert summary["default"] in SEGMENTERS
    figures = summary["segmenters"]["geometric"]
    assert all(summary[k] == v for k, v in figures.items()), "the top level copies the default's figures"
    assert figures["iou_median"] is None and figures["clicks"] == 0  # no own scenes with --source external
    assert figures["clicks_external"] > 0 and figures["not_visible_external"] >= 0
    assert figures["refused_per_source"] and set(figures["refused_per_source"]) == set(figures["iou_median_per_source"])
    fractions = [figures["refused_fraction_external"], figures["iou_median_external"], figures["iou_p10_external"]]
    fractions += [v for v in figures["refused_per_source"].values() if v is not None]
    fractions += [v for v in figures["iou_median_per_source"].values() if v is not None]
    assert all(0.0 <= f <= 1.0 for f in fractions), fractions
    assert 0 < figures["ms_per_mask_median"] <= figures["ms_per_mask_max"]
    assert figures["floor_clicks"] > 0 and 0.0 <= figures["floor_accepted_fraction"] <= 1.0
    assert figures["body_clicks"] > 0 and 0.0 <= figures["body_accepted_fraction"] <= 1.0
    text = (QUICK_RESULTS / "segment.md").read_text()
    assert "| source | segmenter | clicks | IoU median | IoU p10 | refused |" in text
    assert all(f"| {source} | geometric |" in text for source in figures["iou_median_per_source"])
    assert (QUICK_RESULTS / "segment_0.png").exists()
    assert _tracked_results() == before, "a quick run must not change the committed segment results"
