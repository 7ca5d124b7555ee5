"""What a browser may send the app: a gate in front of viser's message handlers.

viser 1.1 applies a GUI update from a client by copying every attribute the message names onto the control's
server-side state, as long as the state has an attribute of that name: ``{"update_cb": []}`` sent to the Stop
button's id removes its callback for everyone, ``{"removed": true}`` kills a control, and a value of any type is
cast with the control's current type (a string into a number input fails there, a float into a dropdown sticks). A
zero-byte file upload aimed at any control's id replaces its value with an upload object. Every client receives
every control's id, so any page can send these.

:class:`GuiGate` takes viser's GUI-update handler off the websocket and puts its own in front: a control the app
registered here (:meth:`GuiGate.button`, :meth:`checkbox`, :meth:`integer`, :meth:`choice`) accepts an update that names
``value`` and nothing else, with a value of the control's type and range, from the operator's browser (Stop and Take
control: from any); every other update -- another attribute, a wrong type or range, a watcher's, a control never
registered -- is dropped, logged and counted, and the control keeps its state. A click in the 3-D view passes only
with a finite ray (:func:`pointer_fault`). File uploads, button holds, form messages and share-tunnel requests are
dropped whole: the app has none of those controls, and its page is not to be published.

The gate replaces viser's handler by its bound method; an upgrade that renames it fails loudly at start
(``unregister_handler`` finds nothing to remove), and tests/test_gate.py sends the crafted updates through a real
server's websocket, so an upgrade that lets them through again fails there.
"""

from __future__ import annotations

import logging
import math
import threading
import warnings
from collections.abc import Callable, Collection
from dataclasses import dataclass

from viser import _messages

from app.refusals import RefusalLog, clip

log = logging.getLogger("ajar.gate")

MAX_TEXT = 200
"""[characters] the longest string any control accepts (a dropdown's labels are shorter)."""

DROPPED_MESSAGES = (
    _messages.FileTransferStartUpload,
    _messages.FileTransferPart,
    _messages.GuiButtonHoldMessage,
    _messages.GuiFormSubmitMessage,
    _messages.GuiFormDirtyMessage,
    _messages.ShareUrlRequest,
)
"""Client messages the app never needs: uploads, button holds, forms, public share tunnels."""


@dataclass(frozen=True)
class Rule:
    """What one control accepts as its ``value``."""

    kind: str
    """"button" (True), "bool", "int" (an integral number in [low, high]) or "choice" (one of ``choices()``)."""
    low: int = 0
    high: int = 0
    choices: Callable[[], Collection[str]] | None = None
    """The options now (a dropdown's may change)."""
    anyone: bool = False
    """Any browser may use it (Stop, Take control); otherwise only the operator's (``GuiGate.is_operator``)."""

    def accepts(self, value) -> bool:
        if self.kind == "button":
            return value is True
        if self.kind == "bool":
            return type(value) is bool
        if self.kind == "int":
            if type(value) not in (int, float) or not math.isfinite(value) or value != int(value):
                return False
            return self.low <= value <= self.high
        if self.kind == "choice":
            return type(value) is str and len(value) <= MAX_TEXT and value in self.choices()
        raise ValueError(f"unknown rule kind {self.kind!r}")


VISER_ANNOTATION_WARNING = r"\[viser\] .* does not match annotation"
"""The text of viser's warning for a message field that does not match its type (a tuple of the wrong length)."""


def quiet_viser_annotations() -> None:
    """Ignore viser's annotation warnings. Their text carries the client's value, and Python keeps every distinct
    warning text it has shown for good (the warning module's ``__warningregistry__``): a client sending wrong values,
    each different, grew the server's memory with every message. An ignored warning is not kept."""
    warnings.filterwarnings("ignore", message=VISER_ANNOTATION_WARNING, category=UserWarning)


class GuiGate:
    """Installed on a viser server before any client connects; the app then registers each control it reads."""

    def __init__(self, server, is_operator: Callable[[int], bool] | None = None) -> None:
        """``is_operator(client_id)``: whether that browser may use the controls not marked ``anyone`` (default:
        every browser may)."""
        quiet_viser_annotations()
        self._gui = server.gui
        self.is_operator = is_operator if is_operator is not None else (lambda client_id: True)
        self._rules: dict[str, Rule] = {}
        self._lock = threading.Lock()
        self.rejected = 0
        """GUI updates and client messages dropped so far."""
        self.last_rejection = ""
        self._refusals = RefusalLog(log)
        """This gate's refusal lines, rate-limited and clipped (app.refusals)."""
        interface = self._gui._websock_interface
        interface.unregister_handler(_messages.GuiUpdateMessage, self._gui._handle_gui_updates)
        interface.register_handler(_messages.GuiUpdateMessage, self._handle_update)
        for message_cls in DROPPED_MESSAGES:
            if message_cls in interface._incoming_handlers:
                interface.unregister_handler(message_cls)
            interface.register_handler(message_cls, self._drop)
        self._scene = server.scene
        scene_interface = self._scene._websock_interface
        scene_interface.unregister_handler(_messages.ScenePointerMessage, self._scene._handle_scene_pointer_updates)
        scene_interface.register_handler(_messages.ScenePointerMessage, self._handle_pointer)

    # ------------------------------------------------------------------------------------------------ rules
    def button(self, handle, anyone: bool = False) -> None:
        self._rules[handle._impl.uuid] = Rule("button", anyone=anyone)

    def checkbox(self, handle) -> None:
        self._rules[handle._impl.uuid] = Rule("bool")

    def integer(self, handle, low: int, high: int) -> None:
        self._rules[handle._impl.uuid] = Rule("int", low, high)

    def choice(self, handle, anyone: bool = False) -> None:
        """A dropdown or a button group: its value must be one of its options at the time the update arrives."""
        self._rules[handle._impl.uuid] = Rule("choice", choices=lambda: handle.options, anyone=anyone)

    def registered(self) -> set[str]:
        return set(self._rules)

    # ------------------------------------------------------------------------------------------------ handlers
    def accepts(self, uuid: str, updates, client_id: int | None = None) -> str | None:
        """None when the update may reach the control, else why not."""
        rule = self._rules.get(uuid)
        if rule is None:
            return "not a control the app reads"
        if not rule.anyone and client_id is not None and not self.is_operator(client_id):
            return "only the operator may change it"
        if not isinstance(updates, dict) or set(updates) != {"value"}:
            names = sorted(map(str, updates)) if isinstance(updates, dict) else type(updates).__name__
            return f"only 'value' may change, not {names}"
        if not rule.accepts(updates["value"]):
            return f"value {str(updates['value'])[:40]!r} is not a valid {rule.kind}"
        return None

    async def _handle_update(self, client_id, message: _messages.GuiUpdateMessage) -> None:
        reason = self.accepts(message.uuid, message.updates, client_id)
        if reason is not None:
            self._reject(client_id, f"GUI update to {clip(message.uuid, 64)}: {reason}")
            return
        await self._gui._handle_gui_updates(client_id, message)

    async def _handle_pointer(self, client_id, message: _messages.ScenePointerMessage) -> None:
        """A click in the 3-D view reaches the app only with two finite 3-vectors (a nonzero direction) and a finite
        screen position; viser asserts on a missing ray, deep in its task, and passes NaN on."""
        reason = pointer_fault(message)
        if reason is not None:
            self._reject(client_id, f"scene pointer: {reason}")
            return
        await self._scene._handle_scene_pointer_updates(client_id, message)

    def _drop(self, client_id, message) -> None:
        self._reject(client_id, f"{type(message).__name__}: the app takes none")

    def _reject(self, client_id, text: str) -> None:
        with self._lock:
            self.rejected += 1
            self.last_rejection = f"client {client_id}: {text}"
        self._refusals.warning(f"refused from client {client_id}: {text}")


def _finite_vector(value, n: int) -> bool:
    return (isinstance(value, (tuple, list)) and len(value) == n
            and all(type(x) in (int, float) and math.isfinite(x) for x in value))  # fmt: skip


def pointer_fault(message: _messages.ScenePointerMessage) -> str | None:
    """Why a scene pointer message is malformed; None when it is a well-formed click or rectangle."""
    screen = message.screen_pos
    if message.event_type == "click":
        if not (_finite_vector(message.ray_origin, 3) and _finite_vector(message.ray_direction, 3)):
            return "a click's ray must be two finite 3-vectors"
        if math.hypot(*message.ray_direction) < 1e-9:
            return "a click's ray direction is zero"
        if not (isinstance(screen, (tuple, list)) and len(screen) == 1 and _finite_vector(screen[0], 2)):
            return "a click has one finite screen position"
        return None
    if message.event_type == "rect-select":
        if not (isinstance(screen, (tuple, list)) and len(screen) == 2 and all(_finite_vector(p, 2) for p in screen)):
            return "a rectangle has two finite screen corners"
        return None
    return f"unknown event type {str(message.event_type)[:20]!r}"
