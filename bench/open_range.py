"""From a jewellery box to a wardrobe door, one configuration: opening across sizes and loads, peak force against need.

Procedural one-front cabinets (sim.objects.resisting_object) swept over front size (sim.objects.RANGE_SIZES,
0.1-1.0 m wide) and how the part resists (sim.objects.RANGE_LOADS): "light" (5 kg/m^2 of front), "heavy" (30 kg/m^2,
dry friction of 2 % of its weight, a stiff damper), "spring" (a return spring: self-closing doors, soft-close
drawers) and "catch" (a magnetic latch to break before it moves). Masses run from 0.05 to 30 kg. Each cell gets
``--seeds`` trials, hinged left, a drawer, hinged right, in turn (both joint types in every cell), all with the
controller's default configuration and the network prior, on the mobile robot.

The load is known (sim.loads), so each trial has the force its part needs at the handle: the largest, over the
opening it reached and the closing after, of friction, damping at the set speed and what holds it shut
(sim.loads.PartLoad.needed). The bench reports the trial's peak wrist force against it: ``peak / (needed + 5 N)``.
Success = opened >= 90 % of the range (sim.trial.SUCCESS_RULE).

Run from the repo root:  .venv/bin/python -m bench.open_range [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/open_range.md (+ _rows.json) and
open_range.png (heat maps of success and of peak over need); --quick (one seed a cell) writes under
bench/results/quick/ instead.
"""

from __future__ import annotations

import json
import math
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name

RESULTS = Path(__file__).parent / "results"
SLACK = 5.0
"""[N] added to the needed force before the ratio (a gentle grasp's own transients)."""
MOTIONS = ("left", "drawer", "right")
"""A cell's trials move in turn: hinged left, a drawer, hinged right."""
LIGHT_LID = (0.2, "light")
"""The cell whose peak force is ``peak_force_light_lid_n``: a 0.2 m front of 0.2 kg."""


@dataclass
class Args:
    seeds: int = 3
    """Trials per cell (hinged left, drawer, hinged right, in turn)."""
    quick: bool = False
    """One trial per cell (the motion alternating from cell to cell), written under bench/results/quick/."""
    workers: int = 2
    """Parallel simulation processes."""
    base: Literal["fixed", "mobile"] = "mobile"
    """The robot (sim.trial.TrialConfig.base)."""
    prior: str = "network"
    """The visual prior (sim.trial.TrialConfig.prior)."""
    fixed: bool = False
    """The paper's fixed threshold (ControllerConfig(effort=None), the default before issue 36) instead of the
    adapted effort (pipeline.control.effort, the default); written under its own name (``..._fixed``)."""
    sizes: tuple[float, ...] = ()
    """Only these sizes [m] (a partial run, written under its own name); () every size."""
    loads: tuple[str, ...] = ()
    """Only these loads (a partial run); () every load."""


def jobs(args: Args) -> list[tuple[float, str, str, int]]:
    """(size, load, motion, seed) for each trial."""
    from sim.objects import RANGE_LOADS, RANGE_SIZES

    sizes = args.sizes or RANGE_SIZES
    loads = args.loads or RANGE_LOADS
    out = []
    for i, size in enumerate(sizes):
        for j, load in enumerate(loads):
            for seed in range(1 if args.quick else args.seeds):
                k = (i + j) if args.quick else seed  # quick: the motion alternates from cell to cell
                out.append((float(size), load, MOTIONS[k % len(MOTIONS)], seed))
    return out


def needed_at_hand(part, opened: float, opening_speed: float, closing_speed: float) -> tuple[float, float]:
    """([N] the force the part needs at its grasp point over an opening to ``opened`` [rad or m] and back,
    [m] its lever arm: the grasp point's distance from a revolute axis, 1 for a prismatic joint)."""
    if part.joint_type == "revolute":
        offset = part.grasp_O - part.point_O
        lever = float(np.linalg.norm(offset - (offset @ part.axis_O) * part.axis_O))
    else:
        lever = 1.0
    load = part.load
    if load is None:
        return float("nan"), lever
    effort = load.needed(opened, part.damping, opening_speed / lever, closing_speed / lever)
    return effort / lever, lever


def run_one(job: tuple, base: str = "mobile", prior: str = "network", fixed: bool = False) -> dict:
    """One trial -> a result row (``fixed``: with the paper's fixed threshold, not the adapted effort)."""
    from dataclasses import replace

    from pipeline.control.controller import ControllerConfig
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    size, load, motion, seed = job
    row = {"size": size, "load": load, "motion": motion, "seed": seed, "success": False, "opened": 0.0,
           "crash": False}  # fmt: skip
    start = time.perf_counter()
    try:
        spec = objects.resisting_object(size, load, motion, seed)
        model = objects.model(spec)
        part = model.parts[0]
        row.update(mass_kg=spec.parts[0].mass, joint_type=part.joint_type)
        config = TrialConfig(prior=prior, base=base)
        if fixed:
            config = replace(config, controller=ControllerConfig(effort=None))
        outcome = run_trial(model, 0, seed, config=config)
    except Exception as err:  # noqa: BLE001 -- a crash is a failed trial with its reason, not a lost benchmark
        row.update(crash=True, reason=f"crash: {err!r}", traceback=traceback.format_exc(limit=6))
        return row
    r = outcome.result
    c = config.controller
    opened = float(outcome.opened_fraction) if math.isfinite(outcome.opened_fraction) else 0.0
    needed, lever = needed_at_hand(part, opened * part.limits[1], c.opening_speed, c.closing_speed)
    peak = float(r.max_force)
    row.update(
        success=bool(outcome.success), opened=opened, reason=r.reason, failure=r.failure.name if r.failure else None,
        axis_error_deg=_finite(outcome.axis_error_deg), peak_n=peak, needed_n=needed, lever_m=lever,
        peak_over_needed=peak / (needed + SLACK), force_factors=r.force_factors, wall_s=time.perf_counter() - start,
    )  # fmt: skip
    return row


def _finite(x):
    return float(x) if x is not None and math.isfinite(x) else None


def figures(rows: list[dict]) -> dict:
    """The JSON's figures over the trials' ``rows``."""
    cells: dict[tuple[float, str], list[dict]] = {}
    for r in rows:
        cells.setdefault((r["size"], r["load"]), []).append(r)
    rates = {k: sum(r["success"] for r in v) / len(v) for k, v in cells.items()}
    ratios = [r["peak_over_needed"] for r in rows if r.get("peak_over_needed") is not None]
    lid = [r["peak_n"] for r in cells.get(LIGHT_LID, []) if r.get("peak_n") is not None]
    peaks = [r["peak_n"] for r in rows if r.get("peak_n") is not None]
    return {
        "success_rate": sum(r["success"] for r in rows) / len(rows) if rows else None,
        "success_rate_min_cell": min(rates.values()) if rates else None,
        "peak_over_needed_max": max(ratios) if ratios else None,
        "peak_over_needed_median": float(np.median(ratios)) if ratios else None,
        "peak_force_light_lid_n": max(lid) if lid else None,
        "peak_force_max_n": max(peaks) if peaks else None,
        "cells": len(cells),
        "trials": len(rows),
        "crashes": sum(r["crash"] for r in rows),
        "clicks_refused": sum(r.get("failure") == "CLICK_REFUSED" for r in rows),
        "success_rate_per_cell": {f"{s:g} m {load}": rate for (s, load), rate in sorted(rates.items())},
    }


def heat_maps(path: Path, rows: list[dict]) -> None:
    """Two heat maps over (size, load): the success rate and the largest peak force over need."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["size"] for r in rows})
    loads = list(dict.fromkeys(r["load"] for r in rows))
    success, ratio = np.full((len(sizes), len(loads)), np.nan), np.full((len(sizes), len(loads)), np.nan)
    for i, s in enumerate(sizes):
        for j, load in enumerate(loads):
            cell = [r for r in rows if r["size"] == s and r["load"] == load]
            if cell:
                success[i, j] = np.mean([r["success"] for r in cell])
                values = [r["peak_over_needed"] for r in cell if r.get("peak_over_needed") is not None]
                ratio[i, j] = max(values) if values else np.nan
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    for ax, data, title, cmap, vmax in ((axes[0], success, "success rate", "RdYlGn", 1.0),
                                        (axes[1], ratio, "peak / (needed + 5 N), max", "magma_r", 3.0)):  # fmt: skip
        image = ax.imshow(data, cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(loads)), loads)
        ax.set_yticks(range(len(sizes)), [f"{s:g} m" for s in sizes])
        ax.set_title(title)
        for (i, j), v in np.ndenumerate(data):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=8,
                        color="black" if 0.3 < v / vmax < 0.8 else "white")  # fmt: skip
        fig.colorbar(image, ax=ax, shrink=0.8)
    axes[0].set_ylabel("front size")
    fig.suptitle("bench.open_range: one configuration, sizes x loads")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args) -> dict:
    from functools import partial

    from sim.pool import worker_pool

    todo = jobs(args)
    partial_run = bool(args.sizes or args.loads) or args.seeds != Args.seeds
    stem = "open_range" + ("_fixed" if args.fixed else "") + ("" if args.base == "mobile" else f"_{args.base}")
    stem += "_partial" if partial_run else ""
    name = results_name(stem, args.quick)
    start = time.perf_counter()
    with worker_pool(args.workers, None) as pool:
        rows = list(tqdm(pool.imap(partial(run_one, base=args.base, prior=args.prior, fixed=args.fixed), todo),
                         total=len(todo), desc="trials", file=sys.stderr))  # fmt: skip
    summary = {"base": args.base, "prior": args.prior, "fixed": args.fixed, **figures(rows),
               "wall_s": time.perf_counter() - start}  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}_rows.json").write_text(json.dumps({"rows": rows}, indent=1, default=str))
    heat_maps(RESULTS / f"{name}.png", rows)
    _write_markdown(RESULTS / f"{name}.md", rows, summary, args, name)
    return summary


def _write_markdown(path: Path, rows: list[dict], summary: dict, args: Args, name: str) -> None:
    flags = " --quick" if args.quick else ""
    flags += f" --base {args.base}" + (" --fixed" if args.fixed else "")
    lines = [
        "# bench.open_range", "",
        f"Reproduce: `.venv/bin/python -m bench.open_range{flags}`", "",
        f"![heat maps]({Path(name).name}.png)", "",
        "| figure | value |", "|---|---|",
        *[f"| `{k}` | {v:.3g} |" if isinstance(v, float) else f"| `{k}` | {v} |" for k, v in summary.items()
          if not isinstance(v, dict)],
        "", "| size | load | motion | seed | mass [kg] | success | opened | peak [N] | needed [N] | ratio | why |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['size']:g} | {r['load']} | {r['motion']} | {r['seed']} | {r.get('mass_kg', float('nan')):.2f} | "
            f"{'yes' if r['success'] else 'no'} | {100 * r['opened']:.0f} % | {r.get('peak_n', float('nan')):.1f} | "
            f"{r.get('needed_n', float('nan')):.1f} | {r.get('peak_over_needed', float('nan')):.2f} | "
            f"{r.get('reason', '')[:80]} |"
        )
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    result = main(tyro.cli(Args))
    print(json.dumps(result, default=str))
