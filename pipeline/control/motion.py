"""Motion generation (paper section "Motion Generation"): arm kinematics in CasADi and differential IK as a QP.

- :class:`ArmKinematics` builds the forward kinematics ``T_world_ee(q)`` and the geometric Jacobian of a serial
  revolute chain from a URDF (the KUKA LBR iiwa 14 that the ``pybullet`` package ships, by default), as CasADi
  functions.
- :class:`DifferentialIK` solves, per control step, the paper's QP over ``x = (q_dot, s)``: minimise
  ``1/2 (w_q |q_dot|^2 + w_s |s|^2)`` subject to ``J q_dot + s = v_task`` and joint position and velocity bounds,
  with proxsuite. The slack s keeps the QP feasible when the task is not; its size is the evidence when a target
  is unreachable (:class:`UnreachableTargetError`).
- :func:`track_screw` follows ``T_world_A(theta_t) = T_world_B exp(hat(xi) theta_t)`` with
  ``theta_{t+1} = theta_t + g_v dt`` (the opening motion for a given twist).

Frames: world = the fixed-base robot's base (its URDF root link; a mobile robot's root is placed in it by
``T_world_root``), ee = the tool frame (link 7 composed with ``tool_offset``).
Twists, where they appear, are (v, omega) as in :mod:`pipeline.screw`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from pipeline import screw
from pipeline.control.mobile_base import BASE_JOINT_PREFIX, MobileBaseConfig, T_world_root, mobile_iiwa_urdf
from pipeline.control.qp import proxsuite

# KUKA LBR iiwa 14 R820 joint speed limits [rad/s] (datasheet: 85, 85, 100, 75, 130, 135, 135 deg/s); the URDF's
# own velocity="10" is not a real limit.
IIWA14_VELOCITY_LIMITS = np.deg2rad([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])


def default_iiwa_urdf() -> Path:
    """Path of the KUKA LBR iiwa URDF in the installed ``pybullet`` package (loaded at run time, never copied)."""
    try:
        import pybullet_data
    except ImportError as err:
        raise FileNotFoundError("the iiwa URDF comes with the pybullet package: pip install pybullet") from err
    path = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing from the installed pybullet package; reinstall pybullet")
    return path


class MotionError(RuntimeError):
    """Base class of motion-generation failures; each carries its evidence."""


class IKInfeasibleError(MotionError):
    """The QP solver did not reach a solution. ``status`` is proxsuite's status; ``q`` the configuration."""

    def __init__(self, status: str, q: np.ndarray) -> None:
        super().__init__(f"the IK QP was not solved (proxsuite status {status}) at q = {np.round(q, 4).tolist()}")
        self.status, self.q = status, q


class UnreachableTargetError(MotionError):
    """The target pose stays out of reach: the pose error after convergence exceeds the tolerance.

    ``position_error`` [m] and ``rotation_error`` [rad] are what remained; ``q`` is where the arm ended; ``limited``
    lists the joints at a position limit, the usual reason."""

    def __init__(self, position_error: float, rotation_error: float, q: np.ndarray, limited: list[int]) -> None:
        super().__init__(
            f"target out of reach: {position_error * 1e3:.1f} mm and {np.degrees(rotation_error):.2f} deg remain "
            f"after convergence; joints at a limit: {limited or 'none'}"
        )
        self.position_error, self.rotation_error, self.q, self.limited = position_error, rotation_error, q, limited


@dataclass(frozen=True)
class _Joint:
    origin: np.ndarray  # (4, 4) parent link -> joint frame at q = 0
    axis: np.ndarray  # (3,) unit, in the joint frame; zero for a fixed joint
    lower: float  # [rad or m]
    upper: float  # [rad or m]
    name: str = ""
    prismatic: bool = False
    velocity: float = np.inf  # [rad/s or m/s] the URDF's velocity limit


def _chain_from_urdf(path: Path, tip_link: str) -> list[_Joint]:
    """The joints from the root to ``tip_link``, read with yourdfpy (the project's one URDF reader: it applies the
    spec's defaults, such as an axis of x when ``<axis>`` is absent). Continuous joints turn without limit; prismatic
    joints (a mobile base's, pipeline.control.mobile_base) slide along their axis."""
    import yourdfpy

    try:
        robot = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False).robot
    except Exception as err:  # noqa: BLE001 -- yourdfpy raises many kinds; all mean the file is not usable
        raise ValueError(f"{path}: not a readable URDF ({type(err).__name__}: {err})") from err
    by_child = {j.child: j for j in robot.joints}
    chain, link = [], tip_link
    while link in by_child:
        joint = by_child[link]
        origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=np.float64)
        if joint.type in ("revolute", "continuous", "prismatic"):
            axis = np.array([1.0, 0, 0]) if joint.axis is None else np.asarray(joint.axis, dtype=np.float64)
            limit = joint.limit
            bounded = joint.type != "continuous" and limit is not None and limit.lower is not None
            lower, upper = (float(limit.lower), float(limit.upper)) if bounded else (-np.inf, np.inf)
            velocity = float(limit.velocity) if limit is not None and limit.velocity else np.inf
            chain.append(_Joint(origin, axis / np.linalg.norm(axis), lower, upper, joint.name,
                                joint.type == "prismatic", velocity))  # fmt: skip
        elif joint.type == "fixed":
            chain.append(_Joint(origin, np.zeros(3), 0.0, 0.0, joint.name))
        else:
            raise ValueError(
                f"{path}: joint {joint.name} has type {joint.type}; a robot chain has revolute, continuous, "
                "prismatic and fixed joints only"
            )
        link = joint.parent
    if not chain:
        raise ValueError(f"{path}: no joint leads to link {tip_link!r}")
    return chain[::-1]


def _rotation_about(axis: np.ndarray, angle) -> ca.SX:
    """CasADi rotation matrix about a fixed unit axis (Rodrigues)."""
    K = ca.SX(screw.hat3(axis))
    return ca.SX.eye(3) + ca.sin(angle) * K + (1 - ca.cos(angle)) * (K @ K)


class ArmKinematics:
    """Forward kinematics and geometric Jacobian of a serial chain, from its URDF, as CasADi functions: the fixed-base
    iiwa (7 revolute joints) or the iiwa on a mobile base (pipeline.control.mobile_base: the base's x, y, yaw and lift
    first, then the arm's 7; :meth:`mobile`). The joint vector q is in the chain's order; ``base_dof`` of its entries
    are the base's."""

    def __init__(
        self,
        urdf_path: Path | None = None,
        tip_link: str = "lbr_iiwa_link_7",
        tool_offset: np.ndarray | None = None,
        T_world_root: np.ndarray | None = None,
        acceleration_limits: np.ndarray | None = None,
    ) -> None:
        """``tool_offset`` (4, 4) is the tool frame in the tip link's frame (default: identity); ``T_world_root``
        (4, 4) the URDF's root link in the world (default: the root is the world); ``acceleration_limits`` (dof,)
        [rad/s^2 or m/s^2] (default: none)."""
        self.urdf_path = Path(urdf_path) if urdf_path is not None else default_iiwa_urdf()
        chain = _chain_from_urdf(self.urdf_path, tip_link)
        moving = [j for j in chain if j.axis.any()]
        self.dof = len(moving)
        self.joint_names = [j.name for j in moving]
        self.base_dof = next((i for i, j in enumerate(moving) if not j.name.startswith(BASE_JOINT_PREFIX)), self.dof)
        """Leading joints that are a mobile base's (named base_*); 0 for the fixed-base arm."""
        self.lower = np.array([j.lower for j in moving])  # [rad or m]
        self.upper = np.array([j.upper for j in moving])  # [rad or m]
        base, arm = moving[: self.base_dof], moving[self.base_dof :]
        arm_limits = IIWA14_VELOCITY_LIMITS if len(arm) == 7 else [j.velocity for j in arm]
        self.velocity_limits = np.r_[[j.velocity for j in base], arm_limits]
        """(dof,) [rad/s or m/s] the base's from its URDF; the iiwa's from its datasheet (its URDF says 10)."""
        self.acceleration_limits = (np.full(self.dof, np.inf) if acceleration_limits is None
                                    else np.asarray(acceleration_limits, float))  # fmt: skip
        if self.acceleration_limits.shape != (self.dof,):
            raise ValueError(f"acceleration_limits must be ({self.dof},), got {self.acceleration_limits.shape}")
        self.base: MobileBaseConfig | None = None
        """The mobile base's configuration (set by :meth:`mobile`; None: a fixed base)."""
        self.T_world_root = (
            np.eye(4) if T_world_root is None else screw.check_rigid_transform(T_world_root, "T_world_root")
        )
        T_tool = np.eye(4) if tool_offset is None else screw.check_rigid_transform(tool_offset, "tool_offset")
        q = ca.SX.sym("q", self.dof)
        R, p = ca.SX(self.T_world_root[:3, :3]), ca.SX(self.T_world_root[:3, 3])
        columns, origins_world, i = [], [], 0
        for joint in chain:
            p = p + R @ ca.SX(joint.origin[:3, 3])
            R = R @ ca.SX(joint.origin[:3, :3])
            if joint.axis.any():
                origins_world.append(p)
                columns.append((R @ ca.SX(joint.axis), p, joint.prismatic))
                if joint.prismatic:
                    p = p + R @ ca.SX(joint.axis) * q[i]
                else:
                    R = R @ _rotation_about(joint.axis, q[i])
                i += 1
        p_ee = p + R @ ca.SX(T_tool[:3, 3])
        R_ee = R @ ca.SX(T_tool[:3, :3])
        J = ca.horzcat(*[ca.vertcat(a, ca.SX.zeros(3)) if prismatic else ca.vertcat(ca.cross(a, p_ee - o), a)
                         for a, o, prismatic in columns])  # fmt: skip
        # rows: linear velocity, angular velocity, both in the world frame
        T = ca.vertcat(ca.horzcat(R_ee, p_ee), ca.DM([[0, 0, 0, 1]]))
        self._fk = ca.Function("T_world_ee", [q], [T])
        self._jac = ca.Function("J_world", [q], [J])
        self._points = ca.Function("points_world", [q], [ca.horzcat(*origins_world[self.base_dof + 1 :])])

    @classmethod
    def mobile(
        cls, floor_z: float, base: MobileBaseConfig | None = None, tool_offset: np.ndarray | None = None
    ) -> ArmKinematics:
        """The iiwa on the mobile base ``base`` (pipeline.control.mobile_base), its root on the floor at ``floor_z``
        [m] placed by :func:`pipeline.control.mobile_base.T_world_root`; q = (x, y, yaw, lift, q_arm (7,))."""
        base = base if base is not None else MobileBaseConfig()
        accel = np.r_[base.acceleration_limits, np.full(7, np.inf)]
        kin = cls(mobile_iiwa_urdf(base), tool_offset=tool_offset, T_world_root=T_world_root(floor_z, base),
                  acceleration_limits=accel)  # fmt: skip
        kin.base = base
        return kin

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.dof,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite ({self.dof},) joint vector [rad, m], got {q!r}")
        return q

    def T_world_ee(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) tool pose in the world frame for joint values q (dof,) [rad, m]."""
        return np.asarray(self._fk(self._check_q(q)))

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, dof) geometric Jacobian: rows (v, omega) of the tool frame's origin, world frame."""
        return np.asarray(self._jac(self._check_q(q)))

    def points_world(self, q: np.ndarray) -> np.ndarray:
        """(arm dof - 1, 3) [m] the origins of the arm's joints 2..7: where the arm's body is, roughly (not the tool
        point, which may well touch what it holds)."""
        return np.asarray(self._points(self._check_q(q))).T

    def with_arm(self, q: np.ndarray, q_arm: np.ndarray) -> np.ndarray:
        """(dof,) ``q`` with its arm joints replaced by ``q_arm`` (dof - base_dof,) [rad]: an arm posture where the
        base is now."""
        q = np.array(self._check_q(q))
        q_arm = np.asarray(q_arm, dtype=np.float64)
        if q_arm.shape != (self.dof - self.base_dof,):
            raise ValueError(f"q_arm must be ({self.dof - self.base_dof},), got {q_arm.shape}")
        q[self.base_dof :] = q_arm
        return q


def grasp_frame(position: np.ndarray, approach_world: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) grasp frame B at ``position``: the paper's predetermined grasp orientation, the tool's z axis along
    the approach direction (default +x, from the robot toward the part), x horizontal (for an approach within
    26 deg of vertical, the world's x made orthogonal to it)."""
    approach_world = np.array([1.0, 0, 0]) if approach_world is None else np.asarray(approach_world, float)
    if approach_world.shape != (3,) or not np.all(np.isfinite(approach_world)) or not np.linalg.norm(approach_world):
        raise ValueError(f"approach_world must be a finite non-zero (3,) direction, got {approach_world!r}")
    z = approach_world / np.linalg.norm(approach_world)
    # x horizontal; for a near-vertical approach (a lid, seen from above) x is the world's x made orthogonal to z
    x = np.cross([0.0, 0, 1], z) if abs(z[2]) < 0.9 else np.array([1.0, 0, 0]) - z[0] * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = position
    return T


def pose_error(T_world_ee: np.ndarray, T_world_target: np.ndarray) -> np.ndarray:
    """(6,) (position error [m], rotation error [rad] as a rotation vector), both in the world frame."""
    e_p = T_world_target[:3, 3] - T_world_ee[:3, 3]
    R_err = T_world_target[:3, :3] @ T_world_ee[:3, :3].T
    T = np.eye(4)
    T[:3, :3] = R_err
    return np.concatenate([e_p, screw.log(T)[3:]])


@dataclass(frozen=True)
class IKConfig:
    """Differential-IK QP settings."""

    dt: float = 1 / 240
    """[s] control period: the velocity command is integrated over this."""
    task_gain: float = 20.0
    """[1/s] desired task velocity = task_gain * pose error."""
    velocity_limits: np.ndarray | None = None
    """(dof,) [rad/s or m/s] joint speed limits; None: the robot's own (ArmKinematics.velocity_limits)."""
    limit_margin: float = 0.02
    """[rad or m] kept from each joint position limit."""
    joint_velocity_weight: float = 1e-3
    """[1] weight of |q_dot|^2 of the arm's joints (damping; keeps the QP strictly convex near singularities)."""
    base_velocity_weight: float = 0.1
    """[1] weight of |q_dot|^2 of a mobile base's joints (ArmKinematics.base_dof), per (m/s)^2 or (rad/s)^2: the
    arm is preferred, and the base takes over as the arm's posture task strains -- near a joint limit, a singularity
    or the edge of its workspace, where the arm alone would need large joint speeds or leave its posture far."""
    move_base: bool = True
    """A mobile base may move; False holds it where it is (the arm alone reaches: the approach and re-grasps)."""
    limit_acceleration: bool = True
    """Each control step's joint speeds stay within ArmKinematics.acceleration_limits of the last step's (a mobile
    base's are finite; the arm's are not limited). :meth:`DifferentialIK.solve`, an iteration to a pose, never is."""
    limit_approach: float | None = None
    """[1/s] a joint may approach its limit margin at most at this times its distance to it, so it slows into the
    margin; None: at any speed, stopping at the margin within one control period (the fixed robot's figures were
    measured so). On the mobile base the controller sets 10: with five redundant degrees of freedom a joint's hard
    stop makes the others jump to keep the hand's task, and a grasp on a part at its stop feels it (an oven door held
    at 6 N went to 51 N in 50 ms; with 10/s it opened to 100 % at 21 N)."""
    hand_ahead: float = 0.15
    """[m] a mobile base's footprint keeps its front edge at least this far behind the hand, along its heading (a
    constraint of the QP while the base may move): what the hand holds -- a drawer coming out, a door swinging
    toward the robot, a flap coming down -- is never nearer the robot than the hand by much, so the base backs away
    before it touches it."""
    hand_ahead_time: float = 0.25
    """[s] a gap under hand_ahead is not let shrink; above it, it may close at most at (gap - hand_ahead) / this."""
    wrist_clearance: float | None = 0.08
    """[m] while a mobile base may move (its floor known: ArmKinematics.T_world_root) the wrist -- wrist_back behind
    the hand along its approach -- is not let fall below this height over the floor (the iiwa's link 6 is 6.5 cm in
    radius). A door hinged near the floor brings the hand, under it, down to the floor: without the row the arm
    pressed on the floor and the wrist force went 3 -> 53 N in 0.1 s (a dishwasher at 80 %); with it the hand stops
    there and the pull ends at the workspace edge. The approach (the arm alone) has no such row: a handle 6 cm above
    the floor is reached with the wrist as low. None: no such row."""
    wrist_back: float = 0.2
    """[m] where the wrist is, behind the hand's tool point along its approach axis (flange 0.126 m, link 6's axis)."""
    slack_weight: float = 1e4
    """[1] weight of |s|^2: the task is met whenever the bounds allow."""
    rotation_weight: float = 0.3
    """[m/rad] scales the rotation rows of the task against the position rows."""
    posture_weight: float = 1e-2
    """[1] weight of the secondary task q_dot = posture_gain (q_rest - q) on the arm's joints: keeps the redundant
    7th degree of freedom away from the joint limits it otherwise drifts into."""
    posture_gain: float = 2.0
    """[1/s] gain of the posture task."""
    limit_zone: float = 0.5
    """[rad] within this of a joint limit the posture task also pushes the joint away from it..."""
    limit_gain: float = 4.0
    """[1/s] ... at this gain times the depth into the zone (a long motion, say a door swinging 90 degrees, would
    otherwise run a wrist joint into its stop while the redundant arm had another way)."""
    q_rest: np.ndarray | None = None
    """(dof,) [rad] posture the null space is pulled to; default: where the current motion started (the q0 of
    :meth:`DifferentialIK.solve` or :func:`track_screw`). The middle of the joint ranges would be the
    stretched, singular candle pose of the iiwa."""


class DifferentialIK:
    """One QP per control step over (q_dot, slack), solved with proxsuite; build once, solve many times. On a mobile
    robot (ArmKinematics.base_dof > 0) the QP moves the base and the arm together (whole-body motion)."""

    def __init__(self, kinematics: ArmKinematics, config: IKConfig | None = None) -> None:
        self.kin = kinematics
        self.config = c = config if config is not None else IKConfig()
        n, nb = kinematics.dof, kinematics.base_dof
        self._keep_ahead = nb > 0 and c.move_base and kinematics.base is not None
        self._keep_up = self._keep_ahead and c.wrist_clearance is not None
        self._qp = proxsuite.proxqp.dense.QP(n + 6, 6, n + int(self._keep_ahead) + int(self._keep_up))
        self._initialised = False
        weights = np.r_[
            np.full(nb, c.base_velocity_weight), np.full(n - nb, c.joint_velocity_weight + c.posture_weight)
        ]
        self._H = np.diag(np.r_[weights, np.full(6, c.slack_weight)])
        self._posture = np.r_[np.zeros(nb), np.ones(n - nb)]  # the posture task is the arm's
        self._q_rest = None if c.q_rest is None else np.asarray(c.q_rest, float)
        self._C = np.hstack([np.eye(n), np.zeros((n, 6))])
        self._row_scale = np.r_[np.ones(3), np.full(3, c.rotation_weight)]
        self.velocity_limits = kinematics.velocity_limits if c.velocity_limits is None else np.asarray(
            c.velocity_limits, float)  # fmt: skip
        if self.velocity_limits.shape != (n,):
            raise ValueError(
                f"IKConfig.velocity_limits must be ({n},) for this robot, got {self.velocity_limits.shape}"
            )
        self._held = np.r_[np.full(nb, not c.move_base), np.zeros(n - nb, bool)]
        self.q_dot = np.zeros(n)
        """(dof,) the last step's joint speeds (the acceleration limit's reference; zero at a motion's start)."""

    def start_motion(self, q0: np.ndarray) -> None:
        """Begin a new motion at q0, at rest: unless a fixed q_rest is configured, q0 becomes the posture target."""
        if self.config.q_rest is None:
            self._q_rest = self.kin._check_q(q0).copy()
        self.q_dot = np.zeros(self.kin.dof)

    def step(
        self,
        q: np.ndarray,
        T_world_target: np.ndarray,
        target_velocity: np.ndarray | None = None,
        *,
        accelerate: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Joint velocity (dof,) [rad/s or m/s] toward the target (4, 4) and the slack (6,) the task needed.

        ``target_velocity`` (6,) is the target's own motion (velocity of its origin [m/s], angular velocity
        [rad/s], world frame), fed forward so a moving target is tracked without lag. With ``accelerate`` False the
        acceleration limits are not applied (an iteration toward a pose, not a motion)."""
        c, n = self.config, self.kin.dof
        q = self.kin._check_q(q)
        T_world_ee, J = self.kin.T_world_ee(q), self.kin.jacobian(q)
        error = pose_error(T_world_ee, T_world_target)
        feedforward = np.zeros(6) if target_velocity is None else np.asarray(target_velocity, float)
        A = np.hstack([J * self._row_scale[:, None], np.eye(6)])
        b = (c.task_gain * error + feedforward) * self._row_scale
        g = np.zeros(n + 6)
        if self._q_rest is None:
            self.start_motion(q)
        into_lower = np.maximum(c.limit_zone - (q - self.kin.lower), 0.0)
        into_upper = np.maximum(c.limit_zone - (self.kin.upper - q), 0.0)
        q_dot_posture = c.posture_gain * (self._q_rest - q) * self._posture + c.limit_gain * (into_lower - into_upper)
        g[:n] = -c.posture_weight * q_dot_posture
        to_lower, to_upper = self.kin.lower + c.limit_margin - q, self.kin.upper - c.limit_margin - q
        if c.limit_approach is None:  # met within one control period (divided, as the fixed robot's figures were)
            to_lower, to_upper = to_lower / c.dt, to_upper / c.dt
        else:  # slowed into the margin
            to_lower, to_upper = to_lower * c.limit_approach, to_upper * c.limit_approach
        lower = np.maximum(-self.velocity_limits, to_lower)
        upper = np.minimum(self.velocity_limits, to_upper)
        if accelerate and c.limit_acceleration:
            step = self.kin.acceleration_limits * c.dt
            lower, upper = np.maximum(lower, self.q_dot - step), np.minimum(upper, self.q_dot + step)
        lower = np.minimum(lower, upper)  # a joint already past its margin (or its speed) may only come back
        lower[self._held], upper[self._held] = 0.0, 0.0
        C = self._C
        if self._keep_ahead:
            row, bound = self._hand_ahead_row(q, T_world_ee, J)
            C, lower, upper = np.vstack([C, np.r_[row, np.zeros(6)]]), np.r_[lower, bound], np.r_[upper, 1e9]
        if self._keep_up:
            row, bound = self._wrist_up_row(T_world_ee, J)
            C, lower, upper = np.vstack([C, np.r_[row, np.zeros(6)]]), np.r_[lower, bound], np.r_[upper, 1e9]
        if not self._initialised:
            self._qp.init(self._H, g, A, b, C, lower, upper)
            self._initialised = True
        else:
            self._qp.update(g=g, A=A, b=b, C=C, l=lower, u=upper)
        self._qp.solve()
        status = self._qp.results.info.status
        if status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
            raise IKInfeasibleError(str(status), q)
        x = self._qp.results.x
        if accelerate:
            self.q_dot = x[:n].copy()
        return x[:n].copy(), x[n:].copy()

    def _wrist_up_row(self, T_world_ee: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, float]:
        """The constraint ``row @ q_dot >= bound`` that keeps the wrist IKConfig.wrist_clearance above the floor: the
        wrist's height h over it may fall at most at (h - clearance) / hand_ahead_time, and not at all below it
        (its velocity v_hand + omega x r, r the wrist from the hand: the rows J_v - [r]x J_omega)."""
        c = self.config
        r = -c.wrist_back * T_world_ee[:3, 2]
        height = float(T_world_ee[2, 3] + r[2] - self.kin.T_world_root[2, 3])
        row = J[2] - (np.cross(r, J[3:].T).T)[2]
        return row, min(0.0, -(height - c.wrist_clearance) / c.hand_ahead_time)

    def _hand_ahead_row(self, q: np.ndarray, T_world_ee: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, float]:
        """The constraint ``row @ q_dot >= bound`` that keeps the hand IKConfig.hand_ahead in front of the base's
        footprint along its heading h: d/dt [h . (p_hand - p_front)] = h . J_hand q_dot - h . (x_dot, y_dot) (the
        front edge's turn about the centre moves it across h, not along it). ``T_world_ee`` (4, 4) and ``J`` (6, dof)
        are the hand's pose and Jacobian at q (step's, not computed again)."""
        c, base = self.config, self.kin.base
        heading = np.array([np.cos(q[2]), np.sin(q[2])])
        front = self.kin.T_world_root[:2, 3] + q[:2] + 0.5 * base.length * heading
        gap = float(heading @ (T_world_ee[:2, 3] - front))
        row = heading @ J[:2]
        row[:2] -= heading
        return row, min(0.0, -(gap - c.hand_ahead) / c.hand_ahead_time)

    def solve(
        self,
        q0: np.ndarray,
        T_world_target: np.ndarray,
        max_steps: int = 2000,
        position_tol: float = 1e-4,
        rotation_tol: float = 1e-3,
        accept: float = 10.0,
    ) -> np.ndarray:
        """Iterate :meth:`step` from q0 until the pose error is within tolerance ([m], [rad]); returns q.

        Raises :class:`UnreachableTargetError` when the iterations stop making progress short of ``accept`` times the
        tolerance (a QP whose rows -- a joint's margin, the wrist's height -- slow the last tenth of a millimetre
        converged all the same: a re-grasp failed with "0.1 mm and 0.01 deg remain")."""
        q = self.kin._check_q(q0).copy()
        self.start_motion(q)
        best = np.inf
        for _ in range(max_steps):
            e = pose_error(self.kin.T_world_ee(q), T_world_target)
            e_p, e_r = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if e_p < position_tol and e_r < rotation_tol:
                return q
            q_dot, _ = self.step(q, T_world_target, accelerate=False)
            q = q + q_dot * self.config.dt
            total = e_p + self.config.rotation_weight * e_r
            if np.linalg.norm(q_dot) < 1e-6 and total >= best - 1e-9:
                break
            best = min(best, total)
        e = pose_error(self.kin.T_world_ee(q), T_world_target)
        if np.linalg.norm(e[:3]) < accept * position_tol and np.linalg.norm(e[3:]) < accept * rotation_tol:
            return q
        limited = [
            int(i)
            for i in np.flatnonzero(
                (q <= self.kin.lower + self.config.limit_margin + 1e-6)
                | (q >= self.kin.upper - self.config.limit_margin - 1e-6)
            )
        ]
        raise UnreachableTargetError(float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), q, limited)


def screw_step(
    ik: DifferentialIK, q: np.ndarray, T_world_base: np.ndarray, twist: np.ndarray, theta: float, theta_rate: float
) -> tuple[np.ndarray, np.ndarray]:
    """One control step toward ``T_world_base exp(hat(twist) theta)``, moving at ``theta_rate`` [rad/s or m/s]
    (fed forward). Returns (the next joint command (dof,), the target (4, 4))."""
    target = T_world_base @ screw.exp(twist, theta)
    twist_world = screw.adjoint(T_world_base) @ np.asarray(twist, float) * theta_rate  # (v, omega), world
    v_origin = screw.velocity_at(twist_world, target[:3, 3])  # velocity of the target's origin
    q_dot, _ = ik.step(q, target, np.concatenate([v_origin, twist_world[3:]]))
    return q + q_dot * ik.config.dt, target


def track_screw(
    ik: DifferentialIK, q0: np.ndarray, T_world_base: np.ndarray, twist: np.ndarray, theta_end: float, speed: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Follow ``T_world_A(theta) = T_world_base exp(hat(twist) theta)`` from theta = 0 to ``theta_end`` with
    ``theta_{t+1} = theta_t + speed dt`` ([rad/s] or [m/s]); one QP step per control period, kinematics only.

    Returns (q trajectory (T, dof), theta (T,), tool pose error (T, 6) against the target)."""
    q = ik.kin._check_q(q0).copy()
    ik.start_motion(q)
    n_steps = int(np.ceil(abs(theta_end) / (speed * ik.config.dt)))
    thetas = np.linspace(0.0, theta_end, n_steps + 1)
    qs, errors = [q.copy()], [pose_error(ik.kin.T_world_ee(q), T_world_base)]
    for theta in thetas[1:]:
        q, target = screw_step(ik, q, T_world_base, twist, theta, np.sign(theta_end) * speed)
        qs.append(q.copy())
        errors.append(pose_error(ik.kin.T_world_ee(q), target))
    return np.array(qs), thetas, np.array(errors)


def pre_grasp_pose(T_world_grasp: np.ndarray, distance: float = 0.1) -> np.ndarray:
    """(4, 4) the grasp pose backed off ``distance`` [m] along the tool's approach axis (its z)."""
    T = np.array(T_world_grasp, dtype=np.float64)
    T[:3, 3] -= distance * T[:3, 2]
    return T


def move_to_pose(
    robot,
    ik: DifferentialIK,
    q_cmd: np.ndarray,
    T_world_target: np.ndarray,
    duration: float,
    settle: float = 0.5,
    on_step=None,
    q_start: np.ndarray | None = None,
) -> np.ndarray:
    """Approach or retreat: solve IK for the target, then command a straight joint-space ramp from ``q_cmd`` over
    ``duration`` [s] and hold it ``settle`` [s], stepping ``robot`` (a RobotInterface). Returns the final
    command. ``on_step()`` runs after every step. Raises UnreachableTargetError before moving if out of reach.
    The IK starts from (and keeps the redundant arm near) ``q_start``, default ``q_cmd``."""
    q_goal = ik.solve(q_cmd if q_start is None else q_start, T_world_target)
    for a in np.linspace(0.0, 1.0, max(1, int(round(duration / robot.dt)))):
        robot.command_joints(q_cmd + a * (q_goal - q_cmd))
        robot.step()
        if on_step is not None:
            on_step()
    for _ in range(int(round(settle / robot.dt))):
        robot.step()
        if on_step is not None:
            on_step()
    return q_goal


def return_to_pose(
    robot,
    ik: DifferentialIK,
    kinematics: ArmKinematics,
    q_cmd: np.ndarray,
    T_world_target: np.ndarray,
    duration: float = 0.4,
    settle: float = 0.2,
    on_step=None,
) -> np.ndarray:
    """Bring the commanded hand from where ``q_cmd`` (dof,) [rad] puts it to a pose (4, 4) along the straight screw
    between them over ``duration`` [s], by differential IK, and let it settle ``settle`` [s] (the grasp pose after
    a blocked pull: the hand holds the part meanwhile). ``on_step()`` runs after every step. Returns the final
    command."""
    T_start = kinematics.T_world_ee(q_cmd)
    delta = screw.log(T_world_target @ screw.inverse_transform(T_start))  # world-frame twist to the target
    ik.start_motion(q_cmd)
    n = max(1, int(round(duration / robot.dt)))
    for i in range(1, n + int(round(settle / robot.dt)) + 1):
        a = min(1.0, i / n)
        target = screw.exp(delta, a) @ T_start
        q_dot, _ = ik.step(q_cmd, target)
        q_cmd = q_cmd + q_dot * robot.dt
        robot.command_joints(q_cmd, q_dot)
        robot.step()
        if on_step is not None:
            on_step()
    return q_cmd


# ------------------------------------------------------------------------------------------------ re-grasping
def follow_reachable(
    ik: DifferentialIK,
    q: np.ndarray,
    T_world_ee: np.ndarray,
    twist_world: np.ndarray,
    theta_max: float,
    speed: float,
    tolerance: float = 0.01,
    min_height: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Follow the rigid motion ``T(theta) = exp(hat(twist_world) theta) T_world_ee`` (twist (6,) (v, omega) in the
    world) from the hand pose at ``q`` toward ``theta_max`` >= 0 with differential IK, kinematics only, and keep
    the part of it IK could follow: until the tool is ``tolerance`` [m] off or a joint reaches its limit margin
    (or, given ``min_height`` [m], a joint origin comes below that height: the floor).

    Returns (theta (K,) [rad or m], q (K, dof)), K >= 1, starting at theta = 0 and q."""
    q = ik.kin._check_q(q)
    if theta_max <= 0:
        return np.zeros(1), q[None].copy()
    twist_ee = screw.adjoint(screw.inverse_transform(T_world_ee)) @ np.asarray(twist_world, float)
    try:
        qs, thetas, errors = track_screw(ik, q, T_world_ee, twist_ee, theta_max, speed)
    except MotionError:
        return np.zeros(1), q[None].copy()
    margin = ik.config.limit_margin - 1e-3
    ok = np.all((qs > ik.kin.lower + margin) & (qs < ik.kin.upper - margin), axis=1)
    ok &= np.linalg.norm(errors[:, :3], axis=1) < tolerance
    if min_height is not None:
        ok &= np.array([ik.kin.points_world(qk)[:, 2].min() >= min_height for qk in qs])
    ok[0] = True
    first_bad = int(np.argmin(ok)) if not ok.all() else len(ok)
    return thetas[:first_bad], qs[:first_bad]


def reach_along(
    ik: DifferentialIK,
    q: np.ndarray,
    T_world_ee: np.ndarray,
    twist_world: np.ndarray,
    theta_max: float,
    speed: float,
    tolerance: float = 0.01,
    min_height: float | None = None,
) -> float:
    """How far [rad or m] :func:`follow_reachable` gets."""
    return float(follow_reachable(ik, q, T_world_ee, twist_world, theta_max, speed, tolerance, min_height)[0][-1])


PLAN_IK_STEPS = 300
"""IK iterations a re-grasp plan allows per pose (a reachable one converges in a few tens at the planning step)."""


@dataclass(frozen=True)
class RegraspPlan:
    """Where to take hold of the part again when the arm can follow its motion no further."""

    T_world_grasp: np.ndarray
    """(4, 4) the new grasp: the held one turned about the joint's axis direction through the grasp point."""
    q_grasp: np.ndarray
    """(dof,) [rad] IK solution there (reached via the pre-grasp poses of the old and the new grasp)."""
    q_rest: np.ndarray
    """(dof,) [rad] the posture the new pre-grasp's IK started from (pass it to move_to_pose as q_start)."""
    retreat: float
    """[m] how far the hand can back off the handle along its approach axis before moving to the new grasp..."""
    approach: float
    """[m] ... and the stand-off of the new grasp's pre-grasp pose (both at most the approach distance asked for;
    near the edge of the workspace a shorter one may be all the arm can do)."""
    rotation: float
    """[rad] the new grasp's rotation from the FIRST grasp about the axis (the grasp offset the plan chose)."""
    reach: float
    """[rad] how far along the motion IK can follow from the new grasp (kinematics only)."""


def plan_regrasp(
    ik: DifferentialIK,
    q: np.ndarray,
    T_world_ee: np.ndarray,
    twist_world: np.ndarray,
    theta_max: float,
    rotation_now: float,
    rotations: tuple[float, ...],
    speed: float,
    approach_distance: float,
    q_rests: tuple[np.ndarray, ...] = (),
    min_height: float | None = None,
) -> RegraspPlan | None:
    """The best new grasp for the rest of a revolute motion (``twist_world`` (6,) (v, omega), unit omega, oriented
    to the direction of travel; ``theta_max`` [rad] still to go) from the hand pose ``T_world_ee`` at ``q``.

    Candidates turn the grasp about the axis direction through the grasp point, to each of ``rotations`` [rad]
    from the first grasp (the held grasp is at ``rotation_now``): a hand holding a bar along the axis turns about
    the bar, and the clicked grasp point stays where it is. Each candidate must be reachable from ``q`` through the
    pre-grasp poses; the one from which :func:`reach_along` goes furthest wins. None if no candidate can move.
    The new grasp's IK starts from ``q`` and from each of ``q_rests`` (postures to come back to, say the first
    grasp's: the arm at the edge of its workspace is often in a poor posture to start the rest of the motion)."""
    omega = np.asarray(twist_world[3:], float)
    if np.linalg.norm(omega) < 1e-9:
        raise ValueError("plan_regrasp needs a revolute motion (nonzero omega); a prismatic part has no bar to turn")
    axis = omega / np.linalg.norm(omega)
    stand_offs = [d for d in (approach_distance, 0.05, 0.03) if d <= approach_distance]
    retreat, q_retreat = _first_reachable(ik, q, T_world_ee, stand_offs)
    if q_retreat is None:
        return None
    best = None
    for rotation in rotations:
        if abs(rotation - rotation_now) < 1e-3:
            continue
        T_new = np.array(T_world_ee, dtype=np.float64)
        T_new[:3, :3] = screw.exp(np.r_[0.0, 0.0, 0.0, axis], rotation - rotation_now)[:3, :3] @ T_new[:3, :3]
        for q_rest in (q_retreat, *q_rests):
            approach, q_pre = _first_reachable(ik, q_rest, T_new, stand_offs)
            try:
                q_new = ik.solve(q_pre, T_new, max_steps=PLAN_IK_STEPS) if q_pre is not None else None
            except MotionError:
                q_new = None
            if q_new is None:
                continue
            reach = reach_along(ik, q_new, T_new, twist_world, theta_max, speed, min_height=min_height)
            if reach > 0 and (best is None or reach > best.reach):
                q_rest = np.array(q_rest, dtype=np.float64)
                best = RegraspPlan(T_new, q_new, q_rest, retreat, approach, float(rotation), reach)
    return best


def _first_reachable(ik: DifferentialIK, q: np.ndarray, T_world_grasp: np.ndarray, stand_offs: list[float]):
    """(stand-off [m], IK solution) of the first of the grasp's pre-grasp poses IK reaches from q, or (0, None)."""
    for distance in stand_offs:
        try:
            return distance, ik.solve(q, pre_grasp_pose(T_world_grasp, distance), max_steps=PLAN_IK_STEPS)
        except MotionError:
            continue
    return 0.0, None
