"""The operator's side panel (viser GUI): status, controls, and the estimation plots -- each twist component over
time with its 3-sigma band (the paper's estimation figure), the wrist force and the configuration theta.

The status block is HTML with one element id per field (``ajar-state``, ``ajar-joint``, ...) so a browser test finds
them by id (viser's text labels are not linked to their inputs). Called from the app's pusher thread and viser's
callback threads; the series are guarded by a lock.
"""

from __future__ import annotations

import html
import threading
import time
from collections import deque

import numpy as np
import viser
import viser.uplot as uplot

from app.session import CABINET, DOOR_NAMES, SceneChoice
from pipeline.control.controller import StepRecord
from pipeline.recording.episode import EpisodeInfo
from sim import objects

TWIST_NAMES = ("v_x", "v_y", "v_z", "ω_x", "ω_y", "ω_z")
STOP_KEY = "space"
"""The key that presses Stop in every browser (viser's command hotkeys)."""
SEED_MAX = 1_000_000
"""The largest seed the panel takes (the server refuses any other, app.gate)."""
STATUS_FIELDS = ("role", "scene", "state", "joint", "axis", "theta", "force", "factors", "solve", "outcome", "message")


def scene_options(extra: list[SceneChoice] = ()) -> dict[str, SceneChoice]:
    """The scene picker's entries: each cabinet door scenario, each procedural family (seeded below it), then the
    ``extra`` scenes (outside models' parts)."""
    options = {SceneChoice(CABINET, 0, d).label(): SceneChoice(CABINET, 0, d) for d in range(len(DOOR_NAMES))}
    for family in sorted(objects.FAMILIES):
        options[family] = SceneChoice(family, 0, 0)
    for choice in extra:
        options[choice.label()] = choice
    return options


MAX_ESTIMATES = 2000
"""Estimates a trial's plots keep (the newest; a 90 s trial solves a few hundred times)."""
MAX_FORCE_SAMPLES = 3000
"""Wrist-force samples the plot keeps (200 s of the 15 Hz stream)."""


class Series:
    """The trial's time series for the plots (thread-safe), bounded: the newest MAX_ESTIMATES estimates and
    MAX_FORCE_SAMPLES force samples."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.clear()

    def clear(self) -> None:
        with self._lock:
            self.t, self.twist, self.std, self.theta = (deque(maxlen=MAX_ESTIMATES) for _ in range(4))
            self.force_t, self.force = deque(maxlen=MAX_FORCE_SAMPLES), deque(maxlen=MAX_FORCE_SAMPLES)
            self.t0: float | None = None
            self.changed = True

    def add_record(self, record: StepRecord) -> None:
        with self._lock:
            self.t.append(record.time)
            self.twist.append(record.twist)
            self.std.append(record.band_std)
            self.theta.append(record.theta)
            self.changed = True

    def add_force(self, time: float, force: float) -> None:
        with self._lock:
            if self.t0 is None:
                return
            self.force_t.append(time - self.t0)
            self.force.append(force)
            self.changed = True

    def start(self, time: float) -> None:
        """A trial started at robot time ``time`` [s] (the force series is relative to it)."""
        self.clear()
        with self._lock:
            self.t0 = time

    def arrays(self):
        with self._lock:
            self.changed = False
            t = np.asarray(list(self.t), dtype=np.float64)
            twist = np.asarray(list(self.twist), dtype=np.float64).reshape(-1, 6)
            std = np.asarray(list(self.std), dtype=np.float64).reshape(-1, 6)
            return (t, twist, std, np.asarray(list(self.theta)), np.asarray(list(self.force_t)),
                    np.asarray(list(self.force)))  # fmt: skip


class Panels:
    """The GUI elements. Callbacks are attached by the app (app.server)."""

    def __init__(self, server: viser.ViserServer, extra_scenes: list[SceneChoice] = ()) -> None:
        gui = server.gui
        self.options = scene_options(extra_scenes)
        gui.add_markdown(
            "**Ajar** -- click a handle on the camera image (or on the point cloud) to open it. "
            "The blue line is the estimated hinge (green: sliding direction), thin lines its 3σ bounds."
        )
        self.status = gui.add_html(self._status_html({}))
        with gui.add_folder("Controls"):
            self.scene = gui.add_dropdown("Scene", tuple(self.options), initial_value=next(iter(self.options)))
            self.seed = gui.add_number("Seed", 0, min=0, max=SEED_MAX, step=1)
            self.reset = gui.add_button("Reset", hint="Load the scene afresh: the object closed, the arm parked")
            self.click_target = gui.add_button("Click the scene's handle", hint="A scripted click on its handle")
            self.stop = gui.add_button("Stop (space)", color="red", hint="The arm halts at once and holds; the "
                                       "space bar does the same, from any browser")  # fmt: skip
            self.close = gui.add_button("Close", hint="End the opening and close the part")
            self.hold = gui.add_checkbox("Hold open until Close", False)
            self.auto = gui.add_checkbox("Auto-demo (kiosk)", False, hint="Opens the four doors in turn, forever")
            self.take = gui.add_button("Take control", hint="Become the operator; the others watch")
        self.stop_key = gui.add_command("Stop the arm", description="The arm halts at once and holds",
                                        hotkey=STOP_KEY)  # fmt: skip
        x = np.zeros(1)
        with gui.add_folder("Estimate ξ (3σ band)"):
            self.twist_plots = [
                gui.add_uplot(
                    (x, x, x, x),
                    (
                        uplot.Series(label="t [s]"),
                        uplot.Series(label="-3σ", stroke="rgba(80,120,255,0.3)"),
                        uplot.Series(label=name, stroke="#1e6eff", width=2),
                        uplot.Series(label="+3σ", stroke="rgba(80,120,255,0.3)"),
                    ),
                    bands=(uplot.Band(series=(3, 1), fill="rgba(80,120,255,0.15)"),),
                    scales={"x": uplot.Scale(time=False)},
                    legend=uplot.Legend(show=False),
                    title=name,
                    aspect=2.5,
                )
                for name in TWIST_NAMES
            ]
        with gui.add_folder("Wrist force and θ"):
            self.force_plot = gui.add_uplot(
                (x, x), (uplot.Series(label="t [s]"), uplot.Series(label="|F| [N]", stroke="#f0a000", width=2)),
                scales={"x": uplot.Scale(time=False)}, title="wrist force [N]", aspect=2.5,
            )  # fmt: skip
            self.theta_plot = gui.add_uplot(
                (x, x), (uplot.Series(label="t [s]"), uplot.Series(label="θ", stroke="#20a060", width=2)),
                scales={"x": uplot.Scale(time=False)}, title="θ [rad or m]", aspect=2.5,
            )  # fmt: skip
        with gui.add_folder("Episodes", expand_by_default=False):
            self.episodes = gui.add_html(self._episodes_html([]))
            self.episode_pick = gui.add_dropdown("Episode", ("-",), initial_value="-")
            self.replay = gui.add_button("Replay estimator", hint="Re-run the estimator on the episode's recorded "
                                         "measurements and compare with its recorded estimates")  # fmt: skip
            self.replay_result = gui.add_html('<div id="ajar-replay"></div>')
        self._fields: dict[str, str] = {}
        self.episode_paths: dict[str, object] = {}
        """Episode dropdown label -> its file."""

    def register(self, gate) -> None:
        """Tell the gate (app.gate.GuiGate) what each control accepts: whatever a page sends, only these values of
        these controls reach the app."""
        for button in (self.reset, self.click_target, self.close, self.replay):
            gate.button(button)
        gate.button(self.stop, anyone=True)  # anyone may stop the arm
        gate.button(self.take, anyone=True)  # the token decides (app.server)
        for dropdown in (self.scene, self.episode_pick):
            gate.choice(dropdown)
        gate.integer(self.seed, 0, SEED_MAX)
        gate.checkbox(self.hold)
        gate.checkbox(self.auto)

    # ------------------------------------------------------------------------------------------------ status
    def set_status(self, **fields: str) -> None:
        """Update some status fields (the rest keep their value)."""
        self._fields.update({k: str(v) for k, v in fields.items()})
        self.status.content = self._status_html(self._fields)

    @staticmethod
    def _status_html(fields: dict[str, str]) -> str:
        rows = "".join(
            f'<tr><td style="opacity:0.6;padding-right:8px">{name}</td>'
            f'<td id="ajar-{name}">{html.escape(fields.get(name, "-"))}</td></tr>'
            for name in STATUS_FIELDS
        )
        return f'<table id="ajar-status" style="font-size:0.85em;font-family:monospace">{rows}</table>'

    def show_record(self, record: StepRecord) -> None:
        axis = record.axis_direction_world  # rotation axis, or sliding direction
        self.set_status(
            state=record.state.value,
            joint=record.joint_type,
            axis=" ".join(f"{a:+.3f}" for a in axis),
            theta=f"{record.theta:.3f}",
            factors=f"{record.kinematic_measurements} kinematic, {record.force_factors} force",
            solve=f"{record.solve_ms:.1f} ms",
        )

    # ------------------------------------------------------------------------------------------------ episodes
    def show_episodes(self, infos: list[EpisodeInfo], shown: int = 12) -> None:
        """The newest ``shown`` episodes in the table and the dropdown."""
        infos = infos[:shown]
        self.episodes.content = self._episodes_html(infos)
        self.episode_paths = {f"{time.strftime('%H:%M:%S', time.localtime(i.started))} {i.label} ({i.outcome})": i.path
                              for i in infos}  # fmt: skip
        options = tuple(self.episode_paths) or ("-",)
        self.episode_pick.options = options
        if self.episode_pick.value not in options:
            self.episode_pick.value = options[0]

    def show_replay(self, text: str) -> None:
        self.replay_result.content = f'<div id="ajar-replay" style="font-size:0.85em">{html.escape(text)}</div>'

    @staticmethod
    def _episodes_html(infos: list[EpisodeInfo]) -> str:
        rows = "".join(
            f"<tr><td>{time.strftime('%m-%d %H:%M:%S', time.localtime(i.started))}</td><td>{html.escape(i.label)}</td>"
            f'<td title="{html.escape(i.reason)}">{i.outcome}</td><td>{i.events}</td></tr>'
            for i in infos
        )
        return (
            '<table id="ajar-episodes" style="font-size:0.8em;font-family:monospace">'
            "<tr><th>started</th><th>trial</th><th>outcome</th><th>events</th></tr>" + (rows or
            '<tr><td colspan="4">no episodes yet</td></tr>') + "</table>"
        )  # fmt: skip

    # ------------------------------------------------------------------------------------------------ plots
    def show_series(self, series: Series) -> None:
        t, twist, std, theta, force_t, force = series.arrays()
        if len(t) >= 2:
            for i, plot in enumerate(self.twist_plots):
                plot.data = (t, twist[:, i] - 3 * std[:, i], twist[:, i], twist[:, i] + 3 * std[:, i])
            self.theta_plot.data = (t, theta)
        if len(force_t) >= 2:
            self.force_plot.data = (force_t, force)
