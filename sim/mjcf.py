"""An MJCF model brought into URDF, compiled by MuJoCo's own compiler, so SAPIEN's URDF loader can load it.

Ajar loads every articulated object through one path, SAPIEN's URDF loader (SAPIEN 3.0.3 has no MJCF loader).
MJCF is not parsed here: ``mujoco.MjModel.from_xml_path`` resolves includes, default classes, ``<compiler
angle=...>`` (degrees by default!), ``meshdir``, ``euler``/``axisangle`` orientations and mesh recentring, and
everything is read from the compiled model. Hinge ranges there are always radians, and mesh offsets are
already folded into ``geom_pos``/``geom_quat``.

Frames: every URDF link named after a body has the body's frame, and the URDF root frame is MuJoCo's world
frame, so with the root at the identity SAPIEN's link poses equal MuJoCo's ``data.xpos``/``data.xquat`` for the
same joint values. URDF joint values are MuJoCo's ``qpos`` (also when a joint has a ``ref``), and URDF limits
are MuJoCo's ``jnt_range``. MuJoCo rotates a hinge about ``jnt_pos`` in the body frame and applies a body's
joints one after another; URDF rotates a child link about its own origin, so a hinge off the body origin (and
every joint of a multi-joint body but the last) moves an intermediate link ``{body}__{joint}`` of tiny mass,
with a fixed joint on to the body's link.

Mapping: hinge -> revolute (``continuous`` when unlimited), slide -> prismatic, a body without joints -> fixed;
a free joint on a top-level body is dropped with a warning (the body is fixed at its ``qpos0`` pose); ball
joints raise :class:`MjcfError`. box/sphere/cylinder geoms -> URDF primitives, capsule/ellipsoid -> meshes
triangulated (sim.meshes), mesh -> OBJ from the compiled vertices, plane -> skipped. A geom is drawn (``<visual>``) when
MuJoCo's viewer draws it by default (geom group 0-2) and its alpha is not 0 -- collision proxies usually sit
in groups 3-5 -- and it collides (``<collision>``) when its contype or conaffinity is nonzero. Visuals keep the
geom names. Colours only: textures are not carried over.

Traps for whoever loads the result: SAPIEN 3.0.3 reads a URDF joint's damping (as drive damping) but drops its
friction (every joint keeps PhysX's 0.05 coefficient), and PhysX's joint friction is a coefficient on the force
through the joint where MuJoCo's ``frictionloss`` (written here as the URDF ``friction``) is a force [N or N m]:
apply it yourself if it matters. MuJoCo filters contacts by contype/conaffinity and between parent and child
bodies; SAPIEN only between a link and its parent, and intermediate links put a joint's two bodies further apart:
disable the object's self-collision (sim.world does) or filter it yourself. MuJoCo (3.3 and 4.0) caches mesh
files in the process by path and modification time in whole seconds: a mesh rewritten within the same second
compiles as the old one.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from sim.meshes import capsule_mesh, ellipsoid_mesh, obj_text

CONVERTER_VERSION = "1"  # part of the cache key: bump it when the output for the same model changes
MIN_MASS = 1e-4  # [kg] PhysX needs a positive mass: massless bodies and intermediate links get this
MIN_INERTIA = 1e-9  # [kg m^2] and a positive inertia
VISIBLE_GROUPS = (0, 1, 2)  # geom groups MuJoCo's viewer draws by default (mjvOption.geomgroup)
UNLIMITED_SLIDE = 1e3  # [m] URDF prismatic joints need limits: an unlimited slide gets +-this
EFFORT_LIMIT = 1e6  # [N or N m] URDF requires effort/velocity limits; MJCF joints have none; SAPIEN ignores them
VELOCITY_LIMIT = 1e6  # [m/s or rad/s]
MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # a geom with this rgba and a material takes the material's colour
WARNINGS_FILE = "warnings.txt"  # beside the URDF: what the conversion dropped, re-issued on cached calls


class MjcfError(ValueError):
    """An MJCF file that cannot be brought into URDF; the message says why and what to do."""


def mjcf_to_urdf(mjcf_path: Path, out_dir: Path) -> Path:
    """Compile an MJCF file with MuJoCo and write it as a URDF with OBJ meshes under out_dir; returns the URDF path.

    The output goes to ``out_dir / f"{stem}-{hash}"``, where the hash is that of the compiled model (so edits to
    included files and meshes count) and of this converter's version: a second call with the same model
    returns the same path without writing. Deterministic: the same model gives the same bytes.
    Raises MjcfError (a ValueError) on files MuJoCo cannot compile, on models without bodies and on ball joints.
    """
    mjcf_path = Path(mjcf_path)
    model = _compile(mjcf_path)
    target = Path(out_dir) / f"{mjcf_path.stem}-{_model_digest(model)[:16]}"
    urdf_path = target / f"{mjcf_path.stem}.urdf"
    if not urdf_path.is_file():
        _write_atomically(target, urdf_path.name, _Converter(model, robot_name=mjcf_path.stem).convert())
    for message in (target / WARNINGS_FILE).read_text().splitlines():  # again on every call, also from the cache
        warnings.warn(message, stacklevel=2)
    return urdf_path


# ------------------------------------------------------------------------------------------------ compile


def _compile(mjcf_path: Path):
    import mujoco

    if not mjcf_path.is_file():
        raise MjcfError(f"{mjcf_path}: no such MJCF file")
    try:
        model = mujoco.MjModel.from_xml_path(str(mjcf_path))
    except ValueError as err:  # MuJoCo reports parse and compile errors as ValueError
        reason = " ".join(str(err).split())
        raise MjcfError(f"{mjcf_path}: MuJoCo cannot compile it: {reason}{_hint(reason)}") from err
    if model.nbody < 2:
        raise MjcfError(f"{mjcf_path}: the model has no bodies besides the world; an object needs at least one")
    return model


def _hint(reason: str) -> str:
    """What to do about a MuJoCo compile error, where there is a usual cause."""
    if "mujocoinclude" in reason:
        return ". This is a fragment: write a <mujoco> file that <include>s it (and its asset fragment) in a body"
    if "file" in reason.lower() or "resource" in reason.lower():
        return (
            ". Mesh, texture and include paths are relative to the main file's folder, or to the <compiler> "
            "meshdir / texturedir"
        )
    return ""


def _model_digest(model) -> str:
    import mujoco

    buffer = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(CONVERTER_VERSION.encode() + buffer.tobytes()).hexdigest()


@dataclass(frozen=True)
class _Urdf:
    """A converted model in memory."""

    xml: str
    """The URDF document."""
    meshes: dict[str, str]
    """OBJ text by its path relative to the URDF's folder."""
    warnings: list[str]
    """What the conversion left out or changed, one line each."""


def _write_atomically(target: Path, urdf_name: str, urdf: _Urdf) -> None:
    """Write into a temporary folder beside target, then rename it: readers never see a half-written model."""
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
    try:
        (staging / urdf_name).write_text(urdf.xml)
        (staging / WARNINGS_FILE).write_text("".join(f"{line}\n" for line in urdf.warnings))
        for relative, text in urdf.meshes.items():
            (staging / relative).parent.mkdir(parents=True, exist_ok=True)
            (staging / relative).write_text(text)
        os.rename(staging, target)
    except OSError:
        if not (target / urdf_name).is_file():  # not just another process that finished first
            raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


# ------------------------------------------------------------------------------------------------ frames


def _T_from_pos_quat(pos, quat_wxyz) -> np.ndarray:
    T = np.eye(4)
    w, x, y, z = np.asarray(quat_wxyz, dtype=np.float64)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = pos
    return T


def _T_translation(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _T_rotation(axis, angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(axis, dtype=np.float64) * angle).as_matrix()
    return T


def _is_identity(T: np.ndarray) -> bool:
    return bool(np.abs(T - np.eye(4)).max() < 1e-12)


def _file_stem(name: str) -> str:
    """name with every character but letters, digits, '_', '-' and '.' replaced by '_', fit for a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _number(value) -> str:
    return repr(float(value) + 0.0)  # + 0.0: -0.0 is written 0.0


def _numbers(values) -> str:
    return " ".join(_number(v) for v in values)


def _origin(parent: ET.Element, T: np.ndarray) -> None:
    """Add ``<origin xyz rpy>`` for the pose T (URDF rpy: fixed-axis x, then y, then z)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns at gimbal lock; the angles it returns are still exact
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    ET.SubElement(parent, "origin", xyz=_numbers(T[:3, 3]), rpy=_numbers(rpy))


# ------------------------------------------------------------------------------------------------ converter


class _Names:
    """Names and type names of a compiled MjModel's objects (MuJoCo's, or made up from the kind and index)."""

    def __init__(self, model) -> None:
        import mujoco

        self.mj, self.model = mujoco, model
        # type names by value ("hinge", "mesh", ...): plain ints, as MuJoCo 4's enums do not compare equal to numpy
        # ints from the left (`enum == np.int32(3)` is False there)
        self.joint_types = {int(v): k.removeprefix("mjJNT_").lower() for k, v in mujoco.mjtJoint.__members__.items()}
        self.geom_types = {int(v): k.removeprefix("mjGEOM_").lower() for k, v in mujoco.mjtGeom.__members__.items()}

    def of(self, obj_type, index: int, fallback: str) -> str:
        return self.mj.mj_id2name(self.model, obj_type, index) or f"{fallback}{index}"

    @staticmethod
    def unique(used: set[str], name: str) -> str:
        """``name``, or ``name_2``, ``name_3``... the first not in ``used`` (which it joins)."""
        candidate, n = name, 1
        while candidate in used:
            n += 1
            candidate = f"{name}_{n}"
        used.add(candidate)
        return candidate

    def joint_type(self, joint: int) -> str:
        return self.joint_types[int(self.model.jnt_type[joint])]

    def geom_type(self, geom: int) -> str:
        return self.geom_types[int(self.model.geom_type[geom])]

    def body(self, body: int) -> str:
        return self.of(self.mj.mjtObj.mjOBJ_BODY, body, "body")

    def joint(self, joint: int) -> str:
        return self.of(self.mj.mjtObj.mjOBJ_JOINT, joint, "joint")

    def geom(self, geom: int) -> str:
        return self.of(self.mj.mjtObj.mjOBJ_GEOM, geom, "geom")


class _Geoms:
    """A compiled MjModel's geoms as URDF visuals and collisions, meshes written once per shape into ``meshes``
    (relative path -> OBJ text); what URDF cannot say goes to ``warnings``."""

    def __init__(self, model, names: _Names, meshes: dict[str, str], warnings: list[str]) -> None:
        self.model, self.names, self.meshes, self.warnings = model, names, meshes, warnings
        self.mesh_files: dict[tuple[str, int], str] = {}  # ("mesh", mesh id) or ("geom", geom id) -> OBJ path

    def kind(self, geom: int) -> str | None:
        """The URDF geometry a geom becomes, or None when it has none (plane, height field, SDF)."""
        kind = self.names.geom_type(geom)
        if kind in ("box", "sphere", "cylinder"):
            return kind
        return "mesh" if kind in ("capsule", "ellipsoid", "mesh") else None

    def add(self, link: ET.Element, geom: int) -> None:
        m = self.model
        if self.kind(geom) is None:
            if (kind := self.names.geom_type(geom)) != "plane":
                self.warnings.append(f"MJCF: geom {self.names.geom(geom)!r} skipped: URDF has no {kind}")
            return
        T_body_geom = _T_from_pos_quat(m.geom_pos[geom], m.geom_quat[geom])
        rgba = self._rgba(geom)
        if m.geom_group[geom] in VISIBLE_GROUPS and rgba[3] > 0:
            visual = ET.SubElement(link, "visual", name=self.names.geom(geom))
            _origin(visual, T_body_geom)
            self._add_geometry(visual, geom)
            material = ET.SubElement(visual, "material", name=f"{self.names.geom(geom)}_colour")
            ET.SubElement(material, "color", rgba=_numbers(rgba))
        if m.geom_contype[geom] or m.geom_conaffinity[geom]:
            collision = ET.SubElement(link, "collision", name=self.names.geom(geom))
            _origin(collision, T_body_geom)
            self._add_geometry(collision, geom)

    def _rgba(self, geom: int) -> np.ndarray:
        """The colour MuJoCo draws: the geom's rgba, or its material's when the geom's is left at the default."""
        m = self.model
        rgba, material = np.asarray(m.geom_rgba[geom], dtype=np.float64), m.geom_matid[geom]
        if material >= 0 and np.allclose(rgba, MUJOCO_DEFAULT_RGBA):
            return np.asarray(m.mat_rgba[material], dtype=np.float64)
        return rgba

    def _add_geometry(self, parent: ET.Element, geom: int) -> None:
        size, kind = self.model.geom_size[geom], self.names.geom_type(geom)
        geometry = ET.SubElement(parent, "geometry")
        if kind == "box":
            ET.SubElement(geometry, "box", size=_numbers(2 * size))
        elif kind == "sphere":
            ET.SubElement(geometry, "sphere", radius=_number(size[0]))
        elif kind == "cylinder":
            ET.SubElement(geometry, "cylinder", radius=_number(size[0]), length=_number(2 * size[1]))
        else:
            ET.SubElement(geometry, "mesh", filename=self._mesh_file(geom))

    def _mesh_file(self, geom: int) -> str:
        """The OBJ (path relative to the URDF) of a mesh, capsule or ellipsoid geom, written once per shape."""
        if self.names.geom_type(geom) == "mesh":
            mesh = int(self.model.geom_dataid[geom])
            key, name = ("mesh", mesh), self.names.of(self.names.mj.mjtObj.mjOBJ_MESH, mesh, "mesh")
        else:
            key, name = ("geom", geom), f"{self.names.geom(geom)}_{self.names.geom_type(geom)}"
        if key not in self.mesh_files:
            stems = {Path(relative).stem for relative in self.meshes}
            relative = f"meshes/{self.names.unique(stems, _file_stem(name))}.obj"
            self.meshes[relative] = self._mesh_obj(key)
            self.mesh_files[key] = relative
        return self.mesh_files[key]

    def _mesh_obj(self, key: tuple[str, int]) -> str:
        kind, index = key
        if kind == "mesh":
            return self._compiled_mesh_obj(index)
        size = self.model.geom_size[index]
        if self.names.geom_type(index) == "capsule":
            return obj_text(*capsule_mesh(size[0], size[1]))
        return obj_text(*ellipsoid_mesh(size))

    def _compiled_mesh_obj(self, mesh: int) -> str:
        """OBJ of a compiled mesh: vertices in the mesh frame (MuJoCo's recentring already in geom_pos/quat)."""
        m = self.model
        v0, nv = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
        f0, nf = m.mesh_faceadr[mesh], m.mesh_facenum[mesh]
        return obj_text(m.mesh_vert[v0 : v0 + nv], m.mesh_face[f0 : f0 + nf])


class _Converter:
    """One compiled MjModel turned into a URDF document and its meshes."""

    def __init__(self, model, robot_name: str) -> None:
        import mujoco

        self.mj = mujoco
        self.model = model
        self.names = _Names(model)
        self.robot = ET.Element("robot", name=robot_name)
        self.meshes: dict[str, str] = {}
        self.warnings: list[str] = []
        self.geoms = _Geoms(model, self.names, self.meshes, self.warnings)
        self.link_names: set[str] = set()
        self.joint_names: set[str] = set()
        self.body_links: dict[int, str] = {}

    def convert(self) -> _Urdf:
        root_body = self._root_body()
        if root_body is None:
            self.body_links[0] = self._add_link(self.names.unique(self.link_names, "world"), body=0)
        for body in range(1, self.model.nbody):
            self._add_body(body, is_root=body == root_body)
        ET.indent(self.robot)
        xml = ET.tostring(self.robot, encoding="unicode") + "\n"
        return _Urdf(xml, dict(sorted(self.meshes.items())), self.warnings)

    # -------------------------------------------------------------------------------- bodies and links

    def _T_parent_body(self, body: int) -> np.ndarray:
        return _T_from_pos_quat(self.model.body_pos[body], self.model.body_quat[body])

    def _root_body(self) -> int | None:
        """The body that can be the URDF root link itself, or None when a ``world`` link must be the root: the
        world has geoms, several bodies hang from it, or the single one moves or sits away from the origin."""
        m = self.model
        top_level = [b for b in range(1, m.nbody) if m.body_parentid[b] == 0]
        if self._has_shapes(0) or len(top_level) != 1:
            return None
        body = top_level[0]
        if m.body_jntnum[body] != 0 or not _is_identity(self._T_parent_body(body)):
            return None
        return body

    def _has_shapes(self, body: int) -> bool:
        geoms = range(self.model.body_geomadr[body], self.model.body_geomadr[body] + self.model.body_geomnum[body])
        return any(self.geoms.kind(g) is not None for g in geoms)

    def _add_link(self, name: str, body: int | None) -> str:
        """A link with the inertia and geoms of body (None: an intermediate link with a tiny mass, no geoms)."""
        link = ET.SubElement(self.robot, "link", name=name)
        if body is None:
            self._add_inertial(link, MIN_MASS, np.eye(4), np.full(3, MIN_INERTIA))
            return name
        m = self.model
        T_body_inertia = _T_from_pos_quat(m.body_ipos[body], m.body_iquat[body])
        self._add_inertial(link, m.body_mass[body], T_body_inertia, m.body_inertia[body])
        for geom in range(m.body_geomadr[body], m.body_geomadr[body] + m.body_geomnum[body]):
            self.geoms.add(link, geom)
        return name

    @staticmethod
    def _add_inertial(link: ET.Element, mass: float, T_link_inertia: np.ndarray, principal) -> None:
        inertial = ET.SubElement(link, "inertial")
        _origin(inertial, T_link_inertia)
        ET.SubElement(inertial, "mass", value=repr(max(float(mass), MIN_MASS)))
        ixx, iyy, izz = (repr(max(float(i), MIN_INERTIA)) for i in principal)
        ET.SubElement(inertial, "inertia", ixx=ixx, iyy=iyy, izz=izz, ixy="0.0", ixz="0.0", iyz="0.0")

    def _add_body(self, body: int, is_root: bool) -> None:
        m = self.model
        link = self._add_link(self.names.unique(self.link_names, self.names.body(body)), body)
        self.body_links[body] = link
        if is_root:
            return
        parent = self.body_links[m.body_parentid[body]]
        joints = list(range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]))
        T_parent_body = self._T_parent_body(body)
        if joints and self.names.joint_type(joints[0]) == "free":
            T_parent_body = self._drop_free_joint(body, joints[0])
            joints = []
        for joint in joints:
            self._check_joint(body, joint)
        self._add_joint_chain(parent, link, joints, T_parent_body)

    def _drop_free_joint(self, body: int, joint: int) -> np.ndarray:
        """T_world_body at qpos0 of a free joint, which URDF cannot express."""
        m = self.model
        if m.body_parentid[body] != 0:
            raise MjcfError(
                f"joint {self.names.joint(joint)!r}: a free joint on body {self.names.body(body)!r}, which is not "
                "top-level; remove the free joint"
            )
        self.warnings.append(
            f"MJCF: free joint {self.names.joint(joint)!r} dropped; body {self.names.body(body)!r} is fixed at its "
            "initial pose"
        )
        qpos0 = m.qpos0[m.jnt_qposadr[joint] : m.jnt_qposadr[joint] + 7]
        return _T_from_pos_quat(qpos0[:3], qpos0[3:])

    def _check_joint(self, body: int, joint: int) -> None:
        kind = self.names.joint_type(joint)
        if kind in ("hinge", "slide"):
            return
        what = "a ball joint" if kind == "ball" else "a free joint among other joints"
        raise MjcfError(
            f"joint {self.names.joint(joint)!r} of body {self.names.body(body)!r} is {what}, which URDF cannot "
            "express; replace it by hinges (one per axis) in the MJCF file"
        )

    # -------------------------------------------------------------------------------- joints

    def _add_joint_chain(self, parent: str, link: str, joints: list[int], T_parent_body: np.ndarray) -> None:
        """URDF joints that put link where MuJoCo puts body: the body's joints one after the other, each about its
        own anchor, with an intermediate link after each joint whose frame is not the body's frame."""
        T_pending = T_parent_body  # from the last URDF link to the frame the next joint acts in
        for k, joint in enumerate(joints):
            T_parent_joint, T_pending = self._joint_frames(joint, T_pending)
            if k == len(joints) - 1 and _is_identity(T_pending):
                child = link
            else:
                child = self._add_link(self.names.unique(self.link_names, f"{link}__{self.names.joint(joint)}"), None)
            self._add_moving_joint(joint, parent, child, T_parent_joint)
            parent = child
        if parent != link:
            self._add_fixed_joint(parent, link, T_pending)

    def _joint_frames(self, joint: int, T_pending: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T_parent_jointframe, T_jointframe_next) for one MuJoCo joint acting after T_pending.

        MuJoCo moves the frame F by T(p) R(axis, q - ref) T(-p) for a hinge at p, and by T(axis (q - ref)) for a
        slide; URDF moves the child frame by R(axis, q) or T(axis q) at the joint origin, so the origin takes
        T(p) R(axis, -ref) (hinge) or T(-axis ref) (slide), and T(-p) follows it."""
        m = self.model
        axis, ref = m.jnt_axis[joint], m.qpos0[m.jnt_qposadr[joint]]
        if self.names.joint_type(joint) == "slide":
            return T_pending @ _T_translation(-axis * ref), np.eye(4)
        anchor = m.jnt_pos[joint]
        return T_pending @ _T_translation(anchor) @ _T_rotation(axis, -ref), _T_translation(-anchor)

    def _add_moving_joint(self, joint: int, parent: str, child: str, T_parent_joint: np.ndarray) -> None:
        m = self.model
        hinge = self.names.joint_type(joint) == "hinge"
        limited = bool(m.jnt_limited[joint])
        kind = ("revolute" if limited else "continuous") if hinge else "prismatic"
        element = self._add_joint_element(self.names.joint(joint), kind, parent, child, T_parent_joint)
        ET.SubElement(element, "axis", xyz=_numbers(m.jnt_axis[joint]))
        if kind != "continuous":
            lower, upper = m.jnt_range[joint] if limited else (-UNLIMITED_SLIDE, UNLIMITED_SLIDE)
            ET.SubElement(
                element, "limit", lower=_number(lower), upper=_number(upper),
                effort=repr(EFFORT_LIMIT), velocity=repr(VELOCITY_LIMIT),
            )  # fmt: skip
        dof = m.jnt_dofadr[joint]
        ET.SubElement(
            element, "dynamics", damping=_number(m.dof_damping[dof]), friction=_number(m.dof_frictionloss[dof])
        )

    def _add_fixed_joint(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        self._add_joint_element(f"{child}_fixed", "fixed", parent, child, T_parent_child)

    def _add_joint_element(self, name: str, kind: str, parent: str, child: str, T_parent_joint) -> ET.Element:
        element = ET.SubElement(self.robot, "joint", name=self.names.unique(self.joint_names, name), type=kind)
        _origin(element, T_parent_joint)
        ET.SubElement(element, "parent", link=parent)
        ET.SubElement(element, "child", link=child)
        return element
