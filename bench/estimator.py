"""Estimator benchmark: solve latency beside the paper's table, online update latency, hand-guiding replica.

Run from the repo root:  .venv/bin/python -m bench.estimator [--quick]
Progress goes to stderr; stdout ends with one JSON line of headline figures. A plot, a Markdown table and the
headline figures as JSON are written to bench/results/ (estimator_hand_guiding.png, estimator.md, estimator.json).

Hand-guiding replica (paper section "Hand Guiding Experiments"): synthetic revolute joints (grasp 0.2-0.6 m from
a hinge of any orientation) and prismatic joints of any direction, a kinematic measurement every 0.1 deg or 1 mm
with noise 0.3 mm and 0.1 deg per axis, the estimator solved online after every measurement. The tangent
similarity of an estimate is the paper's integral, taken over the whole true range of motion (0-90 deg, 0-0.3 m)
at the true grasp-point positions -- how well an estimate made after a little motion predicts all the rest.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name, synthetic
from pipeline import screw
from pipeline.estimation import factors
from pipeline.estimation.estimator import ArticulationEstimator, EstimatorConfig

RESULTS = Path(__file__).parent / "results"
PAPER_SOLVE_S = {200: (0.03, 0.35), 500: (0.11, 0.82), 1000: (0.22, 1.55)}  # average, worst (paper's table)
REVOLUTE_CHECKPOINTS_DEG = [0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0]
PRISMATIC_CHECKPOINTS_MM = [1, 2, 3, 5, 10, 20, 50, 100]
REVOLUTE_RANGE = np.deg2rad(90.0)  # [rad] range the similarity is integrated over
PRISMATIC_RANGE = 0.3  # [m]


@dataclass
class Args:
    quick: bool = False
    """Reduced run (a minute or two)."""
    seed: int = 0
    """Seed of every random draw."""


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def vision_case(joint: synthetic.SyntheticJoint, n: int, rng: np.random.Generator):
    pts = synthetic.panel_points(joint.T_world_base[:3, 3], np.array([1.0, 0, 0]), 0.35, n, rng)
    flow = joint.flow(pts) + rng.normal(0, 0.003, (n, 3))
    return pts, flow, np.full((n, 3), 0.01)


def bench_solve(n_points: int, repeats: int, rng) -> dict:
    """Latency of the first solve after a point cloud of n_points arrives."""
    joints = synthetic.cabinet_joints()
    times = []
    for i in tqdm(range(repeats), desc=f"solve N={n_points}", file=sys.stderr, leave=False):
        joint = joints[i % len(joints)]
        est = ArticulationEstimator(joint.T_world_base)
        est.add_affordance(*vision_case(joint, n_points, rng))
        t0 = time.perf_counter()
        est.solve()
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


def _per_point_factor(model, key_log_scale: int, point: factors.AffordanceData) -> gtsam.CustomFactor:
    """The paper's per-point affordance factor: one 3-row factor per point (the baseline the stacked one beats)."""

    def error(this, values, jacobians):
        xi, J_model = model.twist(values)
        scale = math.exp(values.atVector(key_log_scale)[0])
        if jacobians is None:
            return point.residual(xi, scale)[0]
        r, J = point.residual_and_jacobian(xi, scale, np.hstack(J_model))
        col = 0
        for i, Jm in enumerate(J_model):
            jacobians[i] = J[:, col : col + Jm.shape[1]].copy()
            col += Jm.shape[1]
        jacobians[len(J_model)] = J[:, -1:] * scale
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [*model.keys, key_log_scale], error)


def bench_stacked_vs_per_point(n_points: int, repeats: int, rng) -> dict:
    """Same-run baseline: LM on the revolute hypothesis' vision graph with the stacked affordance factor against
    the same graph built from n_points separate per-point factors, from the same start."""
    joint = synthetic.cabinet_joints()[0]
    key_c = gtsam.symbol("c", 0)
    out = {"stacked": [], "per_point": []}
    for _ in tqdm(range(repeats), desc=f"stacked vs per-point N={n_points}", file=sys.stderr, leave=False):
        pts, flow, std = vision_case(joint, n_points, rng)
        data = factors.AffordanceData.from_world(joint.T_world_base, pts, flow, std)
        model = factors.RevoluteModel()
        graphs = {"stacked": gtsam.NonlinearFactorGraph(), "per_point": gtsam.NonlinearFactorGraph()}
        for graph in graphs.values():
            for fac in model.prior_factors(10.0):
                graph.add(fac)
            graph.add(gtsam.PriorFactorVector(key_c, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.25)))
        graphs["stacked"].add(factors.affordance_factor(model, key_c, data))
        for i in range(n_points):
            one = factors.AffordanceData(
                data.points_B[i : i + 1], data.flow_world[i : i + 1], data.inv_std_world[i : i + 1], data.R_world_B
            )
            graphs["per_point"].add(_per_point_factor(model, key_c, one))
        start = gtsam.Values()
        model.insert(start, screw.to_gtsam_order(joint.twist_B) + rng.normal(0, 0.1, 6))
        start.insert(key_c, np.zeros(1))
        for name, graph in graphs.items():
            t0 = time.perf_counter()
            gtsam.LevenbergMarquardtOptimizer(graph, start, gtsam.LevenbergMarquardtParams()).optimize()
            out[name].append((time.perf_counter() - t0) * 1e3)
    return {name: float(np.median(v)) for name, v in out.items()}


def bench_update(k_max: int, n_joints: int, rng) -> dict:
    """add_kinematic + solve latency as K grows, with a 500-point vision prior in the graph, pooled over
    n_joints random joints (two hinges for every slide); measurements every 0.1 deg or 1 mm with noise."""
    times = np.zeros((n_joints, k_max))
    for j in range(n_joints):
        revolute = j % 3 != 2
        joint = synthetic.random_revolute(rng) if revolute else synthetic.random_prismatic(rng)
        est = ArticulationEstimator(joint.T_world_base)
        est.add_affordance(*vision_case(joint, 500, rng))
        est.solve()
        step = np.deg2rad(0.1) if revolute else 1e-3
        measurements = joint.measurements(step * np.arange(k_max), rng)
        for k, T in enumerate(tqdm(measurements, desc=f"online updates, joint {j + 1}", file=sys.stderr, leave=False)):
            t0 = time.perf_counter()
            est.add_kinematic(T)
            est.solve()
            times[j, k] = time.perf_counter() - t0
    ms = times * 1e3
    bins = {}
    for lo in range(0, k_max, 50):
        chunk = ms[:, lo : lo + 50]
        bins[f"K{lo + 1}-{lo + chunk.shape[1]}"] = {"median": float(np.median(chunk)), "max": float(chunk.max())}
    return bins


def bench_batch(k: int, repeats: int, rng) -> dict:
    """solve() after K kinematic measurements added at once (no vision, no force: one batch solve of both
    hypotheses), per joint type over ``repeats`` random joints: the numpy batch (the default), GTSAM's optimizer on
    the whole graph (``numpy_batch=False``, the reference) and, for the same measurements, the incremental build
    (a solve after each measurement, iSAM2) -- its total against the one batch solve."""
    out = {}
    for joint_type in ("revolute", "prismatic"):
        times = {"numpy": [], "gtsam": [], "incremental": []}
        for _ in tqdm(range(repeats), desc=f"batch K={k} {joint_type}", file=sys.stderr, leave=False):
            joint = synthetic.random_revolute(rng) if joint_type == "revolute" else synthetic.random_prismatic(rng)
            step = np.deg2rad(0.1) if joint_type == "revolute" else 1e-3
            measurements = joint.measurements(step * np.arange(k), rng)
            for name, numpy_batch in (("numpy", True), ("gtsam", False)):
                est = ArticulationEstimator(joint.T_world_base, config=EstimatorConfig(numpy_batch=numpy_batch))
                for T in measurements:
                    est.add_kinematic(T)
                t0 = time.perf_counter()
                est.solve()
                times[name].append(time.perf_counter() - t0)
            est = ArticulationEstimator(joint.T_world_base)
            total = 0.0
            for T in measurements:
                t0 = time.perf_counter()
                est.add_kinematic(T)
                est.solve()
                total += time.perf_counter() - t0
            times["incremental"].append(total)
        medians = {name: float(np.median(v) * 1e3) for name, v in times.items()}
        out[joint_type] = {**medians, "incremental_over_batch": medians["incremental"] / medians["numpy"]}
    return out


def similarity(joint: synthetic.SyntheticJoint, estimate) -> float:
    span = REVOLUTE_RANGE if joint.joint_type == "revolute" else PRISMATIC_RANGE
    contacts = joint.contact_points_B(np.linspace(0, span, 91))
    return screw.tangent_similarity(joint.twist_B, estimate.twist, contacts)  # both in frame B


def hand_guide(joint: synthetic.SyntheticJoint, step: float, checkpoints: list[float], rng) -> dict:
    """Online estimation along a noisy trajectory; returns per-checkpoint (similarity, joint type)."""
    est = ArticulationEstimator(joint.T_world_base)
    n_steps = int(round(checkpoints[-1] / step))
    thetas = step * np.arange(n_steps + 1)
    wanted = {int(round(c / step)): c for c in checkpoints}
    out = {}
    for k, T in enumerate(joint.measurements(thetas, rng)):
        est.add_kinematic(T)
        estimate = est.solve()
        if k in wanted:
            out[wanted[k]] = (similarity(joint, estimate), estimate.joint_type)
    return out


def three_measurements(joint: synthetic.SyntheticJoint, rng) -> tuple[float, str]:
    span = REVOLUTE_RANGE if joint.joint_type == "revolute" else PRISMATIC_RANGE
    est = ArticulationEstimator(joint.T_world_base)
    for T in joint.measurements(np.linspace(0, span, 3), rng):
        est.add_kinematic(T)
    estimate = est.solve()
    return similarity(joint, estimate), estimate.joint_type


def bench_hand_guiding(n_trials: int, rng) -> dict:
    rev = {c: [] for c in REVOLUTE_CHECKPOINTS_DEG}
    pri = {c: [] for c in PRISMATIC_CHECKPOINTS_MM}
    three_rev, three_pri, revolute_as_prismatic = [], [], {}
    prismatic_as_revolute = {c: 0 for c in [*PRISMATIC_CHECKPOINTS_MM, "3 measurements"]}
    for _ in tqdm(range(n_trials), desc="hand guiding", file=sys.stderr, leave=False):
        joint = synthetic.random_revolute(rng)
        res = hand_guide(joint, np.deg2rad(0.1), list(np.deg2rad(REVOLUTE_CHECKPOINTS_DEG)), rng)
        for c, (sim, jtype) in zip(REVOLUTE_CHECKPOINTS_DEG, res.values(), strict=True):
            rev[c].append(sim)
            revolute_as_prismatic[c] = revolute_as_prismatic.get(c, 0) + (jtype != "revolute")
        three_rev.append(three_measurements(joint, rng)[0])
        joint = synthetic.random_prismatic(rng)
        res = hand_guide(joint, 1e-3, [c * 1e-3 for c in PRISMATIC_CHECKPOINTS_MM], rng)
        for c, (sim, jtype) in zip(PRISMATIC_CHECKPOINTS_MM, res.values(), strict=True):
            pri[c].append(sim)
            prismatic_as_revolute[c] += jtype != "prismatic"
        sim, jtype = three_measurements(joint, rng)
        three_pri.append(sim)
        prismatic_as_revolute["3 measurements"] += jtype != "prismatic"
    return {
        "revolute": rev,
        "prismatic": pri,
        "three_rev": three_rev,
        "three_pri": three_pri,
        "misclassified": sum(prismatic_as_revolute.values()),
        "prismatic_as_revolute": prismatic_as_revolute,
        "revolute_as_prismatic": revolute_as_prismatic,
    }


def plot(hg: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, xs, unit in (
        (axes[0], "revolute", REVOLUTE_CHECKPOINTS_DEG, "deg"),
        (axes[1], "prismatic", PRISMATIC_CHECKPOINTS_MM, "mm"),
    ):
        m = np.array([np.mean(hg[key][x]) for x in xs])
        s = np.array([np.std(hg[key][x]) for x in xs])
        ax.plot(xs, m, "o-", label="ours (mean)")
        ax.fill_between(xs, m - s, np.minimum(m + s, 1), alpha=0.25, label="±1 std")
        if key == "revolute":
            ax.plot([0.5, 1.0], [0.90, 0.97], "k*", ms=10, label="paper (mean)")
        ax.set_xscale("log")
        ax.set_xlabel(f"motion before the estimate [{unit}]")
        ax.set_ylabel("tangent similarity over the whole range")
        ax.set_title(f"{key} joints, measurement every 0.1 deg / 1 mm")
        ax.set_ylim(min(0.5, float((m - s).min())), 1.01)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: Args) -> None:
    rng = np.random.default_rng(args.seed)
    repeats, k_max, update_joints, trials = (30, 200, 1, 8) if args.quick else (60, 200, 6, 40)
    solve = {}
    for n in (200, 500, 1000):
        solve[n] = bench_solve(n, repeats, rng)
        log(f"solve N={n}: {solve[n]}  (paper: average {PAPER_SOLVE_S[n][0]} s, worst {PAPER_SOLVE_S[n][1]} s)")
    baseline = bench_stacked_vs_per_point(1000, 3 if args.quick else 5, rng)
    log(f"LM on the vision graph, N=1000, stacked vs per-point factors [ms]: {baseline}")
    update = bench_update(k_max, update_joints, rng)
    log(f"online update: {update}")
    # its own draws, so that the hand-guiding trials after it are those of earlier runs
    batch = bench_batch(100, 5 if args.quick else 20, np.random.default_rng(args.seed + 1))
    log(f"batch solve at K=100 [ms, medians]: {batch}")
    hg = bench_hand_guiding(trials, rng)
    rev_mean = {c: float(np.mean(v)) for c, v in hg["revolute"].items()}
    pri_mean = {c: float(np.mean(v)) for c, v in hg["prismatic"].items()}
    log(f"revolute similarity by motion [deg]: {rev_mean}")
    log(f"revolute reported prismatic, by motion [deg] (of {trials}): {hg['revolute_as_prismatic']}")
    log(f"prismatic similarity by motion [mm]: {pri_mean}")
    log(f"prismatic reported revolute, by motion [mm] (of {trials}): {hg['prismatic_as_revolute']}")
    log(f"3 measurements: revolute {np.mean(hg['three_rev']):.4f}, prismatic {np.mean(hg['three_pri']):.4f}")
    RESULTS.mkdir(exist_ok=True)
    plot(hg, RESULTS / f"{results_name('estimator_hand_guiding', args.quick)}.png")
    last_bin = list(update.values())[-1]
    summary = {
        "solve_ms_median_n200": solve[200]["median"],
        "solve_ms_median_n500": solve[500]["median"],
        "solve_ms_median_n1000": solve[1000]["median"],
        "solve_ms_p95_n1000": solve[1000]["p95"],
        "solve_ms_max_n1000": solve[1000]["max"],
        "lm_ms_stacked_n1000": baseline["stacked"],
        "lm_ms_per_point_n1000": baseline["per_point"],
        "update_ms_median_k200": last_bin["median"],
        "update_ms_max_k200": last_bin["max"],
        "batch_ms_median_k100_revolute": batch["revolute"]["numpy"],
        "batch_ms_median_k100_prismatic": batch["prismatic"]["numpy"],
        "batch_ms_median_k100_revolute_gtsam": batch["revolute"]["gtsam"],
        "batch_ms_median_k100_prismatic_gtsam": batch["prismatic"]["gtsam"],
        "incremental_build_ms_median_k100_revolute": batch["revolute"]["incremental"],
        "incremental_build_ms_median_k100_prismatic": batch["prismatic"]["incremental"],
        "incremental_over_batch_k100_revolute": batch["revolute"]["incremental_over_batch"],
        "incremental_over_batch_k100_prismatic": batch["prismatic"]["incremental_over_batch"],
        "tangent_sim_0p5deg": rev_mean[0.5],
        "tangent_sim_1deg": rev_mean[1.0],
        "tangent_sim_3meas_revolute": float(np.mean(hg["three_rev"])),
        "tangent_sim_3meas_prismatic": float(np.mean(hg["three_pri"])),
        "prismatic_misclassified": int(hg["misclassified"]),
        "prismatic_classifications": trials * (len(PRISMATIC_CHECKPOINTS_MM) + 1),
        "trials": trials,
        "quick": args.quick,
    }
    name = results_name("estimator", args.quick)
    write_table(solve, update, batch, rev_mean, pri_mean, hg, summary, RESULTS / f"{name}.md")
    (RESULTS / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))


def write_table(solve, update, batch, rev_mean, pri_mean, hg, summary, path: Path) -> None:
    lines = [
        "# Estimator benchmark",
        "",
        "`python -m bench.estimator" + (" --quick`" if summary["quick"] else "`"),
        "",
        "## solve() latency, first solve after a point cloud of N points (this 2-core CPU)",
        "",
        "| N | median ms | p95 ms | max ms | paper average s | paper worst s |",
        "|---|---|---|---|---|---|",
    ]
    for n, s in solve.items():
        lines.append(
            f"| {n} | {s['median']:.2f} | {s['p95']:.2f} | {s['max']:.2f} | {PAPER_SOLVE_S[n][0]} | "
            f"{PAPER_SOLVE_S[n][1]} |"
        )
    lines += [
        "",
        f"Baseline in the same run: Levenberg-Marquardt on the revolute hypothesis' vision graph at N = 1000 takes "
        f"{summary['lm_ms_stacked_n1000']:.1f} ms with the stacked affordance factor and "
        f"{summary['lm_ms_per_point_n1000']:.0f} ms with 1000 per-point factors (medians).",
        "",
        "## Online update (add_kinematic + solve), 500-point vision prior in the graph, pooled over joints",
        "",
        "| measurements | median ms | max ms |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {v['median']:.2f} | {v['max']:.2f} |" for k, v in update.items()]
    lines += [
        "",
        "## Batch solve: K = 100 kinematic measurements added at once, one solve() (no vision, no force)",
        "",
        "| joint | numpy batch ms | GTSAM batch ms | incremental build ms (100 solves) | incremental / batch |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {name} | {b['numpy']:.2f} | {b['gtsam']:.1f} | {b['incremental']:.1f} | {b['incremental_over_batch']:.1f} |"
        for name, b in batch.items()
    ]
    lines += [
        "",
        "Medians over random joints (measurements every 0.1 deg or 1 mm with 0.3 mm / 0.1 deg noise). The numpy batch "
        "(pipeline.estimation.batch, the default) and GTSAM's optimizer on the whole graph "
        "(`EstimatorConfig(numpy_batch=False)`) give the same estimates to 1e-6 (tests/test_batch.py); the incremental "
        "build adds the same measurements one by one with a solve after each (iSAM2).",
        "",
        f"## Hand-guiding replica ({summary['trials']} revolute + {summary['trials']} prismatic trials)",
        "",
        "| revolute motion [deg] | " + " | ".join(str(c) for c in rev_mean) + " |",
        "|---" * (len(rev_mean) + 1) + "|",
        "| tangent similarity | " + " | ".join(f"{v:.3f}" for v in rev_mean.values()) + " |",
        "| reported prismatic | " + " | ".join(str(v) for v in hg["revolute_as_prismatic"].values()) + " |",
        "",
        "| prismatic motion [mm] | " + " | ".join(str(c) for c in pri_mean) + " |",
        "|---" * (len(pri_mean) + 1) + "|",
        "| tangent similarity | " + " | ".join(f"{v:.4f}" for v in pri_mean.values()) + " |",
        "",
        f"Paper: 0.90 after 0.5 deg, 0.97 after 1.0 deg. Three measurements over the range: revolute "
        f"{summary['tangent_sim_3meas_revolute']:.4f}, prismatic {summary['tangent_sim_3meas_prismatic']:.4f}. "
        f"Prismatic reported revolute: {summary['prismatic_misclassified']} of "
        f"{summary['prismatic_classifications']} estimates.",
        "",
        "![similarity vs motion](estimator_hand_guiding.png)",
        "",
    ]
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Args))
