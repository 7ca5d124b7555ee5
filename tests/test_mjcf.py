"""sim.mjcf: MJCF compiled by MuJoCo, written as URDF, loaded by SAPIEN where MuJoCo puts every body."""

import glob
import os
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

import sim.mjcf  # noqa: E402
from sim.mjcf import MIN_MASS, MjcfError, mjcf_to_urdf  # noqa: E402

# A cabinet as MuJoCo users write one: default classes, a door on an off-centre hinge whose range is in degrees
# (MuJoCo's default angle unit), a handle body fixed to the door, a drawer whose slide opens toward negative
# values with an inline mesh knob, and a body without geoms (mass 0).
CABINET = """
<mujoco model="cabinet">
  {compiler}
  <asset>
    <mesh name="knob_mesh" vertex="0 0 0  0.02 0 0  0 0.03 0  0 0 0.04  0.02 0.03 0.04"
          face="0 2 1  0 1 3  0 3 2  1 2 4  1 4 3  2 3 4"/>
  </asset>
  <default>
    <default class="panel"><geom type="box" rgba="0.6 0.4 0.2 1"/></default>
    <default class="door">
      <joint type="hinge" axis="0 0 1" damping="0.5" frictionloss="0.25"/>
      <geom type="box" rgba="0.8 0.8 0.8 1"/>
    </default>
    <default class="drawer"><joint type="slide" axis="1 0 0" damping="2"/></default>
  </default>
  <worldbody>
    <body name="carcass" pos="0.7 0.1 0" euler="0 0 30">
      <geom class="panel" name="back" pos="-0.2 0 0.4" size="0.01 0.3 0.4"/>
      <geom class="panel" name="side" pos="0 0.3 0.4" size="0.2 0.01 0.4"/>
      <body name="door" pos="0.2 -0.3 0.6" childclass="door">
        <joint name="door_hinge" range="0 90" pos="0 0.05 0"/>
        <geom name="door_panel" pos="0 0.3 0" size="0.01 0.3 0.2"/>
        <body name="door_handle" pos="0.03 0.5 0" euler="90 0 0">
          <geom name="handle" type="cylinder" size="0.01 0.08"/>
        </body>
      </body>
      <body name="drawer" pos="0.2 0 0.15" childclass="drawer">
        <joint name="drawer_slide" range="-0.3 0"/>
        <geom name="drawer_front" type="box" size="0.01 0.25 0.1"/>
        <geom name="knob" type="mesh" mesh="knob_mesh" pos="0.03 0.01 0.02" euler="10 20 30"/>
      </body>
      <body name="marker" pos="0 0 1"><site name="top" size="0.01"/></body>
    </body>
  </worldbody>
</mujoco>
"""

# A gadget exercising the rest: geoms on the world body (so a `world` root link), a radian range written
# negative, a body with three joints (off-centre hinge, slide with a ref, unlimited hinge with a ref), capsule,
# ellipsoid, a scaled mesh file from meshdir, an inline round mesh, a material colour, visual-only /
# hidden-group / transparent geoms, and a free-floating body whose free joint must be dropped.
GADGET = """
<mujoco model="gadget">
  <compiler angle="radian" meshdir="assets"/>
  <asset>
    <mesh name="wedge" file="wedge.obj" scale="1 2 0.5"/>
    DRUM_MESH
    <material name="red" rgba="1 0 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <geom name="stand" type="box" size="0.1 0.1 0.1" pos="0 0 0.1"/>
    <body name="arm" pos="0 0 0.3" quat="0.9 0.1 0.3 0.2">
      <joint name="swing" type="hinge" axis="0 1 1" pos="0.1 0 0" range="-2.09 0" damping="0.1"/>
      <joint name="lift" type="slide" axis="0 0 1" range="0 0.2" ref="0.05"/>
      <joint name="twist" type="hinge" axis="1 0 0" pos="0 0.05 0.02" limited="false" ref="0.3"/>
      <geom name="rod" type="capsule" size="0.02 0.1" material="red"/>
      <geom name="blob" type="ellipsoid" size="0.03 0.04 0.05" pos="0.1 0 0" contype="0" conaffinity="0"/>
      <geom name="proxy" type="box" size="0.05 0.05 0.05" group="3"/>
      <geom name="ghost" type="sphere" size="0.02" rgba="1 1 1 0"/>
      <body name="tip" pos="0.2 0 0" euler="0.3 -0.2 1.0">
        <geom name="wedge" type="mesh" mesh="wedge" pos="0.01 0.02 0.03"/>
        <geom name="drum" type="mesh" mesh="drum" pos="0 0 0.1"/>
      </body>
    </body>
    <body name="loose" pos="1 0 0.5" euler="0.1 0.2 0.3">
      <freejoint name="loose_free"/>
      <geom name="ball" type="sphere" size="0.05"/>
    </body>
  </worldbody>
</mujoco>
"""

WEDGE_OBJ = """v 0 0 0
v 0.1 0 0
v 0 0.05 0
v 0 0 0.08
v 0.1 0 0.08
v 0 0.05 0.08
f 1 3 2
f 4 5 6
f 1 2 5
f 1 5 4
f 1 4 6
f 1 6 3
f 2 3 6
f 2 6 5
"""  # a right triangular prism: every edge but the rectangles' diagonals is sharp


def _drum_mesh(segments: int = 24, radius: float = 0.03, half_height: float = 0.02) -> str:
    """An inline MJCF mesh: a closed regular prism, smooth-looking around, sharp at its rims."""
    phi = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi)], axis=1)
    vertices = [(x, y, z) for z in (-half_height, half_height) for x, y in ring] + [
        (0, 0, -half_height),
        (0, 0, half_height),
    ]
    n, faces = segments, []
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, n + j), (i, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    vertex_text = "  ".join(f"{x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices)
    return f'<mesh name="drum" vertex="{vertex_text}" face="{"  ".join(" ".join(map(str, f)) for f in faces)}"/>'


GADGET = GADGET.replace("DRUM_MESH", _drum_mesh())


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def cabinet(tmp_path) -> Path:
    return _write(tmp_path, "cabinet.xml", CABINET.format(compiler='<compiler angle="degree"/>'))


@pytest.fixture
def gadget(tmp_path) -> Path:
    _write(tmp_path, "assets/wedge.obj", WEDGE_OBJ)
    return _write(tmp_path, "gadget.xml", GADGET)


def _convert(mjcf: Path) -> Path:
    """mjcf_to_urdf into a folder beside the file, allowing no warning but the gadget's dropped free joint."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        urdf = mjcf_to_urdf(mjcf, mjcf.parent / "out")
    expected = ["MJCF: free joint 'loose_free' dropped"] if "freejoint" in mjcf.read_text() else []
    assert [str(w.message)[: len(e)] for w, e in zip(caught, expected, strict=False)] == expected
    assert len(caught) == len(expected), [str(w.message) for w in caught]
    return urdf


def _joints(urdf: Path) -> dict[str, ET.Element]:
    return {j.get("name"): j for j in ET.parse(urdf).getroot().iter("joint")}


def _links(urdf: Path) -> dict[str, ET.Element]:
    return {link.get("name"): link for link in ET.parse(urdf).getroot().iter("link")}


def _limits(joint: ET.Element) -> tuple[float, float]:
    limit = joint.find("limit")
    return float(limit.get("lower")), float(limit.get("upper"))


def _axis(joint: ET.Element) -> np.ndarray:
    return np.array([float(x) for x in joint.find("axis").get("xyz").split()])


# ------------------------------------------------------------------------------------------------ joints


@pytest.mark.parametrize("compiler", ['<compiler angle="degree"/>', ""], ids=["degree", "default-is-degree"])
def test_hinge_range_in_degrees_becomes_radians_and_slides_keep_their_sign(tmp_path, compiler):
    urdf = _convert(_write(tmp_path, "cabinet.xml", CABINET.format(compiler=compiler)))
    joints = _joints(urdf)
    door, drawer = joints["door_hinge"], joints["drawer_slide"]
    assert door.get("type") == "revolute"
    assert _limits(door) == pytest.approx((0.0, np.pi / 2), abs=1e-9)
    assert _axis(door) == pytest.approx([0, 0, 1])
    assert drawer.get("type") == "prismatic"
    assert _limits(drawer) == pytest.approx((-0.3, 0.0), abs=1e-12)
    assert _axis(drawer) == pytest.approx([1, 0, 0])
    # defaults classes reach the compiled joints: damping and frictionloss from class "door"
    assert float(door.find("dynamics").get("damping")) == pytest.approx(0.5)
    assert float(door.find("dynamics").get("friction")) == pytest.approx(0.25)
    assert float(drawer.find("dynamics").get("damping")) == pytest.approx(2.0)
    # the handle body has no joint: fixed to the door's link
    handle_joint = next(j for j in joints.values() if j.find("child").get("link") == "door_handle")
    assert handle_joint.get("type") == "fixed" and handle_joint.find("parent").get("link") == "door"


def test_radian_range_multi_joint_body_and_unlimited_hinge(gadget):
    joints = _joints(_convert(gadget))
    assert joints["swing"].get("type") == "revolute"
    assert _limits(joints["swing"]) == pytest.approx((-2.09, 0.0), abs=1e-12)
    assert _axis(joints["swing"]) == pytest.approx(np.array([0, 1, 1]) / np.sqrt(2))
    assert joints["lift"].get("type") == "prismatic" and _limits(joints["lift"]) == pytest.approx((0.0, 0.2))
    assert joints["twist"].get("type") == "continuous" and joints["twist"].find("limit") is None
    assert "loose_free" not in joints
    # the three joints act one after another, each about its own anchor: a chain of intermediate links
    chain = [(j.get("name"), j.find("parent").get("link"), j.find("child").get("link")) for j in joints.values()]
    assert [c for c in chain if c[2].startswith("arm")] == [
        ("swing", "world", "arm__swing"),
        ("lift", "arm__swing", "arm__lift"),
        ("twist", "arm__lift", "arm__twist"),
        ("arm_fixed", "arm__twist", "arm"),
    ]


def test_ball_joint_raises_naming_it(tmp_path):
    mjcf = _write(
        tmp_path,
        "ball.xml",
        '<mujoco><worldbody><body name="b"><joint name="shoulder" type="ball"/>'
        '<geom size="0.1"/></body></worldbody></mujoco>',
    )
    with pytest.raises(MjcfError, match="'shoulder'.*ball joint"):
        mjcf_to_urdf(mjcf, tmp_path / "out")


def test_free_joint_is_dropped_with_a_warning(gadget):
    with pytest.warns(UserWarning, match="free joint 'loose_free' dropped"):
        mjcf_to_urdf(gadget, gadget.parent / "out")


# ------------------------------------------------------------------------------------------------ SAPIEN


def _sapien_scene():
    if "VK_ICD_FILENAMES" not in os.environ:
        found = sorted(glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"))
        if found:
            os.environ["VK_ICD_FILENAMES"] = found[0]
    import sapien

    try:
        return sapien.Scene()
    except RuntimeError as err:
        pytest.fail(f"SAPIEN has no Vulkan device ({err}): bash scripts/setup.sh installs Mesa's lavapipe")


@pytest.fixture(scope="module")
def scene():
    return _sapien_scene()


def _load(scene, urdf: Path):
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    return loader.load(str(urdf))


def _mujoco_and_sapien_at(model, data, articulation, qpos: dict[str, float]) -> None:
    """Set the same joint values (by name) in MuJoCo and SAPIEN and update both kinematics."""
    data.qpos[:] = model.qpos0
    for name, value in qpos.items():
        data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]] = value
    mujoco.mj_kinematics(model, data)
    articulation.set_qpos(np.array([qpos[j.name] for j in articulation.get_active_joints()]))


def _configurations(model, articulation, seed: int = 0) -> list[dict[str, float]]:
    """qpos0, and two seeded draws within the limits (unlimited joints within +-2)."""
    rng = np.random.default_rng(seed)
    names = [j.name for j in articulation.get_active_joints()]
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    configurations = [{n: float(model.qpos0[model.jnt_qposadr[i]]) for n, i in zip(names, ids, strict=True)}]
    for _ in range(2):
        ranges = [model.jnt_range[i] if model.jnt_limited[i] else (-2.0, 2.0) for i in ids]
        configurations.append({n: float(rng.uniform(*r)) for n, r in zip(names, ranges, strict=True)})
    return configurations


@pytest.mark.parametrize("which", ["cabinet", "gadget"])
def test_sapien_puts_every_link_where_mujoco_puts_its_body(scene, which, request):
    mjcf = request.getfixturevalue(which)
    urdf = _convert(mjcf)
    articulation = _load(scene, urdf)
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    data = mujoco.MjData(model)
    links = {link.name: link for link in articulation.get_links()}
    bodies = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(1, model.nbody)}
    assert set(bodies) <= set(links)
    assert {j.name for j in articulation.get_active_joints()} == {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        for j in range(model.njnt)
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE
    }
    for qpos in _configurations(model, articulation):
        _mujoco_and_sapien_at(model, data, articulation, qpos)
        for name, body in bodies.items():
            T_world_link = links[name].entity_pose.to_transformation_matrix()
            assert np.abs(T_world_link[:3, 3] - data.xpos[body]).max() < 1e-5, (name, qpos)
            assert np.abs(T_world_link[:3, :3] - data.xmat[body].reshape(3, 3)).max() < 1e-5, (name, qpos)


def test_moving_a_joint_moves_the_link_in_sapien(scene, cabinet):
    """Guards the test above from passing on a model where nothing moves: the door swings, the drawer slides."""
    articulation = _load(scene, _convert(cabinet))
    links = {link.name: link for link in articulation.get_links()}
    names = [j.name for j in articulation.get_active_joints()]
    articulation.set_qpos(np.zeros(len(names)))
    closed = {n: links[n].entity_pose.p.copy() for n in ("door_handle", "drawer")}
    articulation.set_qpos(np.array([{"door_hinge": np.pi / 2, "drawer_slide": -0.3}[n] for n in names]))
    assert np.linalg.norm(links["door_handle"].entity_pose.p - closed["door_handle"]) > 0.3
    assert np.linalg.norm(links["drawer"].entity_pose.p - closed["drawer"]) == pytest.approx(0.3, abs=1e-5)


def _world_vertices_in_sapien(articulation, shape_name: str) -> np.ndarray:
    import sapien

    for link in articulation.get_links():
        body = link.entity.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes if body is not None else []:
            if shape.name == shape_name:
                T = (link.entity_pose * shape.local_pose).to_transformation_matrix()
                vertices = np.vstack([part.get_vertices() for part in shape.parts]) * shape.scale
                return vertices @ T[:3, :3].T + T[:3, 3]
    raise AssertionError(f"no render shape named {shape_name!r}")


def _pose(pos, euler) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", euler).as_matrix()  # MJCF euler: intrinsic xyz by default
    T[:3, 3] = pos
    return T


@pytest.mark.parametrize(
    ("which", "geom", "body", "vertices", "T_body_geom"),
    [
        ("cabinet", "knob", "drawer", [[0, 0, 0], [0.02, 0, 0], [0, 0.03, 0], [0, 0, 0.04], [0.02, 0.03, 0.04]],
         _pose([0.03, 0.01, 0.02], np.radians([10, 20, 30]))),
        ("gadget", "wedge", "tip", [[x, y, z] for z in (0, 0.04) for x, y in ((0, 0), (0.1, 0), (0, 0.1))],
         _pose([0.01, 0.02, 0.03], [0, 0, 0])),
    ],
)  # fmt: skip
def test_mesh_vertices_are_where_the_file_puts_them(scene, request, which, geom, body, vertices, T_body_geom):
    """MuJoCo recentres meshes and moves the geom to make up for it; the OBJ and its origin must agree."""
    mjcf = request.getfixturevalue(which)
    articulation = _load(scene, _convert(mjcf))
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    data = mujoco.MjData(model)
    _mujoco_and_sapien_at(model, data, articulation, _configurations(model, articulation)[1])
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    T_world_body = np.eye(4)
    T_world_body[:3, :3], T_world_body[:3, 3] = data.xmat[b].reshape(3, 3), data.xpos[b]
    T_world_geom = T_world_body @ T_body_geom
    expected = np.asarray(vertices, dtype=float) @ T_world_geom[:3, :3].T + T_world_geom[:3, 3]
    got = _world_vertices_in_sapien(articulation, geom)
    distance = np.linalg.norm(expected[:, None] - got[None], axis=-1)
    assert distance.min(axis=1).max() < 1e-5  # every file vertex is there
    assert distance.min(axis=0).max() < 1e-5  # and nothing else


def test_sapien_keeps_geom_names_and_joint_damping(scene, cabinet):
    import sapien

    articulation = _load(scene, _convert(cabinet))
    names = set()
    for link in articulation.get_links():
        body = link.entity.find_component_by_type(sapien.render.RenderBodyComponent)
        names |= {shape.name for shape in (body.render_shapes if body is not None else [])}
    assert {"handle", "knob", "door_panel", "drawer_front", "back"} <= names
    door = next(j for j in articulation.get_active_joints() if j.name == "door_hinge")
    assert door.damping == pytest.approx(0.5)  # (SAPIEN 3.0.3 drops the URDF's friction: see sim.mjcf's docstring)


# ------------------------------------------------------------------------------------------------ geoms


def _shapes(link: ET.Element, tag: str) -> dict[str, ET.Element]:
    return {element.get("name"): element for element in link.iter(tag)}


def test_geoms_become_visuals_and_collisions_as_mujoco_treats_them(gadget):
    links = _links(_convert(gadget))
    arm = links["arm"]
    assert set(_shapes(arm, "visual")) == {"rod", "blob"}  # proxy: hidden group 3; ghost: alpha 0
    assert set(_shapes(arm, "collision")) == {"rod", "proxy", "ghost"}  # blob: contype = conaffinity = 0
    rod = _shapes(arm, "visual")["rod"]
    assert [float(x) for x in rod.find("material/color").get("rgba").split()] == [1, 0, 0, 1]  # its material's
    assert set(_shapes(links["world"], "visual")) == {"stand"}  # the plane is skipped
    assert _shapes(arm, "collision")["proxy"].find("geometry/box").get("size") == "0.1 0.1 0.1"


def test_primitive_sizes_are_urdf_full_sizes(cabinet):
    links = _links(_convert(cabinet))
    handle = _shapes(links["door_handle"], "collision")["handle"].find("geometry/cylinder")
    assert (float(handle.get("radius")), float(handle.get("length"))) == pytest.approx((0.01, 0.16))
    back = _shapes(links["carcass"], "visual")["back"].find("geometry/box")
    assert [float(x) for x in back.get("size").split()] == pytest.approx([0.02, 0.6, 0.8])


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    lines = [line.split() for line in path.read_text().splitlines()]
    vertices = np.array([[float(x) for x in line[1:]] for line in lines if line[0] == "v"])
    faces = np.array([[int(c.split("/")[0]) - 1 for c in line[1:]] for line in lines if line[0] == "f"])
    return vertices, faces


def _volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume (positive when the faces are wound outward)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


@pytest.mark.parametrize(
    ("geom", "extent", "volume"),
    [
        ("rod", [0.04, 0.04, 0.24], np.pi * 0.02**2 * 0.2 + 4 / 3 * np.pi * 0.02**3),
        ("blob", [0.06, 0.08, 0.10], 4 / 3 * np.pi * 0.03 * 0.04 * 0.05),
    ],
)
def test_capsules_and_ellipsoids_are_closed_outward_meshes_of_their_size(gadget, geom, extent, volume):
    urdf = _convert(gadget)
    visual = _shapes(_links(urdf)["arm"], "visual")[geom]
    vertices, faces = _read_obj(urdf.parent / visual.find("geometry/mesh").get("filename"))
    assert np.ptp(vertices, axis=0) == pytest.approx(extent, abs=1e-9)
    assert _volume(vertices, faces) == pytest.approx(volume, rel=0.03)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    assert (np.unique(edges, axis=0, return_counts=True)[1] == 2).all()  # closed: every edge in two faces


def _read_obj_normals(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, 3) vertices, (F, 3) faces, (F, 3, 3) the normal of each face corner."""
    lines = [line.split() for line in path.read_text().splitlines()]
    normals = np.array([[float(x) for x in line[1:]] for line in lines if line[0] == "vn"])
    corners = np.array([[int(c.split("//")[1]) - 1 for c in line[1:]] for line in lines if line[0] == "f"])
    vertices, faces = _read_obj(path)
    return vertices, faces, normals[corners]


def test_mesh_normals_point_out_smooth_on_curves_and_sharp_at_edges(gadget):
    urdf = _convert(gadget)
    links = _links(urdf)
    wedge = urdf.parent / _shapes(links["tip"], "visual")["wedge"].find("geometry/mesh").get("filename")
    vertices, faces, corner_normals = _read_obj_normals(wedge)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    face_normals /= np.linalg.norm(face_normals, axis=1, keepdims=True)
    assert _volume(vertices, faces) > 0  # MuJoCo kept the file's outward winding
    assert np.abs(corner_normals - face_normals[:, None]).max() < 1e-5  # all edges sharp: flat faces
    rod = urdf.parent / _shapes(links["arm"], "visual")["rod"].find("geometry/mesh").get("filename")
    vertices, faces, corner_normals = _read_obj_normals(rod)
    points = vertices[faces]  # (F, 3, 3) each corner's position
    axis_point = points.copy()
    axis_point[..., :2] = 0
    axis_point[..., 2] = np.clip(points[..., 2], -0.1, 0.1)  # nearest point on the capsule's segment
    radial = (points - axis_point) / 0.02
    assert np.abs(corner_normals - radial).max() < 1e-5  # smooth: the true surface normal
    drum = urdf.parent / _shapes(links["tip"], "visual")["drum"].find("geometry/mesh").get("filename")
    vertices, faces, corner_normals = _read_obj_normals(drum)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    face_normals /= np.linalg.norm(face_normals, axis=1, keepdims=True)
    # MuJoCo recentred and turned the drum onto its principal axes: its axis is the normal 24 cap faces share
    normals, counts = np.unique(np.round(face_normals, 4), axis=0, return_counts=True)
    axis = normals[np.argmax(counts)]
    cap = np.abs(face_normals @ axis) > 0.99
    assert cap.sum() == 48 and np.abs(corner_normals[cap] - face_normals[cap, None]).max() < 1e-5  # sharp rims
    side = corner_normals[~cap]
    radial = vertices[faces[~cap]] - vertices.mean(axis=0)
    radial -= (radial @ axis)[..., None] * axis
    radial /= np.linalg.norm(radial, axis=-1, keepdims=True)
    assert np.abs(side - radial).max() < 1e-5  # smooth around: the normal of the round surface
    blob = urdf.parent / _shapes(links["arm"], "visual")["blob"].find("geometry/mesh").get("filename")
    vertices, faces, corner_normals = _read_obj_normals(blob)
    gradient = vertices[faces] / np.array([0.03, 0.04, 0.05]) ** 2
    assert np.abs(corner_normals - gradient / np.linalg.norm(gradient, axis=-1, keepdims=True)).max() < 1e-5


def test_inertials_come_from_the_compiled_model(cabinet):
    links = _links(_convert(cabinet))
    model = mujoco.MjModel.from_xml_path(str(cabinet))
    door_mass = model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "door")]
    assert door_mass > 1
    assert float(links["door"].find("inertial/mass").get("value")) == pytest.approx(door_mass)
    assert float(links["marker"].find("inertial/mass").get("value")) == MIN_MASS  # no geoms: mass 0 in MuJoCo


# ------------------------------------------------------------------------------------------------ files


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("<mujoco><worldbody><body><joint foo='1'/></body></worldbody></mujoco>", "unrecognized attribute: 'foo'"),
        ("<mujoco><worldbody><body>", "XML parse error"),
        ("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>", "no bodies"),
        ("<mujocoinclude><body><geom size='1'/></body></mujocoinclude>", "model type: 'mujocoinclude'.*<mujoco> file"),
    ],
    ids=["unknown-attribute", "malformed", "no-bodies", "include-fragment"],
)  # fmt: skip
def test_bad_files_raise_mjcf_error_with_the_reason(tmp_path, text, reason):
    mjcf = _write(tmp_path, "bad.xml", text)
    with pytest.raises(MjcfError, match=reason) as caught:
        mjcf_to_urdf(mjcf, tmp_path / "out")
    assert isinstance(caught.value, ValueError) and "bad.xml" in str(caught.value)


def test_missing_file_raises(tmp_path):
    with pytest.raises(MjcfError, match="no such MJCF file"):
        mjcf_to_urdf(tmp_path / "absent.xml", tmp_path / "out")


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_conversion_is_cached_and_deterministic(gadget, tmp_path, monkeypatch):
    first = _convert(gadget)
    with monkeypatch.context() as patch:
        patch.setattr(sim.mjcf._Converter, "convert", lambda self: pytest.fail("converted again"))
        assert _convert(gadget) == first  # from the cache, warning included
    with pytest.warns(UserWarning):
        elsewhere = mjcf_to_urdf(gadget, tmp_path / "elsewhere")
    assert elsewhere.parent.name == first.parent.name
    assert _tree_bytes(elsewhere.parent) == _tree_bytes(first.parent)
    wedge = gadget.parent / "assets" / "wedge.obj"
    wedge.write_text(WEDGE_OBJ.replace("0.08", "0.09"))  # an asset changes; MuJoCo caches assets in-process by
    os.utime(wedge, (wedge.stat().st_atime + 10, wedge.stat().st_mtime + 10))  # path and mtime (in seconds)
    with pytest.warns(UserWarning):
        changed = mjcf_to_urdf(gadget, gadget.parent / "out")
    assert changed.parent != first.parent


# ------------------------------------------------------------------------------------------------ the cache
def test_the_model_cache_is_this_user_s_alone(cabinet, tmp_path, monkeypatch):
    """The converted models go to this user's cache ($XDG_CACHE_HOME/ajar/mjcf, made 0o700), not a temporary folder
    every user shares; a cache others may write to, or another user's, is refused saying which folder and what to
    do (a cache hit is trusted); one that cannot be made falls back to a private folder in the temporary one."""
    import tempfile

    from sim.articulated import ModelError, load_mjcf

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    cache = tmp_path / "xdg" / "ajar" / "mjcf"
    model = load_mjcf(cabinet)
    assert cache.is_dir() and cache.stat().st_mode & 0o777 == 0o700
    assert Path(model.urdf_path).is_relative_to(cache)
    assert not list((tmp_path / "tmp").iterdir())  # nothing in the shared temporary folder

    cache.chmod(0o777)  # anyone could plant a model here
    with pytest.raises(ModelError, match="writable by other users") as refused:
        load_mjcf(cabinet)
    assert str(cache) in str(refused.value) and "chmod 700" in str(refused.value)
    cache.chmod(0o700)
    me = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: me + 1)  # as if another user had made it
    with pytest.raises(ModelError, match="belongs to another user") as refused:
        load_mjcf(cabinet)
    assert str(cache) in str(refused.value) and "XDG_CACHE_HOME" in str(refused.value)
    monkeypatch.setattr(os, "getuid", lambda: me)

    (tmp_path / "plain-file").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "plain-file"))  # no folder can be made under a file
    model = load_mjcf(cabinet)
    fallback = tmp_path / "tmp" / f"ajar-mjcf-{me}"
    assert Path(model.urdf_path).is_relative_to(fallback) and fallback.stat().st_mode & 0o777 == 0o700


def test_a_cache_that_cannot_be_written_is_a_clear_error(cabinet, tmp_path, monkeypatch, capsys):
    """A full disk or a read-only cache is a ModelError naming the model, the cache and what to do -- also through
    the app's start-up, which says it and exits 2 with no traceback."""
    import errno

    from app.server import Args, start
    from sim.articulated import ModelError, load_mjcf

    cache = tmp_path / "cache"

    def full(target, *args):
        raise OSError(errno.ENOSPC, "No space left on device", str(target))

    monkeypatch.setattr(sim.mjcf, "_write_atomically", full)
    with pytest.raises(ModelError, match="No space left on device") as refused:
        load_mjcf(cabinet, cache_dir=cache)
    assert str(cabinet) in str(refused.value) and f"model cache {cache}" in str(refused.value)
    assert "free space there" in str(refused.value)
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    capsys.readouterr()
    assert start(Args(mjcf=cabinet, prior="heuristic", segmenter="geometric")) == 2
    said = capsys.readouterr().err
    assert f"model cache {cache / 'ajar' / 'mjcf'}" in said and "No space left" in said and "Traceback" not in said
