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
    v = screw.velocity_at(door.twist_O(), door.grasp_O[None])[0]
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


@pytest.mark.slow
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


def lid_box():
    """A chest whose lid (front facing up) is hinged along its back edge: the hand approaches from above."""
    from sim.objects import ObjectSpec, PartSpec

    w, d, h, t = 0.5, 0.4, 0.3, 0.018
    base = [((-d / 2, 0.0, 0.01), (d / 2, w / 2, 0.01)), ((-d + 0.01, 0.0, h / 2), (0.01, w / 2, h / 2)),
            ((-0.01, 0.0, h / 2), (0.01, w / 2, h / 2)), ((-d / 2, -w / 2 + 0.01, h / 2), (d / 2, 0.01, h / 2)),
            ((-d / 2, w / 2 - 0.01, h / 2), (d / 2, 0.01, h / 2))]  # fmt: skip
    lid = PartSpec("lid", "revolute", (0.0, -1.0, 0.0), (-d, 0.0, h), (0.0, 1.4),  # the front edge swings up
                   panel=((-d / 2, 0.0, h + t / 2), (d / 2, w / 2, t / 2)),
                   handle=((-0.05, 0.0, h + t + 0.012), (0.02, 0.06, 0.012)))  # fmt: skip
    return ObjectSpec("lid box", base, [lid])


@pytest.mark.slow
def test_a_lid_faces_up_and_its_trial_ends_by_name():
    """The lid's front faces up: the grasp approaches from above (the near-vertical approach that once raised
    'T_world_grasp has a rotation block that is not orthonormal'), and the trial ends with a result, not a
    traceback."""
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    model = objects.model(lid_box())
    lid = model.parts[0]
    np.testing.assert_allclose(lid.normal_O, [0, 0, 1.0], atol=1e-6)
    outcome = run_trial(model, 0, 0, config=TrialConfig())
    assert outcome.result.reason, outcome
    assert outcome.result.max_force < 60.0
    if outcome.result.estimate is not None:  # it got hold of the lid: the estimate is the hinge
        assert outcome.true_joint_type == "revolute"


MICROWAVE_MJCF = """<mujoco model="test microwave">
  <compiler angle="degree"/>
  <worldbody>
    <body name="carcass" pos="0 0 0.15">
      <geom name="shell" type="box" size="0.2 0.15 0.15" pos="-0.2 0 0"/>
      <body name="door" pos="0.005 -0.15 0">
        <joint name="door_hinge" type="hinge" axis="0 0 1" range="-120 0"/>
        <geom name="door_panel" type="box" size="0.005 0.15 0.14" pos="0 0.15 0"/>
        <body name="door_handle" pos="0.02 0.27 0"><geom name="handle_bar" type="box" size="0.01 0.01 0.06"/></body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_an_mjcf_goes_through_the_same_loader_with_its_ranges_in_radians(tmp_path):
    """<compiler angle="degree"> and range -120..0: closed at 0, opening 2.094 rad toward negative q; the handle
    body fixed to the door is part of it and is where the grasp goes."""
    path = tmp_path / "microwave.xml"
    path.write_text(MICROWAVE_MJCF)
    model = load_model(path, cache_dir=tmp_path / "cache")
    (door,) = model.parts
    assert door.name == "door_hinge" and door.joint_type == "revolute"
    assert door.limits == pytest.approx((0.0, np.radians(120)), abs=1e-6) and door.direction == -1
    np.testing.assert_allclose(door.axis_O, [0, 0, -1.0], atol=1e-9)
    assert door.named_handle and "door_handle" in door.links
    np.testing.assert_allclose(door.grasp_O[1:], [-0.15 + 0.27, 0.15], atol=2e-3)
    assert screw.velocity_at(door.twist_O(), door.grasp_O[None])[0][0] > 0  # the door swings out toward +x


def test_sapien_pose_of_a_half_turn_about_a_diagonal_axis():
    """sim.world.sapien_pose lets SAPIEN convert the matrix: the hand-written quaternion it replaced returned a
    wrong one for 180 deg about (1, -1, 0)/sqrt 2, where the off-diagonal differences are exactly zero."""
    from sim.world import sapien_pose

    T = screw.exp(np.r_[0, 0, 0, np.array([1.0, -1.0, 0.0]) / np.sqrt(2)], np.pi)
    T[:3, 3] = [0.1, 0.2, 0.3]
    np.testing.assert_allclose(np.asarray(sapien_pose(T).to_transformation_matrix()), T, atol=1e-6)


def test_the_arm_is_read_with_the_same_urdf_reader(tmp_path):
    """pipeline.control.motion reads the arm with yourdfpy: a joint without <axis> turns about x (the URDF default)
    and a continuous joint has no limits; the kinematics agree with a hand-composed chain."""
    from pipeline.control.motion import ArmKinematics

    arm = """<robot name="arm"><link name="base"/><link name="l1"/><link name="l2"/>
      <joint name="j1" type="continuous"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/></joint>
      <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.5"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""
    path = tmp_path / "arm.urdf"
    path.write_text(arm)
    kin = ArmKinematics(path, tip_link="l2")
    assert kin.dof == 2 and np.isinf(kin.lower[0]) and kin.upper[1] == 1.0
    q = np.array([0.7, 0.4])
    expected = screw.exp(np.r_[0, 0, 0, 0, 0, 1.0], 0.7)
    expected[:3, 3] += expected[:3, :3] @ [0, 0, 0.5]
    expected[:3, :3] = expected[:3, :3] @ screw.exp(np.r_[0, 0, 0, 1.0, 0, 0], 0.4)[:3, :3]  # about x: no <axis>
    np.testing.assert_allclose(kin.T_world_ee(q), expected, atol=1e-9)


def test_the_app_lists_every_model_under_a_folder(cupboard, tmp_path):
    """app.server --objects DIR: one picker entry per movable part of each usable model; a file that is not a
    model is skipped, not fatal; --urdf with an unknown --joint is refused with the reason."""
    from app.server import Args, folder_choices, model_scene

    (tmp_path / "notes.xml").write_text("<notes>not a model</notes>")
    (tmp_path / "micro.xml").write_text(MICROWAVE_MJCF)
    choices = folder_choices(tmp_path)
    assert sorted(c.part_name for c in choices) == ["door_hinge", "door_hinge", "drawer_slide", "knob_turn"]
    assert all(c.label() for c in choices)
    first, extra = model_scene(Args(urdf=cupboard, joint="drawer_slide"))
    assert first.part_name == "drawer_slide" and first.door == 1 and len(extra) == 3
    with pytest.raises(ValueError, match="no movable joint 'lid'"):
        model_scene(Args(urdf=cupboard, joint="lid"))


@pytest.mark.slow
def test_the_app_opens_a_urdf_part_headless(cupboard, capsys):
    """app.server --headless --urdf FILE --handle N: the one headless open (app.cli) loads the model, stands the robot
    in front of part N, clicks its grasp point where the camera sees it and opens it (the path a browser click
    takes: the same segmentation, prior, controller and scoring)."""
    from app.server import Args, run_headless

    code = run_headless(Args(headless=True, urdf=cupboard, handle=1, runs_dir=cupboard.parent / "runs"))
    out = capsys.readouterr().out
    assert code == 0 and '"success": true' in out, out
    assert run_headless(Args(headless=True, urdf=cupboard.with_suffix(".missing.urdf"), handle=0)) == 2
    assert "no such file" in capsys.readouterr().err


def test_the_clicks_span_a_named_handle_and_the_stance_reaches_both_ends(cupboard):
    """The emulated operator clicks anywhere along a handle; the stance search checks the reach from its ends (a
    wide drawer's handle end sits 10 cm nearer the edge of the arm's workspace than its middle: bench.open_external
    found drawers stopping at 65-86 % from stances checked only at the handle's middle)."""
    from pipeline.control.motion import ArmKinematics
    from sim.placement import PRISMATIC_SLACK, reachable_fraction, reachable_placement
    from sim.trial import TOOL_OFFSET

    model = load_urdf(cupboard)
    door, drawer = model.parts[:2]
    ends = door.click_extremes_O(margin=0.01)
    assert ends.shape == (3, 3)
    np.testing.assert_allclose(ends[0], door.grasp_O)
    # the bar is 0.12 m tall: its ends, 1 cm in, are 0.10 m apart along z, on the bar's front
    assert abs(ends[1, 2] - ends[2, 2]) == pytest.approx(0.10, abs=0.01)
    np.testing.assert_allclose(ends[1:, :2], np.tile(door.grasp_O[:2], (2, 1)), atol=5e-3)
    # a drawer with slack to spare: the reach beyond its range is counted (it was capped at the range)
    kin = ArmKinematics(tool_offset=TOOL_OFFSET)
    stance = reachable_placement(model, 1, kin)
    reach = reachable_fraction(kin, drawer, stance.T_world_object, -stance.pedestal, overreach=PRISMATIC_SLACK)
    assert reach > 1.0


# A sliding cabinet door with a long bar standing 8 cm out of it on two posts, none of it named like a handle (as
# the MuJoCo kitchen's slide cabinet: MJCF marks handles with sites, which carry no geometry).
SLIDER = f"""<?xml version="1.0"?>
<robot name="slider">
  <link name="carcass">{box_visual("back", "-0.39 0 0.2", "0.02 0.9 0.4")}
    {box_visual("top", "-0.2 0 0.39", "0.4 0.9 0.02")}
    {box_visual("bottom", "-0.2 0 0.01", "0.4 0.9 0.02")}{box_visual("side", "-0.2 -0.44 0.2", "0.4 0.02 0.4")}
    {box_visual("other side", "-0.2 0.44 0.2", "0.4 0.02 0.4")}{INERTIAL}</link>
  <link name="panel">{box_visual("panel", "0.01 0 0", "0.02 0.44 0.38")}
    {box_visual("post a", "0.04 0.17 0.11", "0.04 0.02 0.02", "0.9 0.9 0.9 1")}
    {box_visual("post b", "0.04 0.17 -0.11", "0.04 0.02 0.02", "0.9 0.9 0.9 1")}
    {box_visual("bar", "0.08 0.17 0", "0.04 0.04 0.32", "0.9 0.9 0.9 1")}{INERTIAL}</link>
  <joint name="slide" type="prismatic"><parent link="carcass"/><child link="panel"/>
    <origin xyz="0 -0.22 0.2"/><axis xyz="0 1 0"/><limit lower="0" upper="0.4" effort="100" velocity="1"/></joint>
</robot>
"""


def test_a_handle_no_one_named_is_found_by_its_shape(tmp_path):
    path = tmp_path / "slider.urdf"
    path.write_text(SLIDER)
    part = load_urdf(path).parts[0]
    assert part.named_handle and part.handle_by_shape
    np.testing.assert_allclose(part.normal_O, [1.0, 0.0, 0.0])  # the way the bar stands out: the front
    assert part.grasp_O[0] == pytest.approx(0.10, abs=2e-3)  # on the bar's front, 8 cm out of the panel
    assert part.grasp_O[1] == pytest.approx(-0.22 + 0.17, abs=0.01)
    ends = part.click_extremes_O()
    assert np.ptp(ends[:, 2]) == pytest.approx(0.30, abs=0.02)  # clicks run along the 0.32 m bar


@pytest.mark.slow
def test_a_long_bar_standing_far_out_of_its_door_is_segmented_with_its_door(tmp_path):
    """The bar fills most of the click's 4-10 cm ring, where the door's front plane is looked for: the segmenter
    looks again in a wider ring (it refused the MuJoCo kitchen's slide cabinet: "no flat part front"). Not yet: a
    click within ~7 cm of the floor on the bar's lower end, where the floor fills most of either ring (the floor is
    taken for the front, and the region refused as background)."""
    from pipeline.control.motion import ArmKinematics
    from pipeline.perception.segment import segment
    from sim.placement import reachable_placement
    from sim.segmentation import click_pixel, part_mask, robot_mask
    from sim.trial import TOOL_OFFSET
    from sim.world import World

    path = tmp_path / "slider.urdf"
    path.write_text(SLIDER)
    model = load_urdf(path)
    stance = reachable_placement(model, 0, ArmKinematics(tool_offset=TOOL_OFFSET))
    world = World(model, stance.world_config())
    frame = world.read_camera()
    truth = part_mask(world, frame, 0)
    points, along, (lo, hi) = model.parts[0].click_span_O()
    for share in np.linspace(0.2, 1.0, 9):  # from 0.11 m above the floor to the bar's top (at 0.3 and 0.7 the narrow
        # ring alone finds no plane)
        point_O = points[np.argmin(np.abs(along - (lo + share * (hi - lo))))]
        uv = click_pixel(frame, (stance.T_world_object @ np.r_[point_O, 1.0])[:3])
        mask = segment(frame.rgb, frame.depth, frame.intrinsics, uv, exclude=robot_mask(world, frame))
        iou = np.count_nonzero(mask & truth) / np.count_nonzero(mask | truth)
        assert iou >= 0.7, (share, uv, iou)


# A door whose handle is a capsule (radius 1.2 cm, 12 cm between the caps' centres, upright), hinged on a frame whose
# post is an OBJ mesh beside the file: yourdfpy knows no <capsule>, so the loader reads a copy with the capsule as a
# mesh (and the post's relative path made absolute); SAPIEN builds the file itself, capsule and all.
CAPSULE_DOOR = f"""<?xml version="1.0"?>
<robot name="capsule door">
  <link name="frame">
    <visual name="post"><origin xyz="-0.1 0 0.3"/><geometry><mesh filename="meshes/post.obj"/></geometry></visual>
    <collision><origin xyz="-0.1 0 0.3"/><geometry><mesh filename="meshes/post.obj"/></geometry></collision>
    {INERTIAL}</link>
  <link name="door">{box_visual("panel", "0.01 0.2 0", "0.02 0.4 0.5")}
    <visual name="handle bar"><origin xyz="0.05 0.35 0"/>
      <geometry><capsule radius="0.012" length="0.12"/></geometry></visual>
    <collision><origin xyz="0.05 0.35 0"/><geometry><capsule radius="0.012" length="0.12"/></geometry></collision>
    {INERTIAL}</link>
  <joint name="hinge" type="revolute"><parent link="frame"/><child link="door"/><origin xyz="0 0.025 0.3"/>
    <axis xyz="0 0 1"/><limit lower="-1.5" upper="0" effort="10" velocity="1"/></joint>
</robot>
"""


def test_a_capsule_handle_is_read_as_a_mesh_and_built_by_sapien(tmp_path):
    import trimesh

    from sim.world import World

    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=[0.2, 0.05, 0.6]).export(tmp_path / "meshes" / "post.obj")
    path = tmp_path / "capsule_door.urdf"
    path.write_text(CAPSULE_DOOR)
    model = load_urdf(path)
    assert model.urdf_path == path  # SAPIEN reads the capsule itself
    (door,) = model.parts
    bar = next(m for m in model.links["door"].meshes if m.name == "handle bar")
    np.testing.assert_allclose(np.ptp(bar.vertices, axis=0), [0.024, 0.024, 0.12 + 0.024], atol=1e-6)
    np.testing.assert_allclose(bar.vertices.mean(axis=0), [0.05, 0.35, 0.0], atol=1e-6)  # at its <origin>
    post = model.links["frame"].meshes[0]
    np.testing.assert_allclose(np.ptp(post.vertices, axis=0), [0.2, 0.05, 0.6], atol=1e-6)
    assert door.named_handle  # grasped on the bar's front, halfway up
    np.testing.assert_allclose(door.grasp_O, [0.05 + 0.012, 0.025 + 0.35, 0.3], atol=2e-3)
    again = next(m for m in load_urdf(path).links["door"].meshes if m.name == "handle bar")  # from the cached copy
    np.testing.assert_allclose(again.vertices, bar.vertices)
    world = World(model)
    shapes = [s for link in world.object.get_links() if link.get_name() == "door"
              for s in link.get_collision_shapes()]  # fmt: skip
    capsule = next(s for s in shapes if type(s).__name__ == "PhysxCollisionShapeCapsule")
    assert capsule.radius == pytest.approx(0.012) and capsule.half_length == pytest.approx(0.06)
    T = np.asarray(capsule.get_local_pose().to_transformation_matrix(), dtype=np.float64)
    np.testing.assert_allclose(np.abs(T[:3, 0]), [0, 0, 1.0], atol=1e-6)  # PhysX's capsule axis (x) along z, as read
    np.testing.assert_allclose(T[:3, 3], [0.05, 0.35, 0.0], atol=1e-6)
    frame = world.read_camera(segmentation=True)
    assert set(np.unique(frame.segmentation)) & set(world.built.part_segmentation_ids[0])  # the door is in view


def test_the_score_is_honest_a_failed_controller_is_never_a_success():
    from pipeline.control.controller import Failure, TrialResult, TrialState
    from sim.trial import TrialOutcome

    def outcome(state, failure, opened):
        result = TrialResult(state, "x" if failure is None else failure.value, failure, None, [], 0, 0.0, 1.0, None,
                             None)  # fmt: skip
        return TrialOutcome("o", "door", 0, 0, result, opened, 0.0, "revolute", False, float("nan"))

    knocked = outcome(TrialState.FAILED, Failure.GRASP_FAILED, 0.93)
    assert not knocked.success and knocked.opened_despite_failure
    assert "failed" in knocked.describe() and "despite the failure" in knocked.describe()
    assert outcome(TrialState.SUCCEEDED, None, 0.93).success
    short = outcome(TrialState.SUCCEEDED, None, 0.5)
    assert not short.success and not short.opened_despite_failure
    assert not outcome(TrialState.FAILED, Failure.FORCE_LIMIT, 0.2).opened_despite_failure
