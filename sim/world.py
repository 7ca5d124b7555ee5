"""The SAPIEN world: a compliant KUKA LBR iiwa 14 (on a pedestal or a mobile base), an articulated object, a fixed
RGB-D camera.

``World`` implements :class:`pipeline.robot_interface.RobotInterface`. Physics steps at ``1 / dt`` (240 Hz by
default); the arm is joint-impedance controlled (drive stiffness and damping) with gravity compensation
refreshed every step; encoders and the wrist wrench may carry Gaussian noise from a seeded generator. The
grasp is a stiff 6-D drive between the tool frame and the handle it closes on (a finite drive strength is how
slip can be simulated). Robot and object do not collide with each other: the grasp is their only contact,
which keeps the arm from snagging door edges (the paper's simulated trials applied forces for the same reason).

Frames: world = the fixed-base robot's base (a mobile robot's arm starts there and moves); the floor is ``pedestal``
below it. Rendering needs a Vulkan device; on a machine
without a GPU that is Mesa's lavapipe (scripts/setup.sh installs it), found through ``VK_ICD_FILENAMES``.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass, field

import numpy as np

from pipeline import screw
from pipeline.control.mobile_base import MobileBaseConfig, T_world_root, home_base, mobile_iiwa_urdf
from pipeline.control.motion import ArmKinematics, default_iiwa_urdf
from pipeline.robot_interface import RGBDFrame, RobotInterface
from sim import articulated, loads, objects
from sim.camera import CameraConfig, SimCamera
from sim.faults import FaultConfig, FaultState

TOOL_OFFSET = np.eye(4)
TOOL_OFFSET[2, 3] = 0.126  # [m] the grasp point beyond link 7's frame: flange + a simple two-finger gripper
Q_READY = np.array([0.0, 0.1, 0.0, -1.6, 0.0, 1.2, 0.0])  # [rad] elbow up, hand raised: the camera sees every door


def _default_T_world_object() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, -1.0, 1.0])  # the object's front (+x of O) faces the robot
    # [m] on the floor, 20 cm below the robot's base (the robot is on a pedestal): from here the arm can follow
    # every door of the default cabinet over its whole range (sim.placement.reachable_fraction: 0.99-1.0)
    T[:3, 3] = [0.75, 0.0, -0.2]
    return T


@dataclass(frozen=True)
class WorldConfig:
    """Physics, control and sensing settings."""

    dt: float = 1 / 240
    """[s] physics and control period."""
    stiffness: tuple[float, ...] = (1000.0, 1000.0, 800.0, 800.0, 400.0, 300.0, 200.0)
    """[N m/rad] joint impedance stiffness."""
    damping: tuple[float, ...] = (80.0, 80.0, 60.0, 60.0, 30.0, 20.0, 15.0)
    """[N m s/rad] joint impedance damping."""
    encoder_noise: float = 0.0
    """[rad] std of the measured joint positions."""
    wrench_noise: float = 0.0
    """[N] std of each measured force component (torques: the same number in N m)."""
    grasp_stiffness: float = 2e4
    """[N/m] translational stiffness of the grasp drive."""
    grasp_damping: float = 400.0
    """[N s/m] translational damping of the grasp drive."""
    grasp_rot_stiffness: float = 500.0
    """[N m/rad] rotational stiffness of the grasp drive."""
    grasp_rot_damping: float = 20.0
    """[N m s/rad] rotational damping of the grasp drive."""
    grasp_reach: float = 0.02
    """[m] close_gripper holds a handle whose surface is this close to the tool point."""
    pedestal: float = 0.2
    """[m] height of the robot's base above the floor."""
    T_world_object: np.ndarray = field(default_factory=_default_T_world_object)
    """(4, 4) pose of the object's frame O (sim.objects) in the world."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    faults: FaultConfig = FaultConfig()
    """Injected faults (sim.faults): slip, noise bursts, dropped readings, a locked or part-way part."""
    seed: int = 0
    """Seed of the sensor noise (and of the faults' timing)."""
    base: MobileBaseConfig | None = None
    """The iiwa on this mobile base (pipeline.control.mobile_base: x, y, yaw and lift, first in the joint vector,
    the footprint colliding with the object), its arm's base starting at the world's origin (the lift at
    ``pedestal``, which must be within its range); None: the iiwa fixed on its pedestal."""
    base_stiffness: tuple[float, float, float, float] = (1e5, 1e5, 3e4, 2e5)
    """[N/m, N/m, N m/rad, N/m] the base's drives (x, y, yaw, lift): its wheels' and lift's controllers, stiff."""
    base_damping: tuple[float, float, float, float] = (6e3, 6e3, 1.5e3, 1e4)
    """[N s/m, N s/m, N m s/rad, N s/m] their damping."""

    def __post_init__(self) -> None:
        if self.base is not None and not self.base.lift_range[0] <= self.pedestal <= self.base.lift_range[1]:
            raise ValueError(f"WorldConfig: a mobile base's lift reaches {self.base.lift_range} m; the arm cannot "
                             f"start {self.pedestal} m above the floor (set pedestal within that range)")  # fmt: skip


def _use_lavapipe_if_no_icd_chosen() -> None:
    if "VK_ICD_FILENAMES" not in os.environ:
        found = sorted(glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"))
        if found:
            os.environ["VK_ICD_FILENAMES"] = found[0]


def _matrix(pose) -> np.ndarray:
    return np.asarray(pose.to_transformation_matrix(), dtype=np.float64)


def sapien_pose(T: np.ndarray):
    """A sapien.Pose of a (4, 4) rigid transform (SAPIEN converts the matrix itself)."""
    import sapien

    return sapien.Pose(np.asarray(T, dtype=np.float32))


@dataclass
class BuiltObject:
    """An ArticulatedModel built in a SAPIEN scene by SAPIEN's URDF loader."""

    articulation: object
    """The SAPIEN articulation."""
    part_links: list
    """Per part, the SAPIEN link its joint moves (the joint's child), in ``model.parts`` order."""
    part_qpos_index: list[int]
    """Per part, the index of its joint in the articulation's qpos."""
    part_link_groups: list[list]
    """Per part, its SAPIEN links (the child and the links fixed to it)."""
    part_closed_q: np.ndarray
    """(n_parts,) [rad or m] each part's file joint value when closed (sim.articulated.Part.closed_q)."""
    part_direction: np.ndarray
    """(n_parts,) +1 or -1: the file's joint value grows (+1) or falls as the part opens."""
    base_links: list
    """The links no part moves."""
    loaded_parts: list = field(default_factory=list)
    """(qpos index, closed q, direction, viscous damping applied as a joint force, load) for each part with a load
    (sim.loads.apply, every step)."""

    @classmethod
    def load(cls, scene, model: articulated.ArticulatedModel, T_world_O: np.ndarray, faults: FaultState):
        """Load ``model``'s URDF at ``T_world_O`` (4, 4) with the parts closed. Joint friction and damping are set
        from the model (SAPIEN's loader leaves its own), a fault may lock a part or stop it part way (not a
        continuous joint: it turns freely, its stated range is the score's), and a hinged part carries no gravity: a
        flap or an oven door on gas struts neither slams open nor has to be lifted, and a heavy door on a vertical
        hinge does not load it (PhysX's joint friction grows with the force through the joint: a 26 kg fridge door's
        weight held it against a 20 N pull, 0.6 deg in 2 s)."""
        T_world_O = screw.check_rigid_transform(T_world_O, "T_world_O")
        loader = scene.create_urdf_loader()
        loader.fix_root_link = True
        loader.scale = model.scale
        articulation = loader.load(str(model.urdf_path))
        if articulation is None:
            raise articulated.ModelError(f"{model.urdf_path}: SAPIEN's URDF loader built nothing from it")
        links = {link.get_name(): link for link in articulation.get_links()}
        active = [joint.get_name() for joint in articulation.get_active_joints()]
        joints = dict(zip(active, articulation.get_active_joints(), strict=True))
        missing = [p.name for p in model.parts if p.name not in joints or p.link not in links]
        if missing:
            raise articulated.ModelError(f"{model.urdf_path}: SAPIEN did not build the movable joints {missing}")
        qpos = np.zeros(len(active))
        for i, part in enumerate(model.parts):
            joint = joints[part.name]
            joint.set_friction(part.friction)
            loads.install(joint, part.damping, part.load)  # a damper against the joint's velocity, or dry friction
            stop = faults.joint_limit(i, part.limits[1])  # a locked part, or one that opens part way
            if part.file_joint_type != "continuous":  # PhysX cannot give a free joint a limit once built
                joint.set_limit(np.array([sorted((part.closed_q, part.file_q(max(stop, 1e-6))))]))
            qpos[active.index(part.name)] = part.closed_q
            if part.joint_type == "revolute":  # a flap's weight would slam it; a door's would load its hinge
                for name in part.links:
                    links[name].set_disable_gravity(True)
        articulation.set_qpos(qpos)
        articulation.set_root_pose(sapien_pose(T_world_O))
        moved = {name for part in model.parts for name in part.links}
        return cls(
            articulation=articulation,
            part_links=[links[p.link] for p in model.parts],
            part_qpos_index=[active.index(p.name) for p in model.parts],
            part_link_groups=[[links[n] for n in p.links] for p in model.parts],
            part_closed_q=np.array([p.closed_q for p in model.parts]),
            part_direction=np.array([p.direction for p in model.parts], dtype=np.float64),
            base_links=[link for name, link in links.items() if name not in moved],
            loaded_parts=[
                (active.index(p.name), p.closed_q, p.direction, p.damping if p.load.has_friction else 0.0, p.load)
                for p in model.parts
                if p.load is not None
            ],  # fmt: skip
        )

    @property
    def part_segmentation_ids(self) -> list[list[int]]:
        """Per part, the ids its pixels carry in the camera's segmentation image (one per link)."""
        return [[link.entity.per_scene_id for link in group] for group in self.part_link_groups]

    @property
    def base_segmentation_ids(self) -> list[int]:
        return [link.entity.per_scene_id for link in self.base_links]


class World(RobotInterface):
    """The simulated robot, object and camera."""

    def __init__(
        self, model: articulated.ArticulatedModel | objects.ObjectSpec | None = None, config: WorldConfig | None = None
    ) -> None:
        _use_lavapipe_if_no_icd_chosen()
        import sapien

        self.config = config if config is not None else WorldConfig()
        if model is None:
            model = objects.ambiguous_cabinet()
        self.model = objects.model(model) if isinstance(model, objects.ObjectSpec) else model
        c = self.config
        try:
            self.scene = sapien.Scene()
        except RuntimeError as err:
            raise RuntimeError(
                f"SAPIEN found no Vulkan device ({err}). On a machine without a GPU install Mesa's lavapipe >= 24.3 "
                "(bash scripts/setup.sh does: mesa-vulkan-drivers, from bookworm-backports on Debian 12) and set "
                "VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.json"
            ) from err
        self.scene.set_timestep(c.dt)
        self.ground = self.scene.add_ground(-c.pedestal)
        self.scene.set_ambient_light([0.5, 0.5, 0.5])
        self.scene.add_directional_light([0.3, 0.2, -1.0], [0.8, 0.8, 0.8])
        self.rng = np.random.default_rng(c.seed)
        loader = self.scene.create_urdf_loader()
        loader.fix_root_link = True
        stiffness, damping, force = c.stiffness, c.damping, (1e4,) * 7
        if c.base is None:
            self.kinematics = ArmKinematics(tool_offset=TOOL_OFFSET)
            self.robot = loader.load(str(default_iiwa_urdf()))
            self.q_ready = Q_READY.copy()
        else:
            self.kinematics = ArmKinematics.mobile(-c.pedestal, c.base, tool_offset=TOOL_OFFSET)
            self.robot = loader.load(str(mobile_iiwa_urdf(c.base)))
            self.robot.set_root_pose(sapien_pose(T_world_root(-c.pedestal, c.base)))
            stiffness, damping, force = (*c.base_stiffness, *stiffness), (*c.base_damping, *damping), (1e6,) * 4 + force
            self.q_ready = np.r_[home_base(-c.pedestal, c.base), Q_READY]
        """(dof,) where the robot waits: the base at home (the world's origin), the arm at Q_READY."""
        self._joints = self.robot.get_active_joints()
        for joint, k, d, f in zip(self._joints, stiffness, damping, force, strict=True):
            joint.set_drive_property(k, d, f, "force")
            joint.set_friction(0.0)  # the URDF's 0.05 is stiction we do not want
        links = {link.get_name(): link for link in self.robot.get_links()}
        self._ee_link = links["lbr_iiwa_link_7"]
        self._base_link = links.get("base_link")
        self._gripper = gripper_visual(self.scene)

        self.faults = FaultState(c.faults, self.rng)
        self.built = BuiltObject.load(self.scene, self.model, c.T_world_object, self.faults)
        self.object, self.part_links = self.built.articulation, self.built.part_links
        robot_links = self.robot.get_links()
        for link in [*robot_links, *self.object.get_links()]:
            for shape in link.get_collision_shapes():
                groups = shape.get_collision_groups()
                # shapes sharing a bit in group 2 ignore each other: the arm and the object, both ways; the base's
                # footprint (bit 4, shared with the arm) collides with the object, and the arm never with the base
                if link is self._base_link:
                    groups[2] |= 4
                elif link in robot_links:
                    groups[2] |= 2 | 4
                else:  # the object (fixed in place) never touches the floor: a fridge door whose bottom edge is
                    groups[2] |= 2 | 8  # the model's lowest point would drag on it (26 kg: 20 N moved it 0.6 deg)
                shape.set_collision_groups(groups)
        for component in self.ground.get_components():
            for shape in getattr(component, "get_collision_shapes", lambda: [])():
                groups = shape.get_collision_groups()
                groups[2] |= 8
                shape.set_collision_groups(groups)

        self.camera = SimCamera(self.scene, c.camera, lambda: self._gripper.set_pose(self._ee_link.get_entity_pose()))
        """The RGB-D camera (sim.camera): read_camera reads it; the cell's stream stages and collects pictures."""
        self._grasp = None  # (drive, part index, pose of the tool frame in the part link)
        self._q_target = self.q_ready.copy()
        self.time = 0.0  # [s]
        self.robot.set_qpos(self.q_ready)
        self.command_joints(self.q_ready)

    # ---------------------------------------------------------------------------------------- RobotInterface
    @property
    def dt(self) -> float:
        return self.config.dt

    def command_joints(self, q_target: np.ndarray, qd_target: np.ndarray | None = None) -> None:
        n = self.kinematics.dof  # 7 (the arm), or 11 on a mobile base (x, y, yaw, lift, the arm's 7)
        q_target = np.asarray(q_target, dtype=np.float64)
        if q_target.shape != (n,) or not np.all(np.isfinite(q_target)):
            raise ValueError(f"q_target must be a finite ({n},) joint vector [rad, m], got {q_target!r}")
        qd_target = np.zeros(n) if qd_target is None else np.asarray(qd_target, dtype=np.float64)
        if qd_target.shape != (n,) or not np.all(np.isfinite(qd_target)):
            raise ValueError(f"qd_target must be a finite ({n},) joint velocity [rad/s, m/s], got {qd_target!r}")
        self._q_target = np.clip(q_target, self.kinematics.lower, self.kinematics.upper)
        for joint, q, qd in zip(self._joints, self._q_target, qd_target, strict=True):
            joint.set_drive_target(float(q))
            joint.set_drive_velocity_target(float(qd))

    def step(self) -> None:
        # set_qf persists across steps: refresh the gravity (and Coriolis) compensation every step
        self.robot.set_qf(self.robot.compute_passive_force(gravity=True, coriolis_and_centrifugal=True))
        if self.built.loaded_parts:  # springs, catches, and the damping a friction drive does not carry (sim.loads)
            loads.apply(self.object, self.built.loaded_parts)
        self.scene.step()
        self.time += self.config.dt
        self.faults.step(self.config.dt)
        if self._grasp is not None and self.config.faults.grasp_hold_force is not None:
            self._slip()

    def _slip(self) -> None:
        """The grip holds up to grasp_hold_force: a harder pull slides the fingers along the handle (the anchor
        moves toward the hand), and fingers that slid slip_release off it have let go."""
        drive, index, T_part_tool = self._grasp
        T_world_part = _matrix(self.part_links[index].get_entity_pose())
        anchor = (T_world_part @ T_part_tool)[:3, 3]
        tool = self.T_world_ee_true()[:3, 3]
        kept = self.faults.slide(anchor - tool, self.config.grasp_stiffness)
        if kept is None:
            return
        if self.faults.lost_hold():
            self.open_gripper()
            return
        T_part_tool = T_part_tool.copy()
        T_part_tool[:3, 3] = (screw.inverse_transform(T_world_part) @ np.r_[tool + kept, 1.0])[:3]
        drive.set_pose_in_child(sapien_pose(T_part_tool))
        self._grasp = (drive, index, T_part_tool)

    def read_joints(self) -> np.ndarray:
        q = np.asarray(self.robot.get_qpos(), dtype=np.float64)
        if self.faults.drop():
            return np.full_like(q, np.nan)
        noise = self.faults.noise(self.config.encoder_noise, 1e-4)
        if noise > 0:
            q = q + self.rng.normal(0.0, noise, q.shape)
        return q

    def read_T_world_ee(self) -> np.ndarray:
        q = self.read_joints()
        if not np.all(np.isfinite(q)):  # a dropped reading (sim.faults): no pose either
            return np.full((4, 4), np.nan)
        return self.kinematics.T_world_ee(q)

    def read_wrench(self) -> np.ndarray:
        """The grasp drive's pull on the hand (zero when nothing is held), world frame, with noise."""
        wrench = np.zeros(6)
        if self._grasp is not None:
            drive, index, T_part_tool = self._grasp
            T_tool = self.T_world_ee_true()
            T_anchor = _matrix(self.part_links[index].get_entity_pose()) @ T_part_tool
            c = self.config
            # the drive is a spring-damper between the anchor on the handle and the tool frame; its force on
            # the hand is what a wrist sensor between the flange and the gripper would read (gripper mass aside)
            wrench[:3] = c.grasp_stiffness * (T_anchor[:3, 3] - T_tool[:3, 3])
            R_err = np.eye(4)
            R_err[:3, :3] = T_anchor[:3, :3] @ T_tool[:3, :3].T
            wrench[3:] = c.grasp_rot_stiffness * screw.log(R_err)[3:]
        noise = self.faults.noise(self.config.wrench_noise, 0.1)
        if noise > 0:
            wrench = wrench + self.rng.normal(0.0, noise, 6)
        wrench[:3] += self.faults.config.bump(self.time)
        if self.faults.config.wrench_lost and self._grasp is not None:
            wrench[:] = np.nan
        return wrench

    def read_camera(self, segmentation: bool = True, scale: float = 1.0) -> RGBDFrame:
        """The RGB-D frame (sim.camera.SimCamera.read); with ``segmentation`` the simulator's ground-truth ids too.
        ``scale`` < 1 renders a smaller image from the same viewpoint (intrinsics scaled alike)."""
        return self.camera.read(segmentation, scale)

    def close_gripper(self) -> bool:
        if self._grasp is not None:
            return True
        self.faults.slipped = 0.0  # a fresh grip
        T_tool = self.T_world_ee_true()
        distances = [self.distance_to_part(i, T_tool[:3, 3]) for i in range(len(self.model.parts))]
        index = int(np.argmin(distances))
        if distances[index] > self.config.grasp_reach:
            return False
        link = self.part_links[index]
        T_part_tool = screw.inverse_transform(_matrix(link.get_entity_pose())) @ T_tool
        drive = self.scene.create_drive(self._ee_link, sapien_pose(TOOL_OFFSET), link, sapien_pose(T_part_tool))
        c = self.config
        for set_axis in (drive.set_drive_property_x, drive.set_drive_property_y, drive.set_drive_property_z):
            set_axis(c.grasp_stiffness, c.grasp_damping)
        drive.set_drive_property_slerp(c.grasp_rot_stiffness, c.grasp_rot_damping)
        self._grasp = (drive, index, T_part_tool)
        return True

    @property
    def grasping(self) -> bool:
        """The gripper holds a handle."""
        return self._grasp is not None

    def open_gripper(self) -> None:
        if self._grasp is not None:
            drive, index, _ = self._grasp
            self.part_links[index].entity.remove_component(drive)
            self._grasp = None

    def set_robot_posture(self, q: np.ndarray) -> None:
        """Put the robot at rest at joints ``q`` (dof,) [rad, m] -- or the arm at ``q`` (7,) [rad], a mobile base
        staying where it is -- and hold it there (simulation only: where it waits before a trial, set before anything
        moves)."""
        q, n = np.asarray(q, dtype=np.float64), self.kinematics.dof
        if q.shape == (7,) and n != 7:
            q = self.kinematics.with_arm(np.asarray(self.robot.get_qpos(), dtype=np.float64), q)
        if q.shape != (n,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite ({n},) joint vector (or the arm's (7,)), got {q!r}")
        self.robot.set_qpos(q)
        self.robot.set_qvel(np.zeros(n))
        self.command_joints(q)

    # ---------------------------------------------------------------------------------------- ground truth
    def T_world_ee_true(self) -> np.ndarray:
        """(4, 4) true tool pose (simulation only)."""
        return _matrix(self._ee_link.get_entity_pose()) @ TOOL_OFFSET

    def handle_world(self, index: int) -> np.ndarray:
        """(3,) [m] where part ``index``'s grasp point (sim.articulated.Part.grasp_O) is now (simulation only)."""
        part = self.model.parts[index]
        grasp_link = screw.inverse_transform(part.T_O_link) @ np.r_[part.grasp_O, 1.0]
        return (_matrix(self.part_links[index].get_entity_pose()) @ grasp_link)[:3]

    def distance_to_part(self, index: int, point_world: np.ndarray) -> float:
        """[m] distance from a world point (3,) to the surface of part ``index`` where the part is now (simulation
        only; the gripper closes on whatever part lies within grasp_reach)."""
        T_link_world = screw.inverse_transform(_matrix(self.part_links[index].get_entity_pose()))
        point_link = (T_link_world @ np.r_[np.asarray(point_world, dtype=np.float64), 1.0])[:3]
        return articulated.distance_to_triangles(point_link, self.model.parts[index].triangles_link)

    def part_at(self, point_world: np.ndarray, tolerance: float = 0.02) -> int | None:
        """The part whose surface is within ``tolerance`` [m] of a world point (3,), or None (simulation ground
        truth: which part a click selected)."""
        distances = [self.distance_to_part(i, point_world) for i in range(len(self.model.parts))]
        index = int(np.argmin(distances))
        return index if distances[index] <= tolerance else None

    def part_joint_positions(self) -> np.ndarray:
        """(n_parts,) [rad or m] true opening of the object's parts (0 closed; sim.articulated's coordinate)."""
        q = np.asarray(self.object.get_qpos(), dtype=np.float64)[self.built.part_qpos_index]  # every physics step
        return self.built.part_direction * (q - self.built.part_closed_q)

    def set_part_positions(self, opening: np.ndarray) -> None:
        """Put the parts at ``opening`` (n_parts,) [rad or m], at rest (simulation only: data generation)."""
        opening = np.asarray(opening, dtype=np.float64)
        if opening.shape != (len(self.model.parts),):
            raise ValueError(f"opening must be ({len(self.model.parts)},), got {opening.shape}")
        q = np.asarray(self.object.get_qpos(), dtype=np.float64)
        for part, i, s in zip(self.model.parts, self.built.part_qpos_index, opening, strict=True):
            q[i] = part.file_q(s)
        self.object.set_qpos(q)
        self.object.set_qvel(np.zeros_like(q))

    def grasp_separation(self) -> float:
        """[m] distance between the tool point and its anchor on the held handle (0 when nothing is held)."""
        if self._grasp is None:
            return 0.0
        _, index, T_part_tool = self._grasp
        anchor = _matrix(self.part_links[index].get_entity_pose()) @ T_part_tool
        return float(np.linalg.norm(anchor[:3, 3] - self.T_world_ee_true()[:3, 3]))


def restore(world: World) -> World:
    """Put ``world`` back as it was built: the gripper open, the parts closed and at rest, the robot at rest where it
    waits, the clock at 0, the sensor noise and the faults restarted from the seed. For a scene loaded again as it
    was (a kiosk resets the same cabinet every trial): building it afresh each time churned SAPIEN's render memory --
    the Vulkan memory blocks it sub-allocates from grew fragmented, and a second 256 MB block came into use after ~50
    trials, +130 MB of the process's memory in one step. Returns ``world``."""
    world.open_gripper()
    joints = world.object.get_active_joints()
    for part, index in zip(world.model.parts, world.built.part_qpos_index, strict=True):  # a closer a test put on
        loads.install(joints[index], part.damping, part.load)  # (sim.faults.SpringBack) comes off
    world.set_part_positions(np.zeros(len(world.model.parts)))
    world.set_robot_posture(world.q_ready)
    world.rng = np.random.default_rng(world.config.seed)
    world.faults = FaultState(world.config.faults, world.rng)
    world.time = 0.0
    return world


def gripper_visual(scene):
    """A simple two-finger gripper, visual only (the grasp itself is a drive): its own entity in ``scene``, moved
    onto link 7 before each render (sim.camera's ``before_render``), since SAPIEN cannot add shapes to a link it has
    already built. Returns the entity."""
    import sapien

    body = sapien.render.RenderBodyComponent()
    material = sapien.render.RenderMaterial(base_color=[0.2, 0.2, 0.22, 1.0])
    tip = TOOL_OFFSET[2, 3]
    for half, centre in (
        ((0.04, 0.045, 0.015), (0.0, 0.0, tip - 0.07)),  # palm
        ((0.008, 0.012, 0.03), (0.0, 0.03, tip - 0.025)),  # fingers, either side of the handle
        ((0.008, 0.012, 0.03), (0.0, -0.03, tip - 0.025)),
    ):
        shape = sapien.render.RenderShapeBox(np.array(half, dtype=np.float32), material)
        shape.local_pose = sapien.Pose(centre)
        body.attach(shape)
    gripper = sapien.Entity()
    gripper.add_component(body)
    scene.add_entity(gripper)
    return gripper
