"""Closed-loop opening of objects no one here wrote: outside URDF and MJCF models (sim.external_objects:
NVIDIA's scene-synthesizer cabinets, microwaves, fridges, dishwashers, ovens; the MuJoCo models of the Franka kitchen
and Meta-World), loaded through the one object loader (sim.articulated), opened by the controller from each prior.

Per part: the robot's stance is searched as for the procedural objects (sim.placement); a part from whose best
stance the fixed-base arm cannot follow >= 90 % of its range is skipped and listed with the reach found. Every
other part gets ``--seeds`` trials per prior (the seed varies the click on the handle and the sensor noise).
Success = opened >= 90 % of the range. A crash (an exception out of a trial) is counted, never hidden.

Run from the repo root:  .venv/bin/python -m bench.open_external [--quick]
Needs the outside sources: pip install -e '.[objects]'. Progress on stderr; stdout ends with one JSON line.
Writes bench/results/open_external.md (+ _rows.json) and open_external.png (one camera frame per source with the
final estimate drawn); a --quick run writes quick/open_external.* instead.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from dataclasses import dataclass, replace
from functools import partial as partial_
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name

RESULTS = Path(__file__).parent / "results"
FEASIBLE_REACH = 0.9
"""A part enters the success rate if, from the best stance sim.placement finds, the arm can follow at least this
share of its range (bench.open_cabinet.FEASIBLE_REACH)."""


@dataclass
class Args:
    seeds: int = 2
    """Trials per part and prior."""
    priors: tuple[str, ...] = ("heuristic", "network")
    workers: int = 2
    """Parallel simulation processes."""
    quick: bool = False
    """One object of each scene-synthesizer kind and the MJCF models, one seed, the heuristic prior only."""
    out: Path = Path("data/external")
    """Where the outside models are generated (a cache, not committed)."""
    max_parts_per_object: int = 3
    """At most this many parts of one object (a kitchen island's ten drawers would outweigh every other model)."""
    base: Literal["fixed", "mobile"] = "mobile"
    """The robot (sim.trial.TrialConfig.base): "fixed", stood by sim.placement where it reaches the whole motion (a
    part it cannot reach from any stance is skipped); "mobile", on its base, waiting 1 m in front of the part
    (sim.placement.mobile_layout) and parking from the vision's estimate: no part is skipped."""
    fixed: bool = False
    """The paper's fixed threshold (ControllerConfig(effort=None), the default before issue 36) instead of the
    adapted effort (pipeline.control.effort, the default); written under its own name (``..._fixed``)."""
    only: tuple[str, ...] = ()
    """Only these objects (by name; a partial run, written under its own name)."""
    ray: str | None = None
    """Run on Ray (sim.pool): "local" starts a Ray cluster here, an address (HOST:PORT, auto) joins one; None: a
    local process pool. Every node needs this checkout and its data/external at the driver's path."""


def part_jobs(args: Args) -> list[tuple]:
    """(source, object name, model path, joint name) for each part to try."""
    from sim.external_objects import external_objects

    jobs = []
    for obj in external_objects(args.out, quick=args.quick):
        if args.only and obj.name not in args.only:
            continue
        for part in obj.parts[: args.max_parts_per_object]:
            jobs.append((obj.source, obj.name, str(obj.path), part.joint, _closed(obj, part)))
    return jobs


def _closed(obj, part) -> dict[str, float]:
    """The closed joint value where the file's range end nearest zero is not closed (Meta-World's laptop is open
    at 0): sim.articulated's rule otherwise."""
    return {part.joint: float(part.closed)}


def find_stance(job: tuple, base: str = "fixed") -> tuple:
    """job + (placement or None, error text): the fixed robot's stance searched with the true joint
    (sim.placement.reachable_placement), the mobile robot's waiting place (sim.placement.mobile_layout: its
    reachable_fraction is nan, and no part is skipped)."""
    from pipeline.control.motion import ArmKinematics
    from sim.articulated import load_model
    from sim.external_objects import mount_height
    from sim.placement import mobile_layout, reachable_placement
    from sim.world import TOOL_OFFSET

    source, name, path, joint, closed = job
    try:
        model = load_model(Path(path), closed=closed)
        index, elevation = model.part_index(joint), mount_height(name)
        if base == "mobile":
            return (*job, mobile_layout(model, index, elevation=elevation), "")
        stance = reachable_placement(model, index, ArmKinematics(tool_offset=TOOL_OFFSET), elevation=elevation)
        return (*job, stance, "")
    except Exception as err:  # noqa: BLE001 -- a model that breaks the loader or the search is a crash, counted
        return (*job, None, f"crash: {err!r}\n{traceback.format_exc(limit=4)}")


def run_one(job: tuple, fixed: bool = False) -> dict:
    """One trial -> a result row (``fixed``: with the paper's fixed threshold, not the adapted effort)."""
    from pipeline.control.controller import ControllerConfig
    from sim.articulated import load_model
    from sim.trial import TrialConfig, run_trial

    source, name, path, joint, closed, stance, prior, seed, picture = job
    base = "fixed" if stance.base is None else "mobile"
    row = {"source": source, "object": name, "joint": joint, "prior": prior, "seed": seed, "base": base,
           "reach": _finite(stance.reachable_fraction), "success": False, "opened": 0.0, "crash": False}  # fmt: skip
    start = time.perf_counter()
    try:
        model = load_model(Path(path), closed=closed)
        index = model.part_index(joint)
        row.update(_where(model, index, name))
        config = replace(TrialConfig(), prior=prior, base=base)
        if fixed:
            config = replace(config, controller=ControllerConfig(effort=None))
        outcome = run_trial(model, index, seed, config=config, stance=stance)
    except Exception as err:  # noqa: BLE001 -- a crash is a failed trial with its reason, not a lost benchmark
        row.update(crash=True, reason=f"crash: {err!r}", traceback=traceback.format_exc(limit=6))
        return row
    r = outcome.result
    row.update(
        success=bool(outcome.success), opened=float(outcome.opened_fraction), reason=r.reason,
        opened_despite_failure=bool(outcome.opened_despite_failure),
        failure=r.failure.name if r.failure else None, joint_type=r.estimate.joint_type if r.estimate else None,
        true_joint_type=outcome.true_joint_type, axis_error_deg=_finite(outcome.axis_error_deg),
        max_force=float(r.max_force), force_factors=r.force_factors, regrasps=r.regrasps,
        time_to_open=r.time_to_open, click_iou=_finite(outcome.click_iou), wall_s=time.perf_counter() - start,
        base_travel_m=float(outcome.base_travel),
    )  # fmt: skip
    if picture and r.estimate is not None:
        row["picture"] = camera_picture(model, index, stance, r.estimate)
    return row


LOW, HIGH = 0.15, 1.6
"""[m] a handle below LOW or above HIGH is at the edge of a person's reach too: near the floor, or high up."""


def _where(model, index: int, name: str) -> dict:
    """Row fields of where the part is: its handle's height above the floor, whether it is low or high, whether its
    hinge is horizontal (an oven or dishwasher door, a flap)."""
    from sim.external_objects import mount_height
    from sim.placement import handle_height

    part = model.parts[index]
    height = handle_height(model, index, mount_height(name))
    horizontal = bool(part.joint_type == "revolute" and abs(part.axis_O[2]) < 0.5)  # a numpy bool is JSON "False"
    return {"handle_height_m": height, "extreme": bool(height < LOW or height > HIGH), "horizontal_hinge": horizontal}


def camera_picture(model, index: int, stance, estimate) -> list:
    """The robot camera's view of the closed object at the stance, with the true axis (green) and the trial's
    final estimate (red: a hinge axis, or the sliding direction from the grasp point), as a nested list (JSON)."""
    import cv2

    from pipeline.robot_interface import project
    from sim.world import World

    world = World(model, stance.world_config())
    frame = world.read_camera(segmentation=False)
    image = np.ascontiguousarray(frame.rgb[..., ::-1])
    part = model.parts[index]
    T = stance.T_world_object
    if part.joint_type == "revolute":
        true_line = [T[:3, :3] @ (part.point_O + s * part.axis_O) + T[:3, 3] for s in (-0.4, 0.4)]
    else:
        grasp = T[:3, :3] @ part.grasp_O + T[:3, 3]
        true_line = [grasp, grasp + 0.25 * (T[:3, :3] @ part.axis_O)]
    p, d = estimate.axis_point_world, estimate.axis_direction_world
    est_line = [p - 0.4 * d, p + 0.4 * d] if estimate.joint_type == "revolute" else [p, p + 0.25 * d]
    for line, colour in ((true_line, (60, 200, 60)), (est_line, (40, 40, 230))):
        (u0, v0), (u1, v1) = project(frame, np.array(line))
        cv2.line(image, (int(u0), int(v0)), (int(u1), int(v1)), colour, 3, cv2.LINE_AA)
    return image[..., ::-1].tolist()


def _finite(x):
    return float(x) if x is not None and np.isfinite(x) else None


def _median(values) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else None


def main(args: Args) -> dict:
    from sim.pool import worker_pool

    priors = ("heuristic",) if args.quick else args.priors
    seeds = 1 if args.quick else args.seeds
    partial = (args.seeds, tuple(args.priors), args.max_parts_per_object, args.only) != (
        Args.seeds, Args.priors, Args.max_parts_per_object, ())  # fmt: skip
    suffix = f"_partial_{'+'.join(args.priors)}_{args.seeds}seeds" if partial and not args.quick else ""
    suffix += f"_{len(args.only)}objects" if args.only and not args.quick else ""
    base = ("" if args.base == "fixed" else f"_{args.base}") + ("_fixed" if args.fixed else "")
    name = results_name("open_external" + base + suffix, args.quick)  # a quick or partial run keeps the full one
    start = time.perf_counter()
    parts = part_jobs(args)
    with worker_pool(args.workers, args.ray) as pool:
        ray_workers = pool.ray_workers
        stances = list(tqdm(pool.imap(partial_(find_stance, base=args.base), parts), total=len(parts),
                            desc="stances", file=sys.stderr))  # fmt: skip
        crashed = [s for s in stances if s[5] is None]
        placed = [s for s in stances if s[5] is not None]
        # the fixed robot skips a part it reaches < FEASIBLE_REACH of from its best stance; the mobile robot none
        skipped = [s for s in placed if s[5].base is None and s[5].reachable_fraction < FEASIBLE_REACH]
        reachable = [s for s in placed if all(s is not k for k in skipped)]
        pictured: set[str] = set()
        jobs = []
        for s in reachable:
            for prior in priors:
                for seed in range(seeds):
                    picture = s[0] not in pictured and prior == priors[0] and seed == 0
                    pictured |= {s[0]} if picture else set()
                    jobs.append((*s[:6], prior, seed, picture))
        rows = list(tqdm(pool.imap(partial_(run_one, fixed=args.fixed), jobs), total=len(jobs), desc="trials",
                         file=sys.stderr))  # fmt: skip
    wall = time.perf_counter() - start
    pictures = {r["source"]: r.pop("picture") for r in rows if "picture" in r}
    RESULTS.mkdir(exist_ok=True)
    skipped_rows = [{"source": s[0], "object": s[1], "joint": s[3], "reach": s[5].reachable_fraction} for s in skipped]
    crash_rows = [{"source": s[0], "object": s[1], "joint": s[3], "error": s[6]} for s in crashed]
    (RESULTS / f"{name}_rows.json").write_text(
        json.dumps({"rows": rows, "skipped": skipped_rows, "stance_crashes": crash_rows}, indent=1, default=str)
    )
    from pipeline.control.controller import ControllerConfig

    limit = ControllerConfig().max_force
    forces = [r["max_force"] for r in rows if r.get("max_force") is not None]
    sources = sorted({p[0] for p in parts})
    per_part = len(priors) * seeds
    summary = {
        "base": args.base,
        "success_rate": _rate(rows),
        "success_rate_all_parts": (
            sum(r["success"] for r in rows) / (len(rows) + per_part * len(skipped)) if rows or skipped else None
        ),  # fmt: skip
        "opened_despite_failure": int(sum(bool(r.get("opened_despite_failure")) for r in rows)),
        "success_rate_per_source": {s: _rate([r for r in rows if r["source"] == s]) for s in sources},
        "success_rate_per_prior": {p: _rate([r for r in rows if r["prior"] == p]) for p in priors},
        "parts": len(parts),
        "parts_reachable": len(reachable),
        "sources": len(sources),
        "trials": len(rows),
        "skipped_out_of_reach": len(skipped),
        "crashes": sum(r["crash"] for r in rows) + len(crashed),
        "max_force": max(forces) if forces else None,
        "max_force_limit": limit,
        "force_limit_exceeded": bool(forces and max(forces) > limit),
        "axis_error_deg_median": _median([r.get("axis_error_deg") for r in rows]),
        "base_travel_m_median": _median([r.get("base_travel_m") for r in rows]),
        **_row_group("extremes", [r for r in rows if r.get("extreme")]),
        **_row_group("horizontal_hinge", [r for r in rows if r.get("horizontal_hinge")]),
        "click_iou_median": _median([r.get("click_iou") for r in rows]),
        "click_iou_per_source": {s: _median([r.get("click_iou") for r in rows if r["source"] == s]) for s in sources},
        "clicks_refused": sum(r.get("failure") == "CLICK_REFUSED" for r in rows),
        "wall_s": wall,
        "ray_workers": ray_workers,
    }
    _picture(RESULTS / f"{name}.png", pictures)
    _write_markdown(RESULTS / f"{name}.md", rows, summary, skipped_rows, crash_rows, args, name)
    return summary


def _row_group(label: str, rows: list[dict]) -> dict:
    """<label>_trials, _success_rate, _axis_error_deg_max and _max_force of a group of rows (the handles near the
    floor or high up; the horizontal hinges)."""
    axis = [r.get("axis_error_deg") for r in rows if r.get("axis_error_deg") is not None]
    forces = [r["max_force"] for r in rows if r.get("max_force") is not None]
    return {f"{label}_trials": len(rows), f"{label}_success_rate": _rate(rows),
            f"{label}_axis_error_deg_max": max(axis) if axis else None,
            f"{label}_max_force": max(forces) if forces else None}  # fmt: skip


def _rate(rows: list[dict]) -> float | None:
    return float(np.mean([r["success"] for r in rows])) if rows else None


def _picture(path: Path, pictures: dict) -> None:
    import cv2

    if not pictures:
        return
    tiles = []
    for source, image in sorted(pictures.items()):
        tile = np.asarray(image, dtype=np.uint8)[..., ::-1].copy()
        cv2.putText(tile, source, (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(tile)
    cv2.imwrite(str(path), np.concatenate(tiles, axis=1))


def _write_markdown(path, rows, summary, skipped, crashes, args, name) -> None:
    from sim.trial import SUCCESS_RULE

    def fmt(v, spec=".2f"):
        return "-" if v is None else format(v, spec)

    lines = [
        f"# Opening objects no one here wrote (`python -m bench.open_external{' --quick' if args.quick else ''}"
        f" --base {args.base}{' --fixed' if args.fixed else ''}`)",
        "",
        "Outside URDF and MJCF models (sim.external_objects), loaded by sim.articulated; "
        + SUCCESS_RULE
        + ". Green: the true axis; red: the final estimate.",
        "",
        f"![camera frames]({name}.png)",
        "",
        "| source | prior | trials | success | axis error [deg], median | force factors, median | largest force [N] |",
        "|---|---|---|---|---|---|---|",
    ]
    for source in sorted({r["source"] for r in rows}):
        for prior in sorted({r["prior"] for r in rows}):
            g = [r for r in rows if r["source"] == source and r["prior"] == prior]
            if not g:
                continue
            ok = sum(r["success"] for r in g)
            forces = [r["max_force"] for r in g if r.get("max_force") is not None]
            axis = fmt(_median([r.get("axis_error_deg") for r in g]))
            factors = fmt(_median([r.get("force_factors") for r in g]), ".0f")
            largest = fmt(max(forces) if forces else None, ".1f")
            lines.append(f"| {source} | {prior} | {len(g)} | {ok}/{len(g)} | {axis} | {factors} | {largest} |")
    lines += ["", "| object | joint | prior | seed | opened | reason |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['object']} | {r['joint']} | {r['prior']} | {r['seed']} | {100 * r['opened']:.0f} % | "
                     f"{r.get('reason', '')[:90]} |")  # fmt: skip
    lines += [
        "",
        f"Skipped as out of the fixed-base arm's reach (< {100 * FEASIBLE_REACH:.0f} % of the range; the "
        "mobile robot skips none):",
        "",
    ]
    lines += [f"- {k['object']} {k['joint']}: reach {100 * k['reach']:.0f} %" for k in skipped] or ["- none"]
    lines += ["", "Crashes (loading or stance search):", ""]
    lines += [f"- {k['object']} {k['joint']}: {k['error'].splitlines()[0]}" for k in crashes] or ["- none"]
    lines += ["", "```json", json.dumps(summary, indent=1), "```", ""]
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    result = main(tyro.cli(Args))
    print(json.dumps(result))
