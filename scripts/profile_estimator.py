"""cProfile of the estimator's two hot paths, for "where the time goes".

    .venv/bin/python scripts/profile_estimator.py batch            # solve() after K = 100 measurements at once
    .venv/bin/python scripts/profile_estimator.py batch --gtsam    # the same with GTSAM's optimizer (the reference)
    .venv/bin/python scripts/profile_estimator.py online           # add_kinematic + solve at K = 151..200

``batch``: 5 random hinges and 5 random slides, K = 100 measurements every 0.1 deg or 1 mm (0.3 mm, 0.1 deg noise)
added at once, one solve() each (both hypotheses' batch solves, the marginal, the band). ``online``: one random
hinge with a 500-point vision prior, solved after every measurement; the updates from K = 151 to 200 are profiled.
Prints the CPU time per call (under the profiler) and the top functions by own time.
"""

from __future__ import annotations

import cProfile
import io
import pstats
import sys
import time

import numpy as np

from bench import synthetic
from bench.estimator import vision_case
from pipeline.estimation.estimator import ArticulationEstimator, EstimatorConfig


def batch_estimators(config: EstimatorConfig) -> list[ArticulationEstimator]:
    """Ten estimators with K = 100 measurements each, not yet solved."""
    out = []
    for joint_type in ("revolute", "prismatic"):
        for seed in range(5):
            rng = np.random.default_rng(seed)
            joint = synthetic.random_revolute(rng) if joint_type == "revolute" else synthetic.random_prismatic(rng)
            step = np.deg2rad(0.1) if joint_type == "revolute" else 1e-3
            est = ArticulationEstimator(joint.T_world_base, config=config)
            for T in joint.measurements(step * np.arange(100), rng):
                est.add_kinematic(T)
            out.append(est)
    return out


def main(argv: list[str]) -> None:
    which = argv[0] if argv else "batch"
    config = EstimatorConfig(numpy_batch="--gtsam" not in argv)
    profile = cProfile.Profile()
    if which == "batch":
        estimators = batch_estimators(config)
        t0 = time.process_time()
        profile.enable()
        for est in estimators:
            est.solve()
        profile.disable()
        calls = len(estimators)
    elif which == "online":
        rng = np.random.default_rng(1)
        joint = synthetic.random_revolute(rng)
        est = ArticulationEstimator(joint.T_world_base, config=config)
        est.add_affordance(*vision_case(joint, 500, rng))
        est.solve()
        measurements = joint.measurements(np.deg2rad(0.1) * np.arange(200), rng)
        for T in measurements[:150]:
            est.add_kinematic(T)
            est.solve()
        t0 = time.process_time()
        profile.enable()
        for T in measurements[150:]:
            est.add_kinematic(T)
            est.solve()
        profile.disable()
        calls = 50
    else:
        raise SystemExit(f"unknown path {which!r}: batch or online")
    cpu = time.process_time() - t0
    text = io.StringIO()
    pstats.Stats(profile, stream=text).sort_stats("tottime").print_stats(15)
    print(f"{which}{' (GTSAM optimizer)' if not config.numpy_batch else ''}: {calls} calls, "
          f"{1e3 * cpu / calls:.2f} ms CPU per call under cProfile")  # fmt: skip
    print("\n".join(line for line in text.getvalue().splitlines() if line.strip()))


if __name__ == "__main__":
    main(sys.argv[1:])
