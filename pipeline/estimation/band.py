"""The calibrated band: the twist's 3-sigma bounds the operator sees, widened for what the factor graph's noise
models leave out.

The graph's marginal covariance is exact for its own model: independent errors on every flow point and every
kinematic measurement, an ideal joint, a rigid grasp, and one joint type known. Measured on closed-loop trials
(``python -m bench.open_cabinet``; docs/opening.md, "Is the 3-sigma band honest?") that marginal held the true
twist within 3 sigma in 10-45 % of the trials, with the truth 4-20 sigma away at the median. Three things it leaves
out, and what the band does about each:

1. **One prediction's points are not independent.** The network reads the part once; its hundreds of points
   share that reading, so a wrong guess is wrong at every point together. The band counts each prediction as
   ``band_effective_points`` independent points: its information in the screw marginal is scaled by
   ``band_effective_points / N`` (:func:`deflated_marginal`). The estimate itself is unchanged.
2. **The model is not the world.** The hand is not rigidly fixed to the part (the fingers give under a 10-40 N
   pull) and a simulated joint is not ideal, so the axis the kinematics converge to differs from the nominal one
   by a few tenths of a degree and millimetres, however many measurements come in. A floor covariance on the
   screw variables (``band_direction_floor`` [rad] on the axis or sliding direction, ``band_point_floor`` [m] on
   the axis point) keeps the band from shrinking below that (:func:`floor_covariance`). Early in the motion the
   same compliance matters more: the hand drifts about a millimetre sideways off the part's path whatever the
   distance travelled, so after 5 mm its direction is up to 0.1 rad off. The direction floor grows by
   ``band_grasp_slack / travel`` (:func:`slack_angle`).
3. **The joint type and the hinge's side are decisions.** A revolute twist (|omega| = 1) and a prismatic one
   (omega = 0, |v| = 1) are far apart, and so are a hinge and its mirror on the other side of the handle
   (``(v, -omega)``: the same motion at the grasp, turning the other way). The chosen hypothesis' marginal says
   nothing about either. The band is the mixture of the chosen twist, the other joint type and the mirrored hinge,
   its second moment about the chosen twist with the chosen one's own spread kept in full (:func:`mixture`). Each
   alternative is weighted by its posterior probability against the chosen one, ``exp(-cost / 2)`` with the
   evidence counted as the band counts it (the two weights scaled down together should they sum above 1). While
   vision alone cannot tell a hinge from a slide the band is wide; once the arm has moved, the kinematics decide
   and it narrows.

The settings are pipeline.estimation.estimator.EstimatorConfig's ``band_*`` fields, fitted on 30 closed-loop trials
(the ambiguous cabinet's seeds 0-4, held-out objects 50001-50013). All functions here are pure numpy; the estimator
calls them with its hypotheses' matrices.
"""

from __future__ import annotations

import math

import numpy as np


def _schur(info: np.ndarray, n: int) -> np.ndarray:
    """The information (n, n) on the first n variables of ``info`` (n + 1, n + 1) with the last one marginalised."""
    a, b, c = info[:n, :n], info[:n, n:], info[n:, n:]
    return a - b @ np.linalg.solve(c, b.T)


def _inverse_psd(matrix: np.ndarray, floor: float = 1e-15) -> np.ndarray:
    """Inverse of a symmetric positive semi-definite matrix, eigenvalues clipped below at ``floor`` x the largest
    (Cholesky when it is well conditioned, the common case)."""
    sym = 0.5 * (matrix + matrix.T)
    try:
        inv_L = np.linalg.inv(np.linalg.cholesky(sym))
        out = inv_L.T @ inv_L
        if np.all(np.isfinite(out)):
            return out
    except np.linalg.LinAlgError:
        pass
    values, vectors = np.linalg.eigh(sym)
    values = np.maximum(values, floor * max(float(values[-1]), 1e-300))
    return (vectors / values) @ vectors.T


def deflated_marginal(
    cov_screw: np.ndarray, vision_info: list[np.ndarray], alphas: list[float], scale_prior_info: float
) -> np.ndarray:
    """The screw variables' marginal covariance (n, n) with each vision factor's information scaled by its alpha.

    ``cov_screw`` (n, n) is the graph's marginal of the n screw variables. ``vision_info[i]`` (n + 1, n + 1) is
    vision factor i's information J^T J on the screw variables and, last, the log flow scale, which only the
    vision factors and its prior (information ``scale_prior_info``) touch. So the scale marginalises out of the
    vision part alone, and the screw information is that of the rest plus the vision's Schur complement:
    swapping the complement of sum(V_i) for that of sum(alpha_i V_i) is exact for the linearised graph."""
    n = cov_screw.shape[0]
    if not vision_info:
        return cov_screw
    prior = np.zeros((n + 1, n + 1))
    prior[n, n] = scale_prior_info
    full = sum(vision_info) + prior
    scaled = sum(a * v for a, v in zip(alphas, vision_info, strict=True)) + prior
    info = _inverse_psd(cov_screw) - _schur(full, n) + _schur(scaled, n)
    try:
        inv_L = np.linalg.inv(np.linalg.cholesky(0.5 * (info + info.T)))
        out = inv_L.T @ inv_L
        if np.all(np.isfinite(out)):
            return out
    except np.linalg.LinAlgError:
        pass
    # The vision's information, taken at another linearisation point than the marginal, exceeds it: fall back on
    # the bound the exact swap always meets (info >= alpha x the marginal's information).
    return cov_screw / min(alphas)


def floor_covariance(dims: list[int], direction_floor: float, point_floor: float) -> np.ndarray:
    """Block-diagonal floor on the screw variables, ``dims`` their tangent dimensions in key order: 2 (a Unit3: a
    direction, std ``direction_floor`` [rad]) or 3 (a Point3: the axis point, std ``point_floor`` [m])."""
    diag = np.concatenate([np.full(d, direction_floor if d == 2 else point_floor) ** 2 for d in dims])
    return np.diag(diag)


def slack_angle(travel: float, slack: float, cap: float) -> float:
    """[rad] std of a direction read from a hand that moved ``travel`` [m] while drifting up to ``slack`` [m]
    (std) sideways off the part's path: ``slack / travel``, at most ``cap``; 0 before the hand has moved (then no
    kinematics inform the direction)."""
    if travel <= 0.0:
        return 0.0
    return min(slack / travel, cap)


def posterior_weight(cost: float, rival_cost: float) -> float:
    """The posterior probability of a hypothesis against its rival from their chi-square costs (equal priors):
    1 / (1 + exp((cost - rival_cost) / 2))."""
    return 1.0 / (1.0 + math.exp(min((cost - rival_cost) / 2.0, 700.0)))


def mixture(
    xi_chosen: np.ndarray, cov_chosen: np.ndarray, others: list[tuple[float, np.ndarray, np.ndarray]]
) -> np.ndarray:
    """(6, 6) a bound on the second moment about ``xi_chosen`` (6,) of a mixture: the chosen hypothesis' Gaussian
    (covariance ``cov_chosen`` (6, 6)) and, for each (weight, xi (6,), covariance (6, 6)) in ``others``, another's.
    Centred on the reported twist, it covers a rival with 3 sigma when the rival's weight is above 1/9.

    The chosen one's covariance is counted in full, not by its weight 1 - sum(w): the robot acts on the chosen
    twist, and its own spread must not shrink because a rival is likely (measured: a sliding door's direction,
    7 deg off after 7 mm of travel, was held by the chosen hypothesis' spread and hidden by a weight of 0.06 that
    came from a hinge rival). The bound exceeds the mixture's second moment by sum(w) x ``cov_chosen``."""
    total = sum(w for w, _, _ in others)
    if not -1e-9 <= total <= 1.0 + 1e-9:
        raise ValueError(f"mixture weights must sum to at most 1; the others' sum to {total}")
    out = np.array(cov_chosen, dtype=float)
    for w, xi, cov in others:
        d = np.asarray(xi) - xi_chosen
        out = out + w * (cov + np.outer(d, d))
    return 0.5 * (out + out.T)
