"""How long the learned prior takes: the flow network on its 1024-point input (farthest-point sampling included) and
the estimator's solve of 1000 of its per-point factors -- what ``bench.flow_table`` reports as "inference" -- with
the ways of running it side by side in one process, so the comparison holds on a machine whose load varies.

Run from the repo root:  .venv/bin/python -m bench.flow_speed [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/flow_speed.json (``quick/`` for --quick).

The inputs are real: the point clouds bench.flow_table cuts from SAPIEN renders of held-out procedural objects and
of the ambiguous cabinet's doors. Variants, interleaved round by round:
- ``now``: one torch thread, numpy farthest-point sampling for one cloud, inference mode (what the app runs);
- ``two_threads``: the same with torch's default two threads on this 2-core CPU (the setting before);
- ``torch_fps``: one thread, farthest-point sampling in torch (the sampling before).
Times are per prediction; the solve (1000 factors, the estimator's batch solve) is timed once per cloud.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

from bench import results_name
from bench.flow_table import CABINET_SEED_START, SEED_START, _direction, _predict, _Scene
from pipeline.perception import flow as flow_module
from pipeline.perception.flow import WEIGHTS, FlowPredictor
from sim import objects

RESULTS = Path(__file__).parent / "results"
TARGET_MS = 40.0


@dataclass
class Args:
    quick: bool = False
    """4 objects, 5 rounds (instead of 16 objects, 20 rounds)."""
    objects: int = 16
    rounds: int = 20
    weights: Path = WEIGHTS
    """The network to time (default: the committed weights)."""
    baseline_weights: Path | None = None
    """Other weights to time in the same rounds, one thread (variant ``baseline``): e.g. the weights before, from
    ``git show REV:pipeline/perception/weights/flow.pt > data/flow_before.pt``."""


def _clouds(n: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, points (1024, 3), on_part (1024,)) from n held-out procedural objects and the cabinet's four doors."""
    families = sorted(objects.FAMILIES)
    clouds = []
    for k in tqdm(range(n), desc="rendering", file=sys.stderr):
        family = families[k % len(families)]
        scene = _Scene(objects.random_object(SEED_START + k, family), np.random.default_rng(SEED_START + k))
        points, on_part, _ = scene.observe()
        clouds.append((family, points, on_part))
    model = objects.model(objects.ambiguous_cabinet())
    for door in range(len(model.parts)):
        scene = _Scene(model, np.random.default_rng(CABINET_SEED_START + 10 * door), door)
        points, on_part, _ = scene.observe()
        clouds.append((f"cabinet door {door}", points, on_part))
    return clouds


def _time_predict(predictor: FlowPredictor, points, on_part, threads: int, torch_fps: bool) -> float:
    """[ms] one prediction with ``threads`` torch threads, the sampling in torch or (one cloud) in numpy."""
    torch.set_num_threads(threads)
    flow_module.ONE_CLOUD_IN_NUMPY = not torch_fps
    start = time.perf_counter()
    try:
        predictor.predict(points, on_part)
    finally:
        flow_module.ONE_CLOUD_IN_NUMPY = True
    return 1e3 * (time.perf_counter() - start)


def main(args: Args) -> dict:
    n_objects, rounds = (4, 5) if args.quick else (args.objects, args.rounds)
    clouds = _clouds(n_objects)
    predictor = FlowPredictor(args.weights)
    networks = {"now": predictor, "two_threads": predictor, "torch_fps": predictor}
    variants = {"now": (1, False), "two_threads": (2, False), "torch_fps": (1, True)}
    if args.baseline_weights is not None:
        networks["baseline"], variants["baseline"] = FlowPredictor(args.baseline_weights), (1, False)
    times: dict[str, list[float]] = {v: [] for v in variants}
    solve_ms: list[float] = []
    rng = np.random.default_rng(0)
    for _, points, on_part in clouds:  # warm every variant once
        for variant, (threads, torch_fps) in variants.items():
            _time_predict(networks[variant], points, on_part, threads, torch_fps)
    for _ in tqdm(range(rounds), desc="rounds", file=sys.stderr):
        for _, points, on_part in clouds:
            for variant, (threads, torch_fps) in variants.items():
                times[variant].append(_time_predict(networks[variant], points, on_part, threads, torch_fps))
    torch.set_num_threads(1)
    for _, points, on_part in clouds:
        flow, std, rivals, _ = _predict(predictor, points, on_part)
        grasp = points[on_part][np.argmax(np.linalg.norm(flow[on_part], axis=1))]
        _, ms = _direction("factor1000", (points, on_part, flow, std, rivals), grasp, rng)
        solve_ms.append(ms)
    solve_mean = float(np.mean(solve_ms))
    summary = {
        "clouds": len(clouds),
        "rounds": rounds,
        "net_ms_mean": {v: float(np.mean(t)) for v, t in times.items()},
        "net_ms_median": {v: float(np.median(t)) for v, t in times.items()},
        "solve_ms_mean": solve_mean,
        "infer_ms_mean_now": float(np.mean(times["now"])) + solve_mean,
        "target_ms": TARGET_MS,
        "quick": args.quick,
        "modes": predictor.modes,
        "weights": str(args.weights),
        "baseline_weights": None if args.baseline_weights is None else str(args.baseline_weights),
        "command": "python -m bench.flow_speed " + " ".join(sys.argv[1:]),
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{results_name('flow_speed', args.quick)}.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
