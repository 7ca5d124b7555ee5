"""Online articulation estimation: a factor graph over the screw xi and configurations theta_k.

Usage (frames: W = world, B = grasp frame at theta = 0, A = grasped part = end effector)::

    est = ArticulationEstimator(T_world_base, config=EstimatorConfig())   # T_world_base = T_W_B (4, 4)
    est.add_affordance(points_world, flow_world, flow_std_world)           # vision, once (rivals optional)
    est.add_force(force_world)                                             # the part did not move
    est.add_kinematic(T_world_ee)                                          # every few mm / tenths of a degree
    estimate = est.solve()

How the joint type is decided. The graph is solved under two hypotheses side by side, each parametrising the
screw on its own manifold (pipeline.estimation.factors): revolute (unit axis through a point, zero pitch) and prismatic
(unit direction). Revolute has two more parameters, so it is chosen only if it lowers the chi-square cost
significantly (an F-test), by a minimum fraction and by a minimum absolute amount; a revolute winner whose axis
is absurdly far away still fails the paper's ``|omega| < 0.01`` check (on the unit-norm twist) and is reported
prismatic. The costs compared are "profile" costs: the data residuals at the measured poses with theta_k
fitted in closed form, evaluated in numpy.

How it stays fast. Each hypothesis keeps an iSAM2 instance; a kinematic measurement adds three factors and an
update costs about a millisecond. A batch Levenberg-Marquardt solve from several starts (the current solution,
linear fits to the flow, a rank-1 fit to the kinematics, each also moved onto the force planes) runs when
vision or force arrives, when iSAM2 reports an ill-conditioned system, and when the number of kinematic
measurements reaches a power of two and the kinematic fit beats the current solution -- so a wrong vision prior
cannot trap the incremental solver in the wrong basin. A clearly losing hypothesis pauses its incremental
updates and catches up every few solves (see ArticulationEstimator._is_paused). From a dozen measurements on, a
batch solve runs the same Levenberg-Marquardt in numpy with each measurement's variables eliminated
(pipeline.estimation.batch; GTSAM's optimizer stays the reference, EstimatorConfig.numpy_batch).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, B, C, Q

from pipeline import screw
from pipeline.estimation import band, batch, factors, pose3

_FLOW_SCALE = C(0)  # log of the common scale of the predicted flow magnitudes, Vector1
_LAMBDA_UPPER_BOUND = 1e10  # Levenberg-Marquardt's damping may grow this far before a start gives up


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise models and decision thresholds of the articulation estimator."""

    kinematic_sigma_rot: float = 1e-3
    """[rad] std of the end-effector orientation from forward kinematics (prior on T_A,k)."""
    kinematic_sigma_trans: float = 1e-3
    """[m] std of the end-effector position from forward kinematics (prior on T_A,k)."""
    grasp_sigma_rot: float = 1e-3
    """[rad] std of the grasp orientation, the prior on every T_B,k (slip)."""
    grasp_sigma_trans: float = 1e-3
    """[m] std of the grasp position, the prior on every T_B,k."""
    articulation_sigma_rot: float = 1e-3
    """[rad] std of the articulation factor's rotation residual."""
    articulation_sigma_trans: float = 1e-3
    """[m] std of the articulation factor's translation residual."""
    min_axis_distance: float = 0.12
    """[m] a revolute axis stays at least this far from the grasp point (the operator clicks a handle, not a
    hinge); a nearly hard one-sided prior."""
    force_sigma: float = 1e-3
    """[sine of an angle] std of the force residual; nearly hard so one reading beats hundreds of points."""
    gauge_prior_sigma: float = 10.0
    """[rad] std of weak priors on the axis directions that keep marginals defined before the data constrain
    them (a zero-mean tangent error on the sphere never exceeds pi, so this barely biases the estimate)."""
    flow_log_scale_sigma: float = 0.25
    """[1] std of the zero-mean prior on the log of the common scale of the flow magnitudes (see factors)."""
    affordance_theta: float = factors.AFFORDANCE_THETA
    """[rad or m] articulation step of the flow labels."""
    revolute_significance: float = 1e-4
    """F-test level: revolute must beat prismatic at this significance to be chosen."""
    revolute_min_relative_gain: float = 0.3
    """Revolute must also lower the prismatic cost by at least this fraction."""
    revolute_min_cost_gain: float = 25.0
    """[chi^2 units] ... and by at least this much in absolute terms (guards noise-free data)."""
    prismatic_omega_threshold: float = screw.PRISMATIC_OMEGA_THRESHOLD
    """The paper's check on the unit-norm twist: |omega| below this is prismatic."""
    relinearize_threshold: float = 0.01
    """iSAM2 relinearisation threshold on the tangent-space change of a variable."""
    screw_relinearize_threshold: float = 0.02
    """iSAM2 relinearisation threshold of the screw variables [rad or m] (see _relinearize_thresholds)."""
    relinearize_skip: int = 5
    """iSAM2 checks for variables to relinearise every this many updates (measured: 1.4 ms against 2.0 ms per
    update at K = 200 for 5 against 1, the same axis error)."""
    reject_cost_ratio: float = 100.0
    """A hypothesis whose cost is this many times the other's pauses its incremental updates (see _is_paused)."""
    paused_catch_up_every: int = 5
    """A paused hypothesis still runs its incremental update at every this many solves."""
    max_iterations: int = 30
    """Levenberg-Marquardt iterations per batch solve and start (from the starts given, 1-5 are typical)."""
    numpy_batch: bool = True
    """Batch solves with at least ``numpy_batch_min_measurements`` kinematic measurements run GTSAM's
    Levenberg-Marquardt in numpy with the K kinematic blocks eliminated (pipeline.estimation.batch; measured 8-13x
    faster at K = 100, the same solution to 1e-6); False: GTSAM's optimizer on the whole graph always, the
    reference the tests compare it to."""
    numpy_batch_min_measurements: int = 12
    """Below this many kinematic measurements GTSAM's optimizer is faster (its cost grows with K, the numpy
    solver's fixed overhead does not: measured equal near K = 10, 2.8x apart at K = 16 in the numpy's favour)."""
    band_effective_points: float = 5.0
    """[1] independent points one flow prediction counts as in the calibrated band (pipeline.estimation.band): its
    N points' information there is scaled by this / N. The estimate itself counts every point."""
    band_direction_floor: float = 0.005
    """[rad] std the calibrated band adds to the axis or sliding direction: what the rigid-grasp, ideal-joint model
    misses (the end of successful trials: 0.05-0.4 deg axis errors)."""
    band_point_floor: float = 0.003
    """[m] std the calibrated band adds to a revolute axis point, per axis."""
    band_grasp_slack: float = 5e-4
    """[m] std of the hand's sideways drift from the part's path: the compliant grasp lets the hand wander about
    1 mm off it (measured on the cabinet's sliding door: the hand's travel direction is 0.02-0.14 rad off the
    true one after 5 mm, 0.05-0.09 after 10 mm, 0.01 after 100 mm, i.e. 0.6-1.2 mm sideways at every distance).
    The band adds ``band_grasp_slack / travel`` [rad] to the direction once the hand has moved (capped at
    ``band_slack_cap``): kinematics cannot tell the direction better than that, however many there are."""
    band_slack_cap: float = 0.3
    """[rad] the grasp-slack term's std at the smallest travel (below 1.7 mm at the default slack)."""
    band_kinematic_std_factor: float = 10.0
    """When the band weighs the joint types, a kinematic residual's std is this many times the graph's: the grasp
    is compliant, and a hand pulled along a wrong estimate turns against the part by about 1 deg a measurement
    (measured at the first degree of motion of the cabinet's drawer), where the graph allows 0.1 deg."""
    band_force_sigma: float = 0.1
    """[sine of an angle] std of the force residual when the band weighs the joint types (friction turns the
    reaction force by several degrees; the graph's ``force_sigma`` is nearly hard by design)."""
    band_rival_tolerance: float = 1e-3
    """The rival hypothesis' band is recomputed when its twist moved this much (GTSAM order), its factors doubled or
    a prediction came in; else the last one is used (a rival's marginals cost as much as the estimate's)."""
    band_min_weight: float = 1e-6
    """The losing hypothesis enters the band only above this posterior weight (below it its marginals are not
    computed: the decided case costs nothing extra)."""

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if isinstance(value, float) and not (math.isfinite(value) and value > 0):
                raise ValueError(f"EstimatorConfig.{name} must be a positive finite number, got {value}")


@dataclass(frozen=True)
class ArticulationEstimate:
    """One solve's result. Twist in frame B (the grasp frame at theta = 0), the paper's order (v, omega)."""

    twist: np.ndarray
    """(6,) xi = (v, omega), normalised: |omega| = 1 [rad] for revolute, omega = 0 and |v| = 1 for prismatic."""
    twist_std: np.ndarray
    """(6,) one-sigma marginal std of the twist components, from GTSAM marginals."""
    twist_covariance: np.ndarray
    """(6, 6) marginal covariance of the twist, order (v, omega)."""
    joint_type: screw.JointType
    axis_direction_world: np.ndarray
    """(3,) unit: rotation axis (revolute; positive theta opens) or opening direction (prismatic)."""
    axis_point_world: np.ndarray
    """(3,) [m] point of a revolute axis closest to the grasp point; the grasp point for prismatic joints."""
    theta: np.ndarray
    """(K,) [rad or m] configuration at each kinematic measurement, in the order they were added."""
    T_world_base: np.ndarray
    """(4, 4) the grasp frame B at theta = 0 the twist is expressed in."""
    hypothesis_costs: dict[str, float] = field(default_factory=dict)
    """Chi-square cost of the best solution under each joint-type hypothesis."""
    band_covariance: np.ndarray | None = None
    """(6, 6) the calibrated band's covariance about ``twist`` (pipeline.estimation.band): the marginal widened for
    correlated flow points, model error and the other joint type. The 3 sigma the operator sees. None: the
    marginal (``twist_covariance``)."""
    band_std: np.ndarray | None = field(init=False, default=None)
    """(6,) one-sigma std of the calibrated band, per component."""

    def __post_init__(self) -> None:
        if self.band_covariance is None:
            object.__setattr__(self, "band_covariance", np.asarray(self.twist_covariance))
        object.__setattr__(self, "band_std", np.sqrt(np.clip(np.diag(self.band_covariance), 0, None)))

    def velocity_world(self, points_world: np.ndarray) -> np.ndarray:
        """Unit direction (M, 3) of the opening motion at world points (M, 3); zero on a revolute axis."""
        points_world = _check_points(points_world, "points_world")
        R = self.T_world_base[:3, :3]
        points_B = (points_world - self.T_world_base[:3, 3]) @ R
        u = screw.velocity_at(self.twist, points_B) @ R.T
        norm = np.linalg.norm(u, axis=1, keepdims=True)
        return np.divide(u, norm, out=np.zeros_like(u), where=norm > 1e-12)

    def T_world_part(self, theta: float) -> np.ndarray:
        """(4, 4) predicted pose of the grasped part after a motion ``theta`` from the grasp: T_W_B exp(xi theta)."""
        return self.T_world_base @ screw.exp(self.twist, theta)


def _check_points(x: np.ndarray, name: str, n: int | None = None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got {x.shape}")
    if n is not None and len(x) != n:
        raise ValueError(f"{name} has {len(x)} rows but points_world has {n}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or inf (rows {np.flatnonzero(~np.isfinite(x).all(1))[:10]})")
    return x


def _check_vector3(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be a finite (3,) vector, got {x!r}")
    return x


@dataclass(frozen=True)
class _Force:
    direction_B: np.ndarray  # (3,) unit reaction force direction in B
    contact_B: np.ndarray  # (3,) [m] contact point in B
    one_sided: bool


class _Hypothesis:
    """The factor graph of one joint-type hypothesis, its iSAM2 solver and its current solution."""

    def __init__(self, model: factors.ScrewModel, config: EstimatorConfig) -> None:
        self.model = model
        self.joint_type = model.joint_type
        self.config = config
        self.graph = gtsam.NonlinearFactorGraph()
        self.screw_graph = gtsam.NonlinearFactorGraph()  # the factors on the screw variables and C(0) only
        self.num_block_factors = 0  # the others: the kinematic blocks' factors, 3 per measurement
        self._screw_keys = set(model.keys) | {_FLOW_SCALE}
        self._flow_scale_in_graph = False
        self.pending_graph = gtsam.NonlinearFactorGraph()
        self.pending_values = gtsam.Values()
        self.add(model.prior_factors(config.gauge_prior_sigma))
        self.pending_graph = gtsam.NonlinearFactorGraph()
        self.isam: gtsam.ISAM2 | None = None  # built lazily from the batch solution
        # all variables; after iSAM2 updates only read on demand (solution()); None after a numpy batch, whose
        # solution (self._batch) is turned into Values only when asked for
        self._solution: gtsam.Values | None = gtsam.Values()
        self._solution_stale = False
        self._batch: tuple[batch.BatchProblem, batch.BatchState] | None = None  # the numpy batch's solution
        self.screw_values = gtsam.Values()  # the screw variables and the flow scale at the current solution
        self.xi: np.ndarray | None = None  # (6,) GTSAM order
        self.kinematic_cost_cache: tuple[np.ndarray, int, float] | None = None  # (xi, K, cost), see _profile_cost
        self.band_cache: tuple | None = None  # its band as the rival, see ArticulationEstimator._band
        self.vision_force_cache: tuple | None = None  # see ArticulationEstimator._vision_force_parts
        self.mirror_ruled_out: tuple[int, int] | None = None  # (predictions, forces) when the mirror fell out
        self.mirror_cost_cache: tuple[np.ndarray, int, float] | None = None  # see _mirror_kinematic_cost

    def project(self, xi: np.ndarray) -> np.ndarray | None:
        """Nearest twist (GTSAM order) this hypothesis can represent, or None if it has no such part."""
        return self.model.project(xi)

    def add(self, factor_list: list, new_values: gtsam.Values | None = None) -> None:
        for fac in factor_list:
            self.graph.add(fac)
            self.pending_graph.add(fac)
            keys = set(fac.keys())
            if keys <= self._screw_keys:
                self.screw_graph.add(fac)
                self._flow_scale_in_graph |= _FLOW_SCALE in keys
            else:
                self.num_block_factors += 1
        if new_values is not None:
            self.pending_values.insert(new_values)

    def batch_solve(
        self,
        candidates: list[tuple[np.ndarray, float]],
        base_values: Callable[[], gtsam.Values],
        thetas_for: Callable[[np.ndarray], np.ndarray],
        rival_error: float | None = None,
        kinematics: batch.KinematicData | None = None,
    ) -> float:
        """LM from each candidate (xi in GTSAM order, log flow scale) on the whole graph; keep the lowest error
        and return it (GTSAM error, chi^2 / 2).

        ``rival_error`` is the simpler hypothesis' batch error: a start still above it after three iterations
        is stopped, since it can no longer win by the margin model selection asks (a hinge fitted to a slide
        otherwise crawls toward an infinitely far axis for dozens of iterations). iSAM2 is (re)built from the
        solution at the next incremental update, so a batch no kinematic measurement follows costs no iSAM2 work.

        ``base_values()`` gives the A(k), B(k) (and C(0)) starting values for GTSAM's optimizer. With
        ``kinematics`` (the K measurements behind the graph's kinematic blocks) and ``config.numpy_batch``, the
        same Levenberg-Marquardt runs in numpy with the blocks eliminated (pipeline.estimation.batch), when the
        graph holds nothing else than those blocks and factors on the screw variables.
        """
        if self._numpy_batch_applies(kinematics):
            best_error, best = self._numpy_batch(candidates, thetas_for, rival_error, kinematics)
            self._solution, self._batch = None, best
            screw = best[1].screw
        else:
            best_error, best = self._gtsam_batch(candidates, base_values(), thetas_for, rival_error)
            self._solution, self._batch = best, None
            screw = best
        self.isam = None
        self.pending_graph = gtsam.NonlinearFactorGraph()
        self.pending_values = gtsam.Values()
        self._solution_stale = False
        self._set_screw(lambda key: _value_of(screw, key))
        return best_error

    def _numpy_batch_applies(self, kinematics: batch.KinematicData | None) -> bool:
        """True if the graph is exactly the screw factors and the kinematic blocks of ``kinematics``."""
        return (
            self.config.numpy_batch
            and kinematics is not None
            and kinematics.size >= self.config.numpy_batch_min_measurements
            and self.num_block_factors == 3 * kinematics.size
            and self.screw_graph.size() + self.num_block_factors == self.graph.size()
        )

    def _run_lm(self, optimizer, rival_error: float | None) -> float:
        """Iterate a Levenberg-Marquardt optimizer (GTSAM's or batch.LevenbergMarquardt) until a step gains
        less than 1 unit of chi^2 or 0.1 %, it has lost to ``rival_error`` (see batch_solve) or it ran
        ``max_iterations``; returns its final error."""
        error = optimizer.error()
        for iteration in range(self.config.max_iterations):
            try:
                optimizer.iterate()
            except ValueError:  # GTSAM: "Unit3::localCoordinates derivative at antipode" -- a step that
                break  # flips an axis onto its opposite; this start ends where it was (its last values)
            gain, error = error - optimizer.error(), optimizer.error()
            if gain < max(0.5, 1e-3 * error) or (rival_error is not None and iteration >= 2 and error > rival_error):
                break
        return error

    def _gtsam_batch(self, candidates, base_values: gtsam.Values, thetas_for, rival_error):
        """batch_solve with GTSAM's optimizer on the whole graph: (best error, its Values)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setlambdaUpperBound(_LAMBDA_UPPER_BOUND)
        params.setDiagonalDamping(True)
        best_error, best = math.inf, None
        for xi0, log_scale in candidates:
            values = gtsam.Values(base_values)
            self.model.insert(values, xi0)
            if values.exists(_FLOW_SCALE):
                values.update(_FLOW_SCALE, np.array([log_scale]))
            for k, th in enumerate(thetas_for(xi0)):
                values.insert(Q(k), np.array([th]))
            optimizer = gtsam.LevenbergMarquardtOptimizer(self.graph, values, params)
            error = self._run_lm(optimizer, rival_error)
            if error < best_error:
                best_error, best = error, optimizer.values()
        return best_error, best

    def _numpy_batch(self, candidates, thetas_for, rival_error, kinematics: batch.KinematicData):
        """batch_solve with batch.LevenbergMarquardt: (best error, (its problem, its state))."""
        keys = list(self.model.keys) + ([_FLOW_SCALE] if self._flow_scale_in_graph else [])
        problem = batch.BatchProblem(self.model, gtsam.NonlinearFactorGraph(self.screw_graph), keys, kinematics)
        params = batch.LMParams(lambda_upper_bound=_LAMBDA_UPPER_BOUND)
        T_world_B = np.broadcast_to(kinematics.T_world_B, kinematics.T_world_A.shape)
        best_error, best = math.inf, None
        for xi0, log_scale in candidates:
            screw = gtsam.Values()
            self.model.insert(screw, xi0)
            if self._flow_scale_in_graph:
                screw.insert(_FLOW_SCALE, np.array([log_scale]))
            start = batch.BatchState(screw, np.asarray(thetas_for(xi0), float), kinematics.T_world_A, T_world_B)
            optimizer = batch.LevenbergMarquardt(problem, start, params)
            error = self._run_lm(optimizer, rival_error)
            if error < best_error:
                best_error, best = error, (problem, optimizer.values())
        return best_error, best

    def incremental_update(self) -> None:
        """Push pending factors to iSAM2; one more Gauss-Newton step if the screw still moved."""
        if self.isam is None:  # first update after a batch: seed iSAM2 with the whole graph
            isam_params = gtsam.ISAM2Params()
            isam_params.setRelinearizeThreshold(_relinearize_thresholds(self.config))
            isam_params.relinearizeSkip = self.config.relinearize_skip
            self.isam = gtsam.ISAM2(isam_params)
            values = gtsam.Values(self.solution())
            values.insert(self.pending_values)
            self.isam.update(self.graph, values)
        else:
            self.isam.update(self.pending_graph, self.pending_values)
        self.pending_graph = gtsam.NonlinearFactorGraph()
        self.pending_values = gtsam.Values()
        self._batch = None
        previous = self.xi
        self._read_screw_from_isam()
        if previous is not None and np.linalg.norm(self.xi - previous) > 1e-3:
            self.isam.update()
            self._read_screw_from_isam()
        self._solution_stale = True

    def _read_screw_from_isam(self) -> None:
        """Current estimate of the screw variables only: linearisation point + delta, no full back-substitution
        (calculateEstimate() of all 4K variables costs more than the rest of an update)."""
        lin, delta = self.isam.getLinearizationPoint(), self.isam.getDelta()
        self._set_screw(lambda key: _retract(lin, delta, key))

    def _set_screw(self, value_of) -> None:
        self.screw_values = gtsam.Values()
        keys = list(self.model.keys) + ([_FLOW_SCALE] if self._has_flow_scale() else [])
        for key in keys:
            self.screw_values.insert(key, value_of(key))
        self.xi = self.model.twist(self.screw_values)[0]

    def _has_flow_scale(self) -> bool:
        return (
            (self._solution is not None and self._solution.exists(_FLOW_SCALE))
            or (self._batch is not None and self._batch[1].screw.exists(_FLOW_SCALE))
            or self.pending_values.exists(_FLOW_SCALE)
            or (self.isam is not None and self.isam.valueExists(_FLOW_SCALE))
        )

    def solution(self) -> gtsam.Values:
        """All variables at the current solution."""
        if self._solution_stale:
            self._solution, self._solution_stale = self.isam.calculateEstimate(), False
        if self._solution is None:  # the numpy batch's solution, as Values at last
            state = self._batch[1]
            K = len(state.theta)
            self._solution = state.to_values(
                [A(k) for k in range(K)], [B(k) for k in range(K)], [Q(k) for k in range(K)]
            )
        return self._solution

    def theta(self) -> np.ndarray:
        """(K,) configurations theta_k at the current solution."""
        if not self._solution_stale and self._batch is not None:
            return self._batch[1].theta.copy()
        return np.asarray(gtsam.utilities.extractVectors(self.solution(), "q")).reshape(-1)

    def flow_scale(self) -> float:
        """The fitted common scale of the flow magnitudes (1 = as predicted, and before any vision is solved)."""
        if not self.screw_values.exists(_FLOW_SCALE):
            return 1.0
        return math.exp(self.screw_values.atVector(_FLOW_SCALE)[0])

    def covariance(self) -> np.ndarray:
        """(6, 6) marginal covariance of xi in GTSAM order at the current solution: the joint marginal of the
        screw variables pushed through d xi / d variables (rank 4 for revolute, 2 for prismatic)."""
        cov, J = self.screw_marginal()
        return J @ cov @ J.T

    def screw_marginal(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint marginal covariance (n, n) of the screw variables (tangent coordinates, key order) and
        d xi / d variables (6, n), GTSAM order.

        If GTSAM finds the system too ill-conditioned to factorise (a direction only the weak priors fix, next
        to a nearly hard force factor), the marginals are taken with a unit prior on each screw variable added:
        an undetermined direction then reports a std of ~1 [rad or m], which reads as "unknown" all the same.
        """
        keys = gtsam.KeyVector(list(self.model.keys))
        J = np.hstack(self.model.twist(self.screw_values)[1])
        if self.isam is None and self._batch is not None:
            cov = self._batch[0].screw_marginal(self._batch[1])
            if cov is not None:
                return cov, J
        try:
            if self.isam is not None:
                cov = self.isam.jointMarginalCovariance(keys).fullMatrix()
            else:
                cov = gtsam.Marginals(self._solved_graph(), self.solution()).jointMarginalCovariance(keys).fullMatrix()
        except RuntimeError:
            graph = self._solved_graph()
            for key, Jk in zip(self.model.keys, self.model.twist(self.screw_values)[1], strict=True):
                graph.add(_unit_prior(key, self.screw_values, Jk.shape[1]))
            cov = gtsam.Marginals(graph, self.solution()).jointMarginalCovariance(keys).fullMatrix()
        return np.asarray(cov), J

    def _solved_graph(self) -> gtsam.NonlinearFactorGraph:
        """The factors the current solution was solved with: all but the pending ones (a paused hypothesis has
        measurements its solution has not taken in yet), as a copy."""
        solved = self.graph.size() - self.pending_graph.size()
        graph = gtsam.NonlinearFactorGraph()
        for i in range(solved):
            graph.add(self.graph.at(i))
        return graph

    def vision_information(self, affordances: list[factors.AffordanceData]) -> list[np.ndarray]:
        """Per affordance factor, its information J^T J (n + 1, n + 1) on the screw variables and the log flow
        scale: at the factor's latest linearisation in this graph (the one its marginals were taken at), else at
        the current solution."""
        out = []
        for data in affordances:
            info = data.information(self.joint_type)
            if info is None:
                xi, J_model = self.model.twist(self.screw_values)
                scale = self.flow_scale()
                _, J = data.residual_and_jacobian(xi, scale, np.hstack(J_model))
                J[:, -1] *= scale  # d scale / d log scale, as in factors.affordance_factor
                info = J.T @ J
            out.append(info)
        return out


def _relinearize_thresholds(config: EstimatorConfig) -> gtsam.ISAM2ThresholdMap:
    """Per-variable-type relinearisation thresholds. Every articulation factor touches the screw, so each time
    the screw is relinearised all K of them are; a looser threshold there keeps an update near O(1)."""
    thresholds = gtsam.ISAM2ThresholdMap()
    for char, dim in (("a", 6), ("b", 6), ("q", 1)):
        thresholds.insert((char, np.full(dim, config.relinearize_threshold)))
    for char, dim in (("w", 2), ("v", 2), ("p", 3), ("c", 1)):
        thresholds.insert((char, np.full(dim, config.screw_relinearize_threshold)))
    return thresholds


def _value_of(values: gtsam.Values, key: int):
    """The value at ``key`` as the type its symbol character stands for (w, v: Unit3; p: Point3; else vector)."""
    char = chr(gtsam.Symbol(key).chr())
    if char in "wv":
        return values.atUnit3(key)
    return values.atPoint3(key) if char == "p" else values.atVector(key)


def _retract(lin: gtsam.Values, delta: gtsam.VectorValues, key: int):
    """iSAM2's current estimate of one variable: its linearisation point retracted by its delta."""
    value = _value_of(lin, key)
    step = delta.at(key)
    return value.retract(step) if isinstance(value, gtsam.Unit3) else value + step


def _unit_prior(key: int, values: gtsam.Values, dim: int):
    """A prior with unit std at the current value of a screw variable (a Unit3 if dim is 2, else a Point3)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(dim, 1.0)
    if dim == 2:
        return gtsam.PriorFactorUnit3(key, values.atUnit3(key), noise)
    return gtsam.PriorFactorPoint3(key, values.atPoint3(key), noise)


class ArticulationEstimator:
    """Factor-graph estimate of one joint from vision (affordance), force and kinematics, updated online.

    ``T_world_base`` (4, 4) is the grasp frame B at theta = 0: the clicked grasp point with the grasp
    orientation. The twist is estimated in B. Bad input raises ``ValueError`` and leaves the graph unchanged.
    """

    def __init__(
        self,
        T_world_base: np.ndarray,
        config: EstimatorConfig | None = None,
        initial_twist: np.ndarray | None = None,
    ) -> None:
        """``initial_twist`` (6,) ``(v, omega)`` in B is an optional extra starting point for the solver."""
        self.config = config if config is not None else EstimatorConfig()
        self.T_world_base = screw.check_rigid_transform(T_world_base, "T_world_base")
        self._T_base_world = screw.inverse_transform(self.T_world_base)
        self._initial_twist = None
        if initial_twist is not None:
            xi = np.asarray(initial_twist, dtype=np.float64)
            if xi.shape != (6,) or not np.all(np.isfinite(xi)) or not xi.any():
                raise ValueError(f"initial_twist must be a finite nonzero (6,) vector (v, omega), got {xi!r}")
            self._initial_twist = screw.to_gtsam_order(xi)
        self._hypotheses = {
            m.joint_type: _Hypothesis(m, self.config)
            for m in (factors.RevoluteModel(self.config.min_axis_distance), factors.PrismaticModel())
        }
        self._affordances: list[factors.AffordanceData] = []
        self._affordance_guesses: list[np.ndarray] = []  # initial twists fitted to the flow, GTSAM order
        self._rival_guesses: list[np.ndarray] = []  # ... and to each rival flow hypothesis
        self._forces: list[_Force] = []
        self._T_world_ee: list[np.ndarray] = []
        self._log_B_A = np.zeros((0, 6))  # (K, 6) Log(T_B^-1 T_A,k), GTSAM order
        self._T_base_ee = np.zeros((0, 4, 4))  # T_B^-1 T_A,k, first K rows in use
        self._travel = 0.0  # [m] the hand's largest distance from the grasp frame B so far (the band's slack term)
        self._needs_batch = True  # vision or force arrived: re-solve both hypotheses from several guesses
        self._check_basin = False  # K reached a power of two: re-solve a hypothesis the kinematics' guess beats
        self._estimate: ArticulationEstimate | None = None
        self._skipped_updates: dict[str, int] = {}  # per hypothesis: solves since its last update while paused
        self._scoring = _Scoring(self)  # the profile costs and the calibrated band

    # ------------------------------------------------------------------------------------------- measurements
    @property
    def num_kinematic(self) -> int:
        """Number of kinematic measurements added so far."""
        return len(self._T_world_ee)

    def add_affordance(self, points_world: np.ndarray, flow_world: np.ndarray, flow_std_world: np.ndarray,
                       rival_flows_world: np.ndarray | None = None) -> None:  # fmt: skip
        """Add the network's flow prediction: points (N, 3) [m] on the moving part, their flow (N, 3) [m]
        (displacement for theta = 0.05 of the unit twist, opening direction) and its std (N, 3) [m] per world
        axis, all > 0. All N points form one stacked factor. ``rival_flows_world`` (R, N, 3) [m]: other hypotheses
        of the flow on the same points (the network's other modes, which the std already covers): not factors, but
        starts of the batch solve, so a rival motion the measurements favour is found from its own basin."""
        points_world = _check_points(points_world, "points_world")
        flow_world = _check_points(flow_world, "flow_world", len(points_world))
        std = _check_points(flow_std_world, "flow_std_world", len(points_world))
        if np.any(std <= 0):
            raise ValueError(f"flow_std_world must be > 0 everywhere; its minimum is {std.min()}")
        rivals = (
            np.zeros((0, len(points_world), 3))
            if rival_flows_world is None
            else np.asarray(rival_flows_world, dtype=np.float64)
        )
        if rivals.ndim != 3 or rivals.shape[1:] != points_world.shape or not np.all(np.isfinite(rivals)):
            raise ValueError(f"rival_flows_world must be finite (R, {len(points_world)}, 3), got {rivals.shape}")
        data = factors.AffordanceData.from_world(
            self.T_world_base, points_world, flow_world, std, self.config.affordance_theta
        )
        for rival in rivals:
            rival_data = factors.AffordanceData.from_world(
                self.T_world_base, points_world, rival, std, self.config.affordance_theta
            )
            self._rival_guesses.extend(_affordance_guesses([rival_data]))
        for hyp in self._hypotheses.values():
            new = [factors.affordance_factor(hyp.model, _FLOW_SCALE, data)]
            values = None
            if not self._affordances:  # the first point cloud brings the flow scale variable and its prior
                noise = gtsam.noiseModel.Isotropic.Sigma(1, self.config.flow_log_scale_sigma)
                new.append(gtsam.PriorFactorVector(_FLOW_SCALE, np.zeros(1), noise))
                values = gtsam.Values()
                values.insert(_FLOW_SCALE, np.zeros(1))
            hyp.add(new, values)
        self._affordances.append(data)
        self._affordance_guesses = _affordance_guesses(self._affordances)
        self._needs_batch = True

    def add_force(
        self, force_world: np.ndarray, contact_point_world: np.ndarray | None = None, one_sided: bool = False
    ) -> None:
        """Add a reaction force (3,) [N] measured at the grasp while the part did not move.

        The reaction force is what the part exerts on the hand: pulling the part along d gives F ~ -d.
        ``contact_point_world`` (3,) [m] defaults to the latest end-effector position (the grasp point B before
        any kinematic measurement). ``one_sided=True`` records only "the part cannot move along -F" (the part
        was pushed one way only); the default is the paper's plane constraint "the motion is perpendicular to F".
        """
        force_world = _check_vector3(force_world, "force_world")
        norm = np.linalg.norm(force_world)
        if norm < 1e-9:
            raise ValueError("force_world is zero: a force factor needs a reaction force with a direction")
        if contact_point_world is None:
            T = self._T_world_ee[-1] if self._T_world_ee else self.T_world_base
            contact_point_world = T[:3, 3]
        contact_world = _check_vector3(contact_point_world, "contact_point_world")
        R_BW, t_BW = self._T_base_world[:3, :3], self._T_base_world[:3, 3]
        force = _Force(R_BW @ (force_world / norm), R_BW @ contact_world + t_BW, bool(one_sided))
        self._forces.append(force)
        for hyp in self._hypotheses.values():
            hyp.add(
                [
                    factors.force_factor(
                        hyp.model, force.direction_B, force.contact_B, self.config.force_sigma, one_sided
                    )
                ]
            )
        self._needs_batch = True

    def add_kinematic(self, T_world_ee: np.ndarray) -> None:
        """Add the end-effector pose (4, 4) from forward kinematics; under a rigid grasp it is the part frame A."""
        T_world_ee = screw.check_rigid_transform(T_world_ee, "T_world_ee")
        k = len(self._T_world_ee)
        c = self.config
        T_base_ee = self._T_base_world @ T_world_ee
        log_B_A = gtsam.Pose3.Logmap(gtsam.Pose3(T_base_ee))  # GTSAM order
        priors = [
            factors.kinematic_factor(A(k), T_world_ee, c.kinematic_sigma_rot, c.kinematic_sigma_trans),
            factors.kinematic_factor(B(k), self.T_world_base, c.grasp_sigma_rot, c.grasp_sigma_trans),
        ]
        for hyp in self._hypotheses.values():
            art = factors.articulation_factor(
                hyp.model, Q(k), A(k), B(k), c.articulation_sigma_rot, c.articulation_sigma_trans
            )
            values = gtsam.Values()
            values.insert(A(k), gtsam.Pose3(T_world_ee))
            values.insert(B(k), gtsam.Pose3(self.T_world_base))
            values.insert(Q(k), np.array([_project_theta(log_B_A, hyp.xi)]))
            hyp.add([*priors, art], values)
        self._T_world_ee.append(T_world_ee)
        self._log_B_A = np.vstack([self._log_B_A, log_B_A])
        if k == len(self._T_base_ee):  # grow the (K, 4, 4) buffer of T_B^-1 T_A,k geometrically
            self._T_base_ee = np.concatenate([self._T_base_ee, np.zeros((max(k, 8), 4, 4))])
        self._T_base_ee[k] = T_base_ee
        self._travel = max(self._travel, float(np.linalg.norm(T_base_ee[:3, 3])))
        if k + 1 >= 2 and (k + 1) & k == 0:  # K reached a power of two: check the basin at the next solve
            self._check_basin = True

    # ------------------------------------------------------------------------------------------- solving
    def solve(self) -> ArticulationEstimate:
        """Optimise both joint-type hypotheses and return the selected estimate with its marginals."""
        if not self._affordances and not self._T_world_ee:
            raise RuntimeError("nothing to estimate from: call add_affordance or add_kinematic before solve")
        to_batch = list(self._hypotheses) if self._needs_batch else []
        if self._check_basin and not to_batch:
            to_batch = [name for name, hyp in self._hypotheses.items() if self._kinematic_guess_is_better(hyp)]
        self._check_basin = False
        for name, hyp in self._hypotheses.items():
            if name in to_batch or hyp.pending_graph.size() == 0 or self._is_paused(name):
                continue
            try:
                hyp.incremental_update()
            except RuntimeError:  # iSAM2 found the system ill-conditioned: Levenberg-Marquardt is damped
                to_batch.append(name)
        if to_batch:
            base, shared, kinematics = self._base_values_once(), self._shared_guesses(), self._kinematic_data()
            rival = None
            for name in sorted(to_batch, key=lambda n: n != "prismatic"):  # the simpler model first
                hyp = self._hypotheses[name]
                error = hyp.batch_solve(self._candidates(hyp, shared), base, self._thetas_for, rival, kinematics)
                rival = error if name == "prismatic" else None
        self._needs_batch = False
        chosen, costs = self._choose()
        hyp = self._hypotheses[chosen]
        if hyp.pending_graph.size() > 0:  # the winner was paused while losing: bring it up to date first
            try:
                hyp.incremental_update()
            except RuntimeError:
                hyp.batch_solve(
                    self._candidates(hyp, self._shared_guesses()),
                    self._base_values,
                    self._thetas_for,
                    kinematics=self._kinematic_data(),
                )
            chosen, costs = self._choose()
        self._estimate = self._make_estimate(self._hypotheses[chosen], costs)
        return self._estimate

    def _kinematic_guess_is_better(self, hyp: _Hypothesis) -> bool:
        """True if the rank-1 fit to the kinematics, projected onto the hypothesis, already has a lower cost than
        the hypothesis' current solution: a sign that iSAM2 sits in the wrong basin (say, of a wrong vision
        prior) and a batch solve should restart from that guess."""
        if hyp.xi is None or not len(self._log_B_A) or np.abs(self._log_B_A).max() < 1e-9:
            return False
        guess = hyp.project(_kinematic_guess(self._log_B_A))
        if guess is None:
            return False
        return self._scoring.profile_cost_at(guess, hyp) < self._scoring.profile_cost(hyp)

    def _is_paused(self, name: str) -> bool:
        """True if this hypothesis may skip its incremental update at this solve.

        A hypothesis pauses while the last solve found it clearly losing: its cost 100 times the other's, or, for
        the revolute model (which can mimic any slide with a far axis), a cost above the prismatic one -- it
        does not even fit as well as the simpler model, as when vision says "slide". An ill-fitting screw drifts
        with every measurement, and each drift relinearises all K articulation factors; pausing keeps an update
        at one hypothesis' cost. A paused hypothesis still catches up every few solves (and at every batch), so
        a hinge that only shows itself after some motion is picked up within a few measurements.
        """
        if self._estimate is None:
            return False
        costs = self._estimate.hypothesis_costs
        other = costs["prismatic" if name == "revolute" else "revolute"]
        losing = costs[name] > self.config.reject_cost_ratio * max(other, 1.0)
        losing |= name == "revolute" and costs["revolute"] > costs["prismatic"]
        skipped = self._skipped_updates.get(name, 0)
        if not losing or skipped + 1 >= self.config.paused_catch_up_every:
            self._skipped_updates[name] = 0
            return False
        self._skipped_updates[name] = skipped + 1
        return True

    def _base_values_once(self) -> Callable[[], gtsam.Values]:
        """_base_values, built at the first call only (a numpy batch needs none; both hypotheses share one)."""
        cache: list[gtsam.Values] = []

        def values() -> gtsam.Values:
            if not cache:
                cache.append(self._base_values())
            return cache[0]

        return values

    def _kinematic_data(self) -> batch.KinematicData:
        """The kinematic measurements and the noise of their factors, for the numpy batch."""
        c = self.config
        sigmas = lambda rot, trans: np.array([rot] * 3 + [trans] * 3)  # noqa: E731  GTSAM order
        return batch.KinematicData(
            T_world_A=np.array(self._T_world_ee, dtype=np.float64).reshape(-1, 4, 4),
            T_world_B=self.T_world_base,
            sigma_A=sigmas(c.kinematic_sigma_rot, c.kinematic_sigma_trans),
            sigma_B=sigmas(c.grasp_sigma_rot, c.grasp_sigma_trans),
            sigma_articulation=sigmas(c.articulation_sigma_rot, c.articulation_sigma_trans),
        )

    def _base_values(self) -> gtsam.Values:
        values = gtsam.Values()
        if self._affordances:
            values.insert(_FLOW_SCALE, np.zeros(1))
        for k, T in enumerate(self._T_world_ee):
            values.insert(A(k), gtsam.Pose3(T))
            values.insert(B(k), gtsam.Pose3(self.T_world_base))
        return values

    def _thetas_for(self, xi: np.ndarray) -> np.ndarray:
        """(K,) least-squares theta_k with Log(T_B^-1 T_A,k) ~ theta_k xi, for a twist in GTSAM order."""
        return self._log_B_A @ xi / max(float(xi @ xi), 1e-12)

    def _shared_guesses(self) -> list[np.ndarray]:
        """Initial twists (GTSAM order) from the measurements, for both hypotheses."""
        raw = [] if self._initial_twist is None else [self._initial_twist]
        if self._affordances:
            raw.extend(self._affordance_guesses)
            raw.extend(self._rival_guesses)
        if len(self._log_B_A) and np.abs(self._log_B_A).max() > 1e-9:
            raw.append(_kinematic_guess(self._log_B_A))
        return raw

    def _candidates(self, hyp: _Hypothesis, shared: list[np.ndarray]) -> list[tuple[np.ndarray, float]]:
        """Starting points ``(xi, log flow scale)`` of a batch solve: the current solution and the shared guesses,
        each also projected onto every force plane, then onto the hypothesis; near-duplicates removed.

        The guesses keep their magnitude until projected: with vision in the graph, the ratio of the grasp point's
        speed before and after projection is the flow scale the guess implies, and starting there saves
        iterations.
        """
        raw = [] if hyp.xi is None else [hyp.xi * hyp.flow_scale()]
        raw += shared
        for f in self._forces:
            raw.extend([guess for xi in list(raw) for guess in _force_guesses(xi, f)])
        out: list[tuple[np.ndarray, float]] = []
        for xi in raw:
            p = hyp.project(xi)
            if p is None or any(np.linalg.norm(p - q) < 1e-3 for q, _ in out):
                continue
            grasp_speed = np.linalg.norm(p[3:])  # speed of the grasp point under the projected twist
            magnitude = np.linalg.norm(xi[3:]) / grasp_speed if grasp_speed > 1e-6 else np.linalg.norm(xi[:3])
            log_scale = float(np.clip(np.log(max(magnitude, 1e-12)), -3, 3)) if self._affordances else 0.0
            out.append((p, log_scale))
        if not out:  # nothing informative yet: any unit twist will do, the weak prior keeps marginals defined
            out.append((hyp.project(np.array([0.0, 0, 1, 1, 0, 0])), 0.0))
        return out

    def _prefer_revolute(self, cost_rev: float, cost_pri: float) -> bool:
        c = self.config
        gain = cost_pri - cost_rev
        if gain <= max(c.revolute_min_relative_gain * cost_pri, c.revolute_min_cost_gain):
            return False
        k = len(self._T_world_ee)
        n_obs = sum(3 * len(d.points_B) for d in self._affordances) + 6 * k + len(self._forces)
        dof = n_obs - (4 + k)  # revolute: a line (4) and theta_k; prismatic: a direction (2) and theta_k
        if dof <= 0:
            return False
        f_stat = (gain / 2) / max(cost_rev / dof, 1e-12)
        return bool(f_stat > _f_critical(c.revolute_significance, dof))

    def _choose(self) -> tuple[str, dict[str, float]]:
        """The joint type to report, and each hypothesis' cost."""
        rev, pri = self._hypotheses["revolute"], self._hypotheses["prismatic"]
        costs = {"revolute": self._scoring.profile_cost(rev), "prismatic": self._scoring.profile_cost(pri)}
        chosen = "prismatic"
        if self._prefer_revolute(costs["revolute"], costs["prismatic"]):
            xi_paper = screw.from_gtsam_order(rev.xi)
            if not screw.is_prismatic(xi_paper, self.config.prismatic_omega_threshold):
                chosen = "revolute"
        return chosen, costs

    def _make_estimate(self, hyp: _Hypothesis, costs: dict[str, float]) -> ArticulationEstimate:
        xi_n, theta, scale = self._normalised(hyp)
        cov_screw, J = hyp.screw_marginal()
        cov = screw.covariance_from_gtsam_order(J @ cov_screw @ J.T) / scale**2
        joint = screw.joint_from_twist(xi_n, threshold=0.0) if hyp.joint_type == "revolute" else None
        R, t = self.T_world_base[:3, :3], self.T_world_base[:3, 3]
        if joint is not None:
            direction, point = R @ joint.axis_direction, R @ joint.axis_point + t
        else:
            direction, point = R @ xi_n[:3], t.copy()
        return ArticulationEstimate(
            twist=xi_n,
            twist_std=np.sqrt(np.clip(np.diag(cov), 0, None)),
            twist_covariance=cov,
            joint_type=hyp.joint_type,
            axis_direction_world=direction,
            axis_point_world=point,
            theta=theta,
            T_world_base=self.T_world_base.copy(),
            hypothesis_costs=costs,
            band_covariance=self._scoring.band_covariance(hyp, xi_n, scale, cov_screw, J, costs),
        )

    def _normalised(self, hyp: _Hypothesis, want_theta: bool = True) -> tuple[np.ndarray, np.ndarray | None, float]:
        """The hypothesis' twist (6,) in the paper's order with the label convention made exact (|omega| = 1, or
        omega = 0 and |v| = 1), its theta_k (K,) in those units (None if not ``want_theta`` and the sign is fixed
        without it: theta needs all variables), and the scale divided out."""
        xi = screw.from_gtsam_order(hyp.xi)
        if hyp.joint_type == "prismatic":
            xi[3:] = 0.0
            scale = float(np.linalg.norm(xi[:3]))
        else:
            scale = float(np.linalg.norm(xi[3:]))
        xi_n = xi / scale  # the constraints hold to ~1e-4
        # Vision (the flow points the opening way) and one-sided forces fix the sign of the twist; kinematics
        # alone leave it free, and positive theta is then the observed motion.
        fixed_sign = self._affordances or any(f.one_sided for f in self._forces)
        if fixed_sign and not want_theta:
            return xi_n, None, scale
        theta = hyp.theta() * scale
        if not fixed_sign and theta.size and theta.mean() < 0:
            xi_n, theta = -xi_n, -theta
        return xi_n, theta, scale


class _Scoring:
    """How well a twist explains an estimator's data (the profile costs that choose the joint type), and the
    calibrated band the chosen estimate earns from them (pipeline.estimation.band): the estimator's scoring, kept
    apart from its graphs. Reads the estimator ``est``'s data and hypotheses; writes only their caches."""

    def __init__(self, est: ArticulationEstimator) -> None:
        self.est = est

    def profile_cost(self, hyp: _Hypothesis) -> float:
        """Chi-square cost of the hypothesis' screw against the data, with T_A, T_B at the measurements and theta_k
        fitted to them in closed form (not read from the solver: that needs a full back-substitution).

        The kinematic sum over all K measurements is the costly part; it is cached per hypothesis, and while the
        screw stays within a tolerance of the cached one only the newest measurements are added: 1e-4 (the cost
        moves by well under a percent) while the decision is open, 1e-2 once the last solve found one hypothesis
        100 times worse than the other, when the costs only need to stay far apart.
        """
        last = self.est._estimate.hypothesis_costs if self.est._estimate is not None else None
        decided = last is not None and max(last.values()) > self.est.config.reject_cost_ratio * max(
            min(last.values()), 1.0
        )
        tolerance = 1e-2 if decided else 1e-4
        cached = hyp.kinematic_cost_cache
        if cached is not None and np.abs(cached[0] - hyp.xi).max() < tolerance:
            xi_ref, start, kinematic = cached
        else:
            xi_ref, start, kinematic = hyp.xi.copy(), 0, 0.0
        kinematic += self.kinematic_cost(hyp.xi, start)
        hyp.kinematic_cost_cache = (xi_ref, self.est.num_kinematic, kinematic)
        return kinematic + self.vision_force_cost(hyp.xi, hyp)

    def profile_cost_at(self, xi: np.ndarray, hyp: _Hypothesis) -> float:
        """Chi-square cost of any twist xi (GTSAM order) against the data, as in _profile_cost."""
        return self.kinematic_cost(xi) + self.vision_force_cost(xi, hyp)

    def vision_force_cost(self, xi: np.ndarray, hyp: _Hypothesis) -> float:
        vision, scale_prior, force = self.vision_force_parts(xi, hyp)
        return sum(vision) + scale_prior + force / self.est.config.force_sigma**2

    def vision_force_parts(self, xi: np.ndarray, hyp: _Hypothesis) -> tuple[list[float], float, float]:
        """At ``xi`` (GTSAM order): each prediction's chi-square, the flow-scale prior's, and the sum of the squared
        force residuals (sines, unweighted). The last call's are kept per hypothesis (the band reads them again)."""
        scale = hyp.flow_scale()
        key = (xi.tobytes(), scale, len(self.est._affordances), len(self.est._forces))
        if hyp.vision_force_cache is not None and hyp.vision_force_cache[0] == key:
            return hyp.vision_force_cache[1]
        vision = [float(np.sum(d.residual(xi, scale)[0] ** 2)) for d in self.est._affordances]
        scale_prior = (math.log(scale) / self.est.config.flow_log_scale_sigma) ** 2 if self.est._affordances else 0.0
        force = sum(
            factors.force_residual(xi, f.direction_B, f.contact_B, f.one_sided)[0] ** 2 for f in self.est._forces
        )
        hyp.vision_force_cache = (key, (vision, scale_prior, force))
        return vision, scale_prior, force

    def kinematic_cost(self, xi: np.ndarray, start: int = 0) -> float:
        """Whitened squared articulation residuals of measurements start..K-1 at the measured poses."""
        if start >= self.est.num_kinematic:
            return 0.0
        c = self.est.config
        theta = self.est._log_B_A[start:] @ xi / max(float(xi @ xi), 1e-12)
        if self.est.num_kinematic - start <= 4:  # the usual online case: GTSAM's scalar maps beat numpy's batch setup
            r_gtsam = np.array(
                [
                    gtsam.Pose3.Logmap(
                        gtsam.Pose3.Expmap(-th * xi).compose(gtsam.Pose3(self.est._T_base_ee[start + i]))
                    )
                    for i, th in enumerate(theta)
                ]
            )
        else:  # the batch maps of the numpy solver: Exp(-theta_k xi) on one ray, then Logmap, GTSAM order
            D = self.est._T_base_ee[start : self.est.num_kinematic]
            r_gtsam = pose3.logmap(pose3.expmap_along(xi, -theta, derivative=False)[0] @ D)
        sig_rot = math.sqrt(c.kinematic_sigma_rot**2 + c.grasp_sigma_rot**2 + c.articulation_sigma_rot**2)
        sig_trans = math.sqrt(c.kinematic_sigma_trans**2 + c.grasp_sigma_trans**2 + c.articulation_sigma_trans**2)
        return float(np.sum(r_gtsam[:, 3:] ** 2) / sig_trans**2 + np.sum(r_gtsam[:, :3] ** 2) / sig_rot**2)

    def band_covariance(self, hyp: _Hypothesis, xi_n: np.ndarray, scale: float, cov_screw: np.ndarray, J: np.ndarray,
              costs: dict[str, float]) -> np.ndarray:  # fmt: skip
        """(6, 6) the calibrated band about ``xi_n`` (pipeline.estimation.band): the chosen hypothesis' marginal
        with the vision counted as ``band_effective_points`` per prediction and the model-error floor added,
        mixed with the other joint type and the mirrored hinge by their posterior weights."""
        c = self.est.config
        alphas = [min(1.0, c.band_effective_points / len(d.points_B)) for d in self.est._affordances]
        own = self.calibrated(hyp, cov_screw, J, alphas) / scale**2
        other = self.est._hypotheses["prismatic" if hyp.joint_type == "revolute" else "revolute"]
        if other.xi is None or other.joint_type not in costs:
            return own
        revolute = hyp if hyp.joint_type == "revolute" else other
        cost = self._band_cost(hyp, costs, alphas)
        weights = [band.posterior_weight(self._band_cost(other, costs, alphas), cost)]
        mirror = self._mirrored_hinge(revolute)  # GTSAM order, or None when ruled out
        if mirror is not None:
            kinematic = self._mirror_kinematic_cost(mirror, revolute)
            weights.append(band.posterior_weight(self._band_cost_at(mirror, revolute, alphas, kinematic), cost))
            if weights[1] < c.band_min_weight:
                revolute.mirror_ruled_out = (
                    len(self.est._affordances),
                    len(self.est._forces),
                )  # kinematics only lower it
        if max(weights) < c.band_min_weight:
            return own
        total = sum(weights)
        weights = [w / max(total, 1.0) for w in weights]  # each against the chosen; together at most 1
        xi_other, cov_other = self._rival_band(other, alphas)
        if not self.est._affordances and not any(f.one_sided for f in self.est._forces) and xi_other @ xi_n < 0:
            xi_other = -xi_other  # no sign is observed: compare like with like
        others = [(weights[0], xi_other, cov_other)]
        if mirror is not None and weights[1] >= c.band_min_weight:
            xi_r, cov_r = (xi_n, own) if revolute is hyp else (xi_other, cov_other)
            others.append((weights[1], np.concatenate([xi_r[:3], -xi_r[3:]]), cov_r))  # (v, omega) -> (v, -omega)
        return band.mixture(xi_n, own, others)

    def _rival_band(self, other: _Hypothesis, alphas: list[float]) -> tuple[np.ndarray, np.ndarray]:
        """The rival hypothesis' normalised twist (6,) and calibrated covariance (6, 6), recomputed only when its
        twist moved ``band_rival_tolerance``, its factors doubled or a prediction came in (a rival's marginals
        cost as much as the estimate's)."""
        solved = other.graph.size() - other.pending_graph.size()
        cache = other.band_cache  # (xi GTSAM order, solved factors, predictions, xi normalised, covariance)
        if (cache is None or np.abs(cache[0] - other.xi).max() > self.est.config.band_rival_tolerance
                or solved > 2 * cache[1] or cache[2] != len(self.est._affordances)):  # fmt: skip
            xi_other, _, scale_other = self.est._normalised(other, want_theta=False)
            cov_other = self.calibrated(other, *other.screw_marginal(), alphas) / scale_other**2
            other.band_cache = (other.xi.copy(), solved, len(self.est._affordances), xi_other, cov_other)
        return other.band_cache[3], other.band_cache[4]

    def _mirrored_hinge(self, revolute: _Hypothesis) -> np.ndarray | None:
        """The revolute hypothesis' hinge mirrored through the grasp, GTSAM order [-omega; v]: the same velocity at
        the grasp, turning the other way (a centred handle's other side). None when a solve since the last
        prediction or force found its weight negligible: more kinematics only lower it further."""
        if revolute.xi is None or revolute.mirror_ruled_out == (len(self.est._affordances), len(self.est._forces)):
            return None
        return np.concatenate([-revolute.xi[:3], revolute.xi[3:]])

    def calibrated(self, hyp: _Hypothesis, cov_screw: np.ndarray, J: np.ndarray, alphas: list[float]) -> np.ndarray:
        """(6, 6) one hypothesis' band before normalisation, paper order: its screw marginal with each vision
        factor's information scaled by its alpha, plus the floor, mapped to the twist."""
        c = self.est.config
        if self.est._affordances:
            info = hyp.vision_information(self.est._affordances)
            cov_screw = band.deflated_marginal(cov_screw, info, alphas, 1.0 / c.flow_log_scale_sigma**2)
        dims = [2 if chr(gtsam.Symbol(k).chr()) in "wv" else 3 for k in hyp.model.keys]
        direction_floor = math.hypot(
            c.band_direction_floor, band.slack_angle(self.est._travel, c.band_grasp_slack, c.band_slack_cap)
        )
        cov_screw = cov_screw + band.floor_covariance(dims, direction_floor, c.band_point_floor)
        return screw.covariance_from_gtsam_order(J @ cov_screw @ J.T)

    def _mirror_kinematic_cost(self, mirror: np.ndarray, revolute: _Hypothesis) -> float:
        """The kinematic cost of the mirrored hinge ``mirror`` (GTSAM order), summed incrementally as the profile
        cost is: while the mirror stays within ``band_rival_tolerance`` of the one summed for, only the newest
        measurements are added."""
        cached = revolute.mirror_cost_cache
        if cached is not None and np.abs(cached[0] - mirror).max() < self.est.config.band_rival_tolerance:
            xi_ref, start, cost = cached
        else:
            xi_ref, start, cost = mirror.copy(), 0, 0.0
        cost += self.kinematic_cost(mirror, start)
        revolute.mirror_cost_cache = (xi_ref, self.est.num_kinematic, cost)
        return cost

    def _band_cost(self, hyp: _Hypothesis, costs: dict[str, float], alphas: list[float]) -> float:
        """The hypothesis' chi-square cost as the band weighs it, at its own solution (see _band_cost_at; its
        kinematic part is the one the profile cost already summed)."""
        vision, scale_prior, force = self.vision_force_parts(hyp.xi, hyp)
        kinematic = costs[hyp.joint_type] - (sum(vision) + scale_prior + force / self.est.config.force_sigma**2)
        return self._band_cost_at(hyp.xi, hyp, alphas, kinematic)

    def _band_cost_at(self, xi: np.ndarray, hyp: _Hypothesis, alphas: list[float], kinematic: float | None = None
                      ) -> float:  # fmt: skip
        """The chi-square cost of any twist ``xi`` (GTSAM order, ``hyp``'s flow scale) as the band weighs it: each
        prediction's flow residuals and the flow-scale prior (the prediction's own nuisance) counted by alpha, the
        kinematic residuals (``kinematic``: their graph cost, else summed here) with ``band_kinematic_std_factor``
        times their std, the forces with ``band_force_sigma``."""
        c = self.est.config
        vision, scale_prior, force = self.vision_force_parts(xi, hyp)
        kinematic = self.kinematic_cost(xi) if kinematic is None else kinematic
        return (
            sum(a * v for a, v in zip(alphas, vision, strict=True))
            + min(alphas, default=1.0) * scale_prior
            + force / c.band_force_sigma**2
            + kinematic / c.band_kinematic_std_factor**2
        )


def _f_critical(significance: float, dof: int) -> float:
    """Critical value of F(2, dof) at the given significance, in closed form: the survival function of F(2, d)
    is (1 + 2x/d)^(-d/2), so x = (d/2) (significance^(-2/d) - 1). (scipy's ppf costs ~0.2 ms a call.)"""
    return 0.5 * dof * (significance ** (-2.0 / dof) - 1.0)


# ------------------------------------------------------------------------------------------- initial guesses
def _project_theta(log_B_A: np.ndarray, xi: np.ndarray | None) -> float:
    """Least-squares theta with Log(T_B^-1 T_A) ~ theta xi (both GTSAM order); 0 without a twist yet."""
    return 0.0 if xi is None else screw.project_theta(log_B_A, xi)


def _kinematic_guess(log_B_A: np.ndarray) -> np.ndarray:
    """Rank-1 fit of the stacked Log(T_B^-1 T_A,k) = theta_k xi (K, 6): the leading right singular vector."""
    _, _, vt = np.linalg.svd(log_B_A, full_matrices=False)
    xi = vt[0]
    return xi if np.sum(log_B_A @ xi) >= 0 else -xi


def _affordance_guesses(data_list: list[factors.AffordanceData]) -> list[np.ndarray]:
    """Initial twists (GTSAM order, frame B) fitted to the flow: a translation and a first-order screw.

    Translation: the exact weighted least-squares v of the prismatic residual, which is linear in v.
    Screw: the linear fit of flow / theta ~ v + omega x p, first order in theta, one weight per point.
    """
    num = sum(np.sum(d.inv_std_world**2 * d.flow_world, axis=0) / d.theta for d in data_list)
    den = sum(np.sum(d.inv_std_world**2, axis=0) for d in data_list)
    R_world_B = data_list[0].R_world_B
    translation = np.concatenate([np.zeros(3), R_world_B.T @ (num / den)])
    rows, rhs = [], []
    for d in data_list:
        w = np.mean(d.inv_std_world, axis=1)[:, None, None]
        M = np.zeros((len(d.points_B), 3, 6))
        M[:, :, :3] = -screw.hat3_batch(d.points_B)
        M[:, :, 3:] = np.eye(3)
        rows.append((w * M).reshape(-1, 6))
        rhs.append((w[:, :, 0] * (d.flow_world @ d.R_world_B) / d.theta).reshape(-1))
    screw_fit, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return [translation, screw_fit]


def _force_guesses(xi: np.ndarray | None, force: _Force) -> list[np.ndarray]:
    """Twists near ``xi`` (GTSAM order) whose contact velocity u = v + omega x c obeys the force reading.

    Two-sided: u projected onto the plane perpendicular to F. One-sided, when u points into the blocked
    direction: the projection and the mirror image of u in that plane (the most similar allowed motion; the
    force residual's gradient vanishes at u = -F, so no solver gets there from u alone).
    """
    if xi is None:
        return []
    w, v = xi[:3], xi[3:]
    s = float(screw.velocity_at(screw.from_gtsam_order(xi), force.contact_B) @ force.direction_B)
    if not force.one_sided:
        return [np.concatenate([w, v - s * force.direction_B])]
    if s >= 0:
        return []
    return [np.concatenate([w, v - s * force.direction_B]), np.concatenate([w, v - 2 * s * force.direction_B])]
