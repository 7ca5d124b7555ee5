"""The paper's simulation experiment (Table "Simulation results"): the flow network's prediction on held-out
objects turned into a pull, FlowBot3D's rule against the affordance factors.

Per object (procedural families, fresh seeds: seen families with new instances, and the families the network never
saw): the part starts closed; the camera renders the scene; the network predicts flow and std on the scene cut
(pipeline.perception.flow.scene_points, the simulator's part mask as in the paper). The grasp point is the part point
with the largest predicted flow (FlowBot3D's rule, for every method). A force of ``force`` newtons is applied at that
point of the part (it moves with the part) for ``duration`` seconds, along

- maxflow: the predicted flow at the grasp point (FlowBot3D);
- factor N: the motion at the grasp point of the screw the estimator solves from N affordance factors (the
  network's flow and std on N part points) -- a joint model, so the pull follows the predicted arc.

Single: one prediction before the pull. Multi: re-predicted from a new camera frame every ``multi_period`` seconds
(the grasp point kept, as in the paper). Success: the part opened >= 90 % of its range. Inference time: network +
estimator (build and solve) for the factor methods, network alone for maxflow. Also the flow's cosine similarity
and NLL on the part points, seen and unseen families.

Run from the repo root:  .venv/bin/python -m bench.flow_table [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/flow_table.md and flow_table_rows.json
(``--oracle``: flow_table_oracle.*, the true flow in place of the network's -- the protocol's own ceiling).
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

from pipeline.estimation.estimator import ArticulationEstimator
from pipeline.perception.flow import WEIGHTS, FlowPredictor, flow_cosine, gaussian_nll, scene_points
from pipeline.robot_interface import backproject
from sim import objects
from sim.flow_data import FlowDataConfig, aim_camera, object_scene, part_flow

RESULTS = Path(__file__).parent / "results"
SEED_START = 80_000
"""Objects random_object(SEED_START + k): instances neither the training data (70000+) nor other benchmarks use."""
METHODS = ("maxflow", "factor200", "factor500", "factor1000")
HINGE_SIDE_CORR = 0.5
"""A hinged part's predicted flow has the hinge on the right side when its magnitude correlates with the true
flow's over the part's points above this (the flow grows linearly away from the hinge)."""


@dataclass
class Args:
    objects: int = 96
    """Held-out objects (families in turn): 12 per family; one object is about one point of a success rate."""
    force: float = 15.0
    """[N] the applied pull."""
    duration: float = 5.0
    """[s] of pulling."""
    multi_period: float = 0.25
    """[s] between re-predictions (Multi)."""
    weights: Path = WEIGHTS
    quick: bool = False
    """8 objects."""
    oracle: bool = False
    """The true flow (std 5 mm) in place of the network's: checks the pull protocol itself can open the objects."""


class _Oracle:
    """A stand-in predictor that returns the true flow (bench sanity check)."""

    def __init__(self) -> None:
        self.scene: _Scene | None = None

    def predict(self, points: np.ndarray, on_part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        flow = np.where(on_part[:, None], part_flow(self.scene.world, 0, points), 0.0)
        return flow, np.full_like(flow, 0.005)


class _Scene:
    """One object in SAPIEN with the camera on its part, the robot out of the way."""

    def __init__(self, spec: objects.ObjectSpec, rng: np.random.Generator) -> None:
        self.world = object_scene(spec)
        self.part = self.world.model.parts[0]
        self.link = self.world.part_links[0]
        self.part_ids = self.world.built.part_segmentation_ids[0]
        aim_camera(self.world, 1.3, np.radians(rng.uniform(-30, 30)), np.radians(rng.uniform(15, 35)))
        self.rng = rng

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (n, 3), on_part (n,), true flow (n, 3)): the network's input from a new frame."""
        frame = self.world.read_camera()
        seen = frame.depth > 0
        cloud = backproject(frame, seen)
        points, on_part = scene_points(cloud, np.isin(frame.segmentation, self.part_ids)[seen], self.rng)
        return points, on_part, np.where(on_part[:, None], part_flow(self.world, 0, points), 0.0)

    def reset(self) -> None:
        self.world.set_part_positions(np.zeros(1))

    def T_world_link(self) -> np.ndarray:
        return np.asarray(self.link.get_entity_pose().to_transformation_matrix(), dtype=np.float64)


def _direction(method: str, prediction, grasp_world: np.ndarray, rng: np.random.Generator):
    """A function of the grasp point's current position (3,) -> unit pull direction (3,), and the ms it took."""
    points, on_part, flow, std = prediction
    start = time.perf_counter()
    if method == "maxflow":
        nearest = np.argmin(np.linalg.norm(points[on_part] - grasp_world, axis=1))
        d = flow[on_part][nearest]
        d = d / max(np.linalg.norm(d), 1e-12)
        return (lambda _p: d), 1e3 * (time.perf_counter() - start)
    n = int(method.removeprefix("factor"))
    part_points, part_flow_, part_std = points[on_part], flow[on_part], np.maximum(std[on_part], 1e-4)
    keep = rng.choice(len(part_points), n, replace=len(part_points) < n)
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = grasp_world
    estimator = ArticulationEstimator(T_world_base)
    estimator.add_affordance(part_points[keep], part_flow_[keep], part_std[keep])
    estimate = estimator.solve()
    ms = 1e3 * (time.perf_counter() - start)

    def along(p: np.ndarray) -> np.ndarray:
        v = estimate.velocity_world(p[None])[0]
        return v if np.linalg.norm(v) > 1e-9 else np.zeros(3)

    return along, ms


def _pull(scene: _Scene, predictor: FlowPredictor, method: str, multi: bool, args: Args, rng) -> dict:
    """One trial: predict, grasp at the largest flow, pull. Returns the row."""
    scene.reset()
    points, on_part, true_flow = scene.observe()
    start = time.perf_counter()
    flow, std = predictor.predict(points, on_part)
    net_ms = 1e3 * (time.perf_counter() - start)
    grasp_index = np.nonzero(on_part)[0][np.argmax(np.linalg.norm(flow[on_part], axis=1))]
    grasp_world = points[grasp_index]
    grasp_link = np.linalg.solve(scene.T_world_link(), np.r_[grasp_world, 1.0])  # fixed on the part
    direction, solve_ms = _direction(method, (points, on_part, flow, std), grasp_world, rng)
    world, limit = scene.world, scene.part.limits[1]
    steps = int(round(args.duration / world.dt))
    every = int(round(args.multi_period / world.dt))
    opened = 0.0
    for k in range(steps):
        p = (scene.T_world_link() @ grasp_link)[:3]
        if multi and k > 0 and k % every == 0:
            points, on_part, _ = scene.observe()
            flow, std = predictor.predict(points, on_part)
            direction, _ = _direction(method, (points, on_part, flow, std), p, rng)
        scene.link.add_force_at_point(args.force * direction(p), p)
        world.scene.step()
        opened = max(opened, float(world.part_joint_positions()[0]) / limit)
        if opened >= 0.9:
            break
    return {"opened": opened, "success": opened >= 0.9, "net_ms": net_ms, "solve_ms": solve_ms}


def main(args: Args) -> dict:
    torch.set_num_threads(2)
    predictor = _Oracle() if args.oracle else FlowPredictor(args.weights)
    heldout = set(FlowDataConfig().heldout_families)
    families = sorted(objects.FAMILIES)
    n = 8 if args.quick else args.objects
    rng = np.random.default_rng(0)
    rows, quality, hinge = [], {"seen": [], "unseen": []}, []
    for k in tqdm(range(n), desc="objects", file=sys.stderr):
        family = families[k % len(families)]
        spec = objects.random_object(SEED_START + k, family)
        scene = _Scene(spec, np.random.default_rng(SEED_START + k))
        if args.oracle:
            predictor.scene = scene
        points, on_part, true_flow = scene.observe()
        flow, std = (torch.from_numpy(a)[None] for a in predictor.predict(points, on_part))
        mask, target = torch.from_numpy(on_part)[None], torch.from_numpy(true_flow)[None]
        quality["unseen" if family in heldout else "seen"].append(
            (float(flow_cosine(flow, target, mask)), float(gaussian_nll(flow, torch.log(std), target, mask)))
        )
        if spec.parts[0].joint_type == "revolute":  # is the hinge on the right side? The flow grows away from it
            speed_true, speed = np.linalg.norm(true_flow[on_part], axis=1), np.linalg.norm(flow[0][mask[0]], axis=1)
            hinge.append((family, float(np.corrcoef(speed_true, speed)[0, 1])))
        for method in METHODS:
            for multi in (False, True):
                row = _pull(scene, predictor, method, multi, args, rng)
                row.update(family=family, seed=SEED_START + k, method=method, mode="multi" if multi else "single",
                           seen=family not in heldout)  # fmt: skip
                rows.append(row)
    RESULTS.mkdir(exist_ok=True)
    name = "flow_table_oracle" if args.oracle else "flow_table"
    (RESULTS / f"{name}_rows.json").write_text(json.dumps(rows, indent=1))

    def rate(method: str, mode: str) -> float:
        return float(np.mean([r["success"] for r in rows if r["method"] == method and r["mode"] == mode]))

    def infer_ms(method: str) -> list[float]:
        return [r["net_ms"] + r["solve_ms"] for r in rows if r["method"] == method and r["mode"] == "single"]

    summary = {
        "objects": n,
        "single_maxflow": rate("maxflow", "single"),
        "single_factor200": rate("factor200", "single"),
        "single_factor500": rate("factor500", "single"),
        "single_factor1000": rate("factor1000", "single"),
        "multi_maxflow": rate("maxflow", "multi"),
        "multi_factor1000": rate("factor1000", "multi"),
        "single_gain_vs_maxflow": rate("factor1000", "single") - rate("maxflow", "single"),
        "infer_ms_factor1000": float(np.mean(infer_ms("factor1000"))),
        "infer_ms_factor1000_worst": float(np.max(infer_ms("factor1000"))),
        "infer_ms_maxflow": float(np.mean(infer_ms("maxflow"))),
        "cosine_seen": float(np.mean([q[0] for q in quality["seen"]])) if quality["seen"] else float("nan"),
        "cosine_unseen": float(np.mean([q[0] for q in quality["unseen"]])) if quality["unseen"] else float("nan"),
        "nll_seen": float(np.mean([q[1] for q in quality["seen"]])) if quality["seen"] else float("nan"),
        "nll_unseen": float(np.mean([q[1] for q in quality["unseen"]])) if quality["unseen"] else float("nan"),
        "hinge_side_right": float(np.mean([c > HINGE_SIDE_CORR for _, c in hinge])) if hinge else float("nan"),
    }
    lines = [
        "# bench.flow_table: the paper's simulation table on our network"
        + (" -- ORACLE (true flow in place of the network's)" if args.oracle else ""),
        "",
        f"{n} held-out objects (seeds {SEED_START}+, families in turn; unseen families: {', '.join(sorted(heldout))}),",
        f"a {args.force:.0f} N pull for {args.duration:.0f} s at the largest predicted flow; success: opened >= 90 %.",
        "Command: `.venv/bin/python -m bench.flow_table`.",
        "",
        "| method | Single | Multi | inference average [ms] | worst [ms] | paper Single / Multi / average |",
        "|---|---|---|---|---|---|",
    ]
    paper = {"maxflow": "53.67 / 61.47 / -", "factor200": "-", "factor500": "-", "factor1000": "57.71 / 68.37 / 220"}
    for method in METHODS:
        times = infer_ms(method)
        lines.append(
            f"| {method} | {100 * rate(method, 'single'):.1f} % | {100 * rate(method, 'multi'):.1f} % | "
            f"{np.mean(times):.0f} | {np.max(times):.0f} | {paper[method]} |"
        )
    lines += [
        "",
        f"Flow on the part points: cosine similarity seen {summary['cosine_seen']:.3f} / unseen "
        f"{summary['cosine_unseen']:.3f}; NLL seen {summary['nll_seen']:.2f} / unseen {summary['nll_unseen']:.2f}.",
        f"Hinged parts whose predicted flow grows away from the true hinge (correlation of predicted and true flow "
        f"magnitude > {HINGE_SIDE_CORR}): {100 * summary['hinge_side_right']:.0f} % of {len(hinge)}.",
        "",
        "| family | objects | maxflow Single | factor1000 Single | maxflow Multi | factor1000 Multi | hinge right |",
        "|---|---|---|---|---|---|---|",
    ]

    def hits(family: str, method: str, mode: str) -> str:
        won = [r["success"] for r in rows if r["family"] == family and r["method"] == method and r["mode"] == mode]
        return f"{sum(won)} / {len(won)}"

    for family in families:
        sides = [c > HINGE_SIDE_CORR for f, c in hinge if f == family]
        count = sum(r["family"] == family for r in rows if r["method"] == "maxflow" and r["mode"] == "single")
        lines.append(
            f"| {family}{' (unseen)' if family in heldout else ''} | {count} | {hits(family, 'maxflow', 'single')} | "
            f"{hits(family, 'factor1000', 'single')} | {hits(family, 'maxflow', 'multi')} | "
            f"{hits(family, 'factor1000', 'multi')} | {f'{sum(sides)} / {len(sides)}' if sides else '-'} |"
        )
    lines += [
        "",
        "Summary: `" + json.dumps(summary) + "`",
        "",
    ]
    (RESULTS / f"{name}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
