"""The operator app: a viser server that shows the robot's camera feed, point cloud, the robot and the object, takes
the operator's click on a handle, and streams the trial -- the estimated joint with its 3-sigma bounds, the flow
prediction, the wrist force -- to every connected browser.

    .venv/bin/python -m app.server                          # the ambiguous cabinet; open the printed URL
    .venv/bin/python -m app.server --kiosk                  # auto-demo: the four doors in turn, forever
    .venv/bin/python -m app.server --headless --handle 3    # no browser: a scripted click on door 3's handle
    .venv/bin/python -m app.server --headless --click 412,300
    .venv/bin/python -m app.server --urdf my_cabinet.urdf [--joint door_hinge]   # a model of your own
    .venv/bin/python -m app.server --objects data/external  # every URDF / MJCF model under a folder in the picker

One browser is the operator: one that opened the operator URL the app prints at start (it carries the operator token,
random per start or set by --token). Any other browser watches the same trial: its clicks and controls are refused
with a note, Stop aside. Opening the operator URL, or pressing Take control in a browser that opened it, makes that
browser the operator and tells the previous one; when the operator leaves, no one operates until a browser with the
token comes. The app listens on 127.0.0.1 unless --host says otherwise, and opens its websocket only to pages it
served itself (app.origin; --allow-origin admits a proxy's). A browser that disconnects mid-trial changes nothing
for the trial.

The headless mode is the CLI's ``open`` (``app.cli``, the one headless trial: the same click segmentation, prior,
controller and scoring as a browser click) on the scene the arguments name, and exits with its outcome: 0 when the
trial succeeded (the controller succeeded and the part opened >= 90 % of its range), 1 when it did not, 2 when the
click or the arguments were refused.

Threads: viser's (callbacks), the cell's (SAPIEN, the controller; sim.cell), and this app's pusher, which
takes the latest events the cell emitted and updates the browser scene and panels at the stream rate, so a
slow browser never slows the robot.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import tyro
import viser.transforms as vtf

from app import network
from app.gate import GuiGate
from app.kiosk import AutoDemo
from app.operators import Operators
from app.origin import OriginGuard
from app.overlay import ImageOverlay
from app.panels import VIEW_MODES, Panels, Series, describe_phase
from app.scene_view import SceneView, ViewConfig, image_click_to_pixel, nearest_point_on_ray
from app.wire import wire_of
from pipeline.control.controller import StepRecord
from pipeline.control.mobile_base import T_world_root, mobile_iiwa_urdf
from pipeline.perception.click import ClickConfig
from pipeline.perception.prior import DEFAULT_PRIOR
from pipeline.perception.segment import DEFAULT_SEGMENTER, LEARNED_SEGMENTERS, SegmentationError
from pipeline.recording.episode import EpisodeIndex, read_episode, replay
from pipeline.robot_interface import RGBDFrame, project
from sim import native_memory, objects
from sim.cell import (
    CABINET,
    DOOR_NAMES,
    RUNS_KEEP,
    BusyError,
    Cell,
    CellConfig,
    CellEvent,
    EstimateUpdated,
    Message,
    SceneChoice,
    SceneLoaded,
    Snapshot,
    TrialEnded,
    model_choices,
)
from sim.trial import ClickAccepted, TrialOutcome

log = logging.getLogger("ajar.server")
HISTORY = 1000
"""Clicks whose timings the app keeps (OperatorApp.click_times, click_stages_ms: bench.app reads them); older ones
are dropped, so a long demo's memory does not grow with its clicks."""
PANEL_WIDTH = 380
"""[px] the side panel, docked right of the view (the camera image takes the rest)."""
FREE_VIEW_FOV = math.radians(55)
"""The free 3-D view's vertical field of view."""
FREE_VIEW_FAR = 50.0
"""[m] the free 3-D view's far plane (the camera view's is SceneView.camera_view_far)."""


@dataclass
class Args:
    """Ajar's operator app (see the module docstring)."""

    object: str = CABINET
    """'cabinet' (the ambiguous cabinet) or a procedural family: cupboard, wall flap, oven, dishwasher, drawer,
    sliding door, fridge, microwave."""
    door: int = 0
    """The cabinet door a scripted click (--handle, the panel's button) targets by default: 0 top left (hinged
    left), 1 top right (hinged right), 2 drawer, 3 sliding."""
    seed: int = 0
    """Draws the procedural object and the sensor noise."""
    host: str = "127.0.0.1"
    """The address to listen on: 127.0.0.1 (this machine only) by default, ::1 its IPv6 loopback; 0.0.0.0 (IPv4) or
    :: (IPv6) opens the port to the network (anyone who reaches it watches; the operator token still decides who
    operates), under the names --allow-host gives."""
    allow_host: tuple[str, ...] = ()
    """With a wildcard --host: the host names (or addresses) a browser may reach the server by, besides localhost;
    a page under any other name is refused (DNS rebinding). Default: this machine's host name and interface
    addresses (logged at start). The printed URLs use them, the first in the operator URL."""
    port: int = 8080
    """The port to listen on (0: any free one). Taken by another program, the app exits (2) saying so."""
    token: str | None = None
    """The operator token (default: --token-file's, else $AJAR_TOKEN, else a random one per start; printed in the
    operator URL). A token given here shows in ``ps``: prefer --token-file or $AJAR_TOKEN."""
    token_file: Path | None = None
    """A file holding the operator token (whitespace around it stripped); used when --token is not given."""
    allow_origin: tuple[str, ...] = ()
    """Web origins (scheme://host[:port]) besides the app's own whose pages may open its websocket: a reverse
    proxy's, say. Any other page's handshake is refused (app.origin)."""
    kiosk: bool = False
    """Start in auto-demo mode."""
    rerun: str | None = None
    """Show the cell live in Rerun too (app.live_view): "spawn" (start the native viewer), "serve" (a gRPC server
    and Rerun's web viewer at http://localhost:9090), a viewer's rerun+http:// address, or a file ending in .rrd."""
    foxglove: int | None = None
    """Serve the cell live to Foxglove on this port (app.live_view: foxglove-sdk's WebSocket server on --host, the
    MCAP export's topics with Foxglove's schemas; 8765 is Foxglove's default); None: not served."""
    headless: bool = False
    """No browser: run one scripted click (--click or --handle) and exit with its outcome."""
    click: str | None = None
    """Headless: the click's pixel 'U,V' in the 640x480 camera image."""
    handle: int | None = None
    """Headless: click the handle of this part (the cabinet's door 0..3) where the camera sees it."""
    hold_open: bool = False
    """Hold the part open after opening until Close is pressed (default: close at once, as the paper's trials)."""
    stream_fps: float = 15.0
    """[Hz] camera frames streamed per second."""
    prior: str = DEFAULT_PRIOR
    """The visual prior: "network" (the default: the articulation-flow network, pipeline/perception/weights/flow.pt)
    or "heuristic" (a drawer-like pull along the clicked front's normal)."""
    segmenter: str = DEFAULT_SEGMENTER
    """The click segmenter: "fused" (the default: the learned one, pipeline/perception/weights/segment.pt, with the
    geometric one's edges where it finds the same part), "network" or "geometric" (planes and edges)."""
    runs_dir: Path = Path("runs")
    """Every trial is recorded here as an episode file (pipeline.recording.episode); the panel lists them."""
    runs_keep: int | None = RUNS_KEEP
    """Keep at most this many episodes in runs_dir (the oldest are deleted after each trial); None: all."""
    weights: Path | None = None
    """The flow network's weights for --prior network (default: the committed pipeline/perception/weights/flow.pt)."""
    base: Literal["fixed", "mobile"] = "mobile"
    """The robot: "mobile" (the default: on an omnidirectional base with a lift, it parks in front of the clicked
    handle and moves with the arm) or "fixed" (the paper's setting: the iiwa on a pedestal, stood where it reaches
    the part)."""
    urdf: Path | None = None
    """Start on this URDF model (its movable joints are its parts; the robot stands in front of --joint)."""
    mjcf: Path | None = None
    """Start on this MJCF model (compiled by MuJoCo), as --urdf."""
    joint: str | None = None
    """With --urdf / --mjcf: the movable joint to stand in front of and to click with --handle (default: the
    first)."""
    objects: Path | None = None
    """List every model file (.urdf, .mjcf, .xml) under this folder in the scene picker; files that are not
    usable models are skipped with a note in the log."""


def model_scene(args: Args) -> tuple[SceneChoice | None, list[SceneChoice]]:
    """(the scene --urdf / --mjcf asks for or None, every model part the picker lists besides the built-in
    scenes). Raises ValueError naming the file and the reason when --urdf / --mjcf is not a usable model."""
    if args.urdf is not None and args.mjcf is not None:
        raise ValueError("give one of --urdf and --mjcf")
    path = args.urdf if args.urdf is not None else args.mjcf
    extra: list[SceneChoice] = []
    first = None
    if path is not None:
        if args.urdf is not None and path.suffix.lower() != ".urdf":
            raise ValueError(f"--urdf {path}: expected a .urdf file")
        choices = model_choices(path)  # ModelError (a ValueError) names the file and what is wrong
        first = choices[0]
        if args.joint is not None:
            named = [c for c in choices if c.part_name == args.joint]
            if not named:
                raise ValueError(f"{path}: no movable joint {args.joint!r}; movable: {[c.part_name for c in choices]}")
            first = named[0]
        extra += choices
    elif args.joint is not None:
        raise ValueError("--joint needs --urdf or --mjcf")
    if args.objects is not None:
        if not args.objects.is_dir():
            raise ValueError(f"--objects {args.objects}: not a folder")
        extra += folder_choices(args.objects)
    return (replace(first, seed=args.seed) if first is not None else None), extra


def folder_choices(folder: Path) -> list[SceneChoice]:
    """A SceneChoice per movable part of every usable model file under ``folder`` (sorted by path); the others
    are skipped and logged (an MJCF fragment meant to be included, a URDF without movable joints)."""
    choices = []
    paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".urdf", ".mjcf", ".xml") and p.is_file())
    for path in paths:
        try:
            choices += model_choices(path)
        except ValueError as err:
            log.info("not listed: %s", err)
    return choices


def cell_config(args: Args, model: SceneChoice | None = None, **overrides) -> CellConfig:
    """The cell the arguments ask for (``model``: an outside model's scene, from :func:`model_scene`). Raises
    ValueError saying which argument is wrong."""
    objects.check_scene_object(args.object, args.door, "--object")
    if args.prior == "network":  # a missing or damaged weights file is said at once, not at the first click
        from pipeline.perception.flow import WEIGHTS, load_weights

        load_weights(args.weights if args.weights is not None else WEIGHTS)
    if args.segmenter in LEARNED_SEGMENTERS:  # likewise the segmentation network's
        from pipeline.perception.segment_net import cached_weights

        cached_weights()
    return CellConfig(
        scene=model if model is not None else SceneChoice(args.object, args.seed, args.door),
        stream_fps=args.stream_fps,
        click=ClickConfig(prior=args.prior, weights=args.weights, segmenter=args.segmenter),
        controller=replace(CellConfig().controller, hold_open=args.hold_open),
        runs_dir=args.runs_dir,
        runs_keep=args.runs_keep,
        base=args.base,
        **overrides,
    )


class EpisodeList:
    """The panel's episode list, refreshed on its own thread (``ajar-episodes``): the pusher that asks for it when a
    trial ends goes on streaming while a slow disk lists. ``index``: the runs directory's (None: no runs directory,
    an empty list); ``show(infos)``: draws the list (Panels.show_episodes). One listing at a time: a request while
    one runs makes one more after it, however many came."""

    def __init__(self, index: EpisodeIndex | None, show: Callable[[list], None]) -> None:
        self.index, self._show = index, show
        self.listings = 0
        """Listings made so far."""
        self._lock = threading.Lock()  # one listing at a time (EpisodeIndex is not thread-safe)
        self._wanted = threading.Event()
        self._open = True
        self._thread = threading.Thread(target=self._loop, name="ajar-episodes", daemon=True)
        self._thread.start()

    def request(self) -> None:
        """Refresh the list on its own thread; returns at once."""
        self._wanted.set()

    def refresh(self) -> None:
        """Refresh the list now, on the caller's thread (after a listing the list's thread is making). Only the
        files that changed are read again (EpisodeIndex): app start-up and each trial's end stay cheap with
        thousands of episodes, and a bad file is a line saying so."""
        with self._lock:
            self._show(self.index.list() if self.index is not None else [])
            self.listings += 1

    def close(self, timeout: float = 1.0) -> None:
        """End the list's thread (one stuck on a slow disk is left behind: a daemon thread)."""
        self._open = False
        self._wanted.set()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            self._wanted.wait()
            if not self._open:
                return
            self._wanted.clear()
            try:
                self.refresh()
            except Exception:  # noqa: BLE001 -- the next request lists again
                log.exception("listing the episodes failed")


@dataclass
class _Inbox:
    """What the cell sent since the pusher last drew: the latest of each kind, every estimate."""

    scene: SceneLoaded | None = None
    click: ClickAccepted | None = None
    snapshot: Snapshot | None = None
    depth: RGBDFrame | None = None
    """The latest stream frame with depth (a colour-only snapshot may follow it before the push)."""
    records: list[StepRecord] = field(default_factory=list)
    ended: TrialEnded | None = None
    message: Message | None = None
    episodes: bool = False
    """A trial ended: its episode joins the list."""


class OperatorApp:
    """The browser side: subscribed to a Cell's events, it draws into a viser server; it turns GUI events into the
    cell's commands."""

    def __init__(self, server, cell_config: CellConfig, view_config: ViewConfig | None = None,
                 extra_scenes: list[SceneChoice] = (), token: str | None = None,
                 hold_grace: float = 30.0, kiosk: bool = False) -> None:  # fmt: skip
        """``extra_scenes``: outside models' parts the scene picker lists beside the cabinet and the families;
        ``token``: the operator token (default: a random one; ``operators.url()`` carries it); ``hold_grace`` [s]:
        how long a part held open waits for an operator who left; ``kiosk``: the banner sized for visitors."""
        self.server = server
        self.operators = Operators(server, token, lambda text: self.panels.set_status(role=text))
        """Who operates, who watches (app.operators)."""
        # before any control: only typed values of known controls, and the operator's, reach the app
        self.gate = GuiGate(server, is_operator=lambda client_id: client_id == self.operators.operator)
        server.gui.configure_theme(titlebar_content=None, control_width="large", show_share_button=False)
        server.gui.main_panel.dock_right()  # beside the view, not over it: the camera image is never covered
        server.gui.main_panel.set_width(PANEL_WIDTH)
        robot_urdf = None if cell_config.base == "fixed" else mobile_iiwa_urdf()
        self.view = SceneView(server, view_config, robot_urdf)
        self.overlay = ImageOverlay()
        self.panels = Panels(server, extra_scenes, kiosk=kiosk, max_force=cell_config.controller.max_force)
        self.panels.register(self.gate)
        self.series = Series()
        self.views: dict[int, str] = {}
        """Per browser (client id): "Camera" (the robot's camera, the default) or "3-D" (the free view)."""
        self._summary: TrialOutcome | None = None  # the ended trial the banner reports, until the next click
        self._force_factors = 0  # the trial's force factors so far, and the robot time the newest joined
        self._force_factor_at = -math.inf
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._inbox = _Inbox()
        self._replaying = threading.Lock()  # one replay at a time
        self.hold_grace = hold_grace
        """[s] a part held open is closed once no operator has been connected for this long."""
        self.frames_pushed = 0
        """Camera frames sent to the browsers (the stream rate is their count over time)."""
        self.click_times: deque[tuple[float, float | None]] = deque(maxlen=HISTORY)
        """Per click, the last HISTORY: (wall time of the browser's click event, of the first estimate shown, or
        None)."""
        self.click_stages_ms: deque[dict[str, float]] = deque(maxlen=HISTORY)
        """Per accepted click, the last HISTORY: the wall time [ms] of its stages (ClickedPart.timings_ms)."""
        self._running = True
        self._last_plots = 0.0
        self.snapshot: Snapshot | None = None
        self._last_record: StepRecord | None = None  # the newest estimate not yet drawn
        self._estimate_shown: float | None = None  # wall time the estimate was last drawn (None: none this trial)
        self._shown_record: StepRecord | None = None  # the estimate drawn last
        self.depth_frame = None  # the latest stream frame with depth: the point cloud a click ray may hit
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        server.scene.on_click()(self._on_scene_click)
        self._wire_controls()
        wire = wire_of(server)
        if wire is not None:  # Stop out of the line: run as its message is read, never behind queued work
            wire.set_token(self.operators.token)

            def stop(client_id: int | None) -> None:  # on the wire's own thread, the press's browser named
                self._stop(None if client_id is None else self.server.get_clients().get(client_id))

            wire.urgent(self.panels.stop._impl.uuid, stop)
            wire.urgent(self.panels.stop_key._impl.uuid, stop)
        else:
            log.warning("the server was not started by app.origin.OriginGuard.serve: Stop waits behind queued work")
        for label, choice in self.panels.options.items():  # the picker starts at the scene the app starts with
            scene = cell_config.scene
            same_model = (choice.path, choice.door) == (scene.path, scene.door)
            if choice.object == scene.object and (scene.object in (CABINET, *objects.FAMILIES) or same_model):
                self.panels.scene.value = label
                self.panels.seed.value = scene.seed
                break
        runs_dir = cell_config.runs_dir
        self._episodes = EpisodeIndex(runs_dir) if runs_dir is not None else None  # the listing's (EpisodeList)
        self.cell = Cell(cell_config, [self._on_event])
        self.demo = AutoDemo(self.cell)
        self.episode_list = EpisodeList(self._episodes, self.panels.show_episodes)
        """The panel's episode list, refreshed on its own thread (at start-up, and when a trial ends)."""
        self.episode_list.request()
        self._pusher = threading.Thread(target=self._push_loop, name="ajar-pusher", daemon=True)
        self._pusher.start()

    def shutdown(self) -> None:
        self.demo.stop()
        self._running = False
        self.cell.shutdown()
        self.episode_list.close()
        self._pusher.join(timeout=5)

    # ------------------------------------------------------------------------------------------------ the cell's events
    def _on_event(self, event: CellEvent) -> None:
        """The cell's sink (called on the cell's thread): keep what the pusher draws next, and wake it."""
        if isinstance(event, ClickAccepted):
            self.series.start(self.snapshot.time if self.snapshot is not None else 0.0)
            self.click_stages_ms.append(dict(event.clicked.timings_ms))
        elif isinstance(event, EstimateUpdated):
            self.series.add_record(event.record)
        with self._lock:
            inbox = self._inbox
            if isinstance(event, Snapshot):
                inbox.snapshot = event
                if event.frame is not None:  # kept even when a colour-only frame follows before the next push
                    inbox.depth = event.frame
            elif isinstance(event, SceneLoaded):
                inbox.scene = event
            elif isinstance(event, ClickAccepted):
                inbox.click = event
            elif isinstance(event, EstimateUpdated):
                inbox.records.append(event.record)
            elif isinstance(event, TrialEnded):
                inbox.ended, inbox.episodes = event, True
            elif isinstance(event, Message):
                inbox.message = event
        self._wake.set()

    # ------------------------------------------------------------------------------------------------ pusher
    def _push_loop(self) -> None:
        """The pusher thread: whatever one pass raises is logged and the next pass goes on (an exception here once
        ended the stream, and the hold watch with it, for good)."""
        while self._running:
            self._wake.wait(timeout=0.2)
            self._wake.clear()
            try:
                _end_abandoned_hold(self)
            except Exception:  # noqa: BLE001 -- the stream goes on; the next pass checks again
                log.exception("checking the part held open failed")
            with self._lock:
                inbox, self._inbox = self._inbox, _Inbox()
            try:
                self._push(inbox)
            except Exception:  # noqa: BLE001 -- one bad update must not end the stream
                log.exception("updating the browsers failed")

    def _push(self, inbox: _Inbox) -> None:
        view, panels = self.view, self.panels
        records = inbox.records
        if inbox.scene is not None:
            scene, model, world_config = inbox.scene.scene, inbox.scene.model, inbox.scene.world_config
            robot_root = None if world_config.base is None else T_world_root(-world_config.pedestal, world_config.base)
            view.show_scene(model, world_config.T_world_object, world_config.pedestal, robot_root)
            self.overlay.clear()
            self._summary = None
            self.series.clear()
            panels.set_status(scene=scene.label(), state="idle", joint="-", axis="-", theta="-", factors="-",
                              solve="-", outcome="-")  # fmt: skip
        if inbox.click is not None:
            accepted = inbox.click
            view.show_click(accepted.clicked.grasp_world, accepted.clicked.prior)
            if self.depth_frame is not None:
                self.overlay.set_click(self.depth_frame, self.snapshot.scale, accepted.clicked.mask,
                                       accepted.clicked.grasp_world, accepted.clicked.prior)  # fmt: skip
            self._last_record, self._estimate_shown, self._shown_record = None, None, None
            self._summary, self._force_factors, self._force_factor_at = None, 0, -math.inf
            part = "?" if accepted.part_index is None else str(accepted.part_index)
            panels.set_status(outcome=f"part {part} clicked: opening", message="")
        if records:
            if records[-1].force_factors > self._force_factors and self.snapshot is not None:
                self._force_factors, self._force_factor_at = records[-1].force_factors, self.snapshot.time
            self._last_record = records[-1]
            if self._estimate_shown is None:  # the first estimate of a trial at once (the click's latency)
                self._estimate_shown = 0.0
        now = time.monotonic()
        if self._last_record is not None and now - self._estimate_shown > 0.2:  # then at most 5 Hz
            view.show_estimate(self._last_record)
            if self.depth_frame is not None:
                self.overlay.set_estimate(self.depth_frame, self._last_record)
            self._shown_record = self._last_record
            panels.show_record(self._last_record)
            self._last_record, self._estimate_shown = None, now
            if self.click_times and self.click_times[-1][1] is None:
                self.click_times[-1] = (self.click_times[-1][0], time.monotonic())
        if inbox.snapshot is not None:
            snapshot = self.snapshot = inbox.snapshot
            if inbox.depth is not None:
                frame = self.depth_frame = inbox.depth
                if not view.has_camera:
                    h, w = frame.rgb.shape[:2]
                    view.show_camera(frame, (int(round(w / snapshot.scale)), int(round(h / snapshot.scale))))
                    for client in self.server.get_clients().values():  # the camera view needs the camera
                        self.apply_view(client)
                view.show_cloud(frame)
            view.show_image(self.overlay.draw(snapshot.rgb))
            view.show_state(snapshot.q, snapshot.part_q)
            T_world_ee = self.cell.kinematics.T_world_ee(snapshot.q)
            view.show_force(T_world_ee, snapshot.wrench)
            self.series.add_force(snapshot.time, float(np.linalg.norm(snapshot.wrench[:3])))
            panels.set_status(state=snapshot.state, force=f"{np.linalg.norm(snapshot.wrench[:3]):.1f} N")
            record = self._shown_record if self.overlay.active else None
            phase = describe_phase(snapshot.state, record, snapshot.time - self._force_factor_at, self._summary,
                                   kiosk_door(self.demo.enabled, self.cell.scene))  # fmt: skip
            panels.show_phase(phase, time.time())
            self.frames_pushed += 1
        if inbox.ended is not None:
            summary = inbox.ended.outcome
            self._summary = summary
            self.series.end()
            r = summary.result
            panels.set_status(
                outcome=f"{summary.describe()}, {r.force_factors} force factors, {r.regrasps} re-grasps, "
                f"max force {r.max_force:.1f} N"
            )
        if inbox.episodes:
            self.episode_list.request()  # on the list's own thread: a slow disk never stalls the stream
        if inbox.message is not None:
            text, error = inbox.message.text, inbox.message.error
            panels.set_status(message=("error: " if error else "") + text)
        now = time.monotonic()
        if now - self._last_plots > 0.25 and self.series.changed:
            panels.show_series(self.series)
            self._last_plots = now

    # ------------------------------------------------------------------------------------------------ clients
    def _on_connect(self, client) -> None:
        if not self.operators.admit(client):
            return
        self.views[client.client_id] = VIEW_MODES[0]
        client.camera.on_update(lambda camera, c=client: self._on_camera(c))
        self.apply_view(client)

    def _on_disconnect(self, client) -> None:
        self.views.pop(client.client_id, None)
        self.operators.leave(client)

    # ------------------------------------------------------------------------------------------------ views
    def set_view(self, client, mode: str) -> None:
        """Show ``client`` (a browser) the robot's camera ("Camera") or the free 3-D view ("3-D")."""
        if mode not in VIEW_MODES:
            raise ValueError(f"view {mode!r}: expected one of {VIEW_MODES}")
        self.views[client.client_id] = mode
        self.apply_view(client)

    def apply_view(self, client) -> None:
        """Pose ``client``'s camera for its view: at the robot's camera, its field of view fitted so the whole image
        fills the canvas (the camera view), or behind the robot (the 3-D view). Waits for the browser's first camera
        report (its canvas size) and the scene's first frame (the robot's camera). The camera view's far plane is just
        past the image (SceneView.camera_view_far): the scene behind it is not drawn."""
        camera = client.camera
        if not _has_reported(camera) or camera.image_height <= 0 or not self.view.has_camera:
            return
        if self.views.get(client.client_id, VIEW_MODES[0]) == VIEW_MODES[0]:
            position, look_at, up, fov = self.view.camera_view((camera.image_width, camera.image_height))
            far = self.view.camera_view_far
        else:
            (position, look_at), up, fov = self.view.default_view(), np.array([0.0, 0.0, 1.0]), FREE_VIEW_FOV
            far = FREE_VIEW_FAR
        camera.far = far
        camera.up_direction = up
        camera.position = position
        camera.look_at = look_at
        camera.fov = fov

    def _on_camera(self, client) -> None:
        """A browser reported its camera. The camera view is held: a new canvas shape refits its field of view, and
        a drag of the mouse (or a late report of an older pose) is undone -- the free 3-D view is the toggle's."""
        if self.views.get(client.client_id) != VIEW_MODES[0] or not self.view.has_camera:
            return
        camera = client.camera
        if not _has_reported(camera) or camera.image_height <= 0:
            return
        position, look_at, _, fov = self.view.camera_view((camera.image_width, camera.image_height))
        looking = (look_at - position) / np.linalg.norm(look_at - position)
        actual = vtf.SO3(camera.wxyz).as_matrix()[:, 2]
        moved = np.linalg.norm(camera.position - position) > 1e-4 or np.linalg.norm(actual - looking) > 1e-4
        if moved or abs(camera.fov - fov) > 1e-4:
            self.apply_view(client)

    # ------------------------------------------------------------------------------------------------ controls
    def _wire_controls(self) -> None:
        p = self.panels

        @p.reset.on_click
        def _(event) -> None:
            if self.operators.allows(event.client) and self.operators.debounced(event.client, "reset"):
                self.reset_to_panel()

        @p.click_target.on_click
        def _(event) -> None:
            if self.operators.allows(event.client) and self.operators.debounced(event.client, "click"):
                self._report(self.cell.click_handle(None, self._trial_config()), event.client)

        p.stop.on_click(lambda event: self._stop(event.client))
        p.stop_key.on_trigger(lambda event: self._stop(event.client))

        @p.view_mode.on_click
        def _(event) -> None:
            if event.client is not None:
                self.set_view(event.client, event.target.value)

        @p.view_key.on_trigger
        def _(event) -> None:
            if event.client is not None:
                current = self.views.get(event.client.client_id, VIEW_MODES[0])
                self.set_view(event.client, VIEW_MODES[1] if current == VIEW_MODES[0] else VIEW_MODES[0])

        @p.close.on_click
        def _(event) -> None:
            if self.operators.allows(event.client) and not self.cell.close():
                event.client.add_notification("Close", "No trial is running: nothing to close.", auto_close_seconds=3.0)

        @p.auto.on_update
        def _(event) -> None:
            if not self.operators.allows(event.client):
                return
            if p.auto.value:
                self.demo.start()
            else:
                self.demo.stop()

        @p.replay.on_click
        def _(event) -> None:
            if not self.operators.allows(event.client) or not self.operators.debounced(event.client, "replay"):
                return
            path = p.episode_paths.get(p.episode_pick.value)
            if path is None:
                event.client.add_notification("Replay", "No episode chosen.", auto_close_seconds=3.0)
                return
            if not self._replaying.acquire(blocking=False):
                event.client.add_notification("Replay", "A replay is running; wait for it.", auto_close_seconds=3.0)
                return
            p.show_replay(f"replaying {path.name} ...")

            def run() -> None:
                try:
                    self.replay_episode(path)
                finally:
                    self._replaying.release()

            threading.Thread(target=run, name="ajar-replay", daemon=True).start()

        @p.take.on_click
        def _(event) -> None:
            if self.operators.has_token(event.client):
                self.operators.grant(event.client)
            else:
                event.client.add_notification("Take control", "Refused: only a browser that opened the operator "
                                              "URL (printed by the app at start) may operate.",
                                              auto_close_seconds=6.0, color="red")  # fmt: skip

    def _stop(self, client) -> None:
        """Stop from any browser (the button or the space bar): anyone's Stop counts, a watcher may see what the
        operator does not. The kiosk leaves its loop too."""
        self.demo.stop()
        if not self.cell.stop() and client is not None:
            client.add_notification("Stop", "Nothing was moving; the arm holds.", auto_close_seconds=3.0)

    def refresh_episodes(self) -> None:
        """The panel's episode list, now, on the caller's thread (:meth:`EpisodeList.refresh`); the app itself asks
        its list's own thread (:meth:`EpisodeList.request`)."""
        self.episode_list.refresh()

    def replay_episode(self, path: Path) -> str:
        """Re-run the estimator on a recorded episode; returns the verdict (also shown in the panel)."""
        try:
            report = replay(read_episode(path))
        except (ValueError, KeyError, TypeError) as err:
            text = f"cannot replay {path.name}: {err}"
        else:
            text = (f"{path.name}: {report.solves} estimates replayed, "
                    + ("all reproduced" if report.reproduced else "NOT reproduced")
                    + f" (largest twist difference {report.max_twist_difference:.2e})")  # fmt: skip
        self.panels.show_replay(text)
        return text

    def reset_to_panel(self):
        choice = self.panels.options[self.panels.scene.value]
        choice = replace(choice, seed=int(self.panels.seed.value))
        return self.cell.reset(choice)

    def _trial_config(self):
        return replace(self.cell.config.controller, hold_open=bool(self.panels.hold.value))

    def _on_scene_click(self, event) -> None:
        """A click in the 3-D view: on the camera image, or on the point cloud (projected into the camera)."""
        if not self.operators.allows(event.client) or not self.operators.debounced(event.client, "click"):
            return
        clicked_at = time.monotonic()
        uv = self.pixel_of_ray(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if uv is None:
            return  # neither on the image nor on the cloud: an orbit of the view, not a command
        self.click_pixel(uv, clicked_at, event.client)

    def pixel_of_ray(self, origin: np.ndarray, direction: np.ndarray) -> tuple[float, float] | None:
        """The camera pixel a click ray selects: where it hits the image, else the first cloud point near it."""
        view = self.view
        uv = image_click_to_pixel(origin, direction, view.T_world_image, view.image_size_m, view.image_size_px)
        if uv is not None or self.depth_frame is None:
            return uv
        point = nearest_point_on_ray(view.cloud_world, origin, direction)
        if point is None:
            return None
        u, v = project(self.depth_frame, point[None].astype(np.float64))[0] / self.snapshot.scale
        return float(u), float(v)

    def click_pixel(self, uv: tuple[float, float], clicked_at: float | None = None, client=None):
        """What a browser click on pixel ``uv`` does (also the benchmark's entry point). Returns the Future."""
        self.click_times.append((clicked_at if clicked_at is not None else time.monotonic(), None))
        future = self.cell.click(uv[0], uv[1], self._trial_config())
        self._report(future, client)
        return future

    def _report(self, future, client) -> None:
        def done(f) -> None:
            err = f.exception()
            if err is None:
                return
            title = "Click refused" if isinstance(err, SegmentationError | BusyError | ValueError) else "Error"
            self.panels.set_status(message=f"{title}: {err}")
            if client is not None:
                try:
                    client.add_notification(title, str(err), auto_close_seconds=6.0, color="red")
                except Exception:  # noqa: BLE001 -- the browser may have gone
                    pass

        future.add_done_callback(done)


def _end_abandoned_hold(app: OperatorApp) -> None:
    """Close a part held open once no operator has been connected to ``app`` for its hold_grace [s]."""
    if app.cell.state == "hold" and app.operators.gone_for(app.hold_grace) and app.cell.close():
        log.warning("the operator left %.0f s ago: closing the part held open", app.hold_grace)
        app.panels.set_status(message=f"no operator for {app.hold_grace:.0f} s: closing the part")


def kiosk_door(demo_on: bool, scene: SceneChoice) -> str | None:
    """The auto-demo's door, as the banner leads with it ("Door 2 of 4, top right, hinged right"); None when the demo
    is off or the scene is not the cabinet."""
    if not demo_on or scene.object != CABINET:
        return None
    return f"Door {scene.door + 1} of {len(DOOR_NAMES)}, {DOOR_NAMES[scene.door]}"


def _has_reported(camera) -> bool:
    """Whether a browser's camera has reported itself yet (viser asserts on reading one that has not)."""
    try:
        return camera.update_timestamp > 0
    except AssertionError:
        return False


# ---------------------------------------------------------------------------------------------------- CLI
def run_headless(args: Args) -> int:
    """--headless: the CLI's ``open`` (app.cli.open_one, the one headless trial) on the scene these arguments name,
    the click at --click's pixel or on --handle's part. Exit codes as app.cli's."""
    from app.cli import Open, open_one

    if (args.click is None) == (args.handle is None):
        print("--headless needs exactly one of --click U,V or --handle N", file=sys.stderr)
        return 2
    door = args.handle if args.handle is not None else args.door
    return open_one(Open(object=args.object, door=door, seed=args.seed, prior=args.prior, segmenter=args.segmenter,
                         runs_dir=args.runs_dir, urdf=args.urdf, mjcf=args.mjcf,
                         joint=args.joint if args.handle is None else None, click=args.click,
                         weights=args.weights, base=args.base))  # fmt: skip


PORT_TAKEN = "port {port} is taken (by another program or another Ajar); choose another with --port"


class Started(NamedTuple):
    """A started operator app (:func:`start`)."""

    server: object
    """The viser server."""
    app: OperatorApp
    hosts: tuple[str, ...]
    """The hosts of the printed URLs, as URL hosts (app.network.url_hosts: IPv6 literals in brackets)."""


def start(args: Args) -> Started | int:
    """Start the operator app the arguments ask for: the server listening on --host:--port, the app drawing into it.
    Returns 2 (said on stderr) when an argument is refused or the port is taken (viser would take the next free
    one, and the printed URL would be another's)."""
    try:
        model, extra = model_scene(args)
        config = cell_config(args, model)
        token = network.operator_token(args.token, args.token_file)
        allowed = network.allowed_hosts(args.host, args.allow_host)
        guard = OriginGuard(args.host, allow=args.allow_origin, allow_hosts=allowed)
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    if args.host == "::":
        log.info("--host :: listens on IPv6 addresses only; --host 0.0.0.0 listens on IPv4's")
    server = guard.serve(args.port, verbose=False)
    if args.port != 0 and server.get_port() != args.port:
        server.stop()
        print(PORT_TAKEN.format(port=args.port), file=sys.stderr)
        return 2
    try:
        app = OperatorApp(server, config, extra_scenes=extra, token=token, kiosk=args.kiosk)
    except ValueError as err:
        server.stop()
        print(err, file=sys.stderr)
        return 2
    return Started(server, app, network.url_hosts(args.host, allowed))


def url_lines(operators: Operators, hosts: Sequence[str]) -> str:
    """What the app prints at start: the operator URL under the first of ``hosts`` (URL hosts: app.network.url_host),
    and a watch URL under each."""
    port = operators.server.get_port()
    watch = "\n           ".join(f"http://{host}:{port}" for host in hosts)
    return f"Ajar operator app (Ctrl+C to quit)\n  operate: {operators.url(hosts[0])}\n  watch:   {watch}"


def main(args: Args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    native_memory.limit_arenas()  # before viser's and the cell's threads: a kiosk runs for hours (sim.native_memory)
    if args.headless:
        return run_headless(args)
    started = start(args)
    if isinstance(started, int):
        return started
    server, app, hosts = started
    try:
        live = live_view(args, app.cell)
    except (ValueError, OSError, RuntimeError) as err:
        app.shutdown()
        server.stop()
        print(err, file=sys.stderr)
        return 2
    if args.kiosk:
        app.panels.auto.value = True
        app.demo.start()
    print(url_lines(app.operators, hosts), flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.shutdown()
        server.stop()
        if live is not None:
            live.close()
    return 0


def live_view(args: Args, cell):
    """The live view --rerun / --foxglove ask for, subscribed to ``cell`` (app.live_view.LiveView), or None."""
    if args.rerun is None and args.foxglove is None:
        return None
    from app.live_view import FoxgloveLog, LiveView, RerunOutput

    outputs = []
    if args.rerun is not None:
        outputs.append(RerunOutput(args.rerun))
    if args.foxglove is not None:
        fox = FoxgloveLog(host=args.host, port=args.foxglove)
        outputs.append(fox)
        print(f"Foxglove: open ws://{args.host}:{fox.port} in Foxglove (Open connection, Foxglove WebSocket)")
    view = LiveView(cell, outputs)
    cell.subscribe(view)
    return view


def entry() -> None:
    """The ``ajar-app`` console script: ``ajar-app [--help]`` is ``python -m app.server``."""
    sys.exit(main(tyro.cli(Args, prog="ajar-app")))


if __name__ == "__main__":
    entry()
