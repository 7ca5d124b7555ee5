"""Closed-loop opening benchmark: the controller, from a vision prior (``--prior``: the system's default, or the
heuristic drawer-like pull or the flow network), on every door of the ambiguous cabinet and on held-out procedural
objects. Success = the part opened >= 90 % of its range (the
FlowBot3D and ManiSkill criterion). The paper: 15 of 20 real trials (75 %), four lost to gripper slip.

Run from the repo root:  .venv/bin/python -m bench.open_cabinet [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/open_cabinet_<prior>.md (+ _rows.json) and
bench/results/open_cabinet_<prior>_estimate.png (xi's components over a sliding-door trial with their 3-sigma bands).
Trials run in parallel worker processes (--workers), each its own simulation.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name

RESULTS = Path(__file__).parent / "results"
PRIOR_TEXT = {
    "heuristic": "Heuristic drawer-like prior (pull along the surface normal at the click)",
    "network": "Flow-network prior (pipeline.perception.flow: predicted flow and std on the clicked part)",
    "adversarial": "Adversarial prior (sim.adversarial: the true twist made wrong -- reversed, hinge on the other "
    "side, the other joint type, a slide turned -- with the network's smallest std, 2 cm)",
}
HELDOUT_SEED_START = 50_000
"""Held-out objects are random_object(seed) from here on: seeds the controller was never tuned on (1000-1023)."""
FEASIBLE_REACH = 0.9
"""A held-out object enters the benchmark if, from the best stance sim.placement finds, the fixed-base arm can
follow at least this share of its range (kinematics, re-grasps, the part clear of the robot, the arm clear of the
floor): the success criterion could not be met otherwise, whatever the estimator does. A full-size fridge door
(0.55-0.75 m, 95-120 deg) sweeps through every stance from which an iiwa reaches both its closed and open handle;
objects skipped this way are counted and listed, not hidden."""


@dataclass
class Args:
    trials_per_door: int = 20
    """Trials on each of the cabinet's four doors; the seed varies the click on the handle and the sensor noise."""
    heldout: int = 50
    """Trials on held-out procedural objects (one object per seed)."""
    workers: int = 2
    """Parallel simulation processes."""
    quick: bool = False
    """3 trials per door and 6 held-out objects."""
    prior: Literal["heuristic", "network", "adversarial"] | None = None
    """The vision prior (sim.trial.TrialConfig.prior); None: TrialConfig's default."""
    base: Literal["fixed", "mobile"] = "mobile"
    """The robot (sim.trial.TrialConfig.base): "fixed", stood by sim.placement where it reaches the whole motion (a
    held-out object it cannot reach from any stance is skipped); "mobile", on its base, waiting 1 m in front of the
    part (sim.placement.mobile_layout) and parking from the vision's estimate: no object is skipped."""
    fixed: bool = False
    """The paper's fixed threshold (ControllerConfig(effort=None), the default before issue 36) instead of the
    adapted effort (pipeline.control.effort, the default); written under its own name (``..._fixed``)."""
    runs_dir: Path | None = None
    """Record every trial as an episode here (pipeline.recording.episode; its end event holds the true twist), to
    study the estimator offline; None: not recorded."""
    ray: str | None = None
    """Run the trials on Ray (sim.pool): "local" starts a Ray cluster here, an address (HOST:PORT, auto) joins one;
    None: a local process pool. The same trials and figures either way; --workers 0 on a cluster: one per CPU."""

    def trial_config(self):
        from pipeline.control.controller import ControllerConfig
        from sim.trial import TrialConfig

        config = TrialConfig(base=self.base) if self.prior is None else TrialConfig(prior=self.prior, base=self.base)
        if self.fixed:
            config = replace(config, controller=ControllerConfig(effort=None))
        return config if self.runs_dir is None else replace(config, runs_dir=self.runs_dir)


def find_stance(seed: int, base: str = "fixed"):
    """(seed, family, part name, the placement for held-out object ``seed``: the fixed robot's, searched by
    sim.placement with the true joint; the mobile robot's waiting place, sim.placement.mobile_layout)."""
    from pipeline.control.motion import ArmKinematics
    from sim import objects
    from sim.placement import mobile_layout, reachable_placement
    from sim.world import TOOL_OFFSET

    spec = objects.random_object(seed)
    model = objects.model(spec)
    if base == "mobile":
        return seed, spec.name, spec.parts[0].name, mobile_layout(model, 0)
    stance = reachable_placement(model, 0, ArmKinematics(tool_offset=TOOL_OFFSET))
    return seed, spec.name, spec.parts[0].name, stance


def run_one(job: tuple) -> dict:
    """One trial -> a result row. ``job`` = ("cabinet", door, seed, None, TrialConfig) or ("heldout", 0, seed,
    placement, TrialConfig)."""
    from sim import objects
    from sim.trial import run_trial

    kind, index, seed, stance, config = job
    spec = objects.ambiguous_cabinet() if kind == "cabinet" else objects.random_object(seed)
    family = spec.name if kind == "heldout" else "ambiguous cabinet"
    start = time.perf_counter()
    try:
        outcome = run_trial(spec, index, seed, config=config, stance=stance)
    except Exception as err:  # a crash is a failed trial with its reason, not a lost benchmark
        return {"kind": kind, "family": family, "index": index, "seed": seed, "part": spec.parts[index].name,
                "success": False, "opened": 0.0, "reason": f"crash: {err!r}", "force_factors": 0, "regrasps": 0,
                "time_to_open": None, "axis_error_deg": None, "type_correct": False, "max_force": None,
                "wall_s": 0.0}  # fmt: skip
    r = outcome.result
    return {
        "kind": kind,
        "family": family,
        "index": index,
        "seed": seed,
        "part": outcome.part_name,
        "success": outcome.success,
        "opened": outcome.opened_fraction,
        "opened_despite_failure": outcome.opened_despite_failure,
        "reason": r.reason,
        "force_factors": r.force_factors,
        "regrasps": r.regrasps,
        "time_to_open": r.time_to_open,
        "axis_error_deg": outcome.axis_error_deg,
        "type_correct": outcome.joint_type_correct,
        "max_force": r.max_force,
        "force_limit": 0.0,
        "wall_s": time.perf_counter() - start,
        "base": config.base,
        "base_travel_m": outcome.base_travel,
        **_band_fields(outcome.bands),
        **_band_fields(outcome.marginal_bands, "marginal_"),
    }


def estimate_plot(path: Path, config, door: int = 3, seed: int = 0) -> dict:
    """Run one trial and plot the estimate's six components with their 3-sigma bands over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim import objects
    from sim.trial import run_trial

    outcome = run_trial(objects.ambiguous_cabinet(), door, seed, config=config)
    log = outcome.result.log
    t = np.array([r.time for r in log])
    xi = np.array([r.twist for r in log])
    std = np.array([r.band_std for r in log])
    fig, axes = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
    names = ["v_x", "v_y", "v_z", "omega_x", "omega_y", "omega_z"]
    for i, name in enumerate(names):
        ax = axes[i % 3, i // 3]
        ax.fill_between(t, xi[:, i] - 3 * std[:, i], xi[:, i] + 3 * std[:, i], alpha=0.3, label="3 sigma")
        ax.plot(t, xi[:, i], lw=1.5, label="estimate")
        ax.set_ylabel(name)
        ax.set_ylim(-1.3, 1.3)
    axes[0, 0].legend(loc="upper right")
    axes[3, 0].plot(t, [r.force for r in log])
    axes[3, 0].set_ylabel("|F| [N]")
    axes[3, 1].plot(t, [r.theta for r in log])
    axes[3, 1].set_ylabel("theta [m or rad]")
    for ax in axes[3]:
        ax.set_xlabel("robot time [s]")
    for r0, r1 in zip(log, log[1:], strict=False):
        if r1.force_factors > r0.force_factors:
            for ax in axes.flat:
                ax.axvline(r1.time, color="r", lw=0.8, ls="--")
    fig.suptitle(
        f"{outcome.part_name}, seed {seed}: twist in B from the {config.prior} prior; red: force factors. "
        f"Opened {100 * outcome.opened_fraction:.0f} %, final {log[-1].joint_type}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {"door": door, "seed": seed, "opened": outcome.opened_fraction, "updates": len(log)}


def sweep(per_door: int, heldout: int, config, pool) -> tuple[list[dict], list[dict]]:
    """Run ``per_door`` trials on each cabinet door and ``heldout`` held-out objects (the first seeds from
    HELDOUT_SEED_START whose stance reaches FEASIBLE_REACH) on ``pool`` (sim.pool.WorkerPool). Returns the result
    rows, in job order, and the held-out seeds skipped as out of reach."""
    jobs = [("cabinet", door, seed, None, config) for door in range(4) for seed in range(per_door)]
    skipped = []
    # held-out objects in seed order, until `heldout` of them are within the arm's reach (a chunk at a time:
    # imap would queue every seed at once)
    feasible: list[tuple] = []
    next_seed = HELDOUT_SEED_START
    with tqdm(total=heldout, desc="held-out stances", file=sys.stderr) as bar:
        while len(feasible) < heldout:
            chunk = range(next_seed, next_seed + 2 * pool.workers)
            next_seed += len(chunk)
            for seed, family, part, stance in pool.map(partial(find_stance, base=config.base), chunk):
                if stance.base is None and stance.reachable_fraction < FEASIBLE_REACH:  # the mobile robot: none
                    skipped.append({"seed": seed, "family": family, "part": part, "reach": stance.reachable_fraction})
                elif len(feasible) < heldout:
                    feasible.append(("heldout", 0, seed, stance, config))
                    bar.update()
    jobs += feasible
    rows = list(tqdm(pool.imap(run_one, jobs), total=len(jobs), desc="trials", file=sys.stderr))
    return rows, skipped


def figures(rows: list[dict], skipped: list[dict], prior: str) -> dict:
    """The bench's figures from its rows: success per set and door, times, forces, calibration (no wall times)."""
    from pipeline.control.controller import ControllerConfig

    cabinet = [r for r in rows if r["kind"] == "cabinet"]
    held = [r for r in rows if r["kind"] == "heldout"]
    per_door_success = [float(np.mean([r["success"] for r in cabinet if r["index"] == d])) for d in range(4)]
    forces = [r["max_force"] for r in rows if r["max_force"] is not None]
    return {
        "cabinet_success_rate": float(np.mean([r["success"] for r in cabinet])) if cabinet else None,
        "per_door_success": per_door_success,
        "heldout_success_rate": float(np.mean([r["success"] for r in held])) if held else None,
        "opened_despite_failure": int(sum(bool(r.get("opened_despite_failure")) for r in rows)),
        "trials": len(rows),
        "heldout_skipped_out_of_reach": len(skipped),
        "heldout_success_rate_all": (
            sum(r["success"] for r in held) / (len(held) + len(skipped)) if held or skipped else None
        ),  # fmt: skip
        "base_travel_m_median": _median([r.get("base_travel_m") for r in rows]),
        "time_to_open_s_median": _median([r["time_to_open"] for r in rows if r["success"]]),
        "force_factors_median_per_door": [
            _median([r["force_factors"] for r in cabinet if r["index"] == d]) for d in range(4)
        ],
        "axis_error_deg_median": _median([r["axis_error_deg"] for r in rows if r["success"]]),
        "axis_error_deg_p90": _percentile([r["axis_error_deg"] for r in rows if r["success"]], 90),
        **calibration(rows),
        "max_force_n": max(forces) if forces else None,
        "max_force_limit_n": ControllerConfig().max_force,
        "prior": prior,
        "base": rows[0].get("base", "fixed") if rows else None,
    }


def main(args: Args) -> dict:
    from sim.pool import worker_pool

    per_door, heldout = (3, 6) if args.quick else (args.trials_per_door, args.heldout)
    config = args.trial_config()
    partial = args.quick or (per_door, heldout) != (Args.trials_per_door, Args.heldout)
    suffix = f"_partial_{per_door}x4_{heldout}" if partial and not args.quick else ""
    base = ("" if args.base == "fixed" else f"_{args.base}") + ("_fixed" if args.fixed else "")
    name = results_name(
        f"open_cabinet_{config.prior}{base}{suffix}", args.quick
    )  # a quick or partial run keeps the full
    start = time.perf_counter()
    with worker_pool(args.workers, args.ray) as pool:
        rows, skipped = sweep(per_door, heldout, config, pool)
        ray_workers = pool.ray_workers
    wall = time.perf_counter() - start
    RESULTS.mkdir(exist_ok=True)  # the raw rows first: a report that fails to render must not lose the run
    (RESULTS / f"{name}_rows.json").write_text(json.dumps({"rows": rows, "skipped": skipped}, default=_plain))
    summary = {**figures(rows, skipped, config.prior), "wall_s": wall, "ray_workers": ray_workers}
    RESULTS.mkdir(exist_ok=True)
    plot = estimate_plot(RESULTS / f"{name}_estimate.png", config)
    _write_markdown(RESULTS / f"{name}.md", rows, summary, plot, args, skipped)
    return summary


def _band_fields(bands: dict, prefix: str = "") -> dict:
    """A trial's bands (sim.trial.TrialOutcome.bands or .marginal_bands) as row fields
    <prefix>band_<stage>_{covered, halfwidth, z}."""
    out = {}
    for stage, band in bands.items():
        for name in ("covered", "halfwidth", "z"):
            out[f"{prefix}band_{stage}_{name}"] = None if band is None else getattr(band, name)
    return out


def calibration(rows: list[dict]) -> dict:
    """coverage_3sigma_<stage>: the share of trials (that reached the stage) whose 3-sigma band held every component
    of the true twist in B; band_halfwidth_median_<stage>: the median of the band's largest half-width; how many
    trials each share is of (sim.trial.BAND_STAGES); and marginal_*: the same for the factor graph's own marginal,
    before calibration (pipeline.estimation.band)."""
    from sim.trial import BAND_STAGES

    out = {}
    for stage in BAND_STAGES:
        covered = [r[f"band_{stage}_covered"] for r in rows if r.get(f"band_{stage}_covered") is not None]
        out[f"coverage_3sigma_{stage}"] = float(np.mean(covered)) if covered else None
        out[f"band_halfwidth_median_{stage}"] = _median([r.get(f"band_{stage}_halfwidth") for r in rows])
        out[f"coverage_trials_{stage}"] = len(covered)
        marginal = [
            r[f"marginal_band_{stage}_covered"] for r in rows if r.get(f"marginal_band_{stage}_covered") is not None
        ]
        out[f"marginal_coverage_3sigma_{stage}"] = float(np.mean(marginal)) if marginal else None
        out[f"marginal_halfwidth_median_{stage}"] = _median([r.get(f"marginal_band_{stage}_halfwidth") for r in rows])
    return out


def _plain(value):
    """JSON for numpy scalars (np.bool_, np.float32, ...)."""
    return value.item() if hasattr(value, "item") else str(value)


def _median(values) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else None


def _percentile(values, q) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.percentile(values, q)) if values else None


def _write_markdown(path: Path, rows: list[dict], summary: dict, plot: dict, args: Args, skipped: list[dict]) -> None:
    from sim.trial import SUCCESS_RULE

    def fmt(v, spec=".2f"):
        return "-" if v is None else format(v, spec)

    lines = [
        "# Closed-loop opening (`python -m bench.open_cabinet --prior "
        + summary["prior"]
        + (" --quick" if args.quick else "")
        + f" --base {args.base}"
        + (" --fixed" if args.fixed else "")
        + "`)",
        "",
        PRIOR_TEXT[summary["prior"]] + "; " + SUCCESS_RULE + ". Paper: 15 of 20 real trials (75 %).",
        "",
        "| set | trials | success | time to open [s], median | force factors, median | re-grasps, median "
        "| axis error [deg], median |",
        "|---|---|---|---|---|---|---|",
    ]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        key = f"cabinet door {r['index']}: {r['part']}" if r["kind"] == "cabinet" else f"held-out: {r['family']}"
        groups.setdefault(key, []).append(r)
    for key in sorted(groups):
        g = groups[key]
        ok = [r for r in g if r["success"]]
        lines.append(
            f"| {key} | {len(g)} | {len(ok)}/{len(g)} | {fmt(_median([r['time_to_open'] for r in ok]))} | "
            f"{fmt(_median([r['force_factors'] for r in g]), '.0f')} | "
            f"{fmt(_median([r['regrasps'] for r in g]), '.0f')} | "
            f"{fmt(_median([r['axis_error_deg'] for r in ok]))} |"
        )
    lines += [
        "",
        "Calibration: the share of trials whose 3-sigma band holds every component of the true twist in B (the "
        "estimator's normalisation), and the median of the band's largest half-width, at the vision-only estimate, "
        "after 1 deg or 5 mm of motion along the estimate, and at the end (target >= 0.95 each).",
        "",
        "| set | prior: covered | prior: half-width | 1 deg / 5 mm: covered | half-width | end: covered | half-width |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in sorted(groups):
        cal = calibration(groups[key])
        cells = []
        for stage in ("prior", "1deg", "end"):
            n, share = cal[f"coverage_trials_{stage}"], cal[f"coverage_3sigma_{stage}"]
            cells += [f"{fmt(share)} of {n}" if n else "-", fmt(cal[f"band_halfwidth_median_{stage}"], ".3f")]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Held-out objects skipped as out of the fixed-base arm's reach (best stance follows < "
        f"{100 * FEASIBLE_REACH:.0f} % of the range; see FEASIBLE_REACH): {len(skipped)}",
        "",
    ]
    lines += [f"- seed {k['seed']} {k['part']}: reach {100 * k['reach']:.0f} %" for k in skipped]
    lines += ["", "Failures:", ""]
    for r in rows:
        if not r["success"]:
            lines.append(f"- {r['kind']} seed {r['seed']} {r['part']}: opened {100 * r['opened']:.0f} %, {r['reason']}")
    if all(r["success"] for r in rows):
        lines.append("- none")
    lines += [
        "",
        f"Largest wrist force in any trial: {fmt(summary['max_force_n'], '.1f')} N "
        f"(limit {summary['max_force_limit_n']:.0f} N).",
        "",
        f"![estimate]({path.stem}_estimate.png) — door {plot['door']}, seed {plot['seed']}.",
        "",
        "```json",
        json.dumps(summary, indent=1),
        "```",
        "",
    ]
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    result = main(tyro.cli(Args))
    print(json.dumps(result))
