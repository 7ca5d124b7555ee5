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
and NLL on the part points, seen and unseen families and per family, and -- where vision cannot tell -- per door
of the ambiguous cabinet (sim.objects.ambiguous_cabinet: its four doors look alike), from ``cabinet_views`` camera
views each: whether the network hedges (a std as large as its error) or is confidently wrong (error >> std).

``--source external``: the same protocol on every part of the outside models (sim.external_objects:
scene-synthesizer, the Franka kitchen, Meta-World) generated under ``--objects-dir``: one row per part, the model
at the part's natural stance (sim.placement), every part closed, only that part pulled; a part whose scene cannot
be built or that the camera barely sees is skipped with its reason.

Run from the repo root:  .venv/bin/python -m bench.flow_table [--quick] [--source external]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/flow_table.md and flow_table_rows.json
(``--source external``: flow_table_external.*; ``--oracle``: *_oracle.*, the true flow in place of the network's --
the protocol's own ceiling; ``--quick``: under quick/).
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm

from bench import results_name
from pipeline.estimation.estimator import ArticulationEstimator
from pipeline.perception.flow import WEIGHTS, FlowModes, FlowPredictor, flow_cosine, gaussian_nll, scene_points
from pipeline.perception.prior import RIVAL_MIN_WEIGHT
from pipeline.robot_interface import backproject
from sim import objects
from sim.articulated import ArticulatedModel
from sim.flow_data import FlowDataConfig, aim_at_part, aim_camera, object_scene, part_flow

RESULTS = Path(__file__).parent / "results"
SEED_START = 80_000
"""Objects random_object(SEED_START + k): instances neither the training data (70000+) nor other benchmarks use."""
EXTERNAL_SEED_START = 81_000
"""Outside part k (in the order of the full set) gets the camera draw and point cut of seed EXTERNAL_SEED_START + k."""
CABINET_SEED_START = 82_000
"""Ambiguous cabinet door d, view v: the camera draw and point cut of seed CABINET_SEED_START + 10 d + v."""
METHODS = ("maxflow", "factor200", "factor500", "factor1000")
HINGE_SIDE_CORR = 0.5
"""A hinged part's predicted flow has the hinge on the right side when its magnitude correlates with the true
flow's over the part's points above this (the flow grows linearly away from the hinge)."""
CAMERA_DISTANCE = 1.3
"""[m] from the part's grasp point."""
CAMERA_AZIMUTH = (-30.0, 30.0)
"""[deg] about the vertical, 0 straight in front of the part."""
CAMERA_ELEVATION = (15.0, 35.0)
"""[deg] above the grasp point."""
MIN_PART_PIXELS = FlowDataConfig().min_part_points
"""An outside part showing fewer pixels than this from its camera view is skipped (hidden or edge-on: the flow
data draws such a view again)."""


@dataclass
class Args:
    source: Literal["procedural", "external"] = "procedural"
    """procedural: held-out objects of the procedural families (+ the ambiguous cabinet's per-door flow table);
    external: every part of the outside models under ``objects_dir``."""
    objects: int = 96
    """Held-out procedural objects (families in turn): 12 per family; one object is about one point of a success
    rate."""
    objects_dir: Path = Path("data/external")
    """--source external: where sim.external_objects generated the outside models (a cache: reused as it is)."""
    sources: tuple[str, ...] = ()
    """--source external: only the parts of these outside sources (e.g. partnet-mobility); all when empty. A run
    limited so is a partial run: its files are named after the sources and weights, never the full run's."""
    cabinet_views: int = 4
    """Camera views per door of the ambiguous cabinet (procedural run)."""
    force: float = 15.0
    """[N] the applied pull."""
    duration: float = 5.0
    """[s] of pulling."""
    multi_period: float = 0.25
    """[s] between re-predictions (Multi)."""
    weights: Path = WEIGHTS
    quick: bool = False
    """8 procedural objects; external: the first part of the first object of each kind."""
    oracle: bool = False
    """The true flow (std 5 mm) in place of the network's: checks the pull protocol itself can open the objects."""


class _Oracle:
    """A stand-in predictor that returns the true flow (bench sanity check)."""

    def __init__(self) -> None:
        self.scene: _Scene | None = None

    def predict_modes(self, points: np.ndarray, on_part: np.ndarray) -> FlowModes:
        flow = np.where(on_part[:, None], part_flow(self.scene.world, self.scene.index, points), 0.0)
        return FlowModes(flow[None], np.full_like(flow, 0.005)[None], np.ones(1))


def _predict(predictor, points: np.ndarray, on_part: np.ndarray):
    """(flow (n, 3), std (n, 3), rivals (R, n, 3) or None, modes): the network's likeliest mode with the std that
    covers the rest (FlowModes.about_likeliest) and the modes at least RIVAL_MIN_WEIGHT likely -- what a click
    hands the estimator (pipeline.perception.prior.network_prior)."""
    modes = predictor.predict_modes(points, on_part)
    flow, std = modes.about_likeliest()
    keep = modes.rivals(RIVAL_MIN_WEIGHT)
    return flow, std, (modes.flow[keep] if keep else None), modes


class _Scene:
    """One object in SAPIEN with the camera on its part ``index``, the robot out of the way.

    A procedural spec's part 0 is aimed at as before (sim.flow_data.aim_camera: the procedural table's numbers stay
    comparable); any other part, or a loaded model, by sim.flow_data.aim_at_part."""

    def __init__(self, spec: objects.ObjectSpec | ArticulatedModel, rng: np.random.Generator, index: int = 0) -> None:
        legacy = isinstance(spec, objects.ObjectSpec) and index == 0
        self.world = object_scene(spec, index)
        self.index = index
        self.part = self.world.model.parts[index]
        self.link = self.world.part_links[index]
        self.part_ids = self.world.built.part_segmentation_ids[index]
        azimuth = np.radians(rng.uniform(*CAMERA_AZIMUTH))
        elevation = np.radians(rng.uniform(*CAMERA_ELEVATION))
        if legacy:
            aim_camera(self.world, CAMERA_DISTANCE, azimuth, elevation)
        else:
            aim_at_part(self.world, index, CAMERA_DISTANCE, azimuth, elevation)
        self.rng = rng

    def part_pixels(self) -> int:
        """How many pixels of the part the camera sees now."""
        return int(np.isin(self.world.read_camera().segmentation, self.part_ids).sum())

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (n, 3) [m], on_part (n,), true flow (n, 3) [m]): the network's input from a new frame."""
        frame = self.world.read_camera()
        seen = frame.depth > 0
        cloud = backproject(frame, seen)
        points, on_part = scene_points(cloud, np.isin(frame.segmentation, self.part_ids)[seen], self.rng)
        return points, on_part, np.where(on_part[:, None], part_flow(self.world, self.index, points), 0.0)

    def reset(self) -> None:
        """Every part closed (its file value ``closed_q``: opening 0), at rest."""
        self.world.set_part_positions(np.zeros(len(self.world.model.parts)))

    def opened(self) -> float:
        """The part's opening as a share of its range: (q - closed_q) * direction / range."""
        return float(self.world.part_joint_positions()[self.index]) / self.part.limits[1]

    def T_world_link(self) -> np.ndarray:
        return np.asarray(self.link.get_entity_pose().to_transformation_matrix(), dtype=np.float64)


def _direction(method: str, prediction, grasp_world: np.ndarray, rng: np.random.Generator):
    """A function of the grasp point's current position (3,) -> unit pull direction (3,), and the ms it took."""
    points, on_part, flow, std, rivals = prediction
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
    estimator.add_affordance(part_points[keep], part_flow_[keep], part_std[keep],
                             None if rivals is None else rivals[:, on_part][:, keep])  # fmt: skip
    estimate = estimator.solve()
    ms = 1e3 * (time.perf_counter() - start)

    def along(p: np.ndarray) -> np.ndarray:
        v = estimate.velocity_world(p[None])[0]
        return v if np.linalg.norm(v) > 1e-9 else np.zeros(3)

    return along, ms


def _pull(scene: _Scene, predictor: FlowPredictor, method: str, multi: bool, args: Args, rng) -> dict:
    """One trial: every part closed, predict, grasp at the largest flow, pull the scene's part. Returns the row."""
    scene.reset()
    points, on_part, true_flow = scene.observe()
    start = time.perf_counter()
    flow, std, rivals, _ = _predict(predictor, points, on_part)
    net_ms = 1e3 * (time.perf_counter() - start)
    grasp_index = np.nonzero(on_part)[0][np.argmax(np.linalg.norm(flow[on_part], axis=1))]
    grasp_world = points[grasp_index]
    grasp_link = np.linalg.solve(scene.T_world_link(), np.r_[grasp_world, 1.0])  # fixed on the part
    direction, solve_ms = _direction(method, (points, on_part, flow, std, rivals), grasp_world, rng)
    world = scene.world
    steps = int(round(args.duration / world.dt))
    every = int(round(args.multi_period / world.dt))
    opened = 0.0
    for k in range(steps):
        p = (scene.T_world_link() @ grasp_link)[:3]
        if multi and k > 0 and k % every == 0:
            points, on_part, _ = scene.observe()
            flow, std, rivals, _ = _predict(predictor, points, on_part)
            direction, _ = _direction(method, (points, on_part, flow, std, rivals), p, rng)
        scene.link.add_force_at_point(args.force * direction(p), p)
        world.scene.step()
        opened = max(opened, scene.opened())
        if opened >= 0.9:
            break
    return {"opened": opened, "success": opened >= 0.9, "net_ms": net_ms, "solve_ms": solve_ms}


def _mode_quality(on_part: np.ndarray, modes: FlowModes, true_flow: np.ndarray) -> dict:
    """The network's modes against the true flow on the part points: the likeliest mode's cosine, and the mode
    nearest the truth (lowest mean error): its cosine, mean error over its own std per point, and its weight."""
    error = [np.linalg.norm(f[on_part] - true_flow[on_part], axis=1) for f in modes.flow]
    best = int(np.argmin([e.mean() for e in error]))
    spread = np.linalg.norm(modes.std[best][on_part], axis=1)
    target, mask = torch.from_numpy(true_flow)[None], torch.from_numpy(on_part)[None]
    cos = [float(flow_cosine(torch.from_numpy(f)[None], target, mask)) for f in modes.flow]
    return {"modes": len(modes.weight), "likeliest_cosine": cos[0], "best_mode": best, "best_mode_cosine": cos[best],
            "best_mode_error_over_std": float(np.mean(error[best] / np.maximum(spread, 1e-12))),
            "best_mode_weight": float(modes.weight[best]), "weights": [float(w) for w in modes.weight]}  # fmt: skip


def _flow_quality(on_part: np.ndarray, flow: np.ndarray, std: np.ndarray, true_flow: np.ndarray) -> dict:
    """The prediction against the true flow on the part points (``on_part`` (n,); flow, std, true flow (n, 3) [m]):
    cosine similarity and Gaussian NLL (pipeline.perception.flow), the mean error |f - f_hat| [mm], the mean
    predicted std as a length sqrt(sum_k sigma_k^2) [mm] (what |f - f_hat| is on average, RMS, if calibrated), the
    mean of their ratio per point (>> 1: confidently wrong; about 1 or below: hedged) and the mean |f| [mm]."""
    f, s = (torch.from_numpy(a)[None] for a in (flow, std))
    mask, target = torch.from_numpy(on_part)[None], torch.from_numpy(true_flow)[None]
    error = np.linalg.norm(flow[on_part] - true_flow[on_part], axis=1)
    spread = np.linalg.norm(std[on_part], axis=1)
    return {
        "cosine": float(flow_cosine(f, target, mask)),
        "nll": float(gaussian_nll(f, torch.log(s), target, mask)),
        "error_mm": 1e3 * float(error.mean()),
        "std_mm": 1e3 * float(spread.mean()),
        "error_over_std": float(np.mean(error / np.maximum(spread, 1e-12))),
        "flow_mm": 1e3 * float(np.linalg.norm(true_flow[on_part], axis=1).mean()),
    }


def _hinge_corr(on_part: np.ndarray, flow: np.ndarray, true_flow: np.ndarray) -> float:
    """Correlation of the predicted and true flow magnitudes over the part points (the flow of a hinged part grows
    away from its hinge: > HINGE_SIDE_CORR says the hinge is on the right side)."""
    speed_true, speed = np.linalg.norm(true_flow[on_part], axis=1), np.linalg.norm(flow[on_part], axis=1)
    return float(np.corrcoef(speed_true, speed)[0, 1])


def _rate(flags) -> float:
    return float(np.mean(flags)) if len(flags) else float("nan")


def _mean(values) -> float:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def _summary_rates(rows: list[dict]) -> dict:
    """The success rates and inference times both tables report, over ``rows``."""

    def rate(method: str, mode: str) -> float:
        won = [r["success"] for r in rows if r["method"] == method and r["mode"] == mode]
        return float(np.mean(won)) if won else float("nan")

    times = {m: [r["net_ms"] + r["solve_ms"] for r in rows if r["method"] == m and r["mode"] == "single"]
             for m in ("factor1000", "maxflow")}  # fmt: skip
    return {
        "single_maxflow": rate("maxflow", "single"),
        "single_factor200": rate("factor200", "single"),
        "single_factor500": rate("factor500", "single"),
        "single_factor1000": rate("factor1000", "single"),
        "multi_maxflow": rate("maxflow", "multi"),
        "multi_factor1000": rate("factor1000", "multi"),
        "single_gain_vs_maxflow": rate("factor1000", "single") - rate("maxflow", "single"),
        "infer_ms_factor1000": _mean(times["factor1000"]),
        "infer_ms_factor1000_worst": float(np.max(times["factor1000"])) if times["factor1000"] else float("nan"),
        "infer_ms_maxflow": _mean(times["maxflow"]),
    }


def _method_table(rows: list[dict], paper: dict[str, str] | None = None) -> list[str]:
    """Markdown lines: one row per method, Single and Multi success and inference time."""
    head, rule = "| method | Single | Multi | inference average [ms] | worst [ms] |", "|---|---|---|---|---|"
    if paper:
        head, rule = head + " paper Single / Multi / average |", rule + "---|"
    lines = [head, rule]
    for method in METHODS:
        rates = []
        for mode in ("single", "multi"):
            won = [r["success"] for r in rows if r["method"] == method and r["mode"] == mode]
            rates.append(f"{100 * np.mean(won):.1f} %" if won else "-")
        times = [r["net_ms"] + r["solve_ms"] for r in rows if r["method"] == method and r["mode"] == "single"]
        timing = f"{np.mean(times):.0f} | {np.max(times):.0f}" if times else "- | -"
        lines.append(f"| {method} | {rates[0]} | {rates[1]} | {timing} |" + (f" {paper[method]} |" if paper else ""))
    return lines


def _hits(rows: list[dict], method: str, mode: str) -> str:
    won = [r["success"] for r in rows if r["method"] == method and r["mode"] == mode]
    return f"{sum(won)} / {len(won)}" if won else "-"


def _procedural(args: Args, predictor) -> dict:
    """The table on the held-out procedural objects, and the ambiguous cabinet's per-door flow table."""
    heldout = set(FlowDataConfig().heldout_families)
    n = 8 if args.quick else args.objects
    rows, hinge, per_family = _procedural_rows(args, predictor, n, heldout)
    cabinet = _cabinet_doors(args, predictor)
    RESULTS.mkdir(exist_ok=True)
    name = results_name("flow_table_oracle" if args.oracle else "flow_table", args.quick)
    (RESULTS / f"{name}_rows.json").write_text(json.dumps(rows, indent=1))
    summary = _procedural_summary(n, rows, hinge, per_family, cabinet, heldout)
    lines = _procedural_lines(args, summary, rows, hinge, heldout)
    lines += ["", *_cabinet_lines(cabinet, args), "", "Summary: `" + json.dumps(summary) + "`", ""]
    (RESULTS / f"{name}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return summary


def _procedural_rows(args: Args, predictor, n: int, heldout: set[str]):
    """(pull rows, (family, hinge correlation) per hinged object, flow quality per family) of ``n`` procedural
    objects, the families in turn, each pulled by every method, Single and Multi."""
    families = sorted(objects.FAMILIES)
    rng = np.random.default_rng(0)
    rows, hinge = [], []
    per_family: dict[str, list[dict]] = {family: [] for family in families}
    for k in tqdm(range(n), desc="objects", file=sys.stderr):
        family = families[k % len(families)]
        spec = objects.random_object(SEED_START + k, family)
        scene = _Scene(spec, np.random.default_rng(SEED_START + k))
        if args.oracle:
            predictor.scene = scene
        points, on_part, true_flow = scene.observe()
        flow, std, _, modes = _predict(predictor, points, on_part)
        q = {**_flow_quality(on_part, flow, std, true_flow), **_mode_quality(on_part, modes, true_flow)}
        per_family[family].append(q)
        if spec.parts[0].joint_type == "revolute":  # is the hinge on the right side? The flow grows away from it
            hinge.append((family, _hinge_corr(on_part, flow, true_flow)))
        for method in METHODS:
            for multi in (False, True):
                row = _pull(scene, predictor, method, multi, args, rng)
                row.update(family=family, seed=SEED_START + k, method=method, mode="multi" if multi else "single",
                           seen=family not in heldout)  # fmt: skip
                rows.append(row)
    return rows, hinge, per_family


def _procedural_summary(n: int, rows, hinge, per_family: dict, cabinet: list[list[dict]], heldout: set[str]) -> dict:
    """The procedural table's JSON fields (see the module docstring)."""

    def split_mean(key: str, unseen: bool) -> float:
        return _mean([q[key] for family, qs in per_family.items() if (family in heldout) == unseen for q in qs])

    summary = {
        "objects": n,
        **_summary_rates(rows),
        "cosine_seen": split_mean("cosine", unseen=False),
        "cosine_unseen": split_mean("cosine", unseen=True),
        "nll_seen": split_mean("nll", unseen=False),
        "nll_unseen": split_mean("nll", unseen=True),
        "hinge_side_right": float(np.mean([c > HINGE_SIDE_CORR for _, c in hinge])) if hinge else float("nan"),
        "cosine_per_family": {f: _mean([q["cosine"] for q in qs]) for f, qs in per_family.items()},
        "nll_per_family": {f: _mean([q["nll"] for q in qs]) for f, qs in per_family.items()},
    }
    for door, views in enumerate(cabinet):
        summary[f"cosine_cabinet_door{door}"] = _mean([v["cosine"] for v in views])
        summary[f"nll_cabinet_door{door}"] = _mean([v["nll"] for v in views])
        summary[f"error_over_std_cabinet_door{door}"] = _mean([v["error_over_std"] for v in views])
        summary[f"best_mode_error_over_std_cabinet_door{door}"] = _mean([v["best_mode_error_over_std"] for v in views])
        summary[f"true_mode_weight_cabinet_door{door}"] = _mean([v["best_mode_weight"] for v in views])
    doors = range(len(cabinet))
    summary["best_mode_error_over_std_cabinet_max"] = max(
        summary[f"best_mode_error_over_std_cabinet_door{d}"] for d in doors
    )
    summary["true_mode_weight_cabinet_min"] = min(summary[f"true_mode_weight_cabinet_door{d}"] for d in doors)
    return summary


def _procedural_lines(args: Args, summary: dict, rows, hinge, heldout: set[str]) -> list[str]:
    """Markdown lines: the procedural table, per method and per family."""
    n = summary["objects"]
    lines = [
        "# bench.flow_table: the paper's simulation table on our network"
        + (" -- ORACLE (true flow in place of the network's)" if args.oracle else ""),
        "",
        f"{n} held-out objects (seeds {SEED_START}+, families in turn; unseen families: {', '.join(sorted(heldout))}),",
        f"a {args.force:.0f} N pull for {args.duration:.0f} s at the largest predicted flow; success: opened >= 90 %.",
        f"Command: `.venv/bin/python -m bench.flow_table{' --quick' if args.quick else ''}`.",
        "",
        *_method_table(
            rows,
            {"maxflow": "53.67 / 61.47 / -", "factor200": "-", "factor500": "-", "factor1000": "57.71 / 68.37 / 220"},
        ),
        "",
        f"Flow on the part points: cosine similarity seen {summary['cosine_seen']:.3f} / unseen "
        f"{summary['cosine_unseen']:.3f}; NLL seen {summary['nll_seen']:.2f} / unseen {summary['nll_unseen']:.2f}.",
        f"Hinged parts whose predicted flow grows away from the true hinge (correlation of predicted and true flow "
        f"magnitude > {HINGE_SIDE_CORR}): {100 * summary['hinge_side_right']:.0f} % of {len(hinge)}.",
        "",
        "| family | objects | maxflow Single | factor1000 Single | maxflow Multi | factor1000 Multi | hinge right "
        "| cosine | NLL |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for family in sorted(objects.FAMILIES):
        sides = [c > HINGE_SIDE_CORR for f, c in hinge if f == family]
        mine = [r for r in rows if r["family"] == family]
        count = sum(r["method"] == "maxflow" and r["mode"] == "single" for r in mine)
        lines.append(
            f"| {family}{' (unseen)' if family in heldout else ''} | {count} | {_hits(mine, 'maxflow', 'single')} | "
            f"{_hits(mine, 'factor1000', 'single')} | {_hits(mine, 'maxflow', 'multi')} | "
            f"{_hits(mine, 'factor1000', 'multi')} | {f'{sum(sides)} / {len(sides)}' if sides else '-'} | "
            f"{summary['cosine_per_family'][family]:.3f} | {summary['nll_per_family'][family]:.2f} |"
        )
    return lines


def _cabinet_doors(args: Args, predictor) -> list[list[dict]]:
    """Per door of the ambiguous cabinet, per camera view (``args.cabinet_views``, seeded draws as _Scene makes):
    the prediction's quality on the closed door (_flow_quality). No pulls."""
    model = objects.model(objects.ambiguous_cabinet())
    doors = []
    for door in tqdm(range(len(model.parts)), desc="cabinet doors", file=sys.stderr):
        views = []
        for view in range(args.cabinet_views):
            scene = _Scene(model, np.random.default_rng(CABINET_SEED_START + 10 * door + view), door)
            if args.oracle:
                predictor.scene = scene
            points, on_part, true_flow = scene.observe()
            flow, std, _, modes = _predict(predictor, points, on_part)
            views.append({**_flow_quality(on_part, flow, std, true_flow), **_mode_quality(on_part, modes, true_flow)})
        doors.append(views)
    return doors


def _cabinet_lines(cabinet: list[list[dict]], args: Args) -> list[str]:
    """Markdown lines: the ambiguous cabinet's per-door table."""
    names = [part.name for part in objects.ambiguous_cabinet().parts]
    lines = [
        f"The ambiguous cabinet (sim.objects.ambiguous_cabinet: four closed doors with the same centred handle; vision "
        f"cannot tell how each opens): the prediction on each closed door from {args.cabinet_views} camera views "
        f"(seeds {CABINET_SEED_START} + 10 door + view; azimuth {CAMERA_AZIMUTH[0]:.0f}..{CAMERA_AZIMUTH[1]:.0f} deg, "
        f"elevation {CAMERA_ELEVATION[0]:.0f}..{CAMERA_ELEVATION[1]:.0f} deg, {CAMERA_DISTANCE} m), means over the "
        "views. Error: |f - f_hat| on the part points; std: sqrt(sum sigma_k^2), the error a calibrated prediction "
        "makes on average (RMS); error / std per point >> 1 is confidently wrong, about 1 or below hedged.",
        "",
        "| door | views | cosine | NLL | error [mm] | std [mm] | error / std | true flow [mm] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for door, views in enumerate(cabinet):
        name = names[door] if door < len(names) else f"part {door}"
        lines.append(
            f"| {door}: {name} | {len(views)} | {_mean([v['cosine'] for v in views]):.3f} | "
            f"{_mean([v['nll'] for v in views]):.2f} | {_mean([v['error_mm'] for v in views]):.1f} | "
            f"{_mean([v['std_mm'] for v in views]):.1f} | {_mean([v['error_over_std'] for v in views]):.2f} | "
            f"{_mean([v['flow_mm'] for v in views]):.1f} |"
        )
    return lines


def _outside_objects(objects_dir: Path) -> list:
    """The whole set of outside models under ``objects_dir`` (sim.external_objects; generated there if missing)."""
    from sim.external_objects import external_objects

    return external_objects(objects_dir)


def _external_jobs(args: Args) -> list[tuple[int, object, object]]:
    """(k, outside object, outside part) per part to evaluate; k numbers the parts of the full set (the seed)."""
    found = _outside_objects(args.objects_dir)
    unknown = set(args.sources) - {obj.source for obj in found}
    if unknown:
        raise ValueError(f"--sources {sorted(unknown)}: not among the outside sources found under {args.objects_dir} "
                         f"({sorted({obj.source for obj in found})})")  # fmt: skip
    jobs = [(obj, part) for obj in found for part in obj.parts if not args.sources or obj.source in args.sources]
    jobs = [(k, obj, part) for k, (obj, part) in enumerate(jobs)]
    if not args.quick:
        return jobs
    quick, kinds = [], set()
    for k, obj, part in jobs:
        kind = obj.name.rstrip("0123456789").rstrip("_")  # ssynth_base_cabinet_00 -> ssynth_base_cabinet
        if kind not in kinds:  # its first part
            kinds.add(kind)
            quick.append((k, obj, part))
    return quick


def _external(args: Args, predictor) -> dict:
    """The table on every part of the outside models (sim.external_objects)."""
    jobs = _external_jobs(args)
    rng = np.random.default_rng(0)
    rows, parts, skipped = [], [], []
    models: dict[str, ArticulatedModel | str] = {}
    for k, obj, xpart in tqdm(jobs, desc="outside parts", file=sys.stderr):
        where = {"source": obj.source, "object": obj.name, "joint": xpart.joint, "joint_type": xpart.joint_type,
                 "seed": EXTERNAL_SEED_START + k}  # fmt: skip
        model = _outside_model(obj, models)
        if isinstance(model, str):
            skipped.append({**where, "reason": model})
            continue
        quality, pulls, skip = _external_part(args, predictor, model, xpart, where, rng)
        if skip is not None:
            skipped.append(skip)
            continue
        parts.append(quality)
        rows.extend(pulls)
    RESULTS.mkdir(exist_ok=True)
    stem = "flow_table_external" + ("_oracle" if args.oracle else "")
    if args.sources:  # a partial run: named after what it ran on, so it never replaces the full run's files
        stem += "_" + "_".join(s.replace(" ", "-") for s in sorted(args.sources)) + "_" + Path(args.weights).stem
    name = results_name(stem, args.quick)
    (RESULTS / f"{name}_rows.json").write_text(
        json.dumps({"rows": rows, "parts": parts, "skipped": skipped}, indent=1, default=str)
    )
    summary = _external_summary(jobs, parts, rows, skipped)
    lines = _external_lines(args, jobs, parts, rows, skipped, summary)
    (RESULTS / f"{name}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return summary


def _outside_model(obj, models: dict[str, ArticulatedModel | str]) -> ArticulatedModel | str:
    """The outside object's model, loaded once (cached in ``models``), or why the loader refused it."""
    from sim.articulated import load_model

    if obj.name not in models:
        try:
            models[obj.name] = load_model(obj.path, closed={p.joint: float(p.closed) for p in obj.parts})
        except Exception as err:  # noqa: BLE001 -- a model the loader refuses is skipped with its reason
            models[obj.name] = f"load: {type(err).__name__}: {err}"
    return models[obj.name]


def _external_part(args: Args, predictor, model: ArticulatedModel, xpart, where: dict, rng: np.random.Generator):
    """One outside part in its scene: (flow quality, pull rows, None), or (None, [], why it was skipped) when the
    camera barely sees it or a stage breaks (counted, with its traceback)."""
    stage = "scene"
    try:
        index = model.part_index(xpart.joint)
        scene = _Scene(model, np.random.default_rng(where["seed"]), index)
        if args.oracle:
            predictor.scene = scene
        scene.reset()
        pixels = scene.part_pixels()
        if pixels < MIN_PART_PIXELS:
            return None, [], {**where, "reason": f"the camera sees {pixels} pixels of the part (< {MIN_PART_PIXELS})"}
        stage = "prediction"
        points, on_part, true_flow = scene.observe()
        flow, std, _, modes = _predict(predictor, points, on_part)
        quality = {**where, "part_pixels": pixels, "part_points": int(on_part.sum()),
                   **_flow_quality(on_part, flow, std, true_flow),
                   **_mode_quality(on_part, modes, true_flow)}  # fmt: skip
        if scene.part.joint_type == "revolute":
            quality["hinge_corr"] = _hinge_corr(on_part, flow, true_flow)
        stage = "pull"
        pulls = []
        for method in METHODS:
            for multi in (False, True):
                row = _pull(scene, predictor, method, multi, args, rng)
                row.update(**where, method=method, mode="multi" if multi else "single")
                pulls.append(row)
    except Exception as err:  # noqa: BLE001 -- a part that breaks the bench is skipped with its reason, counted
        return None, [], {**where, "reason": f"{stage}: {type(err).__name__}: {err}",
                          "traceback": traceback.format_exc(limit=4)}  # fmt: skip
    return quality, pulls, None


def _external_summary(jobs, parts: list[dict], rows: list[dict], skipped: list[dict]) -> dict:
    """The outside table's JSON fields (see the module docstring)."""
    sources = sorted({obj.source for _, obj, _ in jobs})
    joint_types = sorted({xpart.joint_type for _, _, xpart in jobs})
    hinge = [p["hinge_corr"] for p in parts if "hinge_corr" in p]
    unseen = set(FlowDataConfig().outside_heldout_sources)  # never trained on (sim.flow_data)
    hinge_unseen = [p["hinge_corr"] for p in parts if "hinge_corr" in p and p["source"] in unseen]

    def group(key: str, value: str) -> dict:
        mine, rated = [p for p in parts if p[key] == value], [r for r in rows if r[key] == value]
        rates = _summary_rates(rated)
        return {"parts": len(mine), "skipped": sum(s[key] == value for s in skipped),
                "single_maxflow": rates["single_maxflow"], "single_factor1000": rates["single_factor1000"],
                "multi_maxflow": rates["multi_maxflow"], "multi_factor1000": rates["multi_factor1000"],
                "cosine": _mean([p["cosine"] for p in mine]), "nll": _mean([p["nll"] for p in mine])}  # fmt: skip

    return {
        "parts": len(jobs),
        "parts_evaluated": len(parts),
        "parts_skipped": len(skipped),
        **_summary_rates(rows),
        "cosine": _mean([p["cosine"] for p in parts]),
        "nll": _mean([p["nll"] for p in parts]),
        "hinge_side_right": float(np.mean([c > HINGE_SIDE_CORR for c in hinge])) if hinge else float("nan"),
        "unseen_sources": sorted(unseen),
        "cosine_unseen_source": _mean([p["cosine"] for p in parts if p["source"] in unseen]),
        "cosine_seen_source": _mean([p["cosine"] for p in parts if p["source"] not in unseen]),
        "hinge_side_right_unseen_source": _rate([c > HINGE_SIDE_CORR for c in hinge_unseen]),
        "hinge_side_right_seen_source": _rate(
            [p["hinge_corr"] > HINGE_SIDE_CORR for p in parts if "hinge_corr" in p and p["source"] not in unseen]
        ),  # fmt: skip
        "single_factor1000_unseen_source": _summary_rates([r for r in rows if r["source"] in unseen])[
            "single_factor1000"
        ],
        "per_source": {s: group("source", s) for s in sources},
        "per_joint_type": {t: group("joint_type", t) for t in joint_types},
    }


def _external_lines(args: Args, jobs, parts: list[dict], rows: list[dict], skipped: list[dict], summary: dict):
    """Markdown lines: the outside table, by source and joint type, then per part and the skipped parts."""
    sources, joint_types = list(summary["per_source"]), list(summary["per_joint_type"])  # sorted there
    unseen = summary["unseen_sources"]
    hinged = sum("hinge_corr" in p for p in parts)
    command = ".venv/bin/python -m bench.flow_table " + " ".join(sys.argv[1:])
    lines = [
        "# bench.flow_table --source external: the simulation table on the outside models"
        + (" -- ORACLE (true flow in place of the network's)" if args.oracle else ""),
        "",
        f"{len(parts)} of {len(jobs)} parts of the outside models (sim.external_objects under {args.objects_dir}: "
        f"{', '.join(sources)}; never trained on: {', '.join(unseen)}; the scene-synthesizer objects of "
        "this seed are not trained on either, other seeds' are); one row per part, the model at the part's natural "
        f"stance, every part closed, only that part pulled. A {args.force:.0f} N pull for {args.duration:.0f} s at "
        "the largest predicted flow; success: opened >= 90 % of the part's range.",
        f"Command: `{command}`.",
        "",
        *_method_table(rows),
        "",
        f"Flow on the part points: cosine similarity {summary['cosine']:.3f}; NLL {summary['nll']:.2f}. Hinged parts "
        f"whose predicted flow grows away from the true hinge: {100 * summary['hinge_side_right']:.0f} % of "
        f"{hinged}.",
        "",
        "| source / joint type | parts | skipped | maxflow Single | factor1000 Single | maxflow Multi | "
        "factor1000 Multi | cosine | NLL |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, values in (("source", sources), ("joint_type", joint_types)):
        for value in values:
            mine = [r for r in rows if r[key] == value]
            g = summary[f"per_{key}"][value]
            lines.append(
                f"| {value} | {g['parts']} | {g['skipped']} | {_hits(mine, 'maxflow', 'single')} | "
                f"{_hits(mine, 'factor1000', 'single')} | {_hits(mine, 'maxflow', 'multi')} | "
                f"{_hits(mine, 'factor1000', 'multi')} | {g['cosine']:.3f} | {g['nll']:.2f} |"
            )
    lines += [
        "",
        "Per part: opened [% of the range] by maxflow / factor1000, Single and Multi.",
        "",
        "| object | joint | type | cosine | NLL | error / std | maxflow Single | factor1000 Single | maxflow Multi "
        "| factor1000 Multi |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in parts:
        mine = [r for r in rows if r["object"] == p["object"] and r["joint"] == p["joint"]]

        def opened(method: str, mode: str, mine=mine) -> str:
            got = [r["opened"] for r in mine if r["method"] == method and r["mode"] == mode]
            return f"{100 * got[0]:.0f} %" if got else "-"

        lines.append(
            f"| {p['object']} | {p['joint']} | {p['joint_type']} | {p['cosine']:.3f} | {p['nll']:.2f} | "
            f"{p['error_over_std']:.2f} | {opened('maxflow', 'single')} | {opened('factor1000', 'single')} | "
            f"{opened('maxflow', 'multi')} | {opened('factor1000', 'multi')} |"
        )
    lines += ["", f"Skipped ({len(skipped)}):", ""]
    lines += [f"- {s['object']} {s['joint']}: {s['reason'].splitlines()[0][:200]}" for s in skipped] or ["- none"]
    lines += ["", "Summary: `" + json.dumps(summary) + "`", ""]
    return lines


def main(args: Args) -> dict:
    torch.set_num_threads(2)
    predictor = _Oracle() if args.oracle else FlowPredictor(args.weights)
    if args.source == "external":
        summary = _external(args, predictor)
    else:
        summary = _procedural(args, predictor)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
