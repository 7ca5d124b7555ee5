"""Articulated furniture that no one on the team wrote, generated or located at run time: the outside test objects of
the benchmarks, the training data's outside sources (sim.segment_data, sim.flow_data), the app's --objects folder.

Three kinds of outside source, none of whose files is committed:

- NVIDIA's ``scene-synthesizer`` (Apache-2.0) builds base, wall and sink cabinets, a kitchen island, microwaves,
  fridges, dishwashers and ranges from a seed; each is exported as ONE object per URDF (+ OBJ meshes).
- Installed MuJoCo packages ship MJCF furniture: the Franka kitchen of ``gymnasium-robotics`` (hinge cabinet,
  sliding cabinet, microwave; assets Apache-2.0 by Google) and ``metaworld``'s drawer, safe, windows and laptop
  (MIT). Those files are ``<mujocoinclude>`` fragments: a wrapper MJCF that includes them is written here.
- PartNet-Mobility objects (SAPIEN's dataset; non-commercial research only), where some are found
  (sim.partnet_mobility.locate: ``$AJAR_PARTNET_MOBILITY``, ``data/partnet-mobility``; none found: no such objects,
  not an error). Each gets a wrapper URDF here (sim.partnet_mobility.upright_urdf): the files are y-up meshes under
  a z-up root whose front faces -x, centred on the origin, normalised to a 2 m diagonal; the wrapper turns them
  into the frame below and scales them to their category's real size. Parts: the joints that open a door, drawer
  or lid (semantics.txt), not knobs, buttons or wheels.

Every file's root frame: z up, the object's front (where the opener stands) toward -y, origin on the floor
(scene-synthesizer: below the carcass centre, as it exports; MJCF and PartNet-Mobility: the wrapper puts the closed
object's bounding box centre above the origin and its bottom at z = 0). The project's object frame O
(``sim.objects``: +x out of the front) is this frame turned +90 deg about z, shifted to the front face. Each
:class:`ExternalPart` names the joint to open, the joint value at which it is closed and fully open -- MuJoCo files
often open toward negative values and Meta-World's laptop lid is open at 0 -- and where its handle is.

What the files need from a loader (measured with SAPIEN 3.0.3 and MuJoCo 3.3.0):

- scene-synthesizer writes every moving link with mass 0.1 kg (a dishwasher basket 0.001 kg) and inertia diag(1, 1, 1)
  kg m^2: a weightless drawer on a flywheel. By default the inertials are recomputed from the collision geometry at
  ``density`` (convex hulls for meshes, as PhysX collides); ``density=None`` keeps the file's own.
- Handles are named geometry on the moving link (``<obj>_door_handle[_k]`` OBJ meshes, or ``<link>_handle_part_{0,1,2}``
  boxes), never links of their own. A dishwasher's two baskets are prismatic joints behind its door: listed in the
  file, not as parts.
- MJCF geoms come in two groups: visual (group 1, contype = conaffinity = 0) and collision (group 4, kitchen:
  contype 0 / conaffinity 1); a converter must take group 4 for collisions.

Run from the repo root:  .venv/bin/python -m sim.external_objects --out data/external [--quick]
Progress on stderr; stdout lists each object and part and ends with one JSON line (counts per source).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import importlib.util
import inspect
import json
import shutil
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

INSTALL_HINT = "pip install -e '.[objects]'"
CACHE_VERSION = 2
"""Bump when what is generated changes: a cache written by another version is rebuilt."""
DEFAULT_DENSITY = 500.0
"""[kg/m^3] for recomputed scene-synthesizer inertials: a 0.6 x 0.7 m, 2 cm cabinet door weighs 4.2 kg, a fridge
door (7 cm thick) about 25-30 kg, a microwave door 2-3 kg."""
SOURCE_PACKAGES = {  # import name -> distribution name
    "scene_synthesizer": "scene-synthesizer",
    "gymnasium_robotics": "gymnasium-robotics",
    "metaworld": "metaworld",
    "mujoco": "mujoco",
}


@dataclass(frozen=True)
class ExternalPart:
    """One movable part of an outside object, in the file's own names and units."""

    joint: str
    """The joint's name in the file (MJCF joints the package left unnamed get ``<object>_joint<k>``)."""
    link: str
    """The moving link (URDF) or body (MJCF)."""
    joint_type: Literal["revolute", "prismatic"]
    closed: float
    """[rad or m] joint value with the part closed."""
    open: float
    """[rad or m] joint value with the part fully open; may be below ``closed``."""
    handle: tuple[str, ...]
    """Names of the handle's geometry: URDF visual names; MJCF ``site:NAME``, ``geom:NAME``, or ``material:NAME``
    (the link's geoms of that material, where the package left them unnamed)."""
    handle_center: tuple[float, float, float]
    """[m] centre of the handle's bounding box in the file's root frame, part closed."""
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Unit joint axis in the root frame, pointing along increasing joint values (opening is along
    ``sign(open - closed) * axis``)."""
    axis_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """[m] a point on the joint axis in the root frame, part closed (the joint frame's origin)."""


@dataclass(frozen=True)
class ExternalObject:
    """One outside object: a URDF or MJCF file with one or more parts to open."""

    source: str
    """Where it came from: "scene-synthesizer", "gymnasium-robotics kitchen", "metaworld"."""
    name: str
    """Unique and filename-safe."""
    path: Path
    """The URDF or MJCF file to load."""
    format: Literal["urdf", "mjcf"]
    license: str
    parts: tuple[ExternalPart, ...] = ()
    """The parts to open (joints behind other parts, such as a dishwasher's baskets, are left out)."""
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    """[m] (min, max) corners of the closed object's bounding box in the file's root frame (collision geometry)."""


WALL_MOUNT = 1.4
"""[m] a wall cabinet's underside above the floor, as in a kitchen (its handles end up 1.5-1.9 m high)."""


def mount_height(name: str) -> float:
    """[m] where object ``name``'s lowest point is above the floor in the benches' scenes: WALL_MOUNT for a wall
    cabinet (it hangs on the wall), 0 for the rest (they stand on the floor)."""
    return WALL_MOUNT if "wall_cabinet" in name else 0.0


def external_objects(
    out_dir: Path,
    quick: bool = False,
    seed: int = 0,
    density: float | None = DEFAULT_DENSITY,
    partnet_roots: list[Path] | None = None,
) -> list[ExternalObject]:
    """Generate (scene-synthesizer) or locate (installed MJCF packages, PartNet-Mobility folders) the outside test
    set under out_dir.

    out_dir is a cache: a second call with the same arguments, package versions and PartNet-Mobility objects
    reuses what is there (its ``manifest.json``), and a quick call takes its objects from a full set already there.
    ``quick`` makes one object of each scene-synthesizer kind instead of 22 objects; ``seed`` varies them;
    ``density`` [kg/m^3] sets the recomputed scene-synthesizer inertials (None: the file's own). ``partnet_roots``:
    where to look for PartNet-Mobility objects (default sim.partnet_mobility.default_roots; every one found is in
    the set, quick or not).
    Raises RuntimeError naming the pip extra to install when a source package is missing.
    """
    from sim import partnet_mobility

    out_dir = Path(out_dir)
    versions = _source_versions()
    located = partnet_mobility.locate(partnet_roots)
    key = {"cache_version": CACHE_VERSION, "quick": quick, "seed": seed, "density": density, "versions": versions}
    if located:  # (where none are found, the key -- and a cache written before this source -- stays as it was)
        key["partnet_mobility"] = _partnet_key(located)
    cached = _read_manifest(out_dir, key)
    if cached is not None:
        return cached
    if quick:  # a full set already there holds the quick one (the first object of each kind, the same seeds)
        full = _read_manifest(out_dir, {**key, "quick": False})
        if full is not None:
            synth_full = {_synth_name(kind, k) for kind, k, _ in _synth_plan(False, seed)}
            synth_quick = {_synth_name(kind, k) for kind, k, _ in _synth_plan(True, seed)}
            return [obj for obj in full if obj.name not in synth_full or obj.name in synth_quick]
    for sub in ("scene-synthesizer", "mjcf", PARTNET_SOURCE):
        shutil.rmtree(out_dir / sub, ignore_errors=True)
    jobs: list[Callable[[], ExternalObject | None]] = [
        lambda kind=kind, k=k, s=s: _synth_object(kind, k, s, out_dir / "scene-synthesizer", density)
        for kind, k, s in _synth_plan(quick, seed)
    ]
    jobs += [lambda spec=spec: _mjcf_object(spec, out_dir / "mjcf") for spec in MJCF_OBJECTS]
    jobs += [lambda folder=folder: _partnet_object(folder, out_dir / PARTNET_SOURCE) for folder in located]
    objects = []
    for job in tqdm(jobs, desc="external objects", unit="obj", file=sys.stderr):
        obj = job()
        if obj is not None:
            objects.append(obj)
    _write_manifest(out_dir, key, objects)
    return objects


# ------------------------------------------------------------------------------------------------ scene-synthesizer
SYNTH_LICENSE = "Apache-2.0"
SYNTH_COUNTS = {  # kind -> objects in the full set (quick: one each)
    "base_cabinet": 6,
    "wall_cabinet": 4,
    "sink_cabinet": 2,
    "kitchen_island": 1,
    "microwave": 3,
    "refrigerator": 2,
    "dishwasher": 2,
    "range": 2,
}
INTERNAL_JOINT_WORDS = ("basket",)
"""Joints behind another part (a dishwasher's baskets): in the file, not parts to open."""


def _synth_plan(quick: bool, seed: int) -> list[tuple[str, int, int]]:
    """(kind, index, object seed) for each scene-synthesizer object."""
    return [
        (kind, k, seed * 10_000 + 100 * i + k)
        for i, (kind, count) in enumerate(SYNTH_COUNTS.items())
        for k in range(1 if quick else count)
    ]


def _synth_name(kind: str, index: int) -> str:
    return f"ssynth_{kind}_{index:02d}"


def _synth_object(kind: str, index: int, seed: int, root: Path, density: float | None) -> ExternalObject | None:
    import scene_synthesizer as synth

    name = _synth_name(kind, index)
    folder = root / name
    tmp = folder / "_tmp"  # scene-synthesizer writes its procedural meshes to /tmp unless told; keep them here
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        asset = SYNTH_MAKERS[kind](np.random.default_rng(seed), seed, tmp)
        scene = synth.Scene()
        scene.add_object(asset, kind)
        path = folder / f"{name}.urdf"
        scene.export(str(path))
    except Exception as error:  # a seed the generator cannot build: say so and go on
        print(f"[external_objects] scene-synthesizer {kind} seed {seed} failed: {error!r}", file=sys.stderr)
        shutil.rmtree(folder, ignore_errors=True)
        return None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if density is not None:
        _rewrite_urdf_inertials(path, density)
    parts, bounds = _describe_urdf(path)
    return ExternalObject("scene-synthesizer", name, path, "urdf", SYNTH_LICENSE, parts, bounds)


def _in_tmp(shape_args: dict | None, tmp: Path) -> dict | None:
    """Procedural shape arguments with their meshes written under tmp (scene-synthesizer's default is /tmp, where
    it leaves them)."""
    return None if shape_args is None else {**shape_args, "tmp_mesh_dir": str(tmp)}


def _default_in_tmp(cls, argument: str, tmp: Path) -> dict | None:
    """The class's default for a shape argument, meshes under tmp."""
    return _in_tmp(inspect.signature(cls.__init__).parameters[argument].default, tmp)


def _base_cabinet(rng: np.random.Generator, seed: int, tmp: Path):
    from scene_synthesizer import procedural_assets as pa

    door = pa.CabinetDoorAsset.random_shape_params(seed=seed) if rng.random() < 0.5 else None
    return pa.BaseCabinetAsset.random(
        seed=seed,
        handle_shape_args=_in_tmp(pa.HandleAsset.random_shape_params(seed=seed), tmp),
        door_shape_args=_in_tmp(door, tmp),
    )


def _wall_cabinet(rng: np.random.Generator, seed: int, tmp: Path):
    from scene_synthesizer import procedural_assets as pa

    # scene-synthesizer's "door_bottom" opens at the bottom (a flap hinged at the top, lifting up); "door_top" opens
    # at the top (hinged at the bottom, folding down). Consecutive seeds cycle through the layouts.
    layouts = [("door_right", "door_left"), ("door_bottom",), ("door_left",), ("door_top",)]
    return pa.WallCabinetAsset.random(
        seed=seed,
        compartment_types=layouts[seed % len(layouts)],
        handle_shape_args=_in_tmp(pa.HandleAsset.random_shape_params(seed=seed), tmp),
        door_shape_args=_in_tmp(pa.CabinetDoorAsset.random_shape_params(seed=seed), tmp),
    )


def _sink_cabinet(rng: np.random.Generator, seed: int, tmp: Path):
    from scene_synthesizer import procedural_assets as pa

    return pa.SinkCabinetAsset.random(
        seed=seed,
        sink_tmp_mesh_dir=str(tmp),
        handle_shape_args=_in_tmp(pa.HandleAsset.random_shape_params(seed=seed), tmp),
        door_shape_args=_in_tmp(pa.CabinetDoorAsset.random_shape_params(seed=seed), tmp),
    )


def _kitchen_island(rng: np.random.Generator, seed: int, tmp: Path):
    from scene_synthesizer import procedural_assets as pa

    # box handles (its default): the one kind here whose handles are three named boxes, not a mesh
    return pa.KitchenIslandAsset(
        width=rng.uniform(1.0, 1.3), depth=rng.uniform(0.6, 0.7), height=rng.uniform(0.86, 0.95)
    )


def _microwave(rng: np.random.Generator, seed: int, tmp: Path):
    from scene_synthesizer import procedural_assets as pa

    return pa.MicrowaveAsset(
        width=rng.uniform(0.48, 0.62),
        depth=rng.uniform(0.34, 0.42),
        height=rng.uniform(0.28, 0.36),
        display_panel_width=rng.uniform(0.10, 0.15),
        handle_left=bool(rng.random() < 0.5),
        tmp_mesh_dir=str(tmp),
    )


def _with_door_and_handle(class_name: str, seed: int, tmp: Path):
    """A scene-synthesizer asset drawn by its own ``random``, its door and handle meshes written under ``tmp``."""
    from scene_synthesizer import procedural_assets as pa

    cls = getattr(pa, class_name)
    return cls.random(
        seed=seed,
        handle_shape_args=_default_in_tmp(cls, "handle_shape_args", tmp),
        door_shape_args=_default_in_tmp(cls, "door_shape_args", tmp),
    )


def _refrigerator(rng: np.random.Generator, seed: int, tmp: Path):
    return _with_door_and_handle("RefrigeratorAsset", seed, tmp)


def _dishwasher(rng: np.random.Generator, seed: int, tmp: Path):
    from scene_synthesizer import procedural_assets as pa

    cls = pa.DishwasherAsset
    return cls.random(seed=seed, handle_shape_args=_default_in_tmp(cls, "handle_shape_args", tmp))


def _range(rng: np.random.Generator, seed: int, tmp: Path):
    return _with_door_and_handle("RangeAsset", seed, tmp)


SYNTH_MAKERS: dict[str, Callable] = {
    "base_cabinet": _base_cabinet,
    "wall_cabinet": _wall_cabinet,
    "sink_cabinet": _sink_cabinet,
    "kitchen_island": _kitchen_island,
    "microwave": _microwave,
    "refrigerator": _refrigerator,
    "dishwasher": _dishwasher,
    "range": _range,
}


# ------------------------------------------------------------------------------------------------ URDF helpers
def _geometry_mesh(geometry: ET.Element, folder: Path):
    """A trimesh of one URDF <geometry> in its element frame (meshes as their convex hull), or None."""
    import trimesh

    shape = next(iter(geometry), None)
    if shape is None:
        return None
    if shape.tag == "box":
        return trimesh.creation.box(extents=[float(v) for v in shape.get("size").split()])
    if shape.tag == "cylinder":
        return trimesh.creation.cylinder(radius=float(shape.get("radius")), height=float(shape.get("length")))
    if shape.tag == "sphere":
        return trimesh.creation.icosphere(radius=float(shape.get("radius")))
    if shape.tag == "mesh":
        mesh = trimesh.load(folder / shape.get("filename"), force="mesh")
        scale = shape.get("scale")
        if scale:
            mesh.apply_scale([float(v) for v in scale.split()])
        return mesh.convex_hull
    return None


def _origin_matrix(element: ET.Element) -> np.ndarray:
    """(4, 4) the transform of an element's <origin> child (identity without one)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    origin = element.find("origin")
    if origin is not None:
        T[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
        T[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in origin.get("rpy", "0 0 0").split()]).as_matrix()
    return T


def _rewrite_urdf_inertials(path: Path, density: float) -> None:
    """Replace each link's <inertial> by the mass properties of its collision geometry at ``density`` [kg/m^3]."""
    tree = ET.parse(path)
    for link in tree.getroot().iter("link"):
        pieces = []
        for collision in link.findall("collision"):
            mesh = _geometry_mesh(collision.find("geometry"), path.parent)
            if mesh is not None and mesh.volume > 0:
                mesh.apply_transform(_origin_matrix(collision))
                mesh.density = density
                pieces.append(mesh)
        if not pieces:
            continue
        mass = sum(m.mass for m in pieces)
        com = sum(m.mass * m.center_mass for m in pieces) / mass
        inertia = np.zeros((3, 3))
        for m in pieces:
            d = m.center_mass - com
            inertia += m.moment_inertia + m.mass * (d @ d * np.eye(3) - np.outer(d, d))
        for old in link.findall("inertial"):
            link.remove(old)
        inertial = ET.Element("inertial")
        ET.SubElement(inertial, "origin", xyz=" ".join(f"{v:.6g}" for v in com), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=f"{mass:.6g}")
        names = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
        values = (inertia[0, 0], inertia[0, 1], inertia[0, 2], inertia[1, 1], inertia[1, 2], inertia[2, 2])
        ET.SubElement(inertial, "inertia", {n: f"{v:.6g}" for n, v in zip(names, values, strict=True)})
        link.insert(0, inertial)
    tree.write(path, xml_declaration=True, encoding="utf-8")


def _link_poses_closed(root: ET.Element) -> dict[str, np.ndarray]:
    """(4, 4) pose of every link in the root link's frame with all joints at 0 (closed, for scene-synthesizer)."""
    children = {j.find("child").get("link"): j for j in root.iter("joint")}
    poses: dict[str, np.ndarray] = {}

    def pose(link: str) -> np.ndarray:
        if link not in poses:
            joint = children.get(link)
            poses[link] = np.eye(4) if joint is None else pose(joint.find("parent").get("link")) @ _origin_matrix(joint)
        return poses[link]

    for link in root.iter("link"):
        pose(link.get("name"))
    return poses


def _corners(mesh, T: np.ndarray) -> np.ndarray:
    """(8, 3) the corners of a mesh's bounding box moved by T."""
    lo, hi = mesh.bounds
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return box @ T[:3, :3].T + T[:3, 3]


def _describe_urdf(path: Path, joints: set[str] | None = None) -> tuple[tuple[ExternalPart, ...], tuple]:
    """The parts (movable joints that open something; only those named in ``joints`` where given) and the closed
    object's bounds of a URDF."""
    root = ET.parse(path).getroot()
    links = {link.get("name"): link for link in root.iter("link")}
    poses = _link_poses_closed(root)
    parts = []
    for joint in root.iter("joint"):
        kind = joint.get("type")
        name = joint.get("name")
        if kind not in ("revolute", "prismatic") or any(w in name for w in INTERNAL_JOINT_WORDS):
            continue
        if joints is not None and name not in joints:
            continue
        child = joint.find("child").get("link")
        T_root_joint = poses[joint.find("parent").get("link")] @ _origin_matrix(joint)
        axis = T_root_joint[:3, :3] @ np.array([float(v) for v in joint.find("axis").get("xyz").split()])
        limit = joint.find("limit")
        lower, upper = float(limit.get("lower", 0.0)), float(limit.get("upper", 0.0))
        closed, opened = (lower, upper) if abs(lower) <= abs(upper) else (upper, lower)
        handles, corners = [], []
        for visual in links[child].findall("visual"):
            vname = visual.get("name") or ""
            if "handle" in vname or "knob" in vname:
                mesh = _geometry_mesh(visual.find("geometry"), path.parent)
                if mesh is not None:
                    handles.append(vname)
                    corners.append(_corners(mesh, poses[child] @ _origin_matrix(visual)))
        center = _box_center(np.concatenate(corners)) if corners else poses[child][:3, 3]
        parts.append(
            ExternalPart(
                name,
                child,
                kind,
                closed,
                opened,
                tuple(dict.fromkeys(handles)),  # a name once (a PartNet-Mobility handle is several visuals)
                _triple(center),
                _triple(axis / np.linalg.norm(axis)),
                _triple(T_root_joint[:3, 3]),
            )
        )
    corners = [
        _corners(mesh, poses[link.get("name")] @ _origin_matrix(collision))
        for link in root.iter("link")
        for collision in link.findall("collision")
        if (mesh := _geometry_mesh(collision.find("geometry"), path.parent)) is not None
    ]
    return tuple(parts), _bounds(np.concatenate(corners))


def _box_center(points: np.ndarray) -> np.ndarray:
    return (points.min(axis=0) + points.max(axis=0)) / 2


def _triple(v) -> tuple[float, float, float]:
    return (round(float(v[0]), 6), round(float(v[1]), 6), round(float(v[2]), 6))


def _bounds(points: np.ndarray) -> tuple:
    return (_triple(points.min(axis=0)), _triple(points.max(axis=0)))


# ------------------------------------------------------------------------------------------------ PartNet-Mobility
PARTNET_SOURCE = "partnet-mobility"


def _partnet_key(folders: list[Path]) -> list:
    """What the cache depends on: each located object's id, folder, provenance commit and mobility.urdf (its
    digest), and the wrapper's version."""
    from sim.articulated import file_digest
    from sim.partnet_mobility import WRAPPER_VERSION, object_id, provenance

    return [WRAPPER_VERSION] + [
        {"id": object_id(f), "folder": str(f), "commit": (provenance(f) or {}).get("commit"),
         "urdf": file_digest((f / "mobility.urdf").read_text(errors="replace"))}
        for f in folders
    ]  # fmt: skip


def _partnet_object(folder: Path, root: Path) -> ExternalObject | None:
    """One located PartNet-Mobility object: its upright, real-size wrapper written under root, its parts the joints
    that open something (sim.partnet_mobility.Joint.opens); None (said on stderr) if none opens or it cannot be
    loaded."""
    import re

    from sim import partnet_mobility as pm

    anno_id, category = pm.object_id(folder), pm.category(folder)
    opening = {j.name for j in pm.movable_joints(folder) if j.opens}
    if not opening:
        print(f"[external_objects] PartNet-Mobility {anno_id} ({category}): nothing that opens, left out",
              file=sys.stderr)  # fmt: skip
        return None
    name = f"partnet_{re.sub(r'[^a-z0-9]+', '', category.lower())}_{anno_id}"
    try:
        upright = pm.upright_urdf(folder, root / name / f"{name}.urdf")
    except pm.PartNetError as error:
        print(f"[external_objects] PartNet-Mobility {anno_id}: {error}: left out", file=sys.stderr)
        return None
    parts, bounds = _describe_urdf(upright.path, joints=opening)
    return ExternalObject(PARTNET_SOURCE, name, upright.path, "urdf", pm.LICENSE, parts, bounds)


# ------------------------------------------------------------------------------------------------ MJCF sources
@dataclass(frozen=True)
class MjcfPart:
    joint: str
    closed: float  # [rad or m]
    open: float  # [rad or m]
    handle: str  # "site:NAME", "geom:NAME" or "material:NAME"


@dataclass(frozen=True)
class MjcfSpec:
    """Where one object lives in an installed package, and how to wrap it."""

    source: str
    name: str
    package: str
    """Import name of the package that ships the files."""
    base: str
    """Folder inside the package that the paths below are relative to."""
    includes: tuple[str, ...]
    """Top-level fragments (assets, defaults) included before the worldbody."""
    chain: str
    """The body fragment (copied next to the wrapper, with unnamed bodies and joints named)."""
    meshdir: str
    texturedir: str
    compiler: dict[str, str]
    """Compiler attributes the package's own top-level model sets after its includes."""
    license: str
    parts: tuple[MjcfPart, ...]


KITCHEN = "envs/assets/kitchen_franka"
KITCHEN_LICENSE = "Apache-2.0 (Google relay-policy-learning kitchen assets; gymnasium-robotics package MIT)"
KITCHEN_COMPILER = {"inertiafromgeom": "auto", "inertiagrouprange": "3 5", "angle": "radian"}
METAWORLD = "assets/objects"
LAPTOP_JOINT = "metaworld_laptop_joint0"
"""Meta-World left the lid's hinge unnamed: the name :func:`_copy_chain_named` gives it."""


def _kitchen(name: str, item: str, parts: tuple[MjcfPart, ...]) -> MjcfSpec:
    return MjcfSpec(
        "gymnasium-robotics kitchen",
        name,
        "gymnasium_robotics",
        KITCHEN,
        (f"kitchen_assets/item_assets/{item}_asset.xml",),
        f"kitchen_assets/item_assets/{item}_chain.xml",
        "franka_assets/meshes",  # the kitchen's mesh paths read ../../kitchen_assets/meshes/* from here
        "kitchen_assets/textures",
        KITCHEN_COMPILER,
        KITCHEN_LICENSE,
        parts,
    )


def _metaworld(name: str, item: str, dependencies: str, parts: tuple[MjcfPart, ...]) -> MjcfSpec:
    return MjcfSpec(
        "metaworld",
        name,
        "metaworld",
        METAWORLD,
        (f"assets/{dependencies}_dependencies.xml",),
        f"assets/{item}.xml",
        ".",  # Meta-World's paths read ../objects/meshes/* and ../textures/* from the objects folder
        ".",
        {"angle": "radian"},
        "MIT",
        parts,
    )


MJCF_OBJECTS: tuple[MjcfSpec, ...] = (
    _kitchen(
        "kitchen_hinge_cabinet",
        "hingecabinet",
        (
            MjcfPart("left_hinge_cabinet", 0.0, -1.57, "site:hinge_site1"),
            MjcfPart("right_hinge_cabinet", 0.0, 1.57, "site:hinge_site2"),
        ),
    ),
    _kitchen("kitchen_slide_cabinet", "slidecabinet", (MjcfPart("slide_cabinet", 0.0, 0.44, "site:slide_site"),)),
    _kitchen("kitchen_microwave", "microwave", (MjcfPart("microwave", 0.0, -2.094, "site:microhandle_site"),)),
    _metaworld("metaworld_drawer", "drawer", "drawer", (MjcfPart("goal_slidey", 0.0, -0.16, "geom:objGeom"),)),
    _metaworld("metaworld_safe", "doorlockB", "doorlock", (MjcfPart("doorjoint", 0.0, -2.0, "geom:handle"),)),
    _metaworld("metaworld_window", "window", "window", (MjcfPart("window_slide", 0.0, 0.2, "material:window_black"),)),
    _metaworld(
        "metaworld_window_horizontal",
        "window_horiz",
        "window",
        (MjcfPart("window_slide", 0.0, 0.2, "material:window_white"),),
    ),
    # the lid is upright (open) at 0 and lies on the keyboard at +1.57; no handle: its free edge's site
    _metaworld("metaworld_laptop", "laptop", "laptop", (MjcfPart(LAPTOP_JOINT, 1.57, 0.0, "site:laptop_site"),)),
)


def _package_dir(package: str) -> Path:
    spec = importlib.util.find_spec(package)  # finds the folder without importing the package (and gymnasium)
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(f"{package} is not installed: {INSTALL_HINT}")
    return Path(next(iter(spec.submodule_search_locations)))


def _copy_chain_named(source: Path, target: Path, object_name: str) -> None:
    """Copy a body fragment, giving each unnamed body and joint a name (``<object>_body<k>``, ``<object>_joint<k>``)
    so that every part can be addressed by name."""
    tree = ET.parse(source)
    for tag in ("body", "joint"):
        for k, element in enumerate(e for e in tree.getroot().iter(tag) if not e.get("name")):
            element.set("name", f"{object_name}_{tag}{k}")
    tree.write(target, encoding="utf-8")


def _wrapper_xml(spec: MjcfSpec, base: Path, chain: Path, pos: np.ndarray) -> str:
    includes = "\n".join(f'  <include file="{base / f}"/>' for f in spec.includes)
    compiler = " ".join(f'{k}="{v}"' for k, v in spec.compiler.items())
    meshdir, texturedir = (base / spec.meshdir).resolve(), (base / spec.texturedir).resolve()
    return f"""<mujoco model="{spec.name}">
  <!-- Written by sim/external_objects.py: {spec.source} ({spec.license}), files from {base} -->
  <compiler angle="radian" meshdir="{meshdir}" texturedir="{texturedir}"/>
{includes}
  <compiler {compiler}/>
  <worldbody>
    <body name="{spec.name}" pos="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f}">
      <include file="{chain.name}"/>
    </body>
  </worldbody>
</mujoco>
"""


def _mjcf_object(spec: MjcfSpec, root: Path) -> ExternalObject:
    import mujoco

    base = _package_dir(spec.package) / spec.base
    folder = root / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    chain = folder / f"{spec.name}_chain.xml"
    _copy_chain_named(base / spec.chain, chain, spec.name)
    path = folder / f"{spec.name}.xml"
    path.write_text(_wrapper_xml(spec, base, chain, np.zeros(3)))
    model, data = _closed_model(mujoco, path, spec)
    corners = _mjcf_corners(mujoco, model, data, range(model.ngeom))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    path.write_text(_wrapper_xml(spec, base, chain, -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])))
    model, data = _closed_model(mujoco, path, spec)
    parts = tuple(_mjcf_part(mujoco, model, data, part) for part in spec.parts)
    bounds = _bounds(_mjcf_corners(mujoco, model, data, range(model.ngeom)))
    return ExternalObject(spec.source, spec.name, path, "mjcf", spec.license, parts, bounds)


def _closed_model(mujoco, path: Path, spec: MjcfSpec):
    """Compile the wrapper and put its forward kinematics at the closed configuration."""
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    for part in spec.parts:
        joint = model.joint(part.joint)
        low, high = model.jnt_range[joint.id]
        if not (min(low, high) - 1e-6 <= min(part.closed, part.open) and max(part.closed, part.open) <= high + 1e-6):
            raise RuntimeError(f"{spec.name}: {part.joint} range [{low}, {high}] does not hold {part}")
        data.qpos[model.jnt_qposadr[joint.id]] = part.closed
    mujoco.mj_kinematics(model, data)
    return model, data


def _mjcf_corners(mujoco, model, data, geoms) -> np.ndarray:
    """(8 n, 3) world corners of the bounding boxes of the given geoms (world body excluded)."""
    out = []
    for g in geoms:
        if model.geom_bodyid[g] == 0:
            continue
        center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        local = center + half * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        out.append(local @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
    return np.concatenate(out)


def _mjcf_part(mujoco, model, data, part: MjcfPart) -> ExternalPart:
    joint = model.joint(part.joint)
    body = int(model.jnt_bodyid[joint.id])
    kind = {int(mujoco.mjtJoint.mjJNT_HINGE): "revolute", int(mujoco.mjtJoint.mjJNT_SLIDE): "prismatic"}
    how, what = part.handle.split(":", 1)
    if how == "site":
        center = data.site(what).xpos
    else:
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
        if how == "geom":
            geoms = [model.geom(what).id]
        else:
            geoms = [g for g in geoms if model.geom_matid[g] == model.material(what).id]
        center = _box_center(_mjcf_corners(mujoco, model, data, geoms))
    return ExternalPart(
        part.joint,
        model.body(body).name,
        kind[int(model.jnt_type[joint.id])],
        part.closed,
        part.open,
        (part.handle,),
        _triple(center),
        _triple(data.xaxis[joint.id]),
        _triple(data.xanchor[joint.id]),
    )


# ------------------------------------------------------------------------------------------------ cache
def _source_versions() -> dict[str, str]:
    missing = [dist for module, dist in SOURCE_PACKAGES.items() if importlib.util.find_spec(module) is None]
    if missing:
        raise RuntimeError(f"outside object sources not installed ({', '.join(missing)}): {INSTALL_HINT}")
    return {dist: importlib.metadata.version(dist) for dist in SOURCE_PACKAGES.values()}


def _read_manifest(out_dir: Path, key: dict) -> list[ExternalObject] | None:
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    if manifest.get("key") != key:
        return None
    objects = [_object_from_json(out_dir, entry) for entry in manifest["objects"]]
    files = [obj.path for obj in objects] + [
        obj.path.parent / line.split('"')[1] for obj in objects if obj.format == "mjcf" for line in _includes(obj.path)
    ]
    return objects if all(f.exists() for f in files) else None


def _includes(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if "<include file=" in line]


def _write_manifest(out_dir: Path, key: dict, objects: list[ExternalObject]) -> None:
    entries = []
    for obj in objects:
        entry = dataclasses.asdict(obj)
        entry["path"] = str(obj.path.relative_to(out_dir))
        entries.append(entry)
    (out_dir / "manifest.json").write_text(json.dumps({"key": key, "objects": entries}, indent=1))


def _object_from_json(out_dir: Path, entry: dict) -> ExternalObject:
    parts = tuple(
        ExternalPart(**{**p, **{k: tuple(p[k]) for k in ("handle", "handle_center", "axis", "axis_point")}})
        for p in entry["parts"]
    )
    bounds = (tuple(entry["bounds"][0]), tuple(entry["bounds"][1]))
    fields = {k: v for k, v in entry.items() if k not in ("parts", "bounds", "path")}
    return ExternalObject(**fields, path=out_dir / entry["path"], parts=parts, bounds=bounds)


# ------------------------------------------------------------------------------------------------ CLI
@dataclass
class Args:
    out: Path = Path("data/external")
    """Output folder (a cache: reused when the arguments and package versions match)."""
    quick: bool = False
    """One scene-synthesizer object of each kind instead of the full set."""
    seed: int = 0
    """Varies the scene-synthesizer objects."""
    density: float | None = DEFAULT_DENSITY
    """[kg/m^3] recomputed scene-synthesizer inertials; None keeps the generator's 0.1 kg / 1 kg m^2 links."""


def main(args: Args) -> None:
    objects = external_objects(args.out, quick=args.quick, seed=args.seed, density=args.density)
    per_source: dict[str, dict[str, int]] = {}
    for obj in objects:
        size = np.subtract(obj.bounds[1], obj.bounds[0])
        dims = " x ".join(f"{v:.2f}" for v in size)
        print(f"{obj.name:32s} {obj.source:27s} {obj.format}  {dims} m  {obj.path}")
        for p in obj.parts:
            unit = "rad" if p.joint_type == "revolute" else "m"
            travel = f"closed {p.closed:+.3f} open {p.open:+.3f} {unit:3s}"
            axis = "axis " + " ".join(f"{v:+.0f}" if abs(v - round(v)) < 1e-6 else f"{v:+.2f}" for v in p.axis)
            print(f"    {p.joint:40s} {p.joint_type:9s} {travel} {axis}  handle {', '.join(p.handle)}")
        counts = per_source.setdefault(obj.source, {"objects": 0, "parts": 0})
        counts["objects"] += 1
        counts["parts"] += len(obj.parts)
    total = {"objects": len(objects), "parts": sum(len(o.parts) for o in objects), "sources": per_source}
    print(json.dumps(total))


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
