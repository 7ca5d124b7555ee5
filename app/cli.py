"""Headless trials from the command line: one opening in simulation, no browser.

    .venv/bin/python -m app.cli open --object cabinet --door 3 --seed 7
    .venv/bin/python -m app.cli open --object drawer --seed 12      # a procedural object of that family
    .venv/bin/python -m app.cli open --urdf my_cabinet.urdf --joint door_hinge   # a model of your own (or --mjcf)
    .venv/bin/python -m app.cli episodes                            # the recorded trials under runs/
    .venv/bin/python -m app.cli replay runs/<file>.episode.jsonl    # re-run the estimator on one
    .venv/bin/python -m app.cli export runs/<file>.episode.jsonl --mcap out.mcap   # for Foxglove / Rerun

The same commands are the ``ajar`` console script (``ajar open --door 3``), installed with the project.

``open`` prints the per-step estimate log (every ``--every``-th update) and the outcome, and ends its stdout with
one JSON line (success, opened, opened_despite_failure, joint_type, true_joint_type, axis_error_deg, max_force,
force_factors, reason, ...); exits 0 when the trial succeeded -- the controller succeeded and the part opened >= 90 %
of its range --, 1 otherwise (a controller failure is a failure even if the part ended open: "opened_despite_failure"
says so), 2 on bad input (an unknown object or joint, a model file that cannot be read or has no movable joint, a
damaged weights file: the reason on stderr; a click the segmenter refuses: the reason in the JSON line).
``replay`` exits 0 when every recorded estimate is reproduced, 1 when not, 2 when the file is not a readable episode.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from pipeline.perception.prior import DEFAULT_PRIOR
from pipeline.perception.segment import DEFAULT_SEGMENTER
from sim import objects


@dataclass
class Open:
    """Open one part of one object in simulation."""

    object: str = "cabinet"
    """'cabinet' (the ambiguous cabinet) or a procedural family: cupboard, wall flap, oven, dishwasher, drawer,
    sliding door, fridge, microwave."""
    door: int = 0
    """Cabinet door: 0 top left (hinged left), 1 top right (hinged right), 2 drawer, 3 sliding; with --urdf /
    --mjcf and no --joint, the part's index (movable joints in file order). Ignored for procedural objects (one
    part each)."""
    seed: int = 0
    """Varies the click on the handle, the sensor noise and, for procedural objects, the object itself."""
    every: int = 5
    """Print every this many estimate updates (1: all)."""
    prior: str = DEFAULT_PRIOR
    """The visual prior: "network" (the default: the flow network, pipeline/perception/weights/flow.pt) or
    "heuristic" (a drawer-like pull along the clicked front's normal)."""
    segmenter: str = DEFAULT_SEGMENTER
    """The click segmenter: "fused" (the default: the learned one with the geometric one's edges), "network" or
    "geometric" (pipeline.perception.segment.SEGMENTERS)."""
    runs_dir: Path | None = Path("runs")
    """Record the trial as an episode here (None: not recorded)."""
    urdf: Path | None = None
    """Open a part of this URDF model instead of --object (every movable joint is a part)."""
    mjcf: Path | None = None
    """Open a part of this MJCF model (compiled by MuJoCo) instead of --object."""
    joint: str | None = None
    """With --urdf / --mjcf: the movable joint to open (default: the first in the file)."""
    scale: float = 1.0
    """With --urdf / --mjcf: every length of the file is multiplied by this."""
    click: str | None = None
    """Click this pixel 'U,V' of the 640x480 camera image (the arm parked) instead of the part's handle; the trial is
    scored on the part the click selects."""
    weights: Path | None = None
    """The flow network's weights for --prior network (default: the committed pipeline/perception/weights/flow.pt)."""
    base: Literal["fixed", "mobile"] = "mobile"
    """The robot: "mobile" (the default: on an omnidirectional base with a lift, it parks in front of the clicked
    handle and moves with the arm) or "fixed" (the paper's setting: the iiwa on a pedestal, stood where it reaches
    the part)."""


@dataclass
class Episodes:
    """List the recorded trials, newest first."""

    runs_dir: Path = Path("runs")


@dataclass
class Replay:
    """Re-run the estimator on a recorded episode and compare with the estimates it recorded."""

    episode: tyro.conf.Positional[Path]
    """An episode file (runs/*.episode.jsonl)."""


@dataclass
class Export:
    """Write a recorded episode as MCAP with ROS 2 messages (joint states, wrist wrench, tf, the estimate and its
    covariance, the vision's point cloud, the camera's JPEG frames and depth cloud) on the robot's clock, for
    Foxglove or Rerun; and with --rrd as a Rerun file."""

    episode: tyro.conf.Positional[Path]
    """An episode file (runs/*.episode.jsonl)."""
    mcap: Path | None = None
    """The MCAP file to write (default: beside the episode, named <episode>.mcap, unless --rrd is given)."""
    rrd: Path | None = None
    """Write a Rerun file here too (or alone, without --mcap): the camera, the clouds, the estimate and its band, the
    robot, the wrench (app.rerun_view)."""


@dataclass
class Diff:
    """Compare two episodes of the same trial, wall-clock times aside: the first event and field they differ in
    (exit status 1), or that they are the same to the last bit (0). Two runs of one trial (the same object, seed,
    prior and configuration), in two processes on one machine, must be the same (docs/determinism.md)."""

    first: tyro.conf.Positional[Path]
    """An episode file (runs/*.episode.jsonl)."""
    second: tyro.conf.Positional[Path]
    """The episode to compare it with."""


def main(command: Open | Episodes | Replay | Export | Diff) -> int:
    if isinstance(command, Episodes):
        return list_runs(command)
    if isinstance(command, Replay):
        return replay_one(command)
    if isinstance(command, Export):
        return export_one(command)
    if isinstance(command, Diff):
        return diff_two(command)
    return open_one(command)


def choose_part(command: Open):
    """(model or spec, part index) the command asks for. Raises ValueError (sim.articulated.ModelError for a model
    file) saying what is wrong."""
    from sim.articulated import load_model

    if command.urdf is not None and command.mjcf is not None:
        raise ValueError("give one of --urdf and --mjcf")
    path = command.urdf if command.urdf is not None else command.mjcf
    if path is not None:
        if command.urdf is not None and path.suffix.lower() != ".urdf":
            raise ValueError(f"--urdf {path}: expected a .urdf file")
        if command.mjcf is not None and path.suffix.lower() not in (".xml", ".mjcf"):
            raise ValueError(f"--mjcf {path}: expected an .xml or .mjcf file")
        model = load_model(path, scale=command.scale)
        if command.joint is not None:
            return model, model.part_index(command.joint)
        if not 0 <= command.door < len(model.parts):
            raise ValueError(f"{path} has parts 0..{len(model.parts) - 1}, not {command.door}")
        return model, command.door
    if command.joint is not None:
        raise ValueError("--joint needs --urdf or --mjcf")
    objects.check_scene_object(command.object, command.door, "--object")
    if command.object == objects.CABINET:
        return objects.ambiguous_cabinet(), command.door
    return objects.random_object(command.seed, command.object), 0


def parse_click(text: str) -> tuple[float, float]:
    """'U,V' -> (u, v) [px]; ValueError saying the form otherwise."""
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--click must be 'U,V' (two numbers, pixels), got {text!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"--click must be a finite pixel, got {text!r}")
    return u, v


def open_one(command: Open) -> int:
    """``open``: the one headless trial (``app.server --headless`` comes here too). Exit 0 on success, 1 when the
    trial failed (a controller failure is a failure whatever the part's final opening), 2 on bad input."""
    from pipeline.control.states import Failure
    from pipeline.recording.episode import DiskSpaceError
    from sim.trial import TrialConfig, log_lines, run_trial

    try:
        model, index = choose_part(command)
        click_uv = parse_click(command.click) if command.click is not None else None
        config = TrialConfig(prior=command.prior, runs_dir=command.runs_dir, segmenter=command.segmenter,
                             weights=command.weights, base=command.base)  # fmt: skip
        if command.prior == "network":  # a missing or damaged weights file is said at once, not after the set-up
            from pipeline.perception.flow import WEIGHTS, load_weights

            load_weights(command.weights if command.weights is not None else WEIGHTS)
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    try:
        outcome = run_trial(model, index, command.seed, config=config, click_uv=click_uv)
    except DiskSpaceError as err:  # refused before anything moved: the runs directory's disk is nearly full
        print(err, file=sys.stderr)
        return 2
    result = outcome.result
    lines = log_lines(result.log)
    print(lines[0])
    for i, line in enumerate(lines[1:]):
        if i % max(1, command.every) == 0 or i == len(lines) - 2:
            print(line)
    print(
        f"\n{outcome.describe()} (seed {command.seed})\n"
        f"closed to {outcome.closed_to:.3f}; force factors {result.force_factors}, re-grasps {result.regrasps}, "
        f"largest wrist force {result.max_force:.1f} N; "
        f"final estimate {result.estimate.joint_type if result.estimate else '-'} "
        f"(true {outcome.true_joint_type}), axis error {outcome.axis_error_deg:.2f} deg; "
        f"time to open {result.time_to_open or float('nan'):.1f} s of {result.duration:.1f} s robot time"
    )
    print(json.dumps(outcome_figures(outcome)))
    if result.failure is Failure.CLICK_REFUSED:  # nothing moved: the click was bad input
        return 2
    return 0 if outcome.success else 1


def outcome_figures(outcome) -> dict:
    """A trial's outcome as the JSON object ``open`` prints last (finite floats, or null)."""
    result = outcome.result

    def number(x):
        return None if x is None or not math.isfinite(x) else round(float(x), 4)

    return {
        "object": outcome.object_name, "part": outcome.part_name, "seed": outcome.seed, "success": outcome.success,
        "opened": number(outcome.opened_fraction), "opened_despite_failure": outcome.opened_despite_failure,
        "joint_type": result.estimate.joint_type if result.estimate else None,
        "true_joint_type": outcome.true_joint_type, "axis_error_deg": number(outcome.axis_error_deg),
        "max_force": number(result.max_force), "force_factors": result.force_factors, "regrasps": result.regrasps,
        "reason": result.reason, "failure": result.failure.name if result.failure else None,
    }  # fmt: skip


def list_runs(command: Episodes) -> int:
    from pipeline.recording.episode import list_episodes

    if not command.runs_dir.is_dir():
        print(f"no runs directory {command.runs_dir}: no trials recorded yet", file=sys.stderr)
        return 0
    for info in list_episodes(command.runs_dir):
        print(f"{info.outcome:>11}  {info.events:6d} events  {info.path}  {info.reason}")
    return 0


def replay_one(command: Replay) -> int:
    from pipeline.recording.episode import read_episode, replay

    try:
        report = replay(read_episode(command.episode))
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    verdict = "reproduced" if report.reproduced else "NOT reproduced"
    print(f"{command.episode}: {report.solves} estimates replayed, {verdict}; largest differences: twist "
          f"{report.max_twist_difference:.3g}, covariance {report.max_covariance_difference:.3g}; joint types "
          f"{'agree' if report.joint_types_agree else 'differ'}")  # fmt: skip
    return 0 if report.reproduced else 1


def export_one(command: Export) -> int:
    from pipeline.recording.episode import EPISODE_SUFFIX
    from pipeline.recording.mcap_export import export_mcap

    name = command.episode.name.removesuffix(EPISODE_SUFFIX).removesuffix(".jsonl")
    mcap = command.mcap if command.mcap is not None or command.rrd is not None else command.episode.with_name(
        name + ".mcap")  # fmt: skip
    try:
        if mcap is not None:
            summary = export_mcap(command.episode, mcap)
            counts = ", ".join(f"{topic} {n}" for topic, n in sorted(summary.messages.items()))
            print(f"{mcap}: {sum(summary.messages.values())} messages over {summary.duration_s:.1f} s of "
                  f"{summary.clock} time ({counts})")  # fmt: skip
        if command.rrd is not None:
            from app.rerun_view import export_rrd

            rrd = export_rrd(command.episode, command.rrd)
            print(f"{rrd.path}: {rrd.events} events, {rrd.frames} camera frames over {rrd.duration_s:.1f} s of "
                  "robot time")  # fmt: skip
    except (ValueError, OSError) as err:
        print(err, file=sys.stderr)
        return 2
    return 0


def diff_two(command: Diff) -> int:
    from pipeline.recording.episode import episode_difference, read_episode

    try:
        first, second = read_episode(command.first), read_episode(command.second)
    except (ValueError, OSError) as err:
        print(err, file=sys.stderr)
        return 2
    difference = episode_difference(first, second)
    if difference is None:
        print(f"the same, wall-clock times aside: {len(first.events)} events")
        return 0
    print(f"they differ at {difference}")
    return 1


COMMANDS = {"open": Open, "episodes": Episodes, "replay": Replay, "export": Export, "diff": Diff}


def entry() -> None:
    """The ``ajar`` console script: ``ajar open|episodes|replay|export|diff ...`` is ``python -m app.cli ...``."""
    sys.exit(main(tyro.extras.subcommand_cli_from_dict(COMMANDS, prog="ajar")))


if __name__ == "__main__":
    entry()
