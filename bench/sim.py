"""Simulation benchmark: real-time factor of physics + control with and without the camera, IK time per step,
and the oracle on the ambiguous cabinet (told the true twist, open each door and close it again).

Run from the repo root:  .venv/bin/python -m bench.sim [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/sim.md and sim_camera.png (--quick: under
bench/results/quick/).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from bench import results_name
from pipeline.control.motion import DifferentialIK
from sim.oracle import open_with_true_twist
from sim.world import World

RESULTS = Path(__file__).parent / "results"


@dataclass
class Args:
    quick: bool = False
    """Open two doors instead of four for the timings (the oracle result always covers all four)."""


class _TimedIK(DifferentialIK):
    """DifferentialIK that records the wall time of every QP step."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.times: list[float] = []

    def step(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = super().step(*args, **kwargs)
        self.times.append(time.perf_counter() - t0)
        return out


class _CameraWorld(World):
    """World that renders an RGB-D frame every 1/fps of simulated time, as a camera stream would."""

    def __init__(self, *args, fps: float = 15.0, **kwargs):
        super().__init__(*args, **kwargs)
        self._every = max(1, round(1.0 / (fps * self.dt)))
        self._steps = 0
        self.frames = 0
        self.last_frame = None

    def step(self) -> None:
        super().step()
        self._steps += 1
        if self._steps % self._every == 0:
            self.last_frame = self.read_camera()
            self.frames += 1


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_doors(world: World, doors: list[int], ik: DifferentialIK | None = None):
    t0, sim0 = time.perf_counter(), world.time
    results = [open_with_true_twist(world, i, ik=ik) for i in doors]
    return results, (world.time - sim0) / (time.perf_counter() - t0)


def main(args: Args) -> None:
    timing_doors = [0, 2] if args.quick else [0, 1, 2, 3]
    world = World()
    ik = _TimedIK(world.kinematics)
    results, rtf_physics = run_doors(world, [0, 1, 2, 3], ik)
    for r in results:
        log(
            f"{r.part}: opened {100 * r.opened_fraction:.1f} %, closed to {r.closed_to:.4f}, "
            f"max grasp separation {1e3 * r.max_grasp_separation:.2f} mm, within limits {r.within_joint_limits}"
        )
    opened = sum(
        r.grasped
        and r.opened_fraction >= 0.9
        and abs(r.closed_to) <= 0.05 * p.limits[1]
        and r.max_grasp_separation <= 5e-3
        and r.within_joint_limits
        for r, p in zip(results, world.model.parts, strict=True)
    )
    log(f"physics + control, no rendering: real-time factor {rtf_physics:.2f}")
    camera_world = _CameraWorld()
    camera_world.read_camera()  # the first frame compiles shaders for seconds: keep it out of the timing
    _, rtf_camera = run_doors(camera_world, timing_doors)
    log(f"with the camera at 15 fps (640x480): real-time factor {rtf_camera:.2f} ({camera_world.frames} frames)")
    ik_ms = 1e3 * np.array(ik.times)
    log(f"IK QP step: median {np.median(ik_ms):.3f} ms, p95 {np.percentile(ik_ms, 95):.3f} ms over {len(ik_ms)}")

    RESULTS.mkdir(exist_ok=True)
    picture_world = World()
    part = 0
    picture_world.read_camera()
    _picture_mid_opening(picture_world, part, RESULTS / f"{results_name('sim', args.quick)}_camera.png")
    summary = {
        "rtf_physics": rtf_physics,
        "rtf_with_camera": rtf_camera,
        "ik_ms_median": float(np.median(ik_ms)),
        "oracle_doors_opened": int(opened),
        "oracle_doors": len(results),
        "quick": args.quick,
    }
    lines = [
        "# Simulation benchmark",
        "",
        f"`python -m bench.sim{' --quick' if args.quick else ''}`",
        "",
        "| door | opened | closed to | max grasp separation | within joint limits |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {r.part} | {100 * r.opened_fraction:.1f} % | {r.closed_to:.4f} | {1e3 * r.max_grasp_separation:.2f} mm "
        f"| {r.within_joint_limits} |"
        for r in results
    ]
    lines += [
        "",
        f"Real-time factor: {rtf_physics:.2f} (physics + control), {rtf_camera:.2f} with the camera at "
        f"15 fps; IK {np.median(ik_ms):.3f} ms per step (median).",
        "",
        "![camera](sim_camera.png)",
        "",
    ]
    (RESULTS / f"{results_name('sim', args.quick)}.md").write_text("\n".join(lines))
    print(json.dumps(summary))


def _picture_mid_opening(world: World, index: int, path: Path) -> None:
    """Save the camera's view with the robot holding door ``index`` half open, as ``path`` (a quick run's under
    bench/results/quick/, never over the committed picture)."""
    import cv2

    frames = []
    original_step = world.step

    def step_and_grab():
        original_step()
        if world.grasp_separation() > 0 and not frames and world.part_joint_positions()[index] > 0.5:
            frames.append(world.read_camera())

    world.step = step_and_grab
    open_with_true_twist(world, index)
    frame = frames[0] if frames else world.read_camera()
    cv2.imwrite(str(path), frame.rgb[..., ::-1])


if __name__ == "__main__":
    main(tyro.cli(Args))
