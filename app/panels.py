"""The operator's side panel (viser GUI), docked right of the view: the state banner (a large coloured state and one
line saying what the robot is doing, for an operator or a kiosk visitor), Stop, Close and the view toggle, then tabs --
Trial (the twist components over time with their 3-sigma bands, the paper's estimation figure; the wrist force
against its limit; the configuration theta; all on the trial's time axis), Scene and Episodes.

The banner and the status table are HTML with an element id per field (``ajar-phase``, ``ajar-joint``, ...) so a
browser test finds them by id (viser's text labels are not linked to their inputs); their look is static/ajar.css.
Called from the app's pusher thread and viser's callback threads; the series are guarded by a lock.
"""

from __future__ import annotations

import html
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot as uplot

from pipeline.control.controller import StepRecord
from pipeline.recording.episode import EpisodeInfo
from sim import objects
from sim.cell import CABINET, DOOR_NAMES, SceneChoice

TWIST_NAMES = ("v_x", "v_y", "v_z", "ω_x", "ω_y", "ω_z")
TWIST_PLOTS = (("ξ: v in the grasp frame B, x y z [m per unit θ] ± 3σ", TWIST_NAMES[:3]),
               ("ξ: ω in the grasp frame B, x y z [rad per unit θ] ± 3σ", TWIST_NAMES[3:]))  # fmt: skip
AXIS_COLOURS = ("220,50,50", "30,160,60", "40,90,230")
"""x, y, z as RGB triples (for rgba())."""
PLOT_HEIGHT = 88
"""[px] each plot's height: the four of them and the banner fit a 850 px high window."""
VIEW_MODES = ("Camera", "3-D")
VIEW_KEY = "C"
"""The key that switches a browser between the robot's camera view and the free 3-D view."""
STOP_KEY = "space"
"""The key that presses Stop in every browser (viser's command hotkeys)."""
SEED_MAX = 1_000_000
"""The largest seed the panel takes (the server refuses any other, app.gate)."""
STATUS_FIELDS = ("role", "scene", "state", "joint", "axis", "theta", "force", "factors", "solve", "outcome", "message")
"""The numbers under the plots (ids ajar-<name>; the state banner's is ajar-phase)."""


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
            self.t, self.twist, self.std, self.theta, self.threshold = (deque(maxlen=MAX_ESTIMATES) for _ in range(5))
            self.force_t, self.force = deque(maxlen=MAX_FORCE_SAMPLES), deque(maxlen=MAX_FORCE_SAMPLES)
            self.t0: float | None = None
            self.changed = True

    def add_record(self, record: StepRecord) -> None:
        with self._lock:
            self.t.append(record.time)
            self.twist.append(record.twist)
            self.std.append(record.band_std)
            self.theta.append(record.theta)
            self.threshold.append(record.force_threshold)  # the pull's threshold as adapted (pipeline.control.effort)
            self.changed = True

    def add_force(self, time: float, force: float) -> None:
        with self._lock:
            if self.t0 is None:
                return
            self.force_t.append(time - self.t0)
            self.force.append(force)
            self.changed = True

    def end(self) -> None:
        """The trial ended: the force series stops growing (the plots keep the trial until the next click)."""
        with self._lock:
            self.t0 = None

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
                    np.asarray(list(self.force)), np.asarray(list(self.threshold), dtype=np.float64))  # fmt: skip


@dataclass(frozen=True)
class Phase:
    """What the state banner says: a short state, its colour class (static/ajar.css), and one line for a person
    who has never seen the robot."""

    label: str
    tone: str
    """"idle", "busy", "moving", "learning", "done" or "failed"."""
    line: str


FORCE_FACTOR_SHOWN = 4.0
"""[s] robot time the banner says "blocked -> force factor" after a force factor joins the graph."""


def describe_phase(state: str, record: StepRecord | None = None, since_force_factor: float = math.inf,
                   summary=None, door: str | None = None) -> Phase:  # fmt: skip
    """The banner for the cell's ``state`` (Cell.state); ``record``: the trial's newest estimate (None before
    the first); ``since_force_factor`` [s]: robot time since the newest force factor; ``summary``: the ended trial's
    sim.trial.TrialOutcome, for its outcome; ``door``: the kiosk's "door 2 of 4, ..." that leads each line."""
    phase = _phase(state, record, since_force_factor, summary)
    if door is None or phase.tone == "idle":
        return phase
    return Phase(phase.label, phase.tone, f"{door}: {phase.line}")


def _phase(state: str, record: StepRecord | None, since_force_factor: float, summary) -> Phase:
    joint = None if record is None else ("hinge" if record.joint_type == "revolute" else "slide")
    guess = f"its estimate: a {joint}" if joint else "vision predicts how it moves"
    if state == "pull" and since_force_factor < FORCE_FACTOR_SHOWN:
        return Phase("blocked → force factor", "learning",
                     f"The part did not move that way: the robot learns from the push back -- now it guesses a {joint}"
                     if joint else "The part did not move that way: the robot learns from the push back.")  # fmt: skip
    table = {
        "idle": Phase("idle", "idle", "Click a handle on the camera image: the robot opens what you clicked."),
        "stopped": Phase("stopped", "failed", "Stopped by the operator: the arm holds where it is."),
        "loading": Phase("loading", "busy", "Loading the scene: the object closed, the arm parked."),
        "parking": Phase("parking", "busy", "The arm goes back to its parked pose."),
        "segmenting": Phase("segmenting", "busy", "Finding the clicked part and predicting from vision how it moves."),
        "approach": Phase("approaching", "moving", f"The arm reaches for the handle (pink dot); {guess}."),
        "grasp": Phase("grasping", "moving", "The fingers close on the handle."),
        "pull": Phase("pulling", "moving", f"Pulling, and re-estimating from the hand's motion; {guess}."),
        "regrasp": Phase(
            "slip → re-grasp",
            "learning",
            "The handle slipped out of the hand: it takes hold again where the estimate puts the handle.",
        ),
        "hold": Phase("holding open", "done", "Held open: press Close to close it."),
        "close": Phase("closing", "moving", "Closing it again along the estimate."),
        "release": Phase("letting go", "moving", "The fingers open and the arm backs off."),
        "succeeded": Phase("done", "done", f"Opened{'' if joint is None else ' -- it was a ' + joint}."),
        "failed": Phase("failed", "failed", "The trial failed."),
    }
    phase = table.get(state, Phase(state, "busy", ""))
    if summary is not None and state in ("succeeded", "failed", "idle", "parking"):
        r = summary.result
        ok = summary.success
        kind = "" if r.estimate is None else f" as a {'hinge' if r.estimate.joint_type == 'revolute' else 'slide'}"
        phase = Phase("done" if ok else "failed", "done" if ok else "failed",
                      f"{summary.part_name}: {summary.opened_text()}{kind}"
                      + ("" if ok else f" -- {r.reason}") + ".")  # fmt: skip
    return phase


class Panels:
    """The GUI elements. Callbacks are attached by the app (app.server).

    Layout (docked to the right of the 3-D view, which shows the camera by default): the state banner, Stop, Close
    and the view toggle, always in view; below them three tabs -- Trial (the plots and the numbers), Scene (what to
    load, the demo, taking control) and Episodes."""

    def __init__(self, server: viser.ViserServer, extra_scenes: list[SceneChoice] = (), kiosk: bool = False,
                 max_force: float = 60.0) -> None:  # fmt: skip
        gui = server.gui
        self.kiosk = kiosk
        self.max_force = max_force
        """[N] the wrist-force limit the force plot shows."""
        self.options = scene_options(extra_scenes)
        self.banner = gui.add_html(self._banner_html(describe_phase("idle"), None))
        self.age = gui.add_html('<div id="ajar-age" class="ajar-age">stream: -</div>')  # static/ajar.js fills it
        self.stop = gui.add_button("Stop (space)", color="red", hint="The arm halts at once and holds; the "
                                   "space bar does the same, from any browser")  # fmt: skip
        self.close = gui.add_button("Close", hint="End the opening and close the part")
        self.view_mode = gui.add_button_group("View (C)", VIEW_MODES)
        self.stop_key = gui.add_command("Stop the arm", description="The arm halts at once and holds",
                                        hotkey=STOP_KEY)  # fmt: skip
        self.view_key = gui.add_command("Camera / 3-D view", description="Switch this browser between the robot's "
                                        "camera and the free 3-D view", hotkey=VIEW_KEY)  # fmt: skip
        x = np.zeros(1)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Trial"):
            self.twist_plots = [self._twist_plot(gui, part, names, x) for part, names in TWIST_PLOTS]
            self.force_plot = gui.add_uplot(
                (x, x, x, x),
                (uplot.Series(label="t [s]"), uplot.Series(label="|F| [N]", stroke="#f0a000", width=2),
                 uplot.Series(label="limit", stroke="#d03030", dash=(6, 4), width=1),
                 uplot.Series(label="pull threshold", stroke="#3070d0", width=1)),
                scales={"x": uplot.Scale(time=False)}, title="wrist force [N], pull threshold (blue), limit",
                height=PLOT_HEIGHT,
                legend=uplot.Legend(show=False),
            )  # fmt: skip
            self.theta_plot = gui.add_uplot(
                (x, x), (uplot.Series(label="t [s]"), uplot.Series(label="θ", stroke="#20a060", width=2)),
                scales={"x": uplot.Scale(time=False)}, title="θ [rad (hinge) or m (slide)]", height=PLOT_HEIGHT,
                legend=uplot.Legend(show=False),
            )  # fmt: skip
            self.status = gui.add_html(self._status_html({}))
        with tabs.add_tab("Scene"):
            self.scene = gui.add_dropdown("Scene", tuple(self.options), initial_value=next(iter(self.options)))
            self.seed = gui.add_number("Seed", 0, min=0, max=SEED_MAX, step=1)
            self.reset = gui.add_button("Reset", hint="Load the scene afresh: the object closed, the arm parked")
            self.click_target = gui.add_button("Click the scene's handle", hint="A scripted click on its handle")
            self.hold = gui.add_checkbox("Hold open until Close", False)
            self.auto = gui.add_checkbox("Auto-demo (kiosk)", kiosk, hint="Opens the four doors in turn, forever")
            self.take = gui.add_button("Take control", hint="Become the operator; the others watch")
            gui.add_markdown(
                "Click a handle on the camera image (or, in the 3-D view, on the point cloud) to open it. On the "
                "image: the clicked part (pink outline), the predicted flow (arrows, green sure, red unsure), the "
                "grasp point, the estimated hinge (blue) or slide (green) with its 3σ bounds (thin)."
            )
        with tabs.add_tab("Episodes"):
            self.episodes = gui.add_html(self._episodes_html([]))
            self.episode_pick = gui.add_dropdown("Episode", ("-",), initial_value="-")
            self.replay = gui.add_button("Replay estimator", hint="Re-run the estimator on the episode's recorded "
                                         "measurements and compare with its recorded estimates")  # fmt: skip
            self.replay_result = gui.add_html('<div id="ajar-replay"></div>')
        self._fields: dict[str, str] = {}
        self._phase: Phase | None = None
        self._banner_sent = 0.0
        self.episode_paths: dict[str, object] = {}
        """Episode dropdown label -> its file."""

    @staticmethod
    def _twist_plot(gui, part: str, names: tuple[str, ...], x: np.ndarray):
        series, bands = [uplot.Series(label="t [s]")], []
        for i, (name, colour) in enumerate(zip(names, AXIS_COLOURS, strict=True)):
            series += [uplot.Series(label=f"{name} -3σ", stroke=f"rgba({colour},0.35)", width=1),
                       uplot.Series(label=name, stroke=f"rgb({colour})", width=2),
                       uplot.Series(label=f"{name} +3σ", stroke=f"rgba({colour},0.35)", width=1)]  # fmt: skip
            bands.append(uplot.Band(series=(3 * i + 3, 3 * i + 1), fill=f"rgba({colour},0.12)"))
        return gui.add_uplot(
            tuple(x for _ in series), tuple(series), bands=tuple(bands), scales={"x": uplot.Scale(time=False)},
            legend=uplot.Legend(show=False), title=part, height=PLOT_HEIGHT,
        )  # fmt: skip

    def register(self, gate) -> None:
        """Tell the gate (app.gate.GuiGate) what each control accepts: whatever a page sends, only these values of
        these controls reach the app."""
        for button in (self.reset, self.click_target, self.close, self.replay):
            gate.button(button)
        gate.button(self.stop, anyone=True)  # anyone may stop the arm
        gate.button(self.take, anyone=True)  # the token decides (app.server)
        for dropdown in (self.scene, self.episode_pick):
            gate.choice(dropdown)
        gate.choice(self.view_mode, anyone=True)  # each browser picks its own view
        gate.integer(self.seed, 0, SEED_MAX)
        gate.checkbox(self.hold)
        gate.checkbox(self.auto)

    # ------------------------------------------------------------------------------------------------ status
    def set_status(self, **fields: str) -> None:
        """Update some status fields (the rest keep their value)."""
        self._fields.update({k: str(v) for k, v in fields.items()})
        self.status.content = self._status_html(self._fields)

    def show_phase(self, phase: Phase, frame_time: float | None, min_period: float = 0.2) -> None:
        """The banner: ``phase`` at once when it changed, else at most every ``min_period`` [s] (it carries
        ``frame_time``, the wall time [s since the epoch] of the newest camera frame, for the stream's age)."""
        now = time.monotonic()
        if phase == self._phase and now - self._banner_sent < min_period:
            return
        self._phase, self._banner_sent = phase, now
        self.banner.content = self._banner_html(phase, frame_time)

    def _banner_html(self, phase: Phase, frame_time: float | None) -> str:
        frame = "" if frame_time is None else f' data-frame="{frame_time:.3f}"'
        kiosk = " ajar-kiosk" if self.kiosk else ""
        return (f'<div id="ajar-banner" class="ajar-banner ajar-{phase.tone}{kiosk}"{frame}>'
                f'<div id="ajar-phase" class="ajar-phase">{html.escape(phase.label)}</div>'
                f'<div id="ajar-line" class="ajar-line">{html.escape(phase.line)}</div></div>')  # fmt: skip

    @staticmethod
    def _status_html(fields: dict[str, str]) -> str:
        rows = "".join(
            f'<tr><td class="ajar-key">{name}</td><td id="ajar-{name}">{html.escape(fields.get(name, "-"))}</td></tr>'
            for name in STATUS_FIELDS
        )
        return f'<table id="ajar-status" class="ajar-status">{rows}</table>'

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
        """Every plot on one time axis: [0, the trial's latest time] [s since the click]."""
        t, twist, std, theta, force_t, force, threshold = series.arrays()
        t_end = max(t[-1] if len(t) else 0.0, force_t[-1] if len(force_t) else 0.0, 1.0)
        x_scale = {"x": uplot.Scale(time=False, auto=False, range=(0.0, float(t_end)))}
        if len(t) >= 2:
            for k, plot in enumerate(self.twist_plots):
                data = [t]
                for i in range(3 * k, 3 * k + 3):
                    data += [twist[:, i] - 3 * std[:, i], twist[:, i], twist[:, i] + 3 * std[:, i]]
                plot.data = tuple(data)
                plot.scales = x_scale
            self.theta_plot.data = (t, theta)
            self.theta_plot.scales = x_scale
        if len(force_t) >= 2:
            self.force_plot.data = (force_t, force, np.full(len(force_t), self.max_force),
                                    _held(t, threshold, force_t, self.max_force))  # fmt: skip
            self.force_plot.scales = x_scale


def _held(t: np.ndarray, values: np.ndarray, at: np.ndarray, default: float) -> np.ndarray:
    """(len(at),) the last finite one of ``values`` (at times ``t``, sorted) at or before each time of ``at``: a value
    held until the next; before the first, the first; ``default`` with none (the plot takes no NaN)."""
    keep = np.isfinite(values)
    t, values = t[keep], values[keep]
    if len(t) == 0:
        return np.full(len(at), float(default))
    index = np.searchsorted(t, at, side="right") - 1
    return values[np.clip(index, 0, None)]
