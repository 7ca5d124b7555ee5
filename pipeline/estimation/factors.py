"""The paper's four factors (section "Method") as GTSAM factors with analytic Jacobians.

The screw ``xi`` (GTSAM order ``[omega; v]``, frame B) is not a free Vector6 here: each joint-type hypothesis
parametrises it on its own manifold, so the hypothesis' constraints hold exactly and fix the scale gauge
(``(xi s, theta / s)`` give the same motion):

- revolute: ``omega`` a Unit3 (key ``W(0)``) and ``q`` a Point3 on the axis (key ``P(0)``), ``v = q x omega``
  (zero pitch, ``|omega| = 1``);
- prismatic: ``v`` a Unit3 (key ``V(0)``), ``omega = 0``.

Stiff penalty factors for ``|omega| = 1`` and ``omega . v = 0`` on a Vector6 made Levenberg-Marquardt crawl along
the curved constraint (measured: 29 iterations against 3 for the same door). A :class:`ScrewModel` maps its
variables to ``xi`` with the Jacobian ``d xi / d variable``; every factor chains it onto ``d r / d xi``.

Other variables: ``Q(k)`` the configuration ``theta_k`` (Vector1, [rad or m]); ``A(k)``, ``B(k)`` Pose3 of the
grasped part A and of the base grasp frame B at kinematic measurement k.

Each residual is a plain numpy function ``residual(...) -> (r, J)`` tested against finite differences.
Jacobians of Pose3 arguments are for a right perturbation ``T exp(delta)``, ``delta = [omega; v]``; of Unit3
arguments for GTSAM's retraction ``p + basis(p) delta`` to first order.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import P, V, W

from pipeline import screw

AFFORDANCE_THETA = 0.05
"""The articulation step of the flow labels (docs/architecture.md): f = exp(hat(xi) 0.05) p - p with unit xi."""


MAX_AXIS_DISTANCE = 2.0
"""[m] std of a weak zero-mean prior on the revolute axis point (relative to the grasp point)."""

GAUGE_DIRECTION = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
"""Mean of the (very weak) prior on a joint's direction. Oblique on purpose: Unit3's local coordinates are singular
at the antipode of the mean (GTSAM raises "derivative at antipode"), and an axis-aligned mean is the antipode of
real joints seen in an axis-aligned frame (a drawer along -x, a hinge along -z)."""


# ------------------------------------------------------------------------------------------------ screw models
class ScrewModel(abc.ABC):
    """A joint-type hypothesis: the variables that parametrise ``xi`` and the map from them to ``xi``."""

    joint_type: screw.JointType
    keys: tuple[int, ...]

    @abc.abstractmethod
    def twist(self, values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
        """``xi`` (6,) GTSAM order and ``d xi / d variable`` (6, dim) for each key in :attr:`keys`."""

    @abc.abstractmethod
    def project(self, xi: np.ndarray) -> np.ndarray | None:
        """The twist (GTSAM order, unit scale) of this model nearest to ``xi``; None if ``xi`` has no such part."""

    @abc.abstractmethod
    def insert(self, values: gtsam.Values, xi: np.ndarray) -> bool:
        """Insert the variables of ``project(xi)``; False (and nothing inserted) if that is None."""

    @abc.abstractmethod
    def prior_factors(self, direction_sigma: float) -> list:
        """Gauge and prior factors of the model; weak priors on directions (std [rad]) keep marginals defined
        before the data constrain every variable."""


class RevoluteModel(ScrewModel):
    """Zero-pitch revolute joint: unit axis ``omega`` (Unit3) through the point ``q`` (Point3), ``v = q x omega``."""

    joint_type = "revolute"
    keys = (W(0), P(0))

    def twist(self, values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
        axis = values.atUnit3(W(0))
        w, basis = axis.point3(), axis.basis()
        q = values.atPoint3(P(0))
        hat_q = screw.hat3(q)
        J_w = np.empty((6, 2))  # d[omega; v]/d(axis tangent), with v = q x omega
        J_w[:3], J_w[3:] = basis, hat_q @ basis
        J_q = np.zeros((6, 3))
        J_q[3:] = -screw.hat3(w)  # dv/dq = -hat(omega)
        return np.concatenate([w, hat_q @ w]), [J_w, J_q]

    def project(self, xi: np.ndarray) -> np.ndarray | None:
        n = np.linalg.norm(xi[:3])
        if n < 1e-9:
            return None
        w, v = xi[:3] / n, xi[3:] / n
        q = screw.hat3(w) @ v  # the point of the axis closest to the grasp point
        # A nearly flat flow field fits omega ~ 0, i.e. an axis hundreds of metres away; the weak prior on q
        # would then drag it in over dozens of iterations. Such axes start at the prior's scale instead.
        far = np.linalg.norm(q) / MAX_AXIS_DISTANCE
        if far > 1:
            q = q / far
        return np.concatenate([w, screw.hat3(q) @ w])

    def insert(self, values: gtsam.Values, xi: np.ndarray) -> bool:
        p = self.project(xi)
        if p is None:
            return False
        values.insert(W(0), gtsam.Unit3(p[:3]))
        values.insert(P(0), screw.hat3(p[:3]) @ p[3:])  # q = omega x v for v = q x omega, q perpendicular to omega
        return True

    def __init__(self, min_axis_distance: float = 0.05) -> None:
        self.min_axis_distance = min_axis_distance  # [m]

    def prior_factors(self, direction_sigma: float) -> list:
        noise = gtsam.noiseModel.Isotropic.Sigma(2, direction_sigma)
        # An axis tens of metres away is a slide; without a bound a revolute fit to a slide runs off to infinity
        # and its information matrix becomes too ill-conditioned to factorise.
        far = gtsam.noiseModel.Isotropic.Sigma(3, MAX_AXIS_DISTANCE)
        return [
            axis_point_gauge_factor(),
            axis_distance_factor(self, self.min_axis_distance),
            gtsam.PriorFactorPoint3(P(0), np.zeros(3), far),
            gtsam.PriorFactorUnit3(W(0), gtsam.Unit3(GAUGE_DIRECTION), noise),
        ]


class PrismaticModel(ScrewModel):
    """Prismatic joint: unit direction ``v`` (Unit3), ``omega = 0``."""

    joint_type = "prismatic"
    keys = (V(0),)

    def twist(self, values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
        direction = values.atUnit3(V(0))
        J = np.zeros((6, 2))
        J[3:] = direction.basis()
        return np.concatenate([np.zeros(3), direction.point3()]), [J]

    def project(self, xi: np.ndarray) -> np.ndarray | None:
        n = np.linalg.norm(xi[3:])
        return None if n < 1e-9 else np.concatenate([np.zeros(3), xi[3:] / n])

    def insert(self, values: gtsam.Values, xi: np.ndarray) -> bool:
        p = self.project(xi)
        if p is None:
            return False
        values.insert(V(0), gtsam.Unit3(p[3:]))
        return True

    def prior_factors(self, direction_sigma: float) -> list:
        noise = gtsam.noiseModel.Isotropic.Sigma(2, direction_sigma)
        return [gtsam.PriorFactorUnit3(V(0), gtsam.Unit3(GAUGE_DIRECTION), noise)]


def axis_point_gauge_factor(sigma: float = 1e-3) -> gtsam.CustomFactor:
    """``q . omega = 0`` [m]: of the points on the axis, q is the one nearest the grasp point (B's origin).

    Sliding q along the axis changes no twist; this fixes that gauge exactly instead of with a weak prior, which
    made the information matrix too ill-conditioned to invert next to a nearly hard force factor.
    """

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        axis = values.atUnit3(W(0))
        w, q = axis.point3(), values.atPoint3(P(0))
        if jacobians is not None:
            jacobians[0] = (q @ axis.basis())[None]
            jacobians[1] = w[None]
        return np.array([q @ w])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [W(0), P(0)], error)


def axis_distance_factor(model: RevoluteModel, min_distance: float, sigma: float = 1e-3) -> gtsam.CustomFactor:
    """``max(0, d_min - |v|)`` [m]: the grasp point is not on the hinge (the paper's force-factor assumption).

    With ``|omega| = 1`` and zero pitch, ``|v|`` is the distance from the grasp point to the axis. Without this, a
    hinge through the handle explains any blocked pull (its contact velocity vanishes) and any small flow.
    """

    def residual(xi, values, want_jacobian):
        v = xi[3:]
        d = float(np.linalg.norm(v))
        if d >= min_distance:
            return np.zeros(1), np.zeros((1, 6)), []
        J = np.zeros((1, 6))
        J[0, 3:] = -v / max(d, 1e-12)
        return np.array([min_distance - d]), J, []

    return _screw_factor(model, gtsam.noiseModel.Isotropic.Sigma(1, sigma), residual)


def _screw_factor(model: ScrewModel, noise, residual, extra_keys: tuple[int, ...] = ()) -> gtsam.CustomFactor:
    """A CustomFactor on the model's variables (+ extra keys); ``residual(xi, values) -> (r, J_xi, [J_extra])``."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        xi, J_model = model.twist(values)
        r, J_xi, J_extra = residual(xi, values, jacobians is not None)
        if jacobians is not None:
            for i, J in enumerate(J_model):
                jacobians[i] = J_xi @ J
            for i, J in enumerate(J_extra):
                jacobians[len(J_model) + i] = J
        return r

    return gtsam.CustomFactor(noise, list(model.keys) + list(extra_keys), error)


# ------------------------------------------------------------------------------------------------ affordance
@dataclass(frozen=True)
class AffordanceData:
    """One point cloud's flow prediction, prepared for the stacked affordance residual.

    The residual of point i is ``R_world_B (exp(hat(xi) theta) p_i - p_i) - f_i``: the paper's
    ``T_BA(xi, 0.05) p_i - p_i - f_i`` rotated into the world frame, where the predicted std is given per axis.
    Rows are whitened by ``1 / std``, so the sum of squares is the sum of per-point Mahalanobis distances.
    """

    points_B: np.ndarray
    """(N, 3) [m] points on the moving part, in frame B."""
    flow_world: np.ndarray
    """(N, 3) [m] predicted displacement of each point for theta = 0.05, world axes."""
    inv_std_world: np.ndarray
    """(N, 3) [1/m] reciprocal of the predicted std of each flow component, world axes."""
    R_world_B: np.ndarray
    """(3, 3) rotation of frame B in the world."""
    theta: float = AFFORDANCE_THETA

    @staticmethod
    def from_world(
        T_world_B: np.ndarray,
        points_world: np.ndarray,
        flow_world: np.ndarray,
        std_world: np.ndarray,
        theta: float = AFFORDANCE_THETA,
    ) -> AffordanceData:
        """Prepare world-frame inputs (N, 3) each; ``T_world_B`` (4, 4); ``theta`` the labels' step."""
        R = T_world_B[:3, :3]
        points_B = (np.asarray(points_world) - T_world_B[:3, 3]) @ R
        inv_std = 1.0 / np.asarray(std_world, float)
        return AffordanceData(points_B, np.asarray(flow_world, float), inv_std, R, theta)

    def residual(
        self, xi_gtsam: np.ndarray, scale: float = 1.0, want_jacobian: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Whitened residual (3N,) for the motion ``exp(hat(xi) theta scale)`` and, if asked, its Jacobians
        (3N, 6) with respect to ``xi_gtsam`` (6,) and (3N, 1) with respect to ``scale`` (copies)."""
        if not want_jacobian:
            return self._residual(xi_gtsam, scale)[0], None, None
        r, J = self.residual_and_jacobian(xi_gtsam, scale, np.eye(6))
        return r, J[:, :-1].copy(), J[:, -1:].copy()

    def _residual(self, xi_gtsam: np.ndarray, scale: float, H_exp: np.ndarray | None = None):
        """(whitened residual (3N,), G = R_world_B R_E); fills H_exp with d Exp / d x if given."""
        x = self.theta * scale * xi_gtsam
        E = gtsam.Pose3.Expmap(x) if H_exp is None else gtsam.Pose3.Expmap(x, H_exp)
        G = self.R_world_B @ E.rotation().matrix()
        r = self.points_B @ (G - self.R_world_B).T + self.R_world_B @ E.translation() - self.flow_world
        return (r * self.inv_std_world).reshape(-1), G

    def residual_and_jacobian(
        self, xi_gtsam: np.ndarray, scale: float, xi_jacobian: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residual (3N,) and Jacobian (3N, m + 1) with respect to the m variables of ``xi_jacobian``
        = d xi / d variables (6, m) and, last column, to ``scale``. The Jacobian is a reused buffer that the
        next call overwrites."""
        step = self.theta * scale
        H_exp = np.zeros((6, 6), order="F")
        r, G = self._residual(xi_gtsam, scale, H_exp)
        # d(E p)/d(delta) for a right perturbation of E is [-R_E hat(p), R_E]; in the world that is
        # [-G hat(p), G] with G = R_world_B R_E, and -G hat(p) = -hat(q) G with q = G p. Chained with
        # Hc = d delta / d (variables, scale): J_i = -hat(q_i) (G Hc[:3]) + G Hc[3:], and -hat(q) m = m x q.
        Hc = H_exp @ np.column_stack([step * xi_jacobian, xi_gtsam * self.theta])  # x = step xi
        width = Hc.shape[1]
        M, C = G @ Hc[:3], G @ Hc[3:]
        # cross[b, a, j] = hat(M[:, j])[a, b], so (q @ cross)[i, a, j] = (M[:, j] x q_i)[a], laid out (n, 3, width)
        cross = np.zeros((3, 3, width))
        cross[0, 1], cross[0, 2], cross[1, 2] = M[2], -M[1], M[0]
        cross[1, 0], cross[2, 0], cross[2, 1] = -M[2], M[1], -M[0]
        q = self.points_B @ G.T
        n = len(q)
        J = self._jacobian_buffer(width)
        np.matmul(q, cross.reshape(3, 3 * width), out=J.reshape(n, 3 * width))
        J += C
        J *= self.inv_std_world[:, :, None]
        return r, J.reshape(3 * n, width)

    def keep_information(self, hypothesis: str, information: np.ndarray) -> None:
        """Keep the information J^T J (m + 1, m + 1) of this prediction's factor in ``hypothesis``' graph at its
        latest linearisation, the one that hypothesis' marginals were taken at (read by the calibrated band)."""
        self.__dict__.setdefault("_information", {})[hypothesis] = information

    def information(self, hypothesis: str) -> np.ndarray | None:
        """The information kept by :meth:`keep_information`, or None before the factor was first linearised."""
        return self.__dict__.get("_information", {}).get(hypothesis)

    def _jacobian_buffer(self, width: int) -> np.ndarray:
        """A reused (N, 3, width) buffer: at N = 1000 a fresh Jacobian is larger than glibc's mmap threshold,
        and allocating it anew for every linearisation page-faults it in each time (measured: 3x slower)."""
        buffers = self.__dict__.setdefault("_buffers", {})
        if width not in buffers:
            buffers[width] = np.empty((len(self.points_B), 3, width))
        return buffers[width]


def affordance_factor(model: ScrewModel, key_log_scale: int, data: AffordanceData) -> gtsam.CustomFactor:
    """One stacked factor for all N points on the screw variables and the log flow scale (Vector1 at
    ``key_log_scale``), measured ~35x faster than N separate ones (docs/architecture.md).

    The flow scale ``s = exp(l) > 0`` lets the predicted flow magnitudes be off by a common factor, as the
    paper's free 6-D twist lets them be: the residual uses the motion ``exp(hat(xi) 0.05 s)``. Without it a
    closed sliding door whose flow is mostly a (blocked) pull, with a small lateral part, cannot be a unit-speed
    slide and is explained as a hinge next to the handle. A prior on l keeps s near 1, so the magnitudes the
    network learned still count. Positive s keeps the flow's direction the opening direction.

    Square-root compression: GTSAM spends ~200 us just taking in a 3000-row Jacobian, so the whitened residual
    r (3N,) with Jacobian J (3N, m) is handed over as the m + 1 rows ``[L^-1 J^T r + L^T delta; c]`` with
    ``L L^T = J^T J`` and ``c^2 = |r|^2 - |L^-1 J^T r|^2``. Its squared norm is ``|r + J delta|^2`` for every
    delta: the same error, the same linearisation, the same marginals. Error-only calls return ``[|r|, 0, ..]``.
    """
    dims = [2 if chr(gtsam.Symbol(k).chr()) in "wv" else 3 for k in model.keys] + [1]  # Unit3, Point3, scale
    m = sum(dims)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        xi, J_model = model.twist(values)
        scale = math.exp(values.atVector(key_log_scale)[0])
        out = np.zeros(m + 1)
        if jacobians is None:
            out[0] = np.linalg.norm(data.residual(xi, scale)[0])
            return out
        r, J = data.residual_and_jacobian(xi, scale, np.hstack(J_model))
        J[:, -1] *= scale  # d scale / d log scale
        R, out[:-1], out[-1] = _square_root(J, r)
        data.keep_information(model.joint_type, R.T @ R)
        col = 0
        for i, width in enumerate(dims):
            block = np.zeros((m + 1, width))
            block[:-1] = R[:, col : col + width]
            jacobians[i] = block
            col += width
        return out

    keys = list(model.keys) + [key_log_scale]
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m + 1), keys, error)


def _square_root(J: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R, rhs, c)`` with ``R^T R = J^T J``, ``R^T rhs = J^T r`` and ``c^2 + |rhs|^2 = |r|^2``.

    Cholesky when J has full column rank; otherwise an eigendecomposition, whose directions without information
    get zero rows (R = Lambda^1/2 V^T)."""
    H, g = J.T @ J, J.T @ r
    try:
        L = np.linalg.cholesky(H)
        R, rhs = L.T, np.linalg.solve(L, g)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(H)
        keep = lam > 1e-12 * max(float(lam[-1]), 1e-300)
        sqrt_lam = np.sqrt(np.where(keep, lam, 0.0))
        R = sqrt_lam[:, None] * V.T
        rhs = np.where(keep, (V.T @ g) / np.where(keep, sqrt_lam, 1.0), 0.0)
    return R, rhs, math.sqrt(max(float(r @ r - rhs @ rhs), 0.0))


# ------------------------------------------------------------------------------------------------ force
def force_residual(
    xi_gtsam: np.ndarray, force_dir_B: np.ndarray, contact_B: np.ndarray, one_sided: bool = False
) -> tuple[float, np.ndarray]:
    """Scale-free force residual and its Jacobian (1, 6) with respect to ``xi_gtsam``.

    A reaction force F measured while the part does not move means the part cannot move along -F at the contact
    point c. Two-sided (the paper's plane constraint): the opening velocity u = v + omega x c lies on the plane
    with normal F_hat, residual ``F_hat . u / |u|`` (the sine of u's elevation above that plane). This replaces
    the paper's 90-degree-rotation construction, which leaves the in-plane direction undetermined; here only the
    out-of-plane component is penalised and the other factors choose the direction within the plane.

    One-sided: the part was pushed along one direction only, which says just "not along -F_hat"
    (docs/architecture.md, the sliding door): residual ``min(0, F_hat . u / |u|)``, zero for any u with u . F_hat >= 0.
    """
    w, v = xi_gtsam[:3], xi_gtsam[3:]
    hat_c = screw.hat3(contact_B)
    u = v - hat_c @ w
    norm = max(float(np.linalg.norm(u)), 1e-12)
    u_hat = u / norm
    s = float(force_dir_B @ u_hat)
    if one_sided and s >= 0:
        return 0.0, np.zeros((1, 6))
    ds_du = (force_dir_B - s * u_hat) / norm
    # u = v - hat(c) omega  ->  du/domega = -hat(c), du/dv = I
    J = np.concatenate([-ds_du @ hat_c, ds_du])[None]
    return s, J


def force_factor(
    model: ScrewModel, force_dir_B: np.ndarray, contact_B: np.ndarray, sigma: float, one_sided: bool = False
) -> gtsam.CustomFactor:
    """Force factor on the screw; ``sigma`` [unitless, sine of an angle] is nearly hard (paper: 1e-3)."""

    def residual(xi, values, want_jacobian):
        s, J = force_residual(xi, force_dir_B, contact_B, one_sided)
        return np.array([s]), J, []

    return _screw_factor(model, gtsam.noiseModel.Isotropic.Sigma(1, sigma), residual)


# ------------------------------------------------------------------------------------------------ kinematic
def kinematic_factor(key_pose: int, T_world_measured: np.ndarray, sigma_rot: float, sigma_trans: float):
    """The paper's kinematic factor: GTSAM's SE(3) prior, sigmas [rad] and [m]."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [sigma_trans] * 3))
    return gtsam.PriorFactorPose3(key_pose, gtsam.Pose3(T_world_measured), noise)


# ------------------------------------------------------------------------------------------------ articulation
def articulation_residual(
    xi_gtsam: np.ndarray, theta: float, T_world_A: gtsam.Pose3, T_world_B: gtsam.Pose3
) -> tuple[np.ndarray, list[np.ndarray]]:
    """``r = Log(exp(hat(xi) theta)^-1 T_B^-1 T_A)`` (6,) and Jacobians [d xi (6,6), d theta (6,1), dA, dB].

    With ``D = T_B^-1 T_A`` and ``Z = exp(hat(xi) theta)^-1 D = Exp(r)``:
    dr/dA = Jr^-1(r), dr/dB = -Jr^-1(r) Ad(D^-1), dr/d(xi theta) = -Jr^-1(r) Ad(Z^-1) Jr(xi theta).
    """
    x = xi_gtsam * theta
    H_exp = np.zeros((6, 6), order="F")
    E = gtsam.Pose3.Expmap(x, H_exp)
    D = T_world_B.between(T_world_A)
    Z = E.between(D)
    r = gtsam.Pose3.Logmap(Z)
    Jr_inv = gtsam.Pose3.LogmapDerivative(Z)
    H_x = -Jr_inv @ Z.inverse().AdjointMap() @ H_exp
    H_A = Jr_inv
    H_B = -Jr_inv @ D.inverse().AdjointMap()
    return r, [H_x * theta, (H_x @ xi_gtsam)[:, None], H_A, H_B]


def articulation_factor(
    model: ScrewModel, key_theta: int, key_A: int, key_B: int, sigma_rot: float, sigma_trans: float
) -> gtsam.CustomFactor:
    """The paper's articulation factor connecting xi, theta_k, T_A,k and T_B,k; sigmas [rad] and [m]."""

    def residual(xi, values, want_jacobian):
        r, H = articulation_residual(xi, values.atVector(key_theta)[0], values.atPose3(key_A), values.atPose3(key_B))
        return r, H[0], H[1:]

    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [sigma_trans] * 3))
    return _screw_factor(model, noise, residual, (key_theta, key_A, key_B))
