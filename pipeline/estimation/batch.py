"""The batch solve of one hypothesis' graph in numpy: GTSAM's Levenberg-Marquardt with the K per-measurement
variables eliminated by a block Schur complement.

The graph :class:`pipeline.estimation.estimator._Hypothesis` holds has two parts:

- screw factors, on the screw variables ``s`` only (the model's keys, ``W(0)``/``P(0)`` or ``V(0)``, and the
  log flow scale ``C(0)`` once vision is in): the model's priors, affordance, force, the flow-scale prior. A few
  factors whatever K is; GTSAM linearises them here as in its own optimizer;
- K kinematic blocks, the three factors ``add_kinematic`` adds for measurement k: the priors on ``A(k)`` (the
  measured end-effector pose) and ``B(k)`` (the grasp frame), and the articulation factor on
  ``(s, Q(k), A(k), B(k))``. Their 13 variables ``y_k = [dA_k; theta_k; dB_k]`` appear in block k only.

So the Gauss-Newton system is arrow-shaped: ``H = [[H_yy (K blocks 13 x 13), H_ys], [H_sy, H_ss]]``. Each step
factorises the K small blocks at once (numpy batched), solves the Schur complement on ``s`` (n <= 6) and
back-substitutes; every residual and Jacobian of the K blocks is computed in one pass of stacked arrays
(:mod:`.pose3`). The same system, the same solution (to round-off) as GTSAM's multifrontal Cholesky on the
whole graph, at a fraction of the cost of K Python CustomFactor callbacks per linearisation and error.

:class:`LevenbergMarquardt` reproduces ``gtsam.LevenbergMarquardtOptimizer.iterate`` with the parameters the
estimator sets (diagonal damping, lambda from 1e-5 by factors of 10 up to the given bound, model fidelity
1e-3, relative error tolerance 1e-5), so a caller's stopping rules see the same errors step by step.
The marginal covariance of ``s`` is the inverse of the Schur complement of the undamped information at the
solution, as ``gtsam.Marginals`` computes it; an ill-conditioned complement returns None (the caller then asks
GTSAM, whose fallback it keeps).

Work saved against a literal replay (the same decisions, the same numbers to round-off; tests/test_batch.py):
each state caches its poses, residuals, error and linearisation per problem, so an accepted step's error
evaluation feeds the next linearisation and the marginal; a damped try whose error must exceed the
"no progress" bound (1 + 2e-5 times the current error) is rejected on the screw factors' error alone or with a
Logmap-free lower bound of the articulation factors' (the blocks' full error is never needed for it); the
linearised cost change comes from the damped normal equations, not a product with H; a start at the priors'
means (A = measured, B = grasp frame) skips the priors' Logmap and Jacobians, which are zero and the weights.
The cost left is numpy's per-call overhead on (K, 6, 6)-sized arrays: a linearisation is ~60 calls, a try ~50.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np

from pipeline import screw
from pipeline.estimation import factors, pose3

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

    @cached_property
    def prior_inverses(self) -> np.ndarray:
        """(2K, 4, 4) the priors' measured poses inverted, ``[T_world_A,k^-1 (K); T_world_B^-1 (K)]``: one product
        with the stacked ``[A; B]`` of a state gives both priors' residual poses (shared by both hypotheses)."""
        K = self.size
        out = np.empty((2 * K, 4, 4))
        out[:K] = screw.inverse_transform(np.asarray(self.T_world_A, dtype=np.float64))
        out[K:] = screw.inverse_transform(np.asarray(self.T_world_B, dtype=np.float64)[None])[0]
        return out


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
    """What BatchProblem computed at this state, by name (the twist, the block poses and residuals, the error, the
    linearisation): the linearisation that follows an accepted step's error evaluation, and the marginal after
    the last one, reuse them."""

    def poses(self) -> np.ndarray:
        """(2K, 4, 4) ``[A (K); B (K)]`` stacked, C-contiguous (cached)."""
        AB = self.cache.get("AB")
        if AB is None:
            AB = self.cache["AB"] = np.concatenate([self.T_world_A, self.T_world_B])
        return AB

    def to_values(self, keys_A, keys_B, keys_Q) -> gtsam.Values:
        """Every variable as one gtsam.Values (what iSAM2 is seeded with); ``keys_*`` (K,) the GTSAM keys."""
        values = gtsam.Values(self.screw)
        for k in range(len(self.theta)):
            values.insert(keys_A[k], gtsam.Pose3(self.T_world_A[k]))
            values.insert(keys_B[k], gtsam.Pose3(self.T_world_B[k]))
            values.insert(keys_Q[k], self.theta[k : k + 1].copy())
        return values


# Block variables y_k, 13 per measurement, in this order (internal to this module; the damping is diagonal, so the
# order changes nothing but round-off): dA_k (6), theta_k (1), dB_k (6).
_A, _THETA, _B = slice(0, 6), 6, slice(7, 13)


@dataclass
class _Linearization:
    """The Gauss-Newton system at one state, undamped, in the block layout (n screw dimensions)."""

    H_yy: np.ndarray  # (K, 13, 13), a view into the (K, 13 + n, 14 + n) products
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
        K = data.size
        self._prior_inverses = data.prior_inverses  # (2K, 4, 4)
        self._w_art = 1.0 / data.sigma_articulation
        self._w_prior = np.empty((2 * K, 6, 1))  # the priors' row weights, A(k) then B(k)
        self._w_prior[:K, :, 0] = 1.0 / data.sigma_A
        self._w_prior[K:, :, 0] = 1.0 / data.sigma_B

    def _cache(self, state: BatchState) -> dict:
        """This problem's entries in the state's cache (a state may be evaluated by several problems, e.g. with and
        without extra priors)."""
        return state.cache.setdefault(self, {})

    # --------------------------------------------------------------------------------------------- residuals
    def _twist(self, state: BatchState) -> tuple[np.ndarray, np.ndarray]:
        """``xi`` (6,) and ``d xi / d model variables`` (6, n_model) at the state (cached)."""
        cached = self._cache(state).get("twist")
        if cached is None:
            xi, J_model = self.model.twist(state.screw)
            cached = self._cache(state)["twist"] = (xi, np.hstack(J_model))
        return cached

    def _block_poses(self, state: BatchState) -> np.ndarray:
        """(4K, 4, 4) the blocks' poses ``[D = B^-1 A; Z = Exp(theta xi)^-1 D (the articulation's residual pose);
        measured^-1 A; B_0^-1 B]`` (the priors' residual poses last; the linearisation's adjoints take D and Z);
        cached."""
        cache = self._cache(state)
        poses = cache.get("poses")
        if poses is None:
            xi = self._twist(state)[0]
            K = len(state.theta)
            AB = state.poses()
            E_inv = pose3.expmap_along(xi, -state.theta, derivative=False)[0]  # Exp(theta xi)^-1
            at_means = self._at_prior_means(state)
            poses = cache["poses"] = np.empty((2 * K if at_means else 4 * K, 4, 4))
            np.matmul(screw.inverse_transform(AB[K:]), AB[:K], out=poses[:K])
            np.matmul(E_inv, poses[:K], out=poses[K : 2 * K])
            if not at_means:
                np.matmul(self._prior_inverses, AB, out=poses[2 * K :])
        return poses

    def _at_prior_means(self, state: BatchState) -> bool:
        """True if every A(k) and B(k) is its prior's mean (a start: the measured poses themselves, B the broadcast
        grasp frame): the priors' residuals are then zero and their Jacobians the weights (GTSAM's Logmap of
        ``measured^-1 measured`` is zero to round-off, 1e-16)."""
        cache = self._cache(state)
        at_means = cache.get("at_prior_means")
        if at_means is None:
            B = state.T_world_B
            at_means = cache["at_prior_means"] = bool(
                state.T_world_A is self.data.T_world_A
                and B.strides[0] == 0
                and np.array_equal(B[:1], np.asarray(self.data.T_world_B)[None])
            )
        return at_means

    def _block_residuals(self, state: BatchState) -> tuple[np.ndarray, np.ndarray]:
        """Unwhitened residuals (3K, 6) of the K blocks -- articulation ``Log(Exp(theta xi)^-1 B^-1 A)``, prior on
        A ``Log(measured^-1 A)``, prior on B ``Log(B_0^-1 B)`` (PriorFactorPose3) -- and the poses (4K, 4, 4) of
        :meth:`_block_poses`; kept in the state's cache."""
        cache = self._cache(state)
        cached = cache.get("residuals")
        if cached is None:
            poses = self._block_poses(state)
            K = len(state.theta)
            if self._at_prior_means(state):
                residuals = np.zeros((3 * K, 6))
                residuals[:K] = pose3.logmap(poses[K : 2 * K])
            else:
                residuals = pose3.logmap(poses[K:])
            cached = cache["residuals"] = (residuals, poses)
        return cached

    def _articulation_error_lower_bound(self, state: BatchState) -> float:
        """A lower bound of the articulation factors' share of the error, without their Logmap: for ``Log(Z) =
        [omega; u]``, ``|omega|`` is the rotation angle ``arccos((tr R - 1) / 2)`` and ``|u| = |V^-1 t| >= |t|``
        (the singular values of SO(3)'s V are 1 and ``sin(a/2) / (a/2) <= 1``); weighted by the smallest weight of
        each group, less a relative 1e-9 for round-off."""
        K = len(state.theta)
        flat = self._block_poses(state)[K : 2 * K].reshape(K, 16)
        angle = np.arccos(np.clip((flat[:, 0] + flat[:, 5] + flat[:, 10] - 1.0) * 0.5, -1.0, 1.0))
        t = flat[:, pose3.TRANSLATION16]
        w_rot, w_trans = float(self._w_art[:3].min()), float(self._w_art[3:].min())
        total = w_rot * w_rot * float(angle @ angle) + w_trans * w_trans * float(np.einsum("ki,ki->", t, t))
        return 0.5 * total * (1.0 - 1e-9)

    def error(self, state: BatchState) -> float:
        """The graph's GTSAM error (half the chi-square) at ``state``."""
        cached = self._cache(state).get("error")
        if cached is None:
            cached = self._cache(state)["error"] = self._block_error(state) + self._screw_error(state.screw)
        return cached

    def _block_error(self, state: BatchState) -> float:
        """The kinematic blocks' share of the error at ``state``."""
        residuals = self._block_residuals(state)[0]
        K = len(state.theta)
        art = residuals[:K] * self._w_art
        prior = residuals[K:] * self._w_prior[:, :, 0]
        return float(0.5 * (np.sum(art * art) + np.sum(prior * prior)))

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
        """The undamped Gauss-Newton system at ``state`` (see :class:`_Linearization`; cached in the state).

        The articulation factor's whitened Jacobian, with ``L = W Jr^-1(r)``, ``Z`` its residual pose, ``D = B^-1
        A = Exp(theta xi) Z`` and ``Ad(Z^-1) Jr(theta xi) xi = Ad(Z^-1) xi``: ``d/dA = L``, ``d/dB = -L Ad(D^-1)``,
        ``d/dtheta = -L Ad(Z^-1) xi``, ``d/ds = -theta L Ad(Z^-1) Jr(theta xi) J_model``
        (factors.articulation_residual), laid out as (K, 6, 13 + n); the priors' are ``W_A Jr^-1(e_A)`` and
        ``W_B Jr^-1(e_B)`` on A and B only. Each Jacobian carries its whitened residual as a last column, so two
        batched products give H and g of all K blocks."""
        cached = self._cache(state).get("lin")
        if cached is not None:
            return cached
        xi, J_model = self._twist(state)  # (6,), (6, n_model)
        residuals, poses = self._block_residuals(state)  # (3K, 6), (4K, 4, 4)
        K, n, nm = len(state.theta), self.n, self.n_model
        at_means = self._at_prior_means(state)
        J_inv = pose3.logmap_derivative(residuals[:K] if at_means else residuals)  # (3K or K, 6, 6)
        adjoints = pose3.adjoint_inverse(poses[: 2 * K]).reshape(2, K, 6, 6)  # Ad(D^-1), Ad(Z^-1)
        minus_L = J_inv[:K] * -self._w_art[:, None]
        products = minus_L[None] @ adjoints  # -L Ad(D^-1), -L Ad(Z^-1)
        coefficients, basis = pose3.right_jacobian_along(xi, state.theta)
        columns = np.empty((K, 6, 1 + nm))  # [xi, theta Jr(theta xi) J_model]
        columns[:, :, 0] = xi
        columns[:, :, 1:] = (J_model + (coefficients @ (basis @ J_model).reshape(7, 6 * nm)).reshape(K, 6, nm)) * (
            state.theta[:, None, None]
        )
        screw_part = products[1] @ columns  # (K, 6, 1 + nm)
        m = BLOCK_DIM + n  # the columns of a block's Jacobian; one more holds its whitened residual
        J = np.empty((K, 6, m + 1))
        J[:, :, _A] = -minus_L
        J[:, :, _THETA] = screw_part[:, :, 0]
        J[:, :, _B] = products[0]
        J[:, :, BLOCK_DIM : BLOCK_DIM + nm] = screw_part[:, :, 1:]
        J[:, :, BLOCK_DIM + nm : m] = 0.0
        np.multiply(residuals[:K], self._w_art, out=J[:, :, m])
        Hg = np.swapaxes(J[:, :, :m], 1, 2) @ J  # (K, m, m + 1): [H, g]
        if at_means:  # the priors' information is their weights squared, their gradient zero
            diagonal = Hg.reshape(K, m * (m + 1))[:, :: m + 2]
            diagonal[:, _A] += self._w_prior[0, :, 0] ** 2
            diagonal[:, _B] += self._w_prior[K, :, 0] ** 2
            prior_error = 0.0
        else:
            J_prior = np.empty((2 * K, 6, 7))  # [Jacobian, whitened residual] of the priors
            np.multiply(J_inv[K:], self._w_prior, out=J_prior[:, :, :6])
            np.multiply(residuals[K:], self._w_prior[:, :, 0], out=J_prior[:, :, 6])
            Hg_prior = np.swapaxes(J_prior[:, :, :6], 1, 2) @ J_prior  # (2K, 6, 7)
            Hg[:, _A, _A] += Hg_prior[:K, :, :6]
            Hg[:, _A, m] += Hg_prior[:K, :, 6]
            Hg[:, _B, _B] += Hg_prior[K:, :, :6]
            Hg[:, _B, m] += Hg_prior[K:, :, 6]
            prior_error = float(np.einsum("kij,kij->", J_prior[:, :, 6:], J_prior[:, :, 6:]))
        # [H_ys, g_y], each block's columns contiguous: np.linalg.solve copies its right-hand sides into LAPACK's
        # column-major layout, at a third less cost from this one
        rhs = np.swapaxes(np.empty((K, n + 1, BLOCK_DIM)), 1, 2)
        rhs[:] = Hg[:, :BLOCK_DIM, BLOCK_DIM:]
        aug = self._screw_system(state.screw)
        screw_rows = Hg[:, BLOCK_DIM:, BLOCK_DIM:].sum(axis=0)  # (n, n + 1)
        H_ss = screw_rows[:, :n] + aug[:-1, :-1]
        g_s = screw_rows[:, n] - aug[:-1, -1]
        error = 0.5 * (float(np.einsum("kij,kij->", J[:, :, m:], J[:, :, m:])) + prior_error + aug[-1, -1])
        lin = _Linearization(Hg[:, :BLOCK_DIM, :BLOCK_DIM], rhs[:, :, :n], H_ss, rhs[:, :, n], g_s, float(error), rhs)
        self._cache(state)["lin"] = lin
        return lin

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
        schur = H_ss - reduced[:, :n]
        np.linalg.cholesky(schur)  # raises unless the Schur complement is positive definite
        delta_s = np.linalg.solve(schur, reduced[:, n] - lin.g_s)
        delta_y = -sol[:, :, -1] - sol[:, :, :-1] @ delta_s
        return delta_y, delta_s

    def linearized_cost_change(
        self,
        lin: _Linearization,
        delta_y: np.ndarray,
        delta_s: np.ndarray,
        damping: float = 0.0,
        diagonal: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> float:
        """``error(0) - error(delta)`` of the undamped linearised system, ``-(g . delta + delta^T H delta / 2)``, for
        the step :meth:`solve` gave with the same ``damping`` and ``diagonal``: as ``(H + damping diag(d)) delta =
        -g``, that is ``(-g . delta + damping delta^T diag(d) delta) / 2`` (no product with H; the same to
        round-off)."""
        change = -(float(np.einsum("ki,ki->", lin.g_y, delta_y)) + float(lin.g_s @ delta_s))
        if diagonal is not None:
            d_y, d_s = diagonal
            change += damping * (
                float(np.einsum("ki,ki,ki->", d_y, delta_y, delta_y)) + float(d_s @ (delta_s * delta_s))
            )
        return 0.5 * change

    def _retract_screw(self, screw: gtsam.Values, delta_s: np.ndarray) -> gtsam.Values:
        """The screw values' own retraction (Unit3 on the sphere, Point3 and vectors additive)."""
        step = gtsam.VectorValues()
        col = 0
        for key, dim in zip(self.screw_keys, self.dims, strict=True):
            step.insert(key, delta_s[col : col + dim].copy())
            col += dim
        return screw.retract(step)

    def _retract_blocks(self, state: BatchState, screw: gtsam.Values, delta_y: np.ndarray) -> BatchState:
        """The state with the screw values ``screw`` and the blocks retracted: ``theta + d``, ``A Exp(dA)``,
        ``B Exp(dB)``."""
        K = len(state.theta)
        steps = np.empty((2 * K, 6))
        steps[:K] = delta_y[:, _A]
        steps[K:] = delta_y[:, _B]
        AB = state.poses() @ pose3.expmap(steps)
        new = BatchState(screw=screw, theta=state.theta + delta_y[:, _THETA], T_world_A=AB[:K], T_world_B=AB[K:])
        new.cache["AB"] = AB
        return new

    def retract(self, state: BatchState, delta_y: np.ndarray, delta_s: np.ndarray) -> BatchState:
        """GTSAM's retraction of every variable: ``theta + d``, ``A Exp(dA)``, ``B Exp(dB)``, the screw values'
        own (Unit3 on the sphere, Point3 and vectors additive)."""
        return self._retract_blocks(state, self._retract_screw(state.screw, delta_s), delta_y)

    def try_step(
        self, state: BatchState, delta_y: np.ndarray, delta_s: np.ndarray, bound: float = math.inf
    ) -> tuple[float, BatchState | None]:
        """The error at the retracted state and that state; ``(a lower bound above bound, None)`` if the screw
        factors' error alone already exceeds ``bound`` (the K blocks are then not even retracted: their error only
        adds to it), or with a lower bound of the articulation factors' (no Logmap of the blocks). A NaN error is
        evaluated in full, as GTSAM would."""
        screw = self._retract_screw(state.screw, delta_s)
        screw_error = self._screw_error(screw)
        if screw_error > bound:
            return screw_error, None
        new = self._retract_blocks(state, screw, delta_y)
        if bound < math.inf:
            lower = screw_error + self._articulation_error_lower_bound(new)
            if lower > bound:
                return lower, None
        self._cache(new)["error"] = self._block_error(new) + screw_error
        return self._cache(new)["error"], new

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
                linear_change = problem.linearized_cost_change(lin, delta_y, delta_s, self.lam, diagonal)
                if linear_change >= 0:
                    # a new error above this bound is a failed try whatever its exact value (cost change below
                    # -2e-5 of the error: no fidelity, no convergence), so the blocks need not be evaluated
                    bound = self._error * (1.0 + 2.0 * p.relative_error_tol) if self._error > 0 else math.inf
                    new_error, new_state = problem.try_step(self.state, delta_y, delta_s, bound)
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
