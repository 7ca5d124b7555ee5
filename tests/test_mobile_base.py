"""The iiwa on its mobile base: one composed URDF, whole-body differential IK, the stance from the estimate, and the
SAPIEN world driving it (pipeline.control.mobile_base, motion, stance; sim.world)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import screw
from pipeline.control.mobile_base import BASE_JOINTS, MobileBaseConfig, home_base, mobile_iiwa_urdf
from pipeline.control.motion import (
    ArmKinematics,
    DifferentialIK,
    IKConfig,
    grasp_frame,
    pose_error,
    pre_grasp_pose,
    track_screw,
)
from pipeline.control.stance import WORKING_POSTURE, base_move_duration, choose_stance, rolled_posture
from sim.world import Q_READY, TOOL_OFFSET

FLOOR = -0.4  # [m] the world's floor below the arm's home: within the lift's range


@pytest.fixture(scope="module")
def fixed():
    return ArmKinematics(tool_offset=TOOL_OFFSET)


@pytest.fixture(scope="module")
def mobile():
    return ArmKinematics.mobile(FLOOR, tool_offset=TOOL_OFFSET)


def home(q_arm=Q_READY) -> np.ndarray:
    return np.r_[home_base(FLOOR), q_arm]


def test_one_urdf_the_base_first_then_the_arm(mobile):
    assert mobile.joint_names[:4] == list(BASE_JOINTS) and mobile.base_dof == 4 and mobile.dof == 11
    assert mobile.joint_names[4:] == [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]
    lo, hi = MobileBaseConfig().lift_range
    assert (mobile.lower[3], mobile.upper[3]) == (lo, hi)
    text = mobile_iiwa_urdf().read_text()
    assert "meshes/" not in text.replace("/meshes/", "")  # the arm's meshes by absolute path: the file lives in a cache


def test_at_home_the_mobile_robot_is_the_fixed_one(fixed, mobile):
    """Base at home, lift at the fixed robot's pedestal height: the same hand pose, the same arm Jacobian."""
    assert np.abs(fixed.T_world_ee(Q_READY) - mobile.T_world_ee(home())).max() < 1e-9
    assert np.abs(fixed.jacobian(Q_READY) - mobile.jacobian(home())[:, 4:]).max() < 1e-9


def test_the_jacobian_matches_finite_differences_prismatic_joints_too(mobile):
    rng = np.random.default_rng(3)
    q = home() + rng.normal(0, 0.3, 11)
    J, T0, eps = mobile.jacobian(q), mobile.T_world_ee(q), 1e-6
    numeric = np.column_stack([pose_error(T0, mobile.T_world_ee(q + eps * np.eye(11)[i])) / eps for i in range(11)])
    assert np.abs(J - numeric).max() < 1e-5


def test_a_target_beyond_the_arm_is_reached_by_moving_the_base(mobile):
    ik = DifferentialIK(mobile, IKConfig(dt=1 / 30))
    T = mobile.T_world_ee(home())
    T[:3, 3] += [1.5, 0.6, 0.3]  # 1.6 m away: no arm reaches it
    q = ik.solve(home(), T)
    assert np.linalg.norm(pose_error(mobile.T_world_ee(q), T)[:3]) < 1e-3
    assert np.linalg.norm(q[:2] - home()[:2]) > 1.0  # the base drove


def test_the_arm_is_preferred_for_a_small_motion(mobile):
    """A 5 cm hand motion from a comfortable posture: the arm does it, the base barely moves."""
    q0 = home(np.array([0.0, 0.6, 0.0, -1.4, 0.0, 1.1, 0.0]))
    ik = DifferentialIK(mobile)
    T = mobile.T_world_ee(q0)
    qs, _, errors = track_screw(ik, q0, T, np.r_[0.0, 0.0, -1.0, 0.0, 0.0, 0.0], 0.05, 0.05)  # hand back 5 cm
    arm_motion = np.linalg.norm(mobile.T_world_ee(qs[-1])[:3, 3] - T[:3, 3])
    assert arm_motion > 0.045 and np.abs(errors[:, :3]).max() < 3e-3
    assert np.linalg.norm(qs[-1][:2] - q0[:2]) < 0.01  # [m]


def test_a_long_pull_moves_the_base_within_its_limits_and_keeps_it_behind_the_hand(mobile):
    """A drawer pulled 0.7 m toward the robot: the base backs off (the arm alone would run out of reach), never
    faster than its speed and acceleration limits, its front edge >= hand_ahead behind the hand."""
    q0 = home(np.array([0.0, 0.6, 0.0, -1.4, 0.0, 1.1, 0.0]))
    ik = DifferentialIK(mobile)
    T = mobile.T_world_ee(q0)
    twist = np.r_[-T[:3, :3].T @ np.array([1.0, 0.0, 0.0]), 0.0, 0.0, 0.0]  # along world -x, in the hand's frame
    qs, _, errors = track_screw(ik, q0, T, twist, 0.7, 0.1)
    assert np.linalg.norm(errors[:, :3], axis=1).max() < 5e-3
    assert qs[0][0] - qs[-1][0] > 0.3  # the base backed off along x
    base = mobile.base
    speeds = np.diff(qs[:, :4], axis=0) / ik.config.dt
    assert np.all(np.abs(speeds) <= base.velocity_limits + 1e-3)
    accelerations = np.diff(speeds, axis=0) / ik.config.dt
    assert np.all(np.abs(accelerations) <= base.acceleration_limits * 1.01 + 1e-2)
    front = mobile.T_world_root[0, 3] + qs[:, 0] + 0.5 * base.length  # heading +x
    hand = np.array([mobile.T_world_ee(q)[0, 3] for q in qs])
    assert np.min(hand - front) >= ik.config.hand_ahead - 2e-3


def test_the_stance_faces_the_clicked_handle_at_a_comfortable_distance(mobile):
    """A drawer 1.2 m ahead, 0.25 m above the floor (low): the base turns to face it, parks one of the preferred
    distances from it, lowers its lift, and the arm alone reaches it from there."""
    handle = np.array([1.2, 0.3, FLOOR + 0.25])
    approach = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    T_grasp = grasp_frame(handle, approach)
    stance = choose_stance(mobile, home(), T_grasp, np.r_[-approach, 0.0, 0.0, 0.0], 0.5)
    assert stance.clear and stance.reach > 0.99
    assert stance.q_base[2] == pytest.approx(0.3, abs=1e-6)  # heading: the approach
    T = mobile.T_world_ee(np.r_[stance.q_base, Q_READY])
    mount = mobile.T_world_root[:2, 3] + stance.q_base[:2] + mobile.base.mount_offset * approach[:2]
    assert np.linalg.norm(handle[:2] - mount) == pytest.approx(0.72, abs=0.2)
    lo, _ = mobile.base.lift_range
    assert stance.q_base[3] == pytest.approx(lo + 0.03)
    assert np.isfinite(T).all()


def test_the_stance_keeps_the_footprint_out_of_a_door_swinging_toward_the_robot(mobile):
    """A low door hinged 0.5 m to the right of its handle swings toward the robot: the chosen stance keeps the
    footprint clear of where the door goes over the first 30 deg."""
    handle = np.array([1.1, 0.0, FLOOR + 0.3])
    T_grasp = grasp_frame(handle, np.array([1.0, 0.0, 0.0]))
    hinge = handle + [0.0, -0.5, 0.0]
    omega = np.array([0.0, 0.0, 1.0])  # the handle swings toward -x
    twist = np.r_[-np.cross(omega, hinge), omega]
    panel = np.array([hinge + s * (handle - hinge) + [0.0, 0.0, dz] for s in np.linspace(0, 1, 20)
                      for dz in (-0.25, 0.0, 0.25)])  # fmt: skip
    stance = choose_stance(mobile, home(), T_grasp, twist, np.radians(90), panel)
    assert stance.clear
    x, y, yaw = stance.q_base[:3]
    centre = mobile.T_world_root[:2, 3] + [x, y]
    corners = mobile.base.footprint_corners(centre[0], centre[1], yaw)
    for theta in np.linspace(0, np.radians(30), 7):
        moved = panel @ screw.exp(twist, theta)[:3, :3].T + screw.exp(twist, theta)[:3, 3]
        assert np.min(moved[:, 0]) > corners[:, 0].max()  # the panel stays in front of the footprint


def test_a_horizontal_bar_is_grasped_with_the_wrist_roll_not_a_twisted_arm(mobile):
    """A dishwasher's bar straight ahead: the hand's x axis must turn 90 deg about the approach. From the rolled
    posture the stance's arm reaches it planar -- shoulder, elbow and wrist turns (joints 1, 3, 5) near zero; from
    the working posture as it is, the IK spreads the roll over the arm (the arm then meets its limits as the door
    comes down)."""
    handle = np.array([1.0, 0.05, FLOOR + 0.8])
    T_grasp = grasp_frame(handle, np.array([1.0, 0.0, 0.0]))  # x horizontal: along the world's y
    stance = choose_stance(mobile, home(), T_grasp, np.r_[-1.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.5)
    q_rest = np.r_[stance.q_base, stance.posture]
    T_rest = mobile.T_world_ee(q_rest)
    x_seen = T_rest[:3, 0] - (T_rest[:3, 0] @ T_grasp[:3, 2]) * T_grasp[:3, 2]
    assert np.degrees(np.arccos(np.clip(x_seen @ T_grasp[:3, 0] / np.linalg.norm(x_seen), -1, 1))) < 1.0
    assert np.allclose(stance.posture[:6], WORKING_POSTURE[:6])  # only the last joint turned

    def approach(q0):  # as the controller's approach: the pre-grasp, then the grasp, resting at q0
        ik = DifferentialIK(mobile, IKConfig(dt=1 / 30, move_base=False, q_rest=q0))
        return ik.solve(ik.solve(q0, pre_grasp_pose(T_grasp, 0.1), max_steps=300), T_grasp, max_steps=300)

    assert np.abs(approach(q_rest)[4:][[0, 2, 4]]).max() < 0.1  # planar: joints 1, 3, 5 at rest
    assert np.abs(approach(np.r_[stance.q_base, WORKING_POSTURE])[4:][[0, 2, 4]]).max() > 0.3  # what the roll fixes
    assert np.allclose(rolled_posture(mobile, q_rest, T_grasp), stance.posture, atol=1e-6)  # already rolled


def test_the_whole_body_ik_keeps_the_wrist_off_the_floor(mobile):
    """A hand pointing up at a point 0.1 m over the floor (under a dishwasher door nearly down) would put the wrist
    under it: the whole-body IK stops the wrist at IKConfig.wrist_clearance; without the row it goes on, toward the
    floor (to the arm's joint limits)."""
    T = grasp_frame(np.array([0.7, 0.0, FLOOR + 0.1]), np.array([0.3, 0.0, 1.0]))

    def lowest_wrist(config: IKConfig) -> float:
        ik, q, low = DifferentialIK(mobile, config), home(), np.inf
        for _ in range(400):
            q = q + ik.step(q, T, accelerate=False)[0] * config.dt
            T_ee = mobile.T_world_ee(q)
            low = min(low, T_ee[2, 3] - config.wrist_back * T_ee[2, 2] - FLOOR)
        return low

    whole_body = IKConfig(dt=1 / 30)
    assert lowest_wrist(whole_body) > whole_body.wrist_clearance - 0.005
    assert lowest_wrist(IKConfig(dt=1 / 30, wrist_clearance=None)) < whole_body.wrist_clearance - 0.04  # unchecked


def test_a_base_move_takes_as_long_as_its_limits_need(mobile):
    q1 = home()
    q1[0] += 1.0
    duration = base_move_duration(mobile, home(), q1)
    assert duration == pytest.approx(max(1.875 / 0.4, np.sqrt(5.774 / 0.6)), rel=1e-6)


@pytest.mark.slow
def test_the_world_drives_the_base_and_its_encoders_say_where_it_is():
    """SAPIEN: the composed URDF's 11 joints follow their drives; forward kinematics of the read joints is the true
    hand pose; the footprint collides with the object (the arm does not)."""
    from pipeline.control.stance import park
    from sim.world import World, WorldConfig

    world = World(config=WorldConfig(base=MobileBaseConfig(), pedestal=-FLOOR))
    assert world.kinematics.dof == 11 and np.allclose(world.read_joints(), world.q_ready, atol=1e-6)
    target = world.q_ready[:4] + [-0.3, 0.2, 0.3, 0.1]
    q = park(world, world.kinematics, world.q_ready, target)
    for _ in range(120):
        world.step()
    assert np.abs(world.read_joints()[:4] - target).max() < 5e-3
    assert np.abs(world.T_world_ee_true() - world.kinematics.T_world_ee(world.read_joints())).max() < 1e-4
    assert np.allclose(q[:4], target)


@pytest.mark.slow
def test_a_mobile_robot_opens_a_drawer_on_the_floor_the_fixed_one_cannot_reach(tmp_path):
    """A drawer 10 cm above the floor, 1 m from where the robot waits: it parks from the estimate, follows the
    drawer out with the base, opens it >= 90 %; the episode's MCAP carries the base's pose."""
    from pipeline.recording.episode import read_episode
    from pipeline.recording.mcap_export import export_mcap
    from sim import objects
    from sim.trial import TrialConfig, run_trial

    low = objects.Family(("drawer",), (0.4, 0.4), (0.15, 0.15), (0.4, 0.4), (0.0, 0.0), (0.3, 0.3), False)
    model = objects.model(low.draw("low drawer", np.random.default_rng(0)))  # its handle ~8 cm above the floor
    assert model.parts[0].grasp_O[2] - model.bounds_O[0, 2] < 0.15
    runs = tmp_path / "runs"
    outcome = run_trial(model, 0, 0, config=TrialConfig(base="mobile", prior="heuristic", runs_dir=runs))
    assert outcome.success, outcome.describe()
    assert outcome.base_travel > 0.2  # [m] it drove to the drawer and followed it
    episode = next(runs.glob("*.episode.jsonl"))
    recorded = read_episode(episode)
    assert recorded.of("stance") and len(recorded.of("sample")[0]["q"]) == 11
    summary = export_mcap(episode, tmp_path / "trial.mcap")
    samples = len(recorded.of("sample"))
    assert summary.messages["/joint_states"] == samples
    assert summary.messages["/tf"] >= 2 * samples  # world -> hand and world -> base per sample


@pytest.mark.slow
def test_the_cell_runs_the_mobile_robot_and_parks_it_home_before_the_next_click(tmp_path):
    """The app's cell with --base mobile: the drawer of the cabinet opens, and after the trial the robot drives home
    (the camera's view free, the next stance chosen from there); the next click opens the top-right door."""
    from sim.cell import Cell, CellConfig, CellState, StateChanged

    states = []
    with Cell(CellConfig(real_time=False, base="mobile", runs_dir=tmp_path)) as cell:
        cell.subscribe(lambda event: states.append(event.state) if isinstance(event, StateChanged) else None)
        assert cell.wait_idle(120)
        assert cell.world.kinematics.dof == 11
        outcome = cell.run_click(handle=2)
        assert outcome.success, outcome.describe()
        assert outcome.base_travel > 0.05  # [m] it drove to its stance
        assert states[-2:] == [CellState.PARKING, CellState.IDLE]
        assert np.abs(cell.world.read_joints() - cell.world.q_ready).max() < 0.01  # home again
        outcome = cell.run_click(handle=1)
        assert outcome.success, outcome.describe()


@pytest.mark.slow
def test_the_headless_app_takes_base_mobile(tmp_path, capsys):
    """``app.server --headless --handle 2 --base mobile``: the cabinet's drawer opens, exit 0."""
    from app.server import Args, run_headless

    assert run_headless(Args(headless=True, handle=2, base="mobile", prior="heuristic", runs_dir=tmp_path)) == 0
    assert "success" in capsys.readouterr().out


@pytest.mark.slow
def test_a_dishwasher_hinged_near_the_floor_opens_with_the_grip_turned_75_degrees(tmp_path):
    """scene-synthesizer's first dishwasher (its hinge 10 cm up), as bench.open_external generates it: held from
    under, the door coming down brings the hand toward the floor. The re-grasp turns the grip 75 deg about the bar,
    the hand nearly level under the door, and it opens >= 90 %; with the turn limited to 60 deg, as before, the
    wrist meets its floor row and the pull ends short at the workspace edge (88.8 % in the bench)."""
    from dataclasses import replace

    from sim.articulated import load_model
    from sim.external_objects import DEFAULT_DENSITY, _synth_object, _synth_plan, mount_height
    from sim.placement import mobile_layout
    from sim.trial import TrialConfig, run_trial

    pytest.importorskip("scene_synthesizer")
    kind, index, seed = next(job for job in _synth_plan(False, 0) if job[:2] == ("dishwasher", 0))
    made = _synth_object(kind, index, seed, tmp_path, DEFAULT_DENSITY)
    door = made.parts[0]
    model = load_model(made.path, closed={door.joint: float(door.closed)})
    i = model.part_index(door.joint)
    stance = mobile_layout(model, i, elevation=mount_height(made.name))
    config = TrialConfig(base="mobile", prior="heuristic", runs_dir=None)
    turned = run_trial(model, i, 0, config=config, stance=stance)
    assert turned.success and turned.result.regrasps >= 1, turned.describe()
    sixty = replace(config.controller, regrasp_rotations=tuple(np.radians([-60.0, -30.0, 0.0, 30.0, 60.0])))
    limited = run_trial(model, i, 0, config=replace(config, controller=sixty), stance=stance)
    assert limited.opened_fraction < 0.9, limited.describe()
