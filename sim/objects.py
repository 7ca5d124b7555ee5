"""Procedural articulated objects, written as URDF (PartNet-Mobility cannot be downloaded here).

An object is described by an :class:`ObjectSpec` in its own frame O: origin on the floor below the middle of
its front face, +x out of the front (toward whoever opens it), +z up, +y to the opener's right. Each moving part
(:class:`PartSpec`) is a panel with a handle on one joint: type, axis, a point on it, range. :func:`to_urdf` writes
a spec as a URDF and :func:`model` loads that file through the one loader every outside model goes through
(sim.articulated): the ground truth the simulator, the trials and the scores use is what the file says.

Objects: the paper's ambiguous cabinet (:func:`ambiguous_cabinet`) and randomised families (:data:`FAMILIES`,
:func:`random_object`): cupboards hinged left or right, wall flaps (top hinge), ovens and dishwashers (bottom
hinge), drawers, sliding doors, fridges and microwaves, each drawn from a seed in size, handle placement and
orientation, colour, joint friction, damping and limits. Adding a family is one line of FAMILIES.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal
from xml.sax.saxutils import quoteattr

import numpy as np

from sim.articulated import ArticulatedModel, file_digest, load_urdf
from sim.loads import PartLoad

CABINET_NAME = "ambiguous cabinet"
"""The ambiguous cabinet's name: the one object that keeps the world's default layout (no stance search)."""

Box = tuple[tuple[float, float, float], tuple[float, float, float]]  # (centre, half size) [m] in frame O


@dataclass(frozen=True)
class PartSpec:
    """One moving part: a panel with a handle on a one-degree-of-freedom joint to the object's base."""

    name: str
    joint_type: Literal["revolute", "prismatic"]
    axis_O: tuple[float, float, float]
    """Unit joint axis in O, signed so that positive motion opens the part."""
    point_O: tuple[float, float, float]
    """[m] a point on a revolute axis (ignored for prismatic joints)."""
    limits: tuple[float, float]
    """[rad or m] joint range; 0 is closed."""
    panel: Box
    handle: Box
    friction: float = 0.05
    """[1] PhysX joint friction coefficient (stiction that scales with the joint's constraint force)."""
    damping: float = 1.0
    """[N m s/rad or N s/m] joint damping."""
    mass: float | None = None
    """[kg] the moving part's mass (panel and handle); None: from their volume at PART_DENSITY."""
    load: PartLoad | None = None
    """Dry friction, a return spring or a catch (sim.loads); None: the joint's damping and friction only."""


@dataclass(frozen=True)
class ObjectSpec:
    """A base made of boxes plus moving parts, in frame O."""

    name: str
    base: list[Box]
    parts: list[PartSpec]
    color: tuple[float, float, float] = (0.55, 0.4, 0.3)
    handle_color: tuple[float, float, float] = (0.15, 0.15, 0.15)
    part_colors: list[tuple[float, float, float]] = field(default_factory=list)


CABINET_MOTIONS = ("left", "right", "drawer", "slide")
"""The paper's cabinet: how each door moves, top left, top right, bottom left, bottom right."""


def ambiguous_cabinet(
    width: float = 0.6,
    height: float = 0.6,
    depth: float = 0.45,
    gap: float = 0.004,
    motions: tuple[str, str, str, str] = CABINET_MOTIONS,
    name: str | None = None,
) -> ObjectSpec:
    """The paper's first figure: four closed doors that look alike, with identical centred handles.

    By default index 0 top left, hinged on its left edge; 1 top right, hinged on its right edge; 2 bottom left, a
    drawer; 3 bottom right, a door sliding sideways (toward the middle, in front of the left half's frame).
    ``motions`` gives each door's motion in that order instead: hinged "left" or "right" (on that edge of the door),
    "drawer" (pulled out) or "slide" (toward the middle, on an outer track). "Left" is the opener's left (-y).
    Sizes [m].
    """
    if len(motions) != 4 or not set(motions) <= {"left", "right", "drawer", "slide"}:
        raise ValueError(f"motions: four of 'left', 'right', 'drawer', 'slide' (one per door), got {motions!r}")
    wall = 0.02
    door_w, door_h, door_t = width / 2 - gap, height / 2 - gap, 0.018
    half = (door_t / 2, door_w / 2, door_h / 2)
    handle_half = (0.015, 0.06, 0.012)  # a horizontal bar, the same on every door
    base = [
        ((-depth / 2, 0.0, wall / 2), (depth / 2, width / 2, wall / 2)),  # floor
        ((-depth / 2, 0.0, height - wall / 2), (depth / 2, width / 2, wall / 2)),  # top
        ((-depth / 2, -width / 2 + wall / 2, height / 2), (depth / 2, wall / 2, height / 2)),  # left side
        ((-depth / 2, width / 2 - wall / 2, height / 2), (depth / 2, wall / 2, height / 2)),  # right side
        ((-depth + wall / 2, 0.0, height / 2), (wall / 2, width / 2, height / 2)),  # back
        ((-depth / 2, 0.0, height / 2), (depth / 2, wall / 2, wall / 2)),  # middle cross
    ]
    parts = []
    for index, motion in enumerate(motions):
        left, top = index in (0, 2), index < 2
        y = -width / 4 if left else width / 4
        z = 3 * height / 4 if top else height / 4
        x = door_t / 2 + (door_t + 0.002 if motion == "slide" else 0.0)  # a sliding door runs on an outer track
        panel = ((x, y, z), half)
        handle = ((x + door_t / 2 + handle_half[0], y, z), handle_half)
        where = f"{'top' if top else 'bottom'} {'left' if left else 'right'}"
        if motion in ("left", "right"):  # hinge on the door's vertical edge, in the door's plane
            # the free edge swings out toward +x: about -z for a left hinge, +z for a right one
            edge = -1 if motion == "left" else 1
            parts.append(PartSpec(f"{where}, hinged {motion}", "revolute", (0, 0, float(edge)),
                                  (x, y + edge * door_w / 2, z), (0.0, np.pi / 2), panel, handle))  # fmt: skip
        else:
            axis = (1.0, 0, 0) if motion == "drawer" else (0, 1.0 if left else -1.0, 0)
            label = "drawer" if motion == "drawer" else "sliding"
            parts.append(PartSpec(f"{where}, {label}", "prismatic", axis, (0.0, 0.0, 0.0), (0.0, 0.3), panel, handle))
    return ObjectSpec(CABINET_NAME if name is None else name, base, parts)


LOOKALIKE = "look-alike cabinet"
"""The training family of cabinets like the paper's: four identical fronts, each door's motion drawn at random."""


def lookalike_cabinet(seed: int) -> ObjectSpec:
    """A cabinet drawn like :func:`ambiguous_cabinet` (identical fronts and centred handles) with each door's
    motion drawn at random from hinged left, hinged right, drawer and sliding, and a random size and colour: what
    the doors look like says nothing of how they move, so a network trained on these learns to hedge on them."""
    rng = np.random.default_rng(seed)
    motions = tuple(str(m) for m in rng.choice(CABINET_MOTIONS, 4))
    width, height, depth = float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.35, 0.5))
    spec = ambiguous_cabinet(width, height, depth, motions=motions, name=LOOKALIKE)
    return replace(spec, color=tuple(float(c) for c in rng.uniform(0.25, 0.9, 3)))


# ------------------------------------------------------------------------------------------------ families
@dataclass(frozen=True)
class Family:
    """Ranges a family's objects are drawn from (uniformly); one entry of :data:`FAMILIES` per family."""

    motions: tuple[str, ...]
    """Drawn from: hinged "left", "right", "top", "bottom", "drawer", "slide left", "slide right"."""
    width: tuple[float, float]  # [m]
    height: tuple[float, float]  # [m]
    depth: tuple[float, float]  # [m]
    elevation: tuple[float, float]  # [m] plinth under the carcass
    limit: tuple[float, float]  # [rad or m] upper joint limit
    handle_at_edge: bool | None = None
    """Handle near the free edge (True), centred (False) or either (None)."""

    def draw(self, name: str, rng: np.random.Generator) -> ObjectSpec:
        motion = str(rng.choice(self.motions))
        width, height, depth, elevation = (
            float(rng.uniform(*r)) for r in (self.width, self.height, self.depth, self.elevation)
        )
        at_edge = bool(rng.integers(2)) if self.handle_at_edge is None else self.handle_at_edge
        limits = (0.0, float(rng.uniform(*self.limit)))
        part = _front_part(rng, f"{name} ({motion})", motion, width, height, elevation, limits, at_edge)
        color = tuple(float(c) for c in rng.uniform(0.25, 0.9, 3))
        return ObjectSpec(name, _carcass(width, height, depth, elevation), [part], color=color)


_DEG = np.pi / 180
FAMILIES: dict[str, Family] = {  # adding a family is adding a line here
    "cupboard": Family(("left", "right"), (0.3, 0.6), (0.4, 0.9), (0.3, 0.5), (0.0, 0.3), (80 * _DEG, 110 * _DEG)),
    "wall flap": Family(("top",), (0.4, 0.8), (0.3, 0.5), (0.3, 0.4), (0.2, 0.5), (75 * _DEG, 100 * _DEG)),
    "oven": Family(("bottom",), (0.5, 0.7), (0.4, 0.6), (0.45, 0.6), (0.0, 0.2), (80 * _DEG, 95 * _DEG), True),
    "dishwasher": Family(("bottom",), (0.55, 0.65), (0.6, 0.8), (0.5, 0.6), (0.0, 0.0), (80 * _DEG, 95 * _DEG), True),
    "drawer": Family(("drawer",), (0.3, 0.6), (0.15, 0.3), (0.35, 0.5), (0.0, 0.5), (0.2, 0.35), False),
    "sliding door": Family(("slide left", "slide right"), (0.3, 0.5), (0.3, 0.7), (0.3, 0.45), (0.0, 0.3), (0.2, 0.3)),
    "fridge": Family(
        ("left", "right"), (0.55, 0.75), (1.2, 1.7), (0.55, 0.7), (0.0, 0.0), (95 * _DEG, 120 * _DEG), True
    ),
    "microwave": Family(("left",), (0.45, 0.55), (0.28, 0.35), (0.3, 0.4), (0.3, 0.5), (90 * _DEG, 110 * _DEG), True),
}
"""Randomised object families by name."""


CABINET = "cabinet"
"""How the ambiguous cabinet is asked for by name (beside the FAMILIES)."""


def check_scene_object(name: str, door: int = 0, flag: str = "object") -> None:
    """ValueError saying what is wrong when ``name`` is neither the cabinet nor a family, or ``door`` is not one
    of the cabinet's doors 0..3 (``flag``: how the caller's user named the option, say "--object")."""
    if name != CABINET and name not in FAMILIES:
        raise ValueError(f"unknown {flag} {name!r}; known: {', '.join([CABINET, *sorted(FAMILIES)])}")
    if name == CABINET and not 0 <= door < 4:
        raise ValueError(f"the cabinet has doors 0..3, not {door}")


def random_object(seed: int, family_name: str | None = None) -> ObjectSpec:
    """One object drawn from ``family_name`` (default: a family drawn too); the same seed gives the same object."""
    rng = np.random.default_rng(seed)
    name = family_name if family_name is not None else sorted(FAMILIES)[rng.integers(len(FAMILIES))]
    if name not in FAMILIES:
        raise ValueError(f"unknown object family {name!r}; known: {sorted(FAMILIES)}")
    return FAMILIES[name].draw(name, rng)


def _carcass(width: float, height: float, depth: float, elevation: float = 0.0, wall: float = 0.02) -> list[Box]:
    """Floor, top, sides and back of a box open at the front (x = 0), standing on a plinth of ``elevation``."""
    z0 = elevation
    boxes = [
        ((-depth / 2, 0.0, z0 + wall / 2), (depth / 2, width / 2, wall / 2)),
        ((-depth / 2, 0.0, z0 + height - wall / 2), (depth / 2, width / 2, wall / 2)),
        ((-depth / 2, -width / 2 + wall / 2, z0 + height / 2), (depth / 2, wall / 2, height / 2)),
        ((-depth / 2, width / 2 - wall / 2, z0 + height / 2), (depth / 2, wall / 2, height / 2)),
        ((-depth + wall / 2, 0.0, z0 + height / 2), (wall / 2, width / 2, height / 2)),
    ]
    if elevation > 0:
        boxes.append(((-depth / 2, 0.0, elevation / 2), (depth / 2, width / 2, elevation / 2)))
    return boxes


def _front_part(
    rng: np.random.Generator,
    name: str,
    motion: str,
    width: float,
    height: float,
    elevation: float,
    limits: tuple[float, float],
    handle_at_edge: bool,
) -> PartSpec:
    """A panel covering the front opening, moving by ``motion``: hinged "left", "right", "top" or "bottom",
    "drawer" (pulled out) or "slide left" / "slide right" (on an outer track)."""
    t, gap = 0.018, 0.004
    x = t / 2 + (t + 0.002 if motion.startswith("slide") else 0.0)
    zc = elevation + height / 2
    panel = ((x, 0.0, zc), (t / 2, width / 2 - gap, height / 2 - gap))
    vertical = motion in ("left", "right") and handle_at_edge
    if rng.random() < 0.25:  # handle type: a knob, else a bar (vertical beside a side hinge's free edge)
        half = (0.02, 0.018, 0.018)
    else:
        half = (0.015, 0.012, 0.06) if vertical else (0.015, 0.06, 0.012)
    y, z = 0.0, zc
    inset = 0.06  # [m] handle centre from the free edge
    if handle_at_edge:
        y = {"left": width / 2 - inset, "right": -width / 2 + inset}.get(motion, 0.0)
        z = {"top": elevation + inset, "bottom": elevation + height - inset}.get(motion, zc)
    handle = ((x + t / 2 + half[0], y, z), half)
    axis, point = {
        "left": ((0, 0, -1.0), (x, -width / 2, zc)),  # the free edge swings out toward +x
        "right": ((0, 0, 1.0), (x, width / 2, zc)),
        "top": ((0, -1.0, 0), (x, 0.0, elevation + height)),
        # a bottom hinge sits on the front face: about the panel's mid-plane its front edge would dig into the floor
        "bottom": ((0, 1.0, 0), (x + t / 2, 0.0, elevation)),
        "drawer": ((1.0, 0, 0), (0.0, 0.0, 0.0)),
        "slide left": ((0, -1.0, 0), (0.0, 0.0, 0.0)),
        "slide right": ((0, 1.0, 0), (0.0, 0.0, 0.0)),
    }[motion]
    joint = "prismatic" if motion == "drawer" or motion.startswith("slide") else "revolute"
    return PartSpec(
        name,
        joint,
        axis,
        point,
        limits,
        panel,
        handle,
        friction=float(rng.uniform(0.02, 0.1)),
        damping=float(rng.uniform(0.5, 3.0)),
    )


def escape(text: str) -> str:
    """Text for an XML attribute value (between the quotes)."""
    return quoteattr(text)[1:-1]


PART_DENSITY = 400.0
"""[kg/m^3] of doors, drawers and handles: a hollow-core or thin-board panel. PhysX's joint friction scales with the
joint's constraint force, so solid-wood masses (SAPIEN's default 1000) made a wide door's hinge stick like a lock."""


def to_urdf(spec: ObjectSpec) -> str:
    """The spec as URDF text: a base link of boxes and one link per part on its joint, every length in metres.
    Links: ``base`` and ``part{i}``; joints carry the parts' names; visuals are named ``carcass {k}``, ``panel``
    and ``handle`` (sim.articulated finds the handle by that name). Each part link's frame is its joint frame
    (origin on the hinge line, or at the panel's centre for a slide), axes parallel to O's."""
    lines = ['<?xml version="1.0"?>', f'<robot name="{escape(spec.name)}">']
    base = [(c, h, spec.color, f"carcass {k}") for k, (c, h) in enumerate(spec.base)]
    lines += _urdf_link("base", base, (0.0, 0.0, 0.0))
    for i, part in enumerate(spec.parts):
        origin = np.asarray(part.point_O if part.joint_type == "revolute" else part.panel[0], dtype=np.float64)
        colour = spec.part_colors[i] if i < len(spec.part_colors) else spec.color
        boxes = [(np.asarray(part.panel[0]) - origin, part.panel[1], colour, "panel"),
                 (np.asarray(part.handle[0]) - origin, part.handle[1], spec.handle_color, "handle")]  # fmt: skip
        lines += _urdf_link(f"part{i}", boxes, origin, part.mass)
        lines += [
            f'  <joint name="{escape(part.name)}" type="{part.joint_type}">',
            f'    <parent link="base"/><child link="part{i}"/>',
            f'    <origin xyz="{_xyz(origin)}" rpy="0 0 0"/><axis xyz="{_xyz(part.axis_O)}"/>',
            f'    <limit lower="{_num(part.limits[0])}" upper="{_num(part.limits[1])}" effort="1000" velocity="10"/>',
            f'    <dynamics damping="{_num(part.damping)}" friction="{_num(part.friction)}"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _num(x) -> str:
    return repr(float(x))


def _xyz(v) -> str:
    return " ".join(_num(x) for x in v)


def _urdf_link(name: str, boxes: list, origin: np.ndarray, mass: float | None = None) -> list[str]:
    """A link of boxes (centre in the link frame, half size, colour, visual name), with its inertia at
    PART_DENSITY (the base too: it is fixed, its mass does not matter), or scaled to weigh ``mass`` [kg]."""
    lines = [f'  <link name="{name}">']
    masses, centres, inertias = [], [], []
    for centre, half, colour, label in boxes:
        centre, size = np.asarray(centre, dtype=np.float64), 2 * np.asarray(half, dtype=np.float64)
        geometry = f'<geometry><box size="{_xyz(size)}"/></geometry>'
        pose = f'<origin xyz="{_xyz(centre)}" rpy="0 0 0"/>'
        rgba = f"{_xyz(colour)} 1"
        lines.append(f'    <visual name="{escape(label)}">{pose}{geometry}'
                     f'<material name="{escape(label)} colour"><color rgba="{rgba}"/></material></visual>')  # fmt: skip
        lines.append(f"    <collision>{pose}{geometry}</collision>")
        m = PART_DENSITY * float(np.prod(size))
        masses.append(m)
        centres.append(centre)
        inertias.append(m / 12 * np.diag([size[1] ** 2 + size[2] ** 2, size[0] ** 2 + size[2] ** 2,
                                          size[0] ** 2 + size[1] ** 2]))  # fmt: skip
    if mass is not None:  # the same shape, denser or lighter
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"link {name!r}: a part's mass must be a finite number > 0 [kg], got {mass}")
        scale = mass / sum(masses)
        masses, inertias = [m * scale for m in masses], [i * scale for i in inertias]
    mass = sum(masses)
    com = sum(m * c for m, c in zip(masses, centres, strict=True)) / mass
    inertia = sum(box + m * ((c - com) @ (c - com) * np.eye(3) - np.outer(c - com, c - com))
                  for m, c, box in zip(masses, centres, inertias, strict=True))  # fmt: skip
    index = {"xx": (0, 0), "xy": (0, 1), "xz": (0, 2), "yy": (1, 1), "yz": (1, 2), "zz": (2, 2)}
    terms = " ".join(f'i{name}="{_num(inertia[i, j])}"' for name, (i, j) in index.items())
    mass_xml = f'<mass value="{_num(mass)}"/>'
    lines.append(f'    <inertial><origin xyz="{_xyz(com)}" rpy="0 0 0"/>{mass_xml}<inertia {terms}/></inertial>')
    lines.append("  </link>")
    return lines


def model(spec: ObjectSpec, cache_dir: Path | None = None) -> ArticulatedModel:
    """The spec written as URDF (into ``cache_dir``, default a folder under the system's temp dir, named by the
    text's hash) and loaded back through the one loader (sim.articulated.load_urdf): its ground truth is what the
    file says, as for any outside model."""
    text = to_urdf(spec)
    folder = (cache_dir if cache_dir is not None else Path(tempfile.gettempdir()) / "ajar-objects") / file_digest(text)
    path = folder / "object.urdf"
    if not path.is_file() or path.read_text() != text:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f"object.{os.getpid()}.tmp"
        tmp.write_text(text)
        tmp.replace(path)  # atomic: parallel benchmark workers may write the same file
    loaded = load_urdf(path, name=spec.name)
    colours = [spec.part_colors[i] if i < len(spec.part_colors) else spec.color for i in range(len(spec.parts))]
    by_joint = {part.name: part.load for part in spec.parts}  # what a URDF cannot say (sim.loads)
    parts = [replace(part, load=by_joint.get(part.name)) for part in loaded.parts]
    return replace(loaded, source="procedural", part_colors=colours, parts=parts)


RANGE_SIZES = (0.1, 0.2, 0.4, 0.7, 1.0)
"""[m] the front sizes (width) ``bench.open_range`` sweeps: a jewellery box's door to a wardrobe's."""
RANGE_LOADS = ("light", "heavy", "spring", "catch")
"""How the part resists (:func:`resisting_object`): barely; heavy, damped and stiff; a return spring; a catch."""


def resisting_object(size: float, load: str, motion: str, seed: int) -> ObjectSpec:
    """A cabinet with one front of ``size`` [m] wide (a drawer's is half as tall, a door's as tall) that resists
    as ``load`` says (:data:`RANGE_LOADS`), hinged ``motion`` "left" or "right", or a "drawer". The seed jitters
    the size and the loads by +-15 %. Forces are set at the handle, so one load means one feel at every size:

    - "light": 5 kg/m^2 of front (0.2 kg at 0.2 m), 0.3 N of friction, 2 N s/m of damping;
    - "heavy": 30 kg/m^2 (30 kg at 1 m), dry friction of 2 % of its weight plus 1 N, 40 N s/m;
    - "spring": 15 kg/m^2, a return spring from 2 N closed to 4 + 8 N/m x size when fully open;
    - "catch": 10 kg/m^2, a magnetic catch of 4 + 16 N/m x size (20 N at 1 m) over its first 5 mm.

    The cabinet stands on a plinth so that the handle is near 0.8 m up. Friction and damping are sim.loads' (the
    file's PhysX friction is 0): the force each part needs is known, ``sim.loads.PartLoad.needed``."""
    if load not in RANGE_LOADS:
        raise ValueError(f"unknown load {load!r}; known: {RANGE_LOADS}")
    if motion not in ("left", "right", "drawer"):
        raise ValueError(f"resisting_object moves 'left', 'right' or 'drawer', not {motion!r}")
    if not 0.05 <= size <= 1.5:
        raise ValueError(f"a front of {size} m is outside 0.05-1.5 m")
    rng = np.random.default_rng(seed)
    jitter = lambda: float(rng.uniform(0.85, 1.15))  # noqa: E731
    width = size * jitter()
    height = width if motion != "drawer" else 0.5 * width
    depth = max(0.2, 0.6 * width)
    elevation = max(0.0, 0.8 - height / 2)
    t, gap = 0.018, min(0.004, 0.02 * width)
    zc = elevation + height / 2
    bar = min(0.06, 0.3 * height if motion != "drawer" else 0.3 * width)  # [m] the bar's half length
    inset = min(0.06, 0.2 * width)  # [m] a door's handle from its free edge
    if motion == "drawer":
        half, y = (0.015, bar, 0.012), 0.0
    else:
        half, y = (0.015, 0.012, bar), (width / 2 - inset) * (1.0 if motion == "left" else -1.0)
    panel = ((t / 2, 0.0, zc), (t / 2, width / 2 - gap, height / 2 - gap))
    handle = ((t + half[0], y, zc), half)
    area = width * height
    mass = {"light": 5.0, "heavy": 30.0, "spring": 15.0, "catch": 10.0}[load] * area * jitter()
    r = abs(y - (-width / 2 if motion == "left" else width / 2)) if motion != "drawer" else 1.0  # [m] lever
    coulomb = {"light": 0.3, "heavy": 0.02 * mass * 9.81 + 1.0}.get(load, 0.3) * jitter()  # [N] at the handle
    damping = {"light": 2.0, "heavy": 40.0}.get(load, 5.0) * jitter()  # [N s/m] at the handle
    limit = math.radians(95.0) if motion != "drawer" else 0.8 * depth
    spring = preload = catch = 0.0
    if load == "spring":
        preload, full = 2.0 * jitter(), (4.0 + 8.0 * width) * jitter()  # [N] closed, fully open
        spring = (full - preload) / limit  # [N per rad or m] at the handle
    if load == "catch":
        catch = (4.0 + 16.0 * width) * jitter()
    travel = 0.005 / r if motion != "drawer" else 0.005
    # handle forces to joint efforts: x r for torques, x r^2 for a damper in rad/s
    part_load = PartLoad(coulomb=coulomb * r, spring=spring * r, preload=preload * r, catch=catch * r,
                         catch_travel=travel)  # fmt: skip
    if motion == "drawer":
        axis, point, joint = (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), "prismatic"
    else:
        axis = (0.0, 0.0, -1.0) if motion == "left" else (0.0, 0.0, 1.0)
        point, joint = (t / 2, -width / 2 if motion == "left" else width / 2, zc), "revolute"
    name = f"{load} {motion} {100 * size:.0f} cm"
    part = PartSpec(f"{name} ({motion})", joint, axis, point, (0.0, limit), panel, handle, friction=0.0,
                    damping=damping * r * r, mass=mass, load=part_load)  # fmt: skip
    color = tuple(float(c) for c in rng.uniform(0.25, 0.9, 3))
    return ObjectSpec(name, _carcass(width, height, depth, elevation), [part], color=color)
