"""Procedural articulated objects with ground truth, built in SAPIEN (PartNet-Mobility cannot be downloaded here).

An object is described by an :class:`ObjectSpec` in its own frame O: origin on the floor below the middle of
its front face, +x out of the front (toward whoever opens it), +z up, +y to the opener's right. Each moving part
(:class:`PartSpec`) carries its joint's ground truth -- type, axis, a point on it, limits -- from which
:meth:`PartSpec.twist_world` gives the paper's screw in any frame. :func:`build` turns a spec into a SAPIEN
articulation and returns the handles the world needs (link of each part, its joint index).

Objects: the paper's ambiguous cabinet (:func:`ambiguous_cabinet`) and randomised families (:data:`FAMILIES`,
:func:`random_object`): cupboards hinged left or right, wall flaps (top hinge), ovens and dishwashers (bottom
hinge), drawers, sliding doors, fridges and microwaves, each drawn from a seed in size, handle placement and
orientation, colour, joint friction, damping and limits. Adding a family is one line of FAMILIES.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline import screw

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

    @property
    def handle_center_O(self) -> np.ndarray:
        return np.array(self.handle[0], dtype=np.float64)

    def twist_O(self) -> np.ndarray:
        """(6,) normalised twist (v, omega) in frame O at the closed configuration."""
        point = None if self.joint_type == "prismatic" else np.array(self.point_O, dtype=np.float64)
        return screw.twist_from_joint(self.joint_type, np.array(self.axis_O, dtype=np.float64), point)

    def twist_in(self, T_frame_O: np.ndarray) -> np.ndarray:
        """(6,) the part's twist expressed in another frame (say the grasp frame B): adjoint(T_frame_O) xi_O."""
        return screw.adjoint(T_frame_O) @ self.twist_O()


@dataclass(frozen=True)
class ObjectSpec:
    """A base made of boxes plus moving parts, in frame O."""

    name: str
    base: list[Box]
    parts: list[PartSpec]
    color: tuple[float, float, float] = (0.55, 0.4, 0.3)
    handle_color: tuple[float, float, float] = (0.15, 0.15, 0.15)
    part_colors: list[tuple[float, float, float]] = field(default_factory=list)


def ambiguous_cabinet(width: float = 0.8, height: float = 0.8, depth: float = 0.45, gap: float = 0.004) -> ObjectSpec:
    """The paper's first figure: four closed doors that look alike, with identical centred handles.

    Index 0 top left, hinged on its left edge; 1 top right, hinged on its right edge; 2 bottom left, a drawer;
    3 bottom right, a door sliding sideways (toward the middle, in front of the left half's frame).
    "Left" is the opener's left (-y). Sizes [m].
    """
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
    for index, (name, joint, axis, point, limits) in enumerate(
        [
            # the free edge swings out toward +x: about -z for a left hinge, +z for a right one
            ("top left, hinged left", "revolute", (0, 0, -1.0), (0.0, -width / 2, 0.0), (0.0, np.pi / 2)),
            ("top right, hinged right", "revolute", (0, 0, 1.0), (0.0, width / 2, 0.0), (0.0, np.pi / 2)),
            ("bottom left, drawer", "prismatic", (1.0, 0, 0), (0.0, 0.0, 0.0), (0.0, 0.3)),
            ("bottom right, sliding", "prismatic", (0, -1.0, 0), (0.0, 0.0, 0.0), (0.0, 0.3)),
        ]
    ):
        left, top = index in (0, 2), index < 2
        y = -width / 4 if left else width / 4
        z = 3 * height / 4 if top else height / 4
        x = door_t / 2 + (door_t + 0.002 if index == 3 else 0.0)  # the sliding door runs on an outer track
        panel = ((x, y, z), half)
        handle = ((x + door_t / 2 + handle_half[0], y, z), handle_half)
        if joint == "revolute":  # hinge on the door's outer vertical edge, in the door's plane
            edge = -1 if index == 0 else 1
            point = (x, y + edge * door_w / 2, z)
        parts.append(PartSpec(name, joint, axis, point, limits, panel, handle))
    return ObjectSpec("ambiguous cabinet", base, parts)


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


@dataclass
class BuiltObject:
    """A spec built in a SAPIEN scene. Iterating gives ``(articulation, part_links)``."""

    articulation: object
    """The SAPIEN articulation (its active joint i moves part i)."""
    part_links: list
    """Per part, its SAPIEN link, in ``spec.parts`` order."""
    base_link: object
    """The fixed base link."""

    @property
    def part_segmentation_ids(self) -> list[int]:
        """Per part, the id its pixels carry in the camera's segmentation image."""
        return [link.entity.per_scene_id for link in self.part_links]

    @property
    def base_segmentation_id(self) -> int:
        return self.base_link.entity.per_scene_id

    def __iter__(self):
        return iter((self.articulation, self.part_links))


PART_DENSITY = 400.0
"""[kg/m^3] of doors, drawers and handles: a hollow-core or thin-board panel. PhysX's joint friction scales with the
joint's constraint force, so solid-wood masses (SAPIEN's default 1000) made a wide door's hinge stick like a lock."""


def build(scene, spec: ObjectSpec, T_world_O: np.ndarray) -> BuiltObject:
    """Build ``spec`` as a fixed-base SAPIEN articulation at pose ``T_world_O`` (4, 4)."""
    import sapien

    T_world_O = screw.check_rigid_transform(T_world_O, "T_world_O")
    builder = scene.create_articulation_builder()
    base = builder.create_link_builder()
    base.set_name(f"{spec.name}: base")
    for centre, half in spec.base:
        base.add_box_collision(sapien.Pose(centre), half)
        base.add_box_visual(sapien.Pose(centre), half, material=spec.color)
    for i, part in enumerate(spec.parts):
        link = builder.create_link_builder(base)
        link.set_name(f"{spec.name}: {part.name}")
        T_joint = part_link_in_O(part)  # SAPIEN joints move along/about their frame's x axis
        link.set_joint_name(f"joint {i}: {part.name}")
        # the part's link frame is the joint frame at the closed configuration
        link.set_joint_properties(
            part.joint_type, [list(part.limits)], _sapien_pose(T_joint), sapien.Pose(), part.friction, part.damping
        )
        T_link_O = screw.inverse_transform(T_joint)
        color = spec.part_colors[i] if i < len(spec.part_colors) else spec.color
        for (centre, half), material in ((part.panel, color), (part.handle, spec.handle_color)):
            T_shape = T_link_O.copy()
            T_shape[:3, 3] = T_link_O[:3, :3] @ np.array(centre) + T_link_O[:3, 3]
            pose = _sapien_pose(T_shape)
            link.add_box_collision(pose, half, density=PART_DENSITY)
            link.add_box_visual(pose, half, material=material)
    articulation = builder.build(fix_root_link=True)
    for joint, part in zip(articulation.get_active_joints(), spec.parts, strict=True):
        joint.set_friction(part.friction)  # the builder's friction argument does not reach the joint
    links = {link.get_name(): link for link in articulation.get_links()}
    for part in spec.parts:
        if part.joint_type == "revolute" and abs(part.axis_O[2]) < 0.5:
            # a flap or oven door on a horizontal hinge is counterbalanced (gas struts, springs): its weight
            # neither slams it open nor has to be lifted, as with the real thing
            links[f"{spec.name}: {part.name}"].set_disable_gravity(True)
    articulation.set_root_pose(_sapien_pose(T_world_O))
    parts = [links[f"{spec.name}: {p.name}"] for p in spec.parts]
    return BuiltObject(articulation, parts, links[f"{spec.name}: base"])


def part_link_in_O(part: PartSpec) -> np.ndarray:
    """(4, 4) frame of a part's link (= its joint frame at the closed configuration) in O: x along the joint
    axis, origin on the hinge line (revolute) or at the panel centre (prismatic)."""
    T = np.eye(4)
    T[:3, :3] = _rotation_x_to(np.array(part.axis_O, dtype=np.float64))
    T[:3, 3] = part.point_O if part.joint_type == "revolute" else part.panel[0]
    return T


def _sapien_pose(T: np.ndarray):
    import sapien

    return sapien.Pose(T[:3, 3], _quat_of(T[:3, :3]))


def _rotation_x_to(axis: np.ndarray) -> np.ndarray:
    """A rotation whose x axis is ``axis``."""
    x = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0, 1]) if abs(x[2]) < 0.9 else np.array([0.0, 1, 0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def _quat_of(R: np.ndarray) -> np.ndarray:
    """wxyz quaternion of a rotation matrix (SAPIEN's order)."""
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])
