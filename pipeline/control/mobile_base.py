"""The iiwa on an omnidirectional base with a lift (KUKA sells the iiwa on one: the KMR iiwa): one model, one URDF.

:func:`mobile_iiwa_urdf` composes the URDF at run time from the iiwa URDF of the installed ``pybullet`` package (never
copied into the repository) and the base of a :class:`MobileBaseConfig`, and writes it to a cache directory. The base's
degrees of freedom come first in the chain, as joints of the URDF, so the one URDF reader (yourdfpy, in
:class:`pipeline.control.motion.ArmKinematics`) and SAPIEN's loader read the whole robot alike::

    floor root --base_x (prismatic, x)--> --base_y (prismatic, y)--> --base_yaw (revolute, z)--> base_link
      base_link: the footprint (a box, colliding with the world), the arm's mount ``mount_offset`` ahead of its centre
      base_link --base_lift (prismatic, z: the arm's mount height above the floor)--> base_mount
      base_mount --fixed--> lbr_iiwa_link_0 ... lbr_iiwa_link_7

The root link sits on the floor; ``base_x`` and ``base_y`` [m] are where the base's centre is on the floor in the root's
frame, ``base_yaw`` [rad] its heading, ``base_lift`` [m] the height of the iiwa's base (link 0) above the floor. The
drivetrain (mecanum wheels) is not simulated: the virtual joints are driven under the velocity and acceleration
limits below, which is what an omnidirectional base's controller offers.
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

BASE_JOINTS = ("base_x", "base_y", "base_yaw", "base_lift")
"""The base's joints, first in the mobile robot's joint vector: q = (x [m], y [m], yaw [rad], lift [m], q_arm (7,))."""
BASE_JOINT_PREFIX = "base_"
"""Joints named so are the base's (pipeline.control.motion.ArmKinematics counts them)."""


@dataclass(frozen=True)
class MobileBaseConfig:
    """An omnidirectional base with a lift, sized like the KMR iiwa's (1.08 x 0.63 m) but smaller."""

    length: float = 0.7
    """[m] footprint along the base's heading (its x)."""
    width: float = 0.5
    """[m] footprint across it."""
    deck_height: float = 0.2
    """[m] top of the base's body above the floor (the footprint box runs from 2 cm above the floor to here)."""
    mount_offset: float = 0.2
    """[m] the arm's mount ahead of the footprint's centre, along the heading."""
    lift_range: tuple[float, float] = (0.2, 1.2)
    """[m] the arm's mount height above the floor, lowest and highest."""
    travel: float = 6.0
    """[m] the base's x and y stay within this of the root (the room)."""
    linear_speed: float = 0.4
    """[m/s] top speed of the base along x and y."""
    yaw_speed: float = 0.8
    """[rad/s] top turning speed."""
    lift_speed: float = 0.15
    """[m/s] top lift speed."""
    linear_acceleration: float = 0.6
    """[m/s^2] the base's acceleration limit along x and y."""
    yaw_acceleration: float = 1.2
    """[rad/s^2] its turning acceleration limit."""
    lift_acceleration: float = 0.4
    """[m/s^2] the lift's."""
    mass: float = 60.0
    """[kg] the base's body."""

    def __post_init__(self) -> None:
        lo, hi = self.lift_range
        if not (0 < self.deck_height <= lo < hi):
            raise ValueError(f"MobileBaseConfig: need 0 < deck_height <= lift_range[0] < lift_range[1], got "
                             f"deck {self.deck_height}, lift {self.lift_range}")  # fmt: skip
        if min(self.length, self.width, self.linear_speed, self.yaw_speed, self.lift_speed) <= 0:
            raise ValueError("MobileBaseConfig: sizes and speeds must be > 0")

    @property
    def velocity_limits(self) -> np.ndarray:
        """(4,) [m/s, m/s, rad/s, m/s] of BASE_JOINTS."""
        return np.array([self.linear_speed, self.linear_speed, self.yaw_speed, self.lift_speed])

    @property
    def acceleration_limits(self) -> np.ndarray:
        """(4,) [m/s^2, m/s^2, rad/s^2, m/s^2] of BASE_JOINTS."""
        return np.array([self.linear_acceleration, self.linear_acceleration, self.yaw_acceleration,
                         self.lift_acceleration])  # fmt: skip

    def footprint_corners(self, x: float, y: float, yaw: float) -> np.ndarray:
        """(4, 2) [m] the footprint's corners on the floor for the base's centre at (x, y) heading ``yaw``."""
        c, s = np.cos(yaw), np.sin(yaw)
        half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [self.length / 2, self.width / 2]
        return half @ np.array([[c, s], [-s, c]]) + [x, y]


def config_from_record(record: dict) -> MobileBaseConfig:
    """The MobileBaseConfig an episode recorded (its fields as JSON: tuples as lists); fields it does not know (from
    another version) are left out, missing ones take their defaults."""
    names = {f.name for f in fields(MobileBaseConfig)}
    return MobileBaseConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in record.items() if k in names})


def _cache_dir() -> Path:
    """Where composed URDFs are written: $AJAR_CACHE, else ~/.cache/ajar (generated files, never committed)."""
    root = os.environ.get("AJAR_CACHE") or Path.home() / ".cache" / "ajar"
    return Path(root) / "robots"


def _inertial(link: ET.Element, mass: float, box: tuple[float, float, float] = (0.1, 0.1, 0.1)) -> None:
    a, b, c = box
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=f"{mass}")
    ix, iy, iz = (mass / 12 * (b * b + c * c), mass / 12 * (a * a + c * c), mass / 12 * (a * a + b * b))
    ET.SubElement(inertial, "inertia", ixx=f"{ix}", ixy="0", ixz="0", iyy=f"{iy}", iyz="0", izz=f"{iz}")


def _box(link: ET.Element, size: tuple[float, float, float], centre: tuple[float, float, float], colour: str | None,
         collide: bool) -> None:  # fmt: skip
    for kind in ("visual", *(("collision",) if collide else ())):
        element = ET.SubElement(link, kind)
        ET.SubElement(element, "origin", xyz=" ".join(f"{v}" for v in centre), rpy="0 0 0")
        ET.SubElement(ET.SubElement(element, "geometry"), "box", size=" ".join(f"{v}" for v in size))
        if kind == "visual" and colour is not None:
            ET.SubElement(ET.SubElement(element, "material", name=f"base_{colour.replace(' ', '_')}"), "color",
                          rgba=colour)  # fmt: skip


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, axis: str, limits: tuple[float, float],
           velocity: float, origin: str = "0 0 0") -> None:  # fmt: skip
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    ET.SubElement(joint, "origin", xyz=origin, rpy="0 0 0")
    ET.SubElement(joint, "axis", xyz=axis)
    ET.SubElement(joint, "limit", lower=f"{limits[0]}", upper=f"{limits[1]}", effort="1e5", velocity=f"{velocity}")


def compose_mobile_urdf(arm_urdf: Path, config: MobileBaseConfig) -> str:
    """The URDF text of the iiwa of ``arm_urdf`` on the base of ``config`` (see the module docstring); mesh paths of
    the arm made absolute so the text may live anywhere."""
    try:
        arm = ET.parse(arm_urdf).getroot()
    except (ET.ParseError, OSError) as err:
        raise ValueError(f"{arm_urdf}: not a readable URDF ({err})") from err
    first = arm.find("link")
    if first is None:
        raise ValueError(f"{arm_urdf}: has no link to mount on the base")
    for mesh in arm.iter("mesh"):
        mesh.set("filename", str((arm_urdf.parent / mesh.get("filename", "")).resolve()))
    robot = ET.Element("robot", name=f"{arm.get('name', 'arm')}_on_mobile_base")
    c = config
    for name in ("base_root", "base_x_link", "base_y_link"):
        _inertial(ET.SubElement(robot, "link", name=name), 1.0)
    body = ET.SubElement(robot, "link", name="base_link")
    _inertial(body, c.mass, (c.length, c.width, c.deck_height))
    height = c.deck_height - 0.02
    _box(body, (c.length, c.width, height), (0.0, 0.0, 0.02 + height / 2), "0.85 0.55 0.1 1", collide=True)
    # the lift: a mast fixed on the deck behind the arm, from the deck to the highest mount, and a carriage plate
    # under the arm's base that rides it (visual only: the arm's own links and the footprint are what collide)
    mast = c.lift_range[1] + 0.05 - c.deck_height
    _box(body, (0.08, 0.16, mast), (c.mount_offset - 0.14, 0.0, c.deck_height + mast / 2), "0.3 0.3 0.32 1",
         collide=False)  # fmt: skip
    mount = ET.SubElement(robot, "link", name="base_mount")
    _inertial(mount, 5.0)
    _box(mount, (0.28, 0.2, 0.03), (-0.04, 0.0, -0.015), "0.3 0.3 0.32 1", collide=False)
    _joint(robot, "base_x", "prismatic", "base_root", "base_x_link", "1 0 0", (-c.travel, c.travel), c.linear_speed)
    _joint(robot, "base_y", "prismatic", "base_x_link", "base_y_link", "0 1 0", (-c.travel, c.travel), c.linear_speed)
    _joint(robot, "base_yaw", "revolute", "base_y_link", "base_link", "0 0 1", (-2 * np.pi, 2 * np.pi), c.yaw_speed)
    _joint(robot, "base_lift", "prismatic", "base_link", "base_mount", "0 0 1", c.lift_range, c.lift_speed,
           origin=f"{c.mount_offset} 0 0")  # fmt: skip
    fixed = ET.SubElement(robot, "joint", name="base_to_arm", type="fixed")
    ET.SubElement(fixed, "parent", link="base_mount")
    ET.SubElement(fixed, "child", link=first.get("name"))
    ET.SubElement(fixed, "origin", xyz="0 0 0", rpy="0 0 0")
    for element in arm:
        robot.append(element)
    ET.indent(robot)
    return ET.tostring(robot, encoding="unicode")


def mobile_iiwa_urdf(config: MobileBaseConfig | None = None, arm_urdf: Path | None = None) -> Path:
    """Path of the composed URDF of the iiwa (``arm_urdf``, default the pybullet package's) on ``config``'s base,
    written once per configuration to the cache directory ($AJAR_CACHE, else ~/.cache/ajar)."""
    from pipeline.control.motion import default_iiwa_urdf

    config = config if config is not None else MobileBaseConfig()
    arm_urdf = Path(arm_urdf) if arm_urdf is not None else default_iiwa_urdf()
    text = compose_mobile_urdf(arm_urdf, config)
    key = hashlib.sha1((text + repr(asdict(config))).encode()).hexdigest()[:12]
    path = _cache_dir() / f"iiwa_mobile_{key}.urdf"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.tmp")
        partial.write_text(text)
        partial.replace(path)  # atomic: parallel bench workers may write the same file
    return path


def T_world_root(floor_z: float, config: MobileBaseConfig | None = None) -> np.ndarray:
    """(4, 4) the mobile robot's root (on the floor at ``floor_z`` [m]) in the world, placed so that with the base
    joints at (0, 0, 0, lift) the arm's base (link 0) stands at the world's x = y = 0, heading +x."""
    config = config if config is not None else MobileBaseConfig()
    T = np.eye(4)
    T[:3, 3] = [-config.mount_offset, 0.0, floor_z]
    return T


def home_base(floor_z: float, config: MobileBaseConfig | None = None) -> np.ndarray:
    """(4,) the base joints that put the arm's base at the world's origin (the fixed-base robot's frame) with the
    floor at ``floor_z`` [m] (< 0): x = y = yaw = 0, lift = -floor_z clipped to the lift's range."""
    config = config if config is not None else MobileBaseConfig()
    return np.array([0.0, 0.0, 0.0, float(np.clip(-floor_z, *config.lift_range))])
