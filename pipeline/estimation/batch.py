"""The batch solve of one hypothesis' graph in numpy: GTSAM's Levenberg-Marquardt with the K per-measurement
variables eliminated by a block Schur complement.

The graph :class:`pipeline.estimation.estimator._Hypothesis` holds has two parts:

- screw factors, on the screw variables ``s`` only (the model's keys, ``W(0)``/``P(0)`` or ``V(0)``, and the
  log flow scale ``C(0)`` once vision is in): the model's priors, affordance, force, the flow-scale prior. A few
  factors whatever K is; GTSAM linearises them here as in its own optimizer;
- K kinematic blocks, the three factors ``add_kinematic`` adds for measurement k: the priors on ``A(k)`` (the
  measured end-effector pose) and ``B(k)`` (the grasp frame), and the articulation factor on
  ``(s, Q(k), A(k), B(k))``. Their 13 variables ``y_k = [theta_k; dA_k; dB_k]`` appear in block k only.

So the Gauss-Newton system is arrow-shaped: ``H = [[H_yy (K blocks 13 x 13), H_ys], [H_sy, H_ss]]``. Each step
factorises the K small blocks at once (numpy batched), solves the Schur complement on ``s`` (n <= 6) and
back-substitutes; every residual and Jacobian of the K blocks is computed in one pass of stacked arrays
(:mod:`.se3`). The same system, the same solution (to round-off) as GTSAM's multifrontal Cholesky on the
whole graph, at a fraction of the cost of K Python CustomFactor callbacks per linearisation and error.

:class:`LevenbergMarquardt` reproduces ``gtsam.LevenbergMarquardtOptimizer.iterate`` with the parameters the
estimator sets (diagonal damping, lambda from 1e-5 by factors of 10 up to the given bound, model fidelity
1e-3, relative error tolerance 1e-5), so a caller's stopping rules see the same errors step by step.
The marginal covariance of ``s`` is the inverse of the Schur complement of the undamped information at the
solution, as ``gtsam.Marginals`` computes it; an ill-conditioned complement returns None (the caller then asks
GTSAM, whose fallback it keeps).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from pipeline.estimation import factors, se3

BLOCK_DIM = 13
"""Variables of one kinematic block: theta_k (1, [rad or m]), A_k and B_k (6 each, Pose3 tangent [omega; v])."""

_MIN_DIAGONAL, _MAX_DIAGONAL = 1e-6, 1e32  # gtsam LevenbergMarquardtParams minDiagonal, maxDiagonal
_MIN_MODEL_FIDELITY = 1e-3  # gtsam LevenbergMarquardtParams minModelFidelity
_MAX_CONDITION = 1e12  # a Schur complement less well conditioned than this: its marginal is left to GTSAM


class ScrewFactorError(ValueError):
    """A ValueError GTSAM raised while evaluating a screw factor (e.g. "Unit3::localCoordinates derivative at
    antipode"): the caller treats it as it treats the same error from GTSAM's own optimizer. Any other ValueError
    inside the numpy solver is a bug and surfaces as a RuntimeError."""


@dataclass(frozen=True)
class KinematicData:
    """The K kinematic measurements and the noise of their three factors (sigmas GTSAM order, [rad] x3, [m] x3)."""

    T_world_A: np.ndarray
    """(K, 4, 4) measured end-effector poses: the priors on A(k)."""
    T_world_B: np.ndarray
    """(4, 4) the grasp frame at theta = 0: the prior on every B(k)."""
    sigma_A: np.ndarray
    """(6,) std of the prior on A(k)."""
    sigma_B: np.ndarray
    """(6,) std of the prior on B(k)."""
    sigma_articulation: np.ndarray
    """(6,) std of the articulation factor's residual."""

    @property
    def size(self) -> int:
        return len(self.T_world_A)


@dataclass(frozen=True)
class BatchState:
    """All variables of the batch problem: the screw variables as GTSAM values, the K blocks as arrays."""

    screw: gtsam.Values
    """The model's screw variables and, with vision, the log flow scale C(0)."""
    theta: np.ndarray
    """(K,) [rad or m] configurations theta_k."""
    T_world_A: np.ndarray
    """(K, 4, 4) part poses A(k)."""
    T_world_B: np.ndarray
    """(K, 4, 4) grasp frame poses B(k)."""
    cache: dict = field(default_factory=dict, repr=False, compare=False)
    """The blocks' residuals at this state once computed (BatchProblem._block_residuals), for the linearisation
    that follows the error evaluation of an accepted step."""

    def to_values(self, keys_A, keys_B, keys_Q) -> gtsam.Values:
        """Every variable as one gtsam.Values (what iSAM2 is seeded with); ``keys_*`` (K,) the GTSAM keys."""
        values = gtsam.Values(self.screw)
        for k in range(len(self.theta)):
            values.insert(keys_A[k], gtsam.Pose3(self.T_world_A[k]))
            values.insert(keys_B[k], gtsam.Pose3(self.T_world_B[k]))
            values.insert(keys_Q[k], self.theta[k : k + 1].copy())
        return values


@dataclass
class _Linearization:
    """The Gauss-Newton system at one state, undamped, in the block layout (n screw dimensions)."""

    H_yy: np.ndarray  # (K, 13, 13)
    H_ys: np.ndarray  # (K, 13, n)
    H_ss: np.ndarray  # (n, n)
    g_y: np.ndarray  # (K, 13) J^T e of the blocks
    g_s: np.ndarray  # (n,)
    error: float  # 0.5 |e|^2 of the linearised system at delta = 0 (GTSAM error)
    rhs: np.ndarray  # (K, 13, n + 1) [H_ys, g_y], the right-hand sides of the block solves


class BatchProblem:
    """One hypothesis' graph as screw factors + K kinematic blocks (see the module docstring).

    ``screw_graph`` holds every factor that is not a kinematic block (on ``screw_keys`` only); ``screw_keys``
    lists the model's keys first, then C(0) if vision is in.
    """

    def __init__(
        self,
        model: factors.ScrewModel,
        screw_graph: gtsam.NonlinearFactorGraph,
        screw_keys: list[int],
        data: KinematicData,
    ) -> None:
        self.model = model
        self.screw_graph = screw_graph
        self.screw_keys = list(screw_keys)
        self.dims = [_dim(key) for key in self.screw_keys]
        self.n = sum(self.dims)
        self.n_model = sum(_dim(key) for key in model.keys)
        self.data = data
        self._ordering = gtsam.Ordering()
        for key in self.screw_keys:
            self._ordering.push_back(key)
        self._T_A_measured_inv = se3.inverse(data.T_world_A)
        self._T_B_prior_inv = se3.inverse(data.T_world_B[None])[0]
        self._w_A = 1.0 / data.sigma_A
        self._w_B = 1.0 / data.sigma_B
        self._w_art = 1.0 / data.sigma_articulation
        self._w_stacked = np.stack([self._w_art, self._w_A, self._w_B])[:, None]  # (3, 1, 6)

    # --------------------------------------------------------------------------------------------- residuals
    def _twist(self, state: BatchState) -> tuple[np.ndarray, np.ndarray]:
        """``xi`` (6,) and ``d xi / d model variables`` (6, n_model) at the state (cached)."""
        cached = state.cache.get("twist")
        if cached is None:
            xi, J_model = self.model.twist(state.screw)
            cached = state.cache["twist"] = (xi, np.hstack(J_model))
        return cached

    def _block_residuals(self, state: BatchState) -> tuple[np.ndarray, np.ndarray]:
        """Unwhitened residuals (3, K, 6) of the K blocks -- articulation ``Log(Exp(theta xi)^-1 B^-1 A)``, prior
        on A ``Log(measured^-1 A)``, prior on B ``Log(B_0^-1 B)`` (PriorFactorPose3) -- and ``Z = Exp(theta
        xi)^-1 B^-1 A`` (K, 4, 4), the articulation's residual pose; kept in the state's cache."""
        cached = state.cache.get("residuals")
        if cached is None:
            xi = self._twist(state)[0]
            K = len(state.theta)
            E = se3.expmap_along(xi, state.theta, derivative=False)[0]
            Z = se3.inverse(state.T_world_B @ E) @ state.T_world_A
            poses = np.concatenate([Z, self._T_A_measured_inv @ state.T_world_A, self._T_B_prior_inv @ state.T_world_B])
            cached = state.cache["residuals"] = (se3.logmap(poses).reshape(3, K, 6), Z)
        return cached

    def error(self, state: BatchState) -> float:
        """The graph's GTSAM error (half the chi-square) at ``state``."""
        whitened = self._block_residuals(state)[0] * self._w_stacked
        return float(0.5 * np.sum(whitened * whitened) + self._screw_error(state.screw))

    def _screw_error(self, values: gtsam.Values) -> float:
        try:
            return self.screw_graph.error(values)
        except ValueError as err:
            raise ScrewFactorError(str(err)) from err

    def _screw_system(self, values: gtsam.Values) -> np.ndarray:
        """The screw factors linearised by GTSAM: ``[[H, eta], [eta^T, |b|^2]]`` (n + 1, n + 1), eta = -J^T e."""
        try:
            return self.screw_graph.linearize(values).augmentedHessian(self._ordering)
        except ValueError as err:
            raise ScrewFactorError(str(err)) from err

    def linearize(self, state: BatchState) -> _Linearization:
        """The undamped Gauss-Newton system at ``state`` (see :class:`_Linearization`).

        Each block's whitened Jacobian (18 rows: articulation, prior on A, prior on B; columns theta, A, B, then the
        screw) is laid out in one (K, 18, 13 + n) array, so one batched product gives its H_yy, H_ys and share of
        H_ss."""
        xi, J_model = self._twist(state)  # (6,), (6, n_model)
        residuals, Z = self._block_residuals(state)
        K, n, w = len(state.theta), self.n, self._w_art[:, None]
        E, H_exp = se3.expmap_along(xi, state.theta)
        Jr_inv, J_A, J_B = se3.logmap_derivative(residuals.reshape(3 * K, 6)).reshape(3, K, 6, 6)
        inverses = se3.adjoint(se3.inverse(np.concatenate([Z, E])))  # Ad(Z^-1), Ad(E^-1)
        # d r / d x = -Jr^-1(r) Ad(Z^-1) Jr(x), x = theta xi; dr/dA = Jr^-1(r); dr/dB = -Jr^-1(r) Ad(D^-1) with
        # D = B^-1 A = E Z, Ad(D^-1) = Ad(Z^-1) Ad(E^-1) (factors.articulation_residual); the priors' Jacobians
        # are Jr^-1(e) (PriorFactorPose3)
        G = -Jr_inv @ inverses[:K]
        H_x = G @ H_exp
        # articulation rows (K, 6, 13 + n): columns theta, A, B, screw; whitened
        J = np.empty((K, 6, BLOCK_DIM + n))
        J[:, :, 0] = (H_x @ xi) * self._w_art
        J[:, :, 1:7] = Jr_inv * w
        J[:, :, 7:13] = (G @ inverses[K:]) * w
        J[:, :, 13 : 13 + self.n_model] = (H_x * (state.theta[:, None, None] * w)) @ J_model
        J[:, :, 13 + self.n_model :] = 0.0
        J_A = J_A * self._w_A[:, None]  # the priors' rows, on A and B only
        J_B = J_B * self._w_B[:, None]
        e = residuals * self._w_stacked  # (3, K, 6)
        JT = np.swapaxes(J, 1, 2)
        H = JT @ J
        H[:, 1:7, 1:7] += np.swapaxes(J_A, 1, 2) @ J_A
        H[:, 7:13, 7:13] += np.swapaxes(J_B, 1, 2) @ J_B
        rhs = np.empty((K, BLOCK_DIM, n + 1))  # [H_ys, g_y]
        rhs[:, :, :n] = H[:, :13, 13:]
        g = (JT @ e[0][:, :, None])[:, :, 0]
        rhs[:, :, n] = g[:, :13]
        rhs[:, 1:7, n] += (e[1][:, None, :] @ J_A)[:, 0]
        rhs[:, 7:13, n] += (e[2][:, None, :] @ J_B)[:, 0]
        aug = self._screw_system(state.screw)
        H_ss = H[:, 13:, 13:].sum(axis=0) + aug[:-1, :-1]
        g_s = g[:, 13:].sum(axis=0) - aug[:-1, -1]
        error = 0.5 * (float(np.sum(e * e)) + aug[-1, -1])
        return _Linearization(H[:, :13, :13].copy(), rhs[:, :, :n], H_ss, rhs[:, :, n], g_s, float(error), rhs)

    # --------------------------------------------------------------------------------------------- steps
    def solve(self, lin: _Linearization, damping: float, diagonal: tuple[np.ndarray, np.ndarray] | None):
        """The step ``(H + damping diag(d)) delta = -g`` by block elimination: ``(delta_y (K, 13), delta_s (n,))``.
        ``diagonal`` = (d_y (K, 13), d_s (n,)), the clipped Hessian diagonal; None for no damping. Raises
        ``np.linalg.LinAlgError`` if a block is singular or the Schur complement not positive definite."""
        H_yy, H_ss = lin.H_yy, lin.H_ss
        if diagonal is not None:
            d_y, d_s = diagonal
            H_yy = H_yy.copy()
            H_yy.reshape(len(H_yy), BLOCK_DIM * BLOCK_DIM)[:, :: BLOCK_DIM + 1] += damping * d_y
            H_ss = H_ss + damping * np.diag(d_s)
        n = self.n
        sol = np.linalg.solve(H_yy, lin.rhs)  # H_yy^-1 [H_ys, g_y], (K, 13, n + 1)
        reduced = lin.rhs.reshape(-1, n + 1)[:, :n].T @ sol.reshape(-1, n + 1)  # sum_k H_sy H_yy^-1 [H_ys, g_y]
        L = np.linalg.cholesky(H_ss - reduced[:, :n])  # the Schur complement; raises unless positive definite
        delta_s = np.linalg.solve(L.T, np.linalg.solve(L, reduced[:, n] - lin.g_s))
        delta_y = -sol[:, :, -1] - sol[:, :, :-1] @ delta_s
        return delta_y, delta_s

    def linearized_cost_change(self, lin: _Linearization, delta_y: np.ndarray, delta_s: np.ndarray) -> float:
        """``error(0) - error(delta)`` of the undamped linearised system: ``-(g . delta + delta^T H delta / 2)``."""
        H_delta = (lin.H_yy @ delta_y[:, :, None])[:, :, 0] + 2.0 * (lin.H_ys @ delta_s)
        quad = float(np.sum(delta_y * H_delta)) + delta_s @ lin.H_ss @ delta_s
        return float(-(np.sum(lin.g_y * delta_y) + lin.g_s @ delta_s + 0.5 * quad))

    def retract(self, state: BatchState, delta_y: np.ndarray, delta_s: np.ndarray) -> BatchState:
        """GTSAM's retraction of every variable: ``theta + d``, ``A Exp(dA)``, ``B Exp(dB)``, the screw values'
        own (Unit3 on the sphere, Point3 and vectors additive)."""
        step = gtsam.VectorValues()
        col = 0
        for key, dim in zip(self.screw_keys, self.dims, strict=True):
            step.insert(key, delta_s[col : col + dim].copy())
            col += dim
        K = len(state.theta)
        poses = np.concatenate([state.T_world_A, state.T_world_B]) @ se3.expmap(
            np.concatenate([delta_y[:, 1:7], delta_y[:, 7:]])
        )
        return BatchState(
            screw=state.screw.retract(step), theta=state.theta + delta_y[:, 0], T_world_A=poses[:K], T_world_B=poses[K:]
        )

    # --------------------------------------------------------------------------------------------- marginals
    def screw_marginal(self, state: BatchState) -> np.ndarray | None:
        """(n_model, n_model) marginal covariance of the model's screw variables at ``state`` (tangent coordinates,
        key order), as ``gtsam.Marginals(graph, values).jointMarginalCovariance``: the inverse of the Schur
        complement on ``s`` of the information at ``state`` (the flow scale marginalised out too). None if that
        complement is not positive definite or has a condition number above 1e12 (GTSAM then decides)."""
        lin = self.linearize(state)
        try:
            sol = np.linalg.solve(lin.H_yy, lin.H_ys)
        except np.linalg.LinAlgError:
            return None
        schur = lin.H_ss - lin.rhs.reshape(-1, self.n + 1)[:, : self.n].T @ sol.reshape(-1, self.n)
        schur = 0.5 * (schur + schur.T)
        eig = np.linalg.eigvalsh(schur)
        if eig[0] <= 0 or eig[-1] > _MAX_CONDITION * eig[0]:
            return None
        cov = np.linalg.inv(schur)
        return cov[: self.n_model, : self.n_model]


@dataclass(frozen=True)
class LMParams:
    """The LevenbergMarquardtParams the estimator uses (GTSAM's defaults but for the two it sets)."""

    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_upper_bound: float = 1e10
    lambda_lower_bound: float = 0.0
    relative_error_tol: float = 1e-5
    diagonal_damping: bool = True


class LevenbergMarquardt:
    """``gtsam.LevenbergMarquardtOptimizer``'s ``iterate()`` and ``error()`` on a :class:`BatchProblem`.

    One iteration linearises once and tries damped steps (lambda times 10 after each failure, divided by 10
    after a success, fixed factor) until one lowers the error with a model fidelity above 1e-3, the error change
    is below 1e-5 relative, or lambda reaches its upper bound. Exceptions GTSAM raises while evaluating the screw
    factors (e.g. Unit3 at its antipode) propagate as from GTSAM's own optimizer, leaving the state as it was.
    """

    def __init__(self, problem: BatchProblem, initial: BatchState, params: LMParams | None = None) -> None:
        self.problem = problem
        self.params = params if params is not None else LMParams()
        self.state = initial
        self._error = problem.error(initial)
        self.lam = self.params.lambda_initial
        self.iterations = 0

    def error(self) -> float:
        """The GTSAM error (half the chi-square) at the current state."""
        return self._error

    def values(self) -> BatchState:
        return self.state

    def iterate(self) -> None:
        """One outer Levenberg-Marquardt iteration, as GTSAM's. Raises ScrewFactorError where GTSAM's optimizer
        raises its ValueError."""
        try:
            self._iterate()
        except ScrewFactorError:
            raise
        except ValueError as err:  # numpy's (np.linalg.LinAlgError is one): not GTSAM's, so not to be swallowed
            raise RuntimeError(f"numpy batch Levenberg-Marquardt failed: {err!r}") from err

    def _iterate(self) -> None:
        p, problem = self.params, self.problem
        lin = problem.linearize(self.state)
        diagonal = None
        if p.diagonal_damping:
            d_y = np.clip(np.diagonal(lin.H_yy, axis1=1, axis2=2), _MIN_DIAGONAL, _MAX_DIAGONAL)
            d_s = np.clip(np.diag(lin.H_ss), _MIN_DIAGONAL, _MAX_DIAGONAL)
            diagonal = (d_y, d_s)
        while True:
            step_ok, stop = False, False
            try:
                delta_y, delta_s = problem.solve(lin, self.lam, diagonal)
                solved = True
            except np.linalg.LinAlgError:  # GTSAM: IndeterminantLinearSystemException
                solved = False
            if solved:
                old_linear = lin.error
                linear_change = problem.linearized_cost_change(lin, delta_y, delta_s)
                if linear_change >= 0:
                    new_state = problem.retract(self.state, delta_y, delta_s)
                    new_error = problem.error(new_state)
                    cost_change = self._error - new_error
                    if linear_change > np.finfo(float).eps * old_linear:
                        step_ok = cost_change / linear_change > _MIN_MODEL_FIDELITY
                    if abs(cost_change) < p.relative_error_tol * self._error:
                        stop = True
            if step_ok:
                self.state, self._error = new_state, new_error
                self.lam = max(p.lambda_lower_bound, self.lam / p.lambda_factor)
                break
            if stop:
                break
            self.lam *= p.lambda_factor
            if self.lam >= p.lambda_upper_bound:
                break
        self.iterations += 1


def _dim(key: int) -> int:
    """Tangent dimension of a screw-side variable by its symbol: Unit3 (w, v) 2, Point3 (p) 3, else 1 (C(0))."""
    char = chr(gtsam.Symbol(key).chr())
    return 2 if char in "wv" else 3 if char == "p" else 1
