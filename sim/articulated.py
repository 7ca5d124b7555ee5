"""Articulated objects from URDF (and MJCF, through MuJoCo's compiler): one loader, one ground truth.

Every object Ajar simulates -- a model someone else made, our procedural families, the ambiguous cabinet -- is a
URDF file that SAPIEN's URDF loader builds (:meth:`sim.world.World`) and that :func:`load_urdf` reads (with
yourdfpy, the one URDF reader of the project) into an :class:`ArticulatedModel`: its links with their visual
geometry as triangle meshes, and one :class:`Part` per movable joint (revolute, continuous, prismatic) with the
joint's ground truth read from the file.

Frames: O is the file's root link frame (scaled by ``scale``), placed in the world at ``WorldConfig.T_world_object``.
Joint coordinates: a file's joint value q is mapped to an *opening* coordinate s >= 0 (what the rest of Ajar calls
the part's joint position): the closed configuration is the end of the joint's range nearest zero, and opening
runs toward the other end, so q = closed_q + direction * s with direction = +1 or -1. Ranges such as [-2.09, 0]
(closed at 0, opening toward negative q) are common in MuJoCo models. A continuous joint opens over
:data:`CONTINUOUS_RANGE` from 0 (it turns on freely in the simulator: PhysX cannot limit a free joint once built).

Where a person would grasp a part (:attr:`Part.grasp_O`): on its link or visual named like a handle or knob
(:data:`HANDLE_WORDS`) if there is one; else on the small visuals that stand out of the front of its panels, if
any (:func:`_protruding_handle`: MJCF models mark handles with sites, which carry no geometry); else on the part's
outward face near its free edge (revolute: 4-8 cm in
from the edge farthest from the axis, halfway along it; prismatic: the face's middle). The outward face is the one
the opening motion pushes forward: its normal along the velocity of the part's far points (revolute) or along the
slide (a drawer); when that face is a thin edge (a sliding door), the largest face across the motion facing away
from the object's middle.

Geometry: box, cylinder, sphere, mesh and ``<capsule radius length>`` (a cylinder of that radius and length along
z capped by half spheres, as SAPIEN, Drake and PyBullet read it). yourdfpy knows no capsule: a file with capsules
is read from a copy (:func:`_readable_copy`, cached in this user's ``urdf`` cache: :func:`user_cache_dir`) whose
capsules are OBJ meshes and whose other mesh paths are absolute; :attr:`ArticulatedModel.urdf_path` stays the file
given, whose capsules SAPIEN 3.0.3's URDF loader builds itself (a PhysX capsule, no mesh).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import stat
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import screw
from sim.loads import PartLoad

log = logging.getLogger("ajar.articulated")

CONTINUOUS_RANGE = np.pi / 2
"""[rad] the opening range given to a continuous joint (its file states none)."""
DEFAULT_FRICTION = 0.05
"""[1] PhysX joint friction of a movable joint whose file gives no ``<dynamics friction>``."""
MAX_FRICTION_COEFFICIENT = 0.2
"""URDF's ``<dynamics friction>`` is a force [N or N m]; PhysX takes a coefficient of the joint's constraint force.
Our own files write the coefficient (0.02-0.1); a value above this is read as a force PhysX cannot represent (the
Franka kitchen's 2 N m, converted from MuJoCo's frictionloss) and DEFAULT_FRICTION is used instead."""
DEFAULT_DAMPING = 1.0
"""[N m s/rad or N s/m] joint damping of a movable joint whose file gives no ``<dynamics damping>``."""
HANDLE_WORDS = ("handle", "knob", "pull")
"""A link or visual whose name contains one of these (case-insensitive) is a handle."""
MOVABLE = ("revolute", "continuous", "prismatic")
GENERIC_NAMES = ("scene", "robot", "object", "mobility")
"""A URDF's robot name that says nothing (scene-synthesizer writes "Scene"): the file's stem names the model."""


class ModelError(ValueError):
    """A model file Ajar cannot load: the message names the file and what is wrong with it."""


@dataclass(frozen=True)
class Mesh:
    """One visual element as triangles, in its link's frame."""

    vertices: np.ndarray
    """(V, 3) [m] in the link frame (scaled)."""
    faces: np.ndarray
    """(F, 3) int vertex indices."""
    rgba: tuple[float, float, float, float]
    name: str
    """The visual's name in the file ('' if it has none)."""
    handle: bool
    """This visual, or its link, is named like a handle (HANDLE_WORDS)."""


@dataclass(frozen=True)
class Link:
    """One link of the model's tree."""

    name: str
    parent: str | None
    """The parent link (None for the root)."""
    joint: str | None
    """The joint from the parent (None for the root)."""
    joint_type: str
    """'fixed', 'revolute', 'continuous' or 'prismatic' ('' for the root)."""
    T_parent_joint: np.ndarray
    """(4, 4) the joint frame in the parent link's frame (the joint's origin; [m], scaled)."""
    axis_joint: np.ndarray
    """(3,) unit joint axis in the joint frame (zeros for a fixed joint)."""
    meshes: tuple[Mesh, ...]


@dataclass(frozen=True)
class Part:
    """One movable joint and the links it moves: the unit an operator clicks and Ajar opens."""

    name: str
    """The joint's name in the file."""
    link: str
    """The joint's child link."""
    links: tuple[str, ...]
    """The child link and every link fixed to it (a handle on its own link, say)."""
    joint_type: screw.JointType
    file_joint_type: str
    """'revolute', 'continuous' or 'prismatic' as the file says."""
    axis_O: np.ndarray
    """(3,) unit joint axis in O at the closed configuration, signed so that positive motion opens the part."""
    point_O: np.ndarray
    """(3,) [m] a point on a revolute axis in O (the joint origin; for prismatic joints, the same)."""
    limits: tuple[float, float]
    """[rad or m] the opening range (0, range): 0 is closed."""
    closed_q: float
    """[rad or m] the file's joint value at the closed configuration."""
    direction: int
    """+1 or -1: file q = closed_q + direction * opening."""
    friction: float
    """[1] PhysX joint friction."""
    damping: float
    """[N m s/rad or N s/m] joint damping."""
    T_O_link: np.ndarray
    """(4, 4) the child link's frame in O at the closed configuration."""
    triangles_link: np.ndarray
    """(T, 3, 3) [m] every triangle of the part's links, in the child link's frame."""
    grasp_O: np.ndarray
    """(3,) [m] where a person would grasp the closed part (see the module docstring), in O."""
    normal_O: np.ndarray
    """(3,) unit outward normal of the grasped face in O (the hand approaches along -normal_O)."""
    click_points_O: np.ndarray
    """(M, 3) [m] points a person might click to grasp, nearest first: the front of the named handle, or the
    outward face around :attr:`grasp_O`. The first row is grasp_O."""
    named_handle: bool
    """The grasp is on a handle: a link or visual named like one, or (:attr:`handle_by_shape`) visuals that stand
    out of the part's front."""
    handle_by_shape: bool
    """The handle was found by its shape (:func:`_protruding_handle`), not by its name."""
    surface_points_O: np.ndarray
    """(K, 3) [m] points spread over the part's surfaces, closed, in O (reach and clearance checks)."""
    load: PartLoad | None = None
    """Dry friction, a return spring or a catch beyond the file's damping (sim.loads; the procedural objects' own:
    a URDF cannot say them), or None."""

    @property
    def handle_center_O(self) -> np.ndarray:
        """(3,) [m] the grasp point in O (older name)."""
        return self.grasp_O

    def click_span_O(self, margin: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Where along a named handle a person may click: (points (M, 3) [m] near the front's mid-line, their
        coordinate (M,) [m] along the handle's longest extent, (lo, hi) [m] the coordinates within ``margin`` of
        its ends); None when the grasp is not on a named handle (the click is then near grasp_O)."""
        points = self.click_points_O
        if not self.named_handle or len(points) <= 3:
            return None
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        along = centred @ vt[0]  # the handle's longest extent on its front
        across = np.abs(centred @ vt[1])
        line = across <= np.percentile(across, 30)  # near the front's mid-line
        lo, hi = along.min() + margin, along.max() - margin
        if hi <= lo:
            lo = hi = 0.5 * (along.min() + along.max())
        return points[line], along[line], np.array([lo, hi])

    def click_extremes_O(self, margin: float = 0.01) -> np.ndarray:
        """(N, 3) [m] the grasp point and, on a named handle, the two clicks nearest its ends (the stance search
        checks the reach from each: the emulated operator clicks anywhere along the handle)."""
        span = self.click_span_O(margin)
        if span is None:
            return self.grasp_O[None].copy()
        points, along, (lo, hi) = span
        ends = [points[np.argmin(np.abs(along - s))] for s in (lo, hi)]
        return np.vstack([self.grasp_O, *ends])

    def twist_O(self) -> np.ndarray:
        """(6,) unit twist (v, omega) in O at the closed configuration, opening positive."""
        point = None if self.joint_type == "prismatic" else self.point_O
        return screw.twist_from_joint(self.joint_type, self.axis_O, point)

    def twist_in(self, T_frame_O: np.ndarray) -> np.ndarray:
        """(6,) the part's twist expressed in another frame (say the grasp frame B): adjoint(T_frame_O) xi_O."""
        return screw.adjoint(T_frame_O) @ self.twist_O()

    def file_q(self, opening: float) -> float:
        """[rad or m] the file's joint value at ``opening`` [rad or m]."""
        return self.closed_q + self.direction * float(opening)

    def opening(self, file_q: float) -> float:
        """[rad or m] the opening coordinate of the file's joint value."""
        return self.direction * (float(file_q) - self.closed_q)


@dataclass(frozen=True)
class ArticulatedModel:
    """An articulated object as loaded from its file (see the module docstring)."""

    name: str
    urdf_path: Path
    """The URDF SAPIEN loads (for an MJCF, the URDF it was compiled into)."""
    scale: float
    """Every length of the file is multiplied by this."""
    links: dict[str, Link]
    """By name, in the file's order."""
    root: str
    parts: list[Part]
    """One per movable joint, in the file's order."""
    source: str = ""
    """Where it came from: the file given (URDF or MJCF), or 'procedural'."""
    part_colors: list = field(default_factory=list)

    def part_index(self, joint_name: str) -> int:
        """The index of the part moved by joint ``joint_name``; ModelError listing the movable joints if none."""
        for i, part in enumerate(self.parts):
            if part.name == joint_name:
                return i
        raise ModelError(
            f"{self.source or self.urdf_path}: no movable joint named {joint_name!r}; "
            f"movable joints: {[p.name for p in self.parts]}"
        )

    def link_poses_O(self, opening: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """(4, 4) every link's frame in O with the parts at ``opening`` (n_parts,) [rad or m] (default closed)."""
        opening = np.zeros(len(self.parts)) if opening is None else np.asarray(opening, dtype=np.float64)
        if opening.shape != (len(self.parts),):
            raise ValueError(f"opening must be ({len(self.parts)},), got {opening.shape}")
        q_by_joint = {p.name: p.file_q(s) for p, s in zip(self.parts, opening, strict=True)}
        return _forward_kinematics(self.links, self.root, q_by_joint)

    @property
    def bounds_O(self) -> np.ndarray:
        """(2, 3) [m] the closed model's axis-aligned bounding box in O."""
        return _bounds(self.links, self.link_poses_O())


# ------------------------------------------------------------------------------------------------ loading
def load_model(
    path: Path, scale: float = 1.0, cache_dir: Path | None = None, closed: dict[str, float] | None = None
) -> ArticulatedModel:
    """A URDF (``.urdf``) or MJCF (``.xml``, ``.mjcf``) file as an ArticulatedModel; ModelError on bad input.
    ``closed`` names joints whose closed value is not the range end nearest zero (say a laptop lid closed at its
    upper limit) and gives it, in the file's units."""
    path = Path(path)
    if path.suffix.lower() == ".urdf":
        return load_urdf(path, scale, closed=closed)
    if path.suffix.lower() in (".xml", ".mjcf"):
        return load_mjcf(path, scale, cache_dir, closed)
    raise ModelError(f"{path}: not a model file (expected .urdf, or .xml / .mjcf for MJCF)")


def load_mjcf(
    path: Path, scale: float = 1.0, cache_dir: Path | None = None, closed: dict[str, float] | None = None
) -> ArticulatedModel:
    """An MJCF file, compiled by MuJoCo and written as URDF (sim.mjcf), then loaded as any URDF."""
    from sim.mjcf import mjcf_to_urdf

    cache_dir = user_cache_dir("mjcf") if cache_dir is None else private_dir(Path(cache_dir))
    try:
        urdf_path = mjcf_to_urdf(Path(path), cache_dir)
    except OSError as err:  # the cache's writes: MuJoCo reports a file it cannot read as a ValueError (MjcfError)
        raise _cache_write_error(path, cache_dir, err) from err
    model = load_urdf(urdf_path, scale, closed=closed)
    return _with_source(model, str(path), Path(path).stem)


def _with_source(model: ArticulatedModel, source: str, name: str) -> ArticulatedModel:
    from dataclasses import replace

    return replace(model, source=source, name=name)


def load_urdf(
    path: Path, scale: float = 1.0, name: str | None = None, closed: dict[str, float] | None = None
) -> ArticulatedModel:
    """Read a URDF's tree, visual meshes and movable joints (see the module docstring). ModelError when the file
    cannot be read or parsed, a mesh cannot be loaded, or no joint moves."""
    import yourdfpy

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such file")
    if not (np.isfinite(scale) and scale > 0):
        raise ModelError(f"{path}: scale must be a positive number, got {scale}")
    try:
        ET.parse(path)  # yourdfpy's parser recovers from broken XML; say that it is broken instead
        readable = _readable_copy(path)
        urdf = yourdfpy.URDF.load(str(readable), build_scene_graph=False, load_meshes=False)
    except ModelError:
        raise
    except Exception as err:  # noqa: BLE001 -- yourdfpy raises many kinds; all mean the file is not usable
        raise ModelError(f"{path}: not a readable URDF ({type(err).__name__}: {err})") from err
    robot = urdf.robot
    materials = {m.name: m for m in robot.materials if m.name}
    child_of = {j.child: j for j in robot.joints}
    roots = [link.name for link in robot.links if link.name not in child_of]
    if len(roots) != 1:
        raise ModelError(f"{path}: a URDF needs exactly one root link, found {roots}")
    links: dict[str, Link] = {}
    for link in robot.links:
        joint = child_of.get(link.name)
        links[link.name] = Link(
            name=link.name,
            parent=joint.parent if joint else None,
            joint=joint.name if joint else None,
            joint_type=joint.type if joint else "",
            T_parent_joint=_scaled(
                joint.origin if joint is not None and joint.origin is not None else np.eye(4), scale
            ),
            axis_joint=_joint_axis(joint, path) if joint is not None else np.zeros(3),
            meshes=tuple(_link_meshes(link, path, scale, materials)),
        )
    for joint in robot.joints:
        if joint.type not in ("fixed", *MOVABLE):
            raise ModelError(f"{path}: joint {joint.name!r} is {joint.type}; Ajar handles fixed and {MOVABLE} joints")
    movable = [j for j in robot.joints if j.type in MOVABLE]
    if not movable:
        raise ModelError(f"{path}: no movable joint (revolute, continuous or prismatic): nothing to open")
    closed = dict(closed or {})
    unknown = sorted(set(closed) - {j.name for j in movable})
    if unknown:
        raise ModelError(f"{path}: closed values given for {unknown}, which are not movable joints of the file")
    try:
        ends = {j.name: _closed_end(j, scale, closed.get(j.name)) for j in movable}
    except ModelError as err:
        raise ModelError(f"{path}: {err}") from err
    T_O = _forward_kinematics(links, roots[0], {name: end[0] for name, end in ends.items()})
    bounds = _bounds(links, T_O)
    parts = [_part(j, ends[j.name], links, T_O, bounds, path) for j in movable]
    if name is None:
        name = robot.name if robot.name and robot.name.lower() not in GENERIC_NAMES else path.stem
    return ArticulatedModel(
        name=name, urdf_path=path, scale=float(scale), links=links, root=roots[0], parts=parts, source=str(path)
    )


def _scaled(T: np.ndarray, scale: float) -> np.ndarray:
    T = np.array(T, dtype=np.float64)
    T[:3, 3] *= scale
    return T


def _joint_axis(joint, path: Path) -> np.ndarray:
    if joint.type == "fixed":
        return np.zeros(3)
    axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, dtype=np.float64)
    norm = np.linalg.norm(axis)
    if not (np.all(np.isfinite(axis)) and norm > 1e-9):
        raise ModelError(f"{path}: joint {joint.name!r} has a zero or invalid axis {axis}")
    return axis / norm


def _closed_end(joint, scale: float, closed: float | None = None) -> tuple[float, int, float]:
    """(closed q, direction, range) of a movable joint, in the file's units (prismatic: scaled metres); ``closed``
    (file units, unscaled) overrides the rule "the range end nearest zero" with one of the two ends."""
    if joint.type == "continuous" or joint.limit is None or joint.limit.lower is None or joint.limit.upper is None:
        if joint.type == "prismatic":
            raise ModelError(f"prismatic joint {joint.name!r} has no <limit lower upper>: its range is unknown")
        start = 0.0 if closed is None else float(closed)
        return start, 1, CONTINUOUS_RANGE
    lower, upper = float(joint.limit.lower), float(joint.limit.upper)
    factor = scale if joint.type == "prismatic" else 1.0
    lower, upper = lower * factor, upper * factor
    if not upper > lower:
        raise ModelError(f"joint {joint.name!r} has an empty range [{lower}, {upper}]")
    if closed is not None:
        closed = float(closed) * factor
        if min(abs(closed - lower), abs(closed - upper)) > 1e-6 * max(1.0, abs(closed)):
            raise ModelError(f"joint {joint.name!r}: closed at {closed} is not an end of its range [{lower}, {upper}]")
        return (lower, 1, upper - lower) if abs(closed - lower) <= abs(closed - upper) else (upper, -1, upper - lower)
    if abs(lower) <= abs(upper):
        return lower, 1, upper - lower
    return upper, -1, upper - lower


def _motion(link: Link, q: float) -> np.ndarray:
    """(4, 4) the joint's motion at q, in the joint frame."""
    if link.joint_type in ("revolute", "continuous"):
        return screw.exp(np.r_[np.zeros(3), link.axis_joint], q)
    if link.joint_type == "prismatic":
        T = np.eye(4)
        T[:3, 3] = link.axis_joint * q
        return T
    return np.eye(4)


def _forward_kinematics(links: dict[str, Link], root: str, q_by_joint: dict[str, float]) -> dict[str, np.ndarray]:
    poses = {root: np.eye(4)}
    pending = [name for name in links if name != root]
    while pending:
        progressed = []
        for name in pending:
            link = links[name]
            if link.parent in poses:
                poses[name] = poses[link.parent] @ link.T_parent_joint @ _motion(link, q_by_joint.get(link.joint, 0.0))
                progressed.append(name)
        if not progressed:
            raise ModelError(f"links {pending} are not connected to the root {root!r}")
        pending = [n for n in pending if n not in progressed]
    return poses


def _triangles(links: dict[str, Link], names, T_frame_link: dict[str, np.ndarray], handles: bool | None = None,
               opaque: bool = False):  # fmt: skip
    """(T, 3, 3) triangles of the named links' meshes in one frame (handles None: all; True/False: only those;
    ``opaque``: leave out see-through visuals, alpha < 0.5, such as a window's glass)."""
    out = []
    for name in names:
        T = T_frame_link[name]
        for mesh in links[name].meshes:
            if handles is not None and mesh.handle != handles:
                continue
            if opaque and mesh.rgba[3] < 0.5:
                continue
            v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
            out.append(v[mesh.faces])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def _bounds(links: dict[str, Link], T_O: dict[str, np.ndarray]) -> np.ndarray:
    tris = _triangles(links, list(links), T_O)
    if len(tris) == 0:
        return np.zeros((2, 3))
    flat = tris.reshape(-1, 3)
    return np.stack([flat.min(axis=0), flat.max(axis=0)])


def _subtree_fixed(links: dict[str, Link], top: str) -> list[str]:
    """``top`` and every link attached to it through fixed joints only."""
    out, frontier = [top], [top]
    while frontier:
        parent = frontier.pop()
        for link in links.values():
            if link.parent == parent and link.joint_type == "fixed":
                out.append(link.name)
                frontier.append(link.name)
    return out


# ------------------------------------------------------------------------------------------------ meshes
def _is_handle_name(name: str | None) -> bool:
    return bool(name) and any(word in name.lower() for word in HANDLE_WORDS)


def _link_meshes(link, path: Path, scale: float, materials: dict):
    handle_link = _is_handle_name(link.name)
    for k, visual in enumerate(link.visuals):
        vertices, faces = _geometry(visual.geometry, path, f"link {link.name!r} visual {k}")
        if len(faces) == 0:
            continue
        T = np.eye(4) if visual.origin is None else np.asarray(visual.origin, dtype=np.float64)
        vertices = (vertices @ T[:3, :3].T + T[:3, 3]) * scale
        yield Mesh(vertices, faces, _rgba(visual.material, materials), visual.name or "",
                   handle_link or _is_handle_name(visual.name))  # fmt: skip


def _rgba(material, materials: dict) -> tuple[float, float, float, float]:
    if material is not None and material.color is None and material.name in materials:
        material = materials[material.name]
    if material is not None and material.color is not None and material.color.rgba is not None:
        return tuple(float(c) for c in material.color.rgba)
    return (0.6, 0.6, 0.6, 1.0)


def _geometry(geometry, path: Path, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), faces (F, 3)) of a URDF geometry element, in the visual's frame, unscaled."""
    import trimesh

    if geometry is None:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    if geometry.box is not None:
        mesh = trimesh.creation.box(extents=np.asarray(geometry.box.size, dtype=np.float64))
    elif geometry.cylinder is not None:
        mesh = trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length, sections=24)
    elif geometry.sphere is not None:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=geometry.sphere.radius)
    elif geometry.mesh is not None:
        mesh = _load_mesh(geometry.mesh.filename, path, what)
        if geometry.mesh.scale is not None:
            mesh.apply_scale(np.broadcast_to(np.asarray(geometry.mesh.scale, dtype=np.float64), (3,)))
    else:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _find_mesh(filename: str, urdf_path: Path) -> Path | None:
    """The file a URDF's mesh filename names: beside the URDF, absolute, or (``package://pkg/meshes/x.obj``) its
    path less the leading folders, beside the URDF; None if none of these exists."""
    name = re.sub(r"^(package|file)://", "", filename)
    candidates = [urdf_path.parent / name, Path(name)]
    parts = Path(name).parts
    candidates += [urdf_path.parent / Path(*parts[i:]) for i in range(1, len(parts))]
    return next((c for c in candidates if c.is_file()), None)


def _load_mesh(filename: str, urdf_path: Path, what: str):
    import trimesh

    found = _find_mesh(filename, urdf_path)
    if found is None:
        raise ModelError(f"{urdf_path}: {what}: mesh file {filename!r} not found (looked beside the URDF)")
    try:
        loaded = trimesh.load(str(found), force="mesh", process=False)
    except Exception as err:  # noqa: BLE001 -- trimesh raises many kinds for formats it cannot read
        raise ModelError(f"{urdf_path}: {what}: cannot read mesh {found} ({type(err).__name__}: {err})") from err
    if not isinstance(loaded, trimesh.Trimesh):
        raise ModelError(f"{urdf_path}: {what}: mesh {found} holds no triangles")
    return loaded


URDF_COPIES = "urdf"
"""This user's cache (:func:`user_cache_dir`) of the readable copies of URDFs with capsules (:func:`_readable_copy`)."""
COPY_VERSION = "1"
"""Part of a copy's cache key: bump it when what is written for the same file changes."""


def _readable_copy(path: Path) -> Path:
    """``path`` when yourdfpy reads every geometry in it; for a file with ``<capsule>`` elements, a copy (in a folder
    keyed by the file's text and place) whose capsules are OBJ meshes of the same shape and whose other relative mesh
    paths are absolute, so that it still finds them. ModelError on a capsule without a positive radius and length."""
    from sim.meshes import capsule_mesh, obj_text

    text = path.read_text()
    if "capsule" not in text:
        return path
    root = ET.fromstring(text)
    capsules = list(root.iter("capsule"))
    if not capsules:
        return path
    folder = user_cache_dir(URDF_COPIES)
    folder = folder / f"{path.stem}-{file_digest(COPY_VERSION + str(path.resolve()) + chr(0) + text)}"
    target = folder / path.name
    if target.is_file():
        return target
    meshes: dict[str, str] = {}
    for element in root.iter("mesh"):
        found = _find_mesh(element.get("filename", ""), path)
        if found is not None:
            element.set("filename", str(found.resolve()))
    for element in capsules:
        try:
            radius, length = float(element.get("radius", "nan")), float(element.get("length", "nan"))
        except ValueError:
            radius = length = float("nan")
        if not (radius > 0 and length >= 0 and np.isfinite(radius) and np.isfinite(length)):
            raise ModelError(f"{path}: a <capsule> needs a positive radius and a length >= 0, got {element.attrib}")
        name = f"capsule_r{radius:.6g}_l{length:.6g}.obj"
        meshes[name] = obj_text(*capsule_mesh(radius, length / 2))
        element.tag = "mesh"
        element.attrib.clear()
        element.set("filename", str(folder / name))
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    except OSError as err:
        raise _cache_write_error(path, folder.parent, err) from err
    try:  # written beside, then renamed: a reader in another process never sees half a copy
        for name, obj in meshes.items():
            (staging / name).write_text(obj)
        (staging / path.name).write_text(ET.tostring(root, encoding="unicode"))
        os.rename(staging, folder)
    except OSError as err:
        if not target.is_file():  # not just another process that finished first
            raise _cache_write_error(path, folder.parent, err) from err
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def _cache_write_error(path: Path, cache: Path, err: OSError) -> ModelError:
    return ModelError(f"{path}: cannot write its converted model into the model cache {cache} ({err}); free space "
                      "there or make it writable, or set XDG_CACHE_HOME to a folder of your own")  # fmt: skip


CACHE_NAME = "ajar"
"""This user's cache folder's name under $XDG_CACHE_HOME (or ~/.cache): :func:`user_cache_dir`."""


def user_cache_dir(kind: str) -> Path:
    """This user's private cache folder for ``kind`` ("mjcf": converted MJCF models; "urdf": readable copies of
    URDFs): ``$XDG_CACHE_HOME/ajar/<kind>``, else ``~/.cache/ajar/<kind>``, else (that cannot be made: a read-only
    home, no home) ``ajar-<kind>-<uid>`` in the temporary folder. Made with mode 0o700 and checked
    (:func:`private_dir`): a cache hit is trusted, so no one else may write there. ModelError saying which folder
    and what to do when it is someone else's or writable by others, or none can be made."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    try:
        base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
        candidates = [base / CACHE_NAME / kind]
    except (RuntimeError, KeyError):  # no home directory to be found
        candidates = []
    candidates.append(Path(tempfile.gettempdir()) / f"{CACHE_NAME}-{kind}-{os.getuid()}")
    failures = []
    for k, folder in enumerate(candidates):
        try:
            return private_dir(folder)
        except _CacheUnmadeError as err:
            failures.append(str(err))
            if k + 1 < len(candidates):
                log.warning("%s: using %s instead", err, candidates[k + 1])
    raise ModelError(f"no model cache folder can be made ({'; '.join(failures)}): set XDG_CACHE_HOME to a writable "
                     "folder of your own")  # fmt: skip


class _CacheUnmadeError(ModelError):
    """A cache folder that could not be made (an OSError): the next candidate is tried."""


def private_dir(folder: Path) -> Path:
    """``folder``, made (with its parent) with mode 0o700 if missing, once it is checked to be a folder this user
    owns that no one else may write to: a model read from a cache another user can write to could be anyone's.
    ModelError naming the folder and what to do otherwise (_CacheUnmadeError when it cannot be made)."""
    try:
        folder.parent.mkdir(mode=0o700, parents=True, exist_ok=True)  # parents above it: the default mode
        folder.mkdir(mode=0o700, exist_ok=True)
        info = os.stat(folder)
    except OSError as err:
        raise _CacheUnmadeError(f"cannot make the model cache {folder} ({err})") from err
    if not stat.S_ISDIR(info.st_mode):
        raise ModelError(f"the model cache {folder} is not a folder: remove it, or set XDG_CACHE_HOME elsewhere")
    if info.st_uid != os.getuid():
        raise ModelError(f"the model cache {folder} belongs to another user (uid {info.st_uid}, you are "
                         f"{os.getuid()}): its models could be anyone's. Remove it (or have its owner), or set "
                         "XDG_CACHE_HOME to a folder of your own")  # fmt: skip
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ModelError(f"the model cache {folder} is writable by other users (mode {info.st_mode & 0o777:o}): its "
                         f"models could be anyone's. chmod 700 {folder} (or remove it), or set XDG_CACHE_HOME to a "
                         "folder of your own")  # fmt: skip
    return folder


# ------------------------------------------------------------------------------------------------ parts
def _part(joint, end: tuple[float, int, float], links: dict[str, Link], T_O: dict[str, np.ndarray],
          bounds: np.ndarray, path: Path) -> Part:  # fmt: skip
    closed_q, direction, span = end
    child = links[joint.child]
    T_O_joint = T_O[child.parent] @ child.T_parent_joint
    axis_O = direction * (T_O_joint[:3, :3] @ child.axis_joint)
    joint_type = "prismatic" if joint.type == "prismatic" else "revolute"
    part_links = tuple(_subtree_fixed(links, joint.child))
    T_link = {name: screw.inverse_transform(T_O[joint.child]) @ T_O[name] for name in part_links}
    tris_link = _triangles(links, part_links, T_link)
    if len(tris_link) == 0:
        raise ModelError(f"{path}: the part moved by joint {joint.name!r} has no visual geometry to see or grasp")
    T_O_link = T_O[joint.child]
    tris_O = tris_link @ T_O_link[:3, :3].T + T_O_link[:3, 3]
    T_O_part = {n: T_O_link @ T for n, T in T_link.items()}
    handle_tris = _triangles(links, part_links, T_O_part, handles=True, opaque=True)
    body_tris = _triangles(links, part_links, T_O_part, handles=False, opaque=True)
    named, outward = len(handle_tris) > 0, None
    if not named:  # no handle by name: what stands out of the part, if anything, is its handle
        found = _protruding_handle(links, part_links, T_O_part)
        if found is not None:
            handle_tris, body_tris, outward = found
    if len(body_tris) == 0:
        body_tris = tris_O
    rng = np.random.default_rng(0)
    grasp, normal, clicks = _grasp_site(
        body_tris, handle_tris, joint_type, axis_O, T_O_joint[:3, 3], bounds.mean(axis=0), rng, outward
    )
    dynamics = joint.dynamics
    friction = float(dynamics.friction) if dynamics is not None and dynamics.friction is not None else DEFAULT_FRICTION
    if not 0 <= friction <= MAX_FRICTION_COEFFICIENT:  # a force (MuJoCo's frictionloss 2 N m), not a coefficient
        friction = DEFAULT_FRICTION
    damping = float(dynamics.damping) if dynamics is not None and dynamics.damping is not None else DEFAULT_DAMPING
    return Part(
        name=joint.name, link=joint.child, links=part_links, joint_type=joint_type, file_joint_type=joint.type,
        axis_O=axis_O, point_O=T_O_joint[:3, 3].copy(), limits=(0.0, float(span)), closed_q=float(closed_q),
        direction=int(direction), friction=float(friction), damping=float(damping), T_O_link=T_O_link,
        triangles_link=tris_link, grasp_O=grasp, normal_O=normal, click_points_O=clicks,
        named_handle=len(handle_tris) > 0, handle_by_shape=len(handle_tris) > 0 and not named,
        surface_points_O=_sample(tris_O, 400, rng),
    )  # fmt: skip


def _normals_areas(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    return cross / np.maximum(2 * area, 1e-15)[:, None], area


def _sample(tris: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniform over the triangles' area."""
    _, area = _normals_areas(tris)
    if len(tris) == 0 or area.sum() <= 0:
        return np.zeros((0, 3))
    pick = rng.choice(len(tris), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tris[pick]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


COS_FACE = np.cos(np.radians(35.0))
"""Triangles whose normals are within 35 deg of a direction make up the face that looks that way."""


def _outward_face(tris: np.ndarray, joint_type: str, axis_O: np.ndarray, point_O: np.ndarray,
                  centre_O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(unit normal (3,), triangles of the outermost layer of that face) -- see the module docstring."""
    normals, area = _normals_areas(tris)
    centroids = tris.mean(axis=1)
    if joint_type == "revolute":
        velocity = np.cross(axis_O, centroids - point_O)  # the opening velocity of each triangle
        motion = (area[:, None] * velocity).sum(axis=0)
    else:
        motion = axis_O.copy()
    motion /= max(np.linalg.norm(motion), 1e-12)

    def face_area(direction):
        return area[normals @ direction > COS_FACE].sum()

    biggest = max((face_area(normals[i]) for i in np.argsort(-area)[:60]), default=0.0)
    if face_area(motion) >= 0.25 * biggest:
        direction = motion
    else:  # the face along the motion is an edge (a sliding door): the broad face looking away from the middle
        across = [i for i in np.argsort(-area)[:60] if abs(normals[i] @ motion) < 0.3
                  and normals[i] @ (centroids[i] - centre_O) > 0]  # fmt: skip
        direction = normals[max(across, key=lambda i: face_area(normals[i]))] if across else motion
    on_face = normals @ direction > COS_FACE
    normal = (area[on_face, None] * normals[on_face]).sum(axis=0)
    normal /= max(np.linalg.norm(normal), 1e-12)
    height = centroids[on_face] @ normal
    outer = height >= height.max() - 0.01  # the outermost layer (a drawer's front, not its inner back wall)
    return normal, tris[on_face][outer]


HANDLE_OUT = 0.015
"""[m] a visual standing at least this far out of the front of the panels its part is made of (and no more than
1 cm into it) ..."""
HANDLE_MAX_SHARE = 0.15
"""... smaller than this share of the part's surface (larger ones are its panels) ..."""
HANDLE_MAX_EXTENT = 0.35
"""[m] ... and no longer than this is part of a handle (:func:`_protruding_handle`)."""


def _protruding_handle(links: dict[str, Link], part_links, T_O_part: dict[str, np.ndarray]):
    """A handle found by its shape when nothing is named like one (MJCF models mark handles with sites, which
    carry no geometry): the small opaque visuals that stand out of the front of the part's panels along one of
    O's six axis directions, as a bar, a bow or a knob stands out of a door. Returns (handle triangles (H, 3, 3),
    the rest's triangles (B, 3, 3), the outward direction (3,)) for the direction with the most such surface, or
    None."""
    meshes = []
    for name in part_links:
        T = T_O_part[name]
        for mesh in links[name].meshes:
            if mesh.rgba[3] >= 0.5:
                meshes.append((mesh.vertices @ T[:3, :3].T + T[:3, 3])[mesh.faces])
    if len(meshes) < 2:
        return None
    areas = np.array([_normals_areas(t)[1].sum() for t in meshes])
    extents = np.array([np.ptp(t.reshape(-1, 3), axis=0).max() for t in meshes])
    body = areas > HANDLE_MAX_SHARE * areas.sum()  # the panels and boxes a handle is mounted on
    body[np.argmax(areas)] = True
    small = ~body & (extents <= HANDLE_MAX_EXTENT)
    best = None
    for d in np.vstack([np.eye(3), -np.eye(3)]):
        heights = [t.reshape(-1, 3) @ d for t in meshes]  # along d, per mesh
        front = max(float(heights[i].max()) for i in np.flatnonzero(body))
        out = [i for i in np.flatnonzero(small)
               if heights[i].min() >= front - 0.01 and heights[i].max() >= front + HANDLE_OUT]  # fmt: skip
        if out and (best is None or areas[out].sum() > areas[best[1]].sum()):
            best = (d, out)
    if best is None:
        return None
    d, out = best
    if np.ptp(np.concatenate([meshes[i] for i in out]).reshape(-1, 3), axis=0).max() > HANDLE_MAX_EXTENT:
        return None  # several such pieces spread over the part: trim, not one handle
    rest = [m for i, m in enumerate(meshes) if i not in out]
    return np.concatenate([meshes[i] for i in out]), np.concatenate(rest), d


def _grasp_site(body_tris: np.ndarray, handle_tris: np.ndarray, joint_type: str, axis_O: np.ndarray,
                point_O: np.ndarray, centre_O: np.ndarray, rng: np.random.Generator,
                outward: np.ndarray | None = None):  # fmt: skip
    """(grasp point (3,), outward normal (3,), click candidates (M, 3)) of one closed part, in O. ``outward``: the
    front's normal where it is known (the direction a handle found by shape stands out)."""
    normal, face = _outward_face(body_tris, joint_type, axis_O, point_O, centre_O)
    if outward is not None:
        normal = np.asarray(outward, float)
    if len(handle_tris):  # the front of the handle, its middle first
        points = _sample(handle_tris, 600, rng)
        height = points @ normal
        front = points[height >= height.max() - 0.004]
        normals, area = _normals_areas(handle_tris)
        centroids = handle_tris.mean(axis=1)
        facing = (normals @ normal > COS_FACE) & (centroids @ normal >= height.max() - 0.004)
        # on the handle's front for a bar, a knob or a bow handle: the area-weighted middle of its front triangles
        middle = (area[facing, None] * centroids[facing]).sum(axis=0) / area[facing].sum() if facing.any() else (
            front.mean(axis=0))  # fmt: skip
        order = np.argsort(np.linalg.norm(front - middle, axis=1))
        return middle, normal, np.concatenate([middle[None], front[order]])
    points = _sample(face, 2000, rng)
    if joint_type == "revolute":
        offset = points - point_O
        along = offset @ axis_O
        radius = np.linalg.norm(offset - along[:, None] * axis_O, axis=1)
        band = (radius >= radius.max() - 0.08) & (radius <= radius.max() - 0.04)
        if band.sum() < 10:  # a small part: its outer fifth
            band = radius >= radius.max() - 0.2 * (radius.max() - radius.min())
        mid = np.median(along[band])
        target = points[band][np.argmin(np.abs(along[band] - mid))]
    else:
        target = points[np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1))]
    order = np.argsort(np.linalg.norm(points - target, axis=1))[:400]  # the face, nearest first: where it is seen
    return target, normal, np.concatenate([target[None], points[order]])


def distance_to_triangles(point: np.ndarray, tris: np.ndarray) -> float:
    """[m] distance from a point (3,) to the nearest of the triangles (T, 3, 3) (0 on a surface)."""
    p = np.asarray(point, dtype=np.float64)
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 1e-15
    n_hat = n / np.maximum(nn, 1e-15)[:, None]
    height = ((p - a) * n_hat).sum(axis=1)
    q = p - height[:, None] * n_hat
    inside = ok.copy()
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(w - u, q - u) * n).sum(axis=1) >= 0
    best = np.where(inside, np.abs(height), np.inf)
    for u, w in ((a, b), (b, c), (c, a)):
        e = w - u
        t = np.clip(((p - u) * e).sum(axis=1) / np.maximum((e * e).sum(axis=1), 1e-30), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(u + t[:, None] * e - p, axis=1))
    return float(best.min()) if len(best) else float("inf")


def file_digest(text: str) -> str:
    """A short content hash: the cache key of a written model."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]
