"""The one object loader (sim.articulated): a URDF written here -- negative ranges, a continuous joint, a joint
without <axis>, a chain of fixed joints and a base of several links, a handle on its own link, a part with no
handle -- read into the ground truth, built by SAPIEN, and opened in closed loop; bad files get a ModelError."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline import screw
from sim.articulated import CONTINUOUS_RANGE, ModelError, load_model, load_urdf

ROOT = Path(__file__).resolve().parents[1]


def box_visual(name, xyz, size, rgba="0.6 0.5 0.4 1"):
    return (f'<visual name="{name}"><origin xyz="{xyz}"/><geometry><box size="{size}"/></geometry>'
            f'<material name="m"><color rgba="{rgba}"/></material></visual>'
            f'<collision><origin xyz="{xyz}"/><geometry><box size="{size}"/></geometry></collision>')  # fmt: skip


INERTIAL = '<inertial><mass value="1.0"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'

# A cupboard 0.5 m wide, front toward +x of its root: a base made of two links (carcass + plinth, fixed), a door
# hinged on its left edge opening toward NEGATIVE q (range [-1.6, 0]) whose handle is a link of its own on a chain
# of two fixed joints, a drawer below with no <axis> (the default, x) and no handle, and a knob on a continuous
# joint.
CUPBOARD = f"""<?xml version="1.0"?>
<robot name="test cupboard">
  <link name="plinth">{box_visual("plinth", "-0.2 0 0.05", "0.4 0.5 0.1")}{INERTIAL}</link>
  <link name="carcass">{box_visual("back", "-0.39 0 0.35", "0.02 0.5 0.5")}
    {box_visual("top", "-0.2 0 0.59", "0.4 0.5 0.02")}
    {box_visual("left", "-0.2 -0.24 0.35", "0.4 0.02 0.5")}{box_visual("right", "-0.2 0.24 0.35", "0.4 0.02 0.5")}
    {INERTIAL}</link>
  <joint name="plinth_to_carcass" type="fixed"><parent link="plinth"/><child link="carcass"/></joint>
  <link name="door">{box_visual("door panel", "0.009 0.24 0", "0.018 0.48 0.28")}{INERTIAL}</link>
  <joint name="door_hinge" type="revolute"><parent link="carcass"/><child link="door"/>
    <origin xyz="0 -0.245 0.45"/><axis xyz="0 0 1"/><limit lower="-1.6" upper="0" effort="100" velocity="1"/></joint>
  <link name="bracket">{INERTIAL}</link>
  <joint name="door_to_bracket" type="fixed"><parent link="door"/><child link="bracket"/>
    <origin xyz="0.018 0.42 0"/></joint>
  <link name="door_handle">{box_visual("bar", "0.015 0 0", "0.03 0.024 0.12", "0.1 0.1 0.1 1")}{INERTIAL}</link>
  <joint name="bracket_to_handle" type="fixed"><parent link="bracket"/><child link="door_handle"/></joint>
  <link name="drawer">{box_visual("drawer front", "0.009 0 0", "0.018 0.46 0.16")}{INERTIAL}</link>
  <joint name="drawer_slide" type="prismatic"><parent link="carcass"/><child link="drawer"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><limit lower="0" upper="0.3" effort="100" velocity="1"/></joint>
  <link name="knob">{box_visual("dial", "0.01 0 0", "0.02 0.04 0.04")}{INERTIAL}</link>
  <joint name="knob_turn" type="continuous"><parent link="carcass"/><child link="knob"/>
    <origin xyz="0.02 0.2 0.3"/><axis xyz="1 0 0"/></joint>
</robot>
"""


@pytest.fixture
def cupboard(tmp_path) -> Path:
    path = tmp_path / "cupboard.urdf"
    path.write_text(CUPBOARD)
    return path


def test_ground_truth_read_from_the_file(cupboard):
    model = load_urdf(cupboard)
    assert [p.name for p in model.parts] == ["door_hinge", "drawer_slide", "knob_turn"]
    door, drawer, knob = model.parts
    # [-1.6, 0]: closed at 0 (the end nearest zero), opening toward negative q, so the opening axis is -z
    assert door.joint_type == "revolute" and door.closed_q == 0.0 and door.direction == -1
    assert door.limits == pytest.approx((0.0, 1.6))
    np.testing.assert_allclose(door.axis_O, [0, 0, -1.0])
    np.testing.assert_allclose(door.point_O, [0, -0.245, 0.45])
    v = screw.point_velocity(door.twist_O(), door.grasp_O[None])[0]
    assert v[0] > 0.3  # opening swings the free edge out of the front
    # the handle is a link of its own two fixed joints down: part of the door, and where the grasp goes
    assert set(door.links) == {"door", "bracket", "door_handle"} and door.named_handle
    np.testing.assert_allclose(door.grasp_O, [0.048, 0.175, 0.45], atol=2e-3)
    # no <axis>: x; no handle: the middle of the outward face
    assert drawer.joint_type == "prismatic" and drawer.limits == pytest.approx((0.0, 0.3))
    np.testing.assert_allclose(drawer.axis_O, [1.0, 0, 0])
    assert not drawer.named_handle
    np.testing.assert_allclose(drawer.grasp_O, [0.018, 0.0, 0.2], atol=0.01)
    np.testing.assert_allclose(drawer.normal_O, [1.0, 0, 0], atol=1e-6)
    # continuous: a revolute with the stated default range
    assert knob.file_joint_type == "continuous" and knob.joint_type == "revolute"
    assert knob.limits == pytest.approx((0.0, CONTINUOUS_RANGE))
    assert {"plinth", "carcass"} <= set(model.links) and model.root == "plinth"


def test_a_door_without_a_handle_is_grasped_near_its_free_edge(tmp_path):
    bar = re.search(r'<visual name="bar">.*?</collision>', CUPBOARD).group(0)
    text = CUPBOARD.replace(bar, "")  # the door's only geometry is its panel
    path = tmp_path / "plain.urdf"
    path.write_text(text)
    door = load_urdf(path).parts[0]
    assert not door.named_handle
    radius = np.linalg.norm((door.grasp_O - door.point_O)[:2])
    assert 0.48 - 0.09 < radius < 0.48 - 0.03  # 4-8 cm in from the free edge (the door is 0.48 m wide)
    assert door.grasp_O[0] == pytest.approx(0.018, abs=1e-3) and door.grasp_O[2] == pytest.approx(0.45, abs=0.03)


def test_scale_multiplies_every_length(cupboard):
    model = load_urdf(cupboard, scale=2.0)
    door, drawer, knob = model.parts
    np.testing.assert_allclose(door.point_O, [0, -0.49, 0.9])
    assert drawer.limits == pytest.approx((0.0, 0.6))  # metres scale
    assert door.limits == pytest.approx((0.0, 1.6))  # radians do not


def test_sapien_builds_the_file_as_read(cupboard):
    pytest.importorskip("sapien")
    from sim.world import World, WorldConfig

    T_world_O = screw.exp(np.r_[0, 0, 0, 0, 0, 1.0], 2.5)
    T_world_O[:3, 3] = [0.8, 0.1, -0.2]
    world = World(load_model(cupboard), WorldConfig(T_world_object=T_world_O))
    np.testing.assert_allclose(world.part_joint_positions(), 0.0, atol=1e-6)  # closed at the end nearest zero
    for i, part in enumerate(world.model.parts):
        T0 = np.asarray(world.part_links[i].get_entity_pose().to_transformation_matrix(), dtype=np.float64)
        q = np.zeros(3)
        q[i] = 0.5 * part.limits[1]
        world.set_part_positions(q)
        np.testing.assert_allclose(world.part_joint_positions(), q, atol=1e-5)
        T1 = np.asarray(world.part_links[i].get_entity_pose().to_transformation_matrix(), dtype=np.float64)
        np.testing.assert_allclose(T1 @ screw.inverse_transform(T0), screw.exp(part.twist_in(T_world_O), q[i]),
                                   atol=2e-5)  # fmt: skip
        world.set_part_positions(np.zeros(3))
    # the door's file range is [-1.6, 0]: SAPIEN keeps its qpos there, opening toward negative q
    world.set_part_positions(np.array([1.6, 0.3, CONTINUOUS_RANGE]))
    assert world.object.get_qpos()[world.built.part_qpos_index[0]] == pytest.approx(-1.6, abs=1e-4)


def test_bad_files_say_what_is_wrong(tmp_path):
    with pytest.raises(ModelError, match="no such file"):
        load_model(tmp_path / "missing.urdf")
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ModelError, match="not a readable URDF"):
        load_model(broken)
    rigid = tmp_path / "rigid.urdf"
    rigid.write_text(f"<robot name='r'><link name='a'>{box_visual('a', '0 0 0', '1 1 1')}</link></robot>")
    with pytest.raises(ModelError, match="no movable joint"):
        load_model(rigid)
    with pytest.raises(ModelError, match="not a model file"):
        load_model(tmp_path / "cupboard.obj")


def test_cli_opens_a_urdf_part_and_reports_json(cupboard):
    """The headless trial on a file: the drawer (no handle: grasped on its front) opens; the last stdout line is
    the JSON outcome; a joint that is not in the file exits 2 with the reason."""
    run = [sys.executable, "-m", "app.cli", "open", "--urdf", str(cupboard), "--runs-dir", "None"]
    bad = subprocess.run([*run, "--joint", "no_such_joint"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no movable joint named 'no_such_joint'" in bad.stderr
    done = subprocess.run([*run, "--joint", "drawer_slide"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    assert figures["true_joint_type"] == "prismatic" and figures["joint_type"] == "prismatic", figures
    assert done.returncode == 0 and figures["success"] and figures["opened"] >= 0.9, (figures, done.stderr[-2000:])
    assert figures["max_force"] < 60.0
