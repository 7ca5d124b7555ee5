"""Reliability benchmark: the ambiguous cabinet with a slipping grip, and episodes across a killed server.

1. Slip: ``trials`` cabinet trials (the four doors in turn, seeds 0, 1, ...) with the grip's strength limited to
   ``hold_force`` newtons (sim.faults: above it the fingers slide along the handle and, 1.5 cm later, let go),
   while the pull regulates up to 20 N -- so every trial slips, at a blocked pull or at the part's stop. Success =
   opened >= 90 % of the range. Also the largest wrist force of any trial against the configured maximum, and
   whether each recorded episode replays to its estimates.
2. Killed server: ``kills`` times, the headless app (``python -m app.server --headless --handle D``) is started,
   and once it logs the episode it records, killed with SIGKILL a random 0.5-4 s later (mid-trial: the headless
   trial runs faster than real time, 5-15 s; one that already ended is not killed, and counted); then the server
   runs once more to the end in the same runs directory ("restart"), and the episodes are counted: an episode is
   lost if its file is gone or unreadable. The interrupted ones must still replay.

Run from the repo root:  .venv/bin/python -m bench.faults [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/faults.md and faults_rows.json.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name

RESULTS = Path(__file__).parent / "results"
ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Args:
    trials: int = 20
    """Slip trials (cabinet doors in turn)."""
    hold_force: float = 12.0
    """[N] the grip's strength (the pull regulates up to ControllerConfig.force_threshold = 20 N)."""
    kills: int = 5
    """Server processes killed mid-trial."""
    workers: int = 2
    """Parallel simulation processes for the slip trials."""
    quick: bool = False
    """4 slip trials, 2 kills."""


def slip_trial(job: tuple[int, int, float, str]) -> dict:
    """One cabinet trial with the grip limited; the row, with the episode's replay verdict."""
    from pipeline.control.controller import ControllerConfig
    from pipeline.recording.episode import list_episodes, read_episode, replay
    from sim import objects
    from sim.faults import FaultConfig
    from sim.trial import TrialConfig, run_trial

    door, seed, hold, runs = job
    runs_dir = Path(runs) / f"door{door}-seed{seed}"
    config = TrialConfig(faults=FaultConfig(grasp_hold_force=hold), runs_dir=runs_dir)
    start = time.perf_counter()
    outcome = run_trial(objects.ambiguous_cabinet(), door, seed, config=config)
    r = outcome.result
    report = replay(read_episode(list_episodes(runs_dir)[0].path))
    return {
        "door": door, "seed": seed, "part": outcome.part_name, "success": outcome.success,
        "opened_despite_failure": outcome.opened_despite_failure,
        "opened": outcome.opened_fraction, "state": r.state.value, "reason": r.reason, "slips": r.slips,
        "regrasps": r.regrasps, "max_force": r.max_force, "force_limit": ControllerConfig().max_force,
        "axis_error_deg": outcome.axis_error_deg, "replay_reproduced": report.reproduced,
        "wall_s": time.perf_counter() - start,
    }  # fmt: skip


def kill_mid_trial(runs_dir: Path, door: int, seed: int, delay: float) -> dict:
    """Start the headless server on ``door``, wait for its episode to start, kill -9 it ``delay`` s later."""
    command = [sys.executable, "-m", "app.server", "--headless", "--handle", str(door), "--seed", str(seed),
               "--runs-dir", str(runs_dir)]  # fmt: skip
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    started: list[str] = []
    seen = threading.Event()

    def read_log() -> None:
        for line in process.stderr:
            match = re.search(r"recording episode (\S+)", line)
            if match and not started:
                started.append(match.group(1))
                seen.set()

    reader = threading.Thread(target=read_log, daemon=True)
    reader.start()
    if not seen.wait(timeout=180):
        process.kill()
        raise RuntimeError(f"the server (door {door}) never started an episode")
    time.sleep(delay)
    alive = process.poll() is None
    if alive:
        os.kill(process.pid, signal.SIGKILL)
    process.wait(10)
    return {"door": door, "seed": seed, "episode": started[0], "delay_s": delay, "killed_mid_trial": alive}


def main(args: Args) -> dict:
    from pipeline.recording.episode import list_episodes, read_episode, replay

    n_trials, n_kills = (4, 2) if args.quick else (args.trials, args.kills)
    name = results_name("faults", args.quick)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ajar-faults-") as tmp:
        jobs = [(k % 4, k // 4, args.hold_force, tmp) for k in range(n_trials)]
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            rows = list(tqdm(pool.imap(slip_trial, jobs), total=len(jobs), desc="slip trials", file=sys.stderr))
        RESULTS.mkdir(exist_ok=True)  # raw rows as soon as there are some: a later failure must not lose them
        (RESULTS / f"{name}_rows.json").write_text(json.dumps({"slip": rows}, indent=1, default=str))
        runs_dir = Path(tmp) / "server-runs"
        rng = np.random.default_rng(0)
        kills = []
        for k in tqdm(range(n_kills), desc="kill -9 mid-trial", file=sys.stderr):
            kills.append(kill_mid_trial(runs_dir, k % 4, k, float(rng.uniform(0.5, 4.0))))
        restart = subprocess.run([sys.executable, "-m", "app.server", "--headless", "--handle", "2", "--runs-dir",
                                  str(runs_dir)], cwd=ROOT, capture_output=True, text=True, timeout=600)  # fmt: skip
        listed = {info.path.resolve(): info for info in list_episodes(runs_dir)}
        for kill in kills:
            path = Path(kill["episode"]).resolve()
            info = listed.get(path)
            kill["found"] = info is not None and info.outcome != "damaged"
            kill["outcome"] = None if info is None else info.outcome
            if kill["found"]:
                ep = read_episode(path)
                kill["events"], kill["torn_last_line"] = len(ep.events), ep.torn
                kill["replay_reproduced"] = replay(ep).reproduced
    wall = time.perf_counter() - start
    RESULTS.mkdir(exist_ok=True)  # raw rows first: a report that fails to render must not lose the run
    (RESULTS / f"{name}_rows.json").write_text(json.dumps({"slip": rows, "kills": kills}, indent=1, default=str))
    limit = rows[0]["force_limit"]
    max_force = max(r["max_force"] for r in rows)
    summary = {
        "slip_trials": len(rows),
        "slip_success_rate": float(np.mean([r["success"] for r in rows])),
        "slip_completed_rate": float(np.mean([r["state"] == "succeeded" for r in rows])),
        "slips_median": float(np.median([r["slips"] for r in rows])),
        "slip_axis_error_deg_median": float(np.median([r["axis_error_deg"] for r in rows if r["success"]] or [np.nan])),
        "max_force_n": max_force,
        "force_limit_n": limit,
        "force_over_limit_n": max(0.0, max_force - limit),
        "slip_episodes_replayed": float(np.mean([r["replay_reproduced"] for r in rows])),
        "episodes_started": len(kills),
        "episodes_lost": sum(not k["found"] for k in kills),
        "killed_mid_trial": sum(k["killed_mid_trial"] for k in kills),
        "interrupted_replayed": sum(bool(k.get("replay_reproduced")) for k in kills),
        "restart_exit_code": restart.returncode,
        "wall_s": wall,
    }
    _write_markdown(rows, kills, summary, args, name)
    print(json.dumps(summary))
    return summary


def _write_markdown(rows: list[dict], kills: list[dict], summary: dict, args: Args, name: str) -> None:
    from sim.trial import SUCCESS_RULE

    lines = [
        "# bench.faults: a slipping grip, and episodes across a killed server",
        "",
        f"Command: `.venv/bin/python -m bench.faults{' --quick' if args.quick else ''}`. Grip strength "
        f"{args.hold_force:.0f} N (the pull regulates up to 20 N); " + SUCCESS_RULE + ".",
        "",
        "| door | seed | opened | slips | re-grasps | max force [N] | axis error [deg] | ended | replayed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['door']} {r['part']} | {r['seed']} | {100 * r['opened']:.0f} % | {r['slips']} | {r['regrasps']} | "
            f"{r['max_force']:.1f} | {r['axis_error_deg']:.1f} | {r['state']}: {r['reason']} | "
            f"{'yes' if r['replay_reproduced'] else 'NO'} |"
        )
    lines += ["", "Killed mid-trial (SIGKILL), then the server run once more in the same runs directory:", "",
              "| door | killed after [s] | still running when killed | found | outcome | events | replayed |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for k in kills:
        lines.append(
            f"| {k['door']} | {k['delay_s']:.1f} | {k['killed_mid_trial']} | {k['found']} | {k['outcome']} | "
            f"{k.get('events', '-')} | {k.get('replay_reproduced', '-')} |"
        )
    lines += ["", "Summary:", "", "```json", json.dumps(summary, indent=1), "```", ""]
    (RESULTS / f"{name}.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Args))
