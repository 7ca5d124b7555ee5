"""Screw theory for one-degree-of-freedom joints (paper section "Screw Theory Background").

A twist is ``xi = (v, omega)`` in R^6 -- the paper's order, linear part first -- and ``exp(xi_hat * theta)`` is
the rigid transform of the moving part A relative to the base frame B after a motion ``theta``:
``T_B_A = exp(xi_hat * theta)`` and ``T_world_A = T_world_B @ T_B_A``.

GTSAM stores tangent vectors of Pose3 as ``[omega; v]``. The conversion between the two orders happens in
:func:`to_gtsam_order` / :func:`from_gtsam_order` and nowhere else.

Conventions (docs/architecture.md): a revolute twist has ``|omega| = 1`` and ``omega . v = 0`` (theta in rad); a
prismatic twist has ``omega = 0`` and ``|v| = 1`` (theta in m). Twists are expressed in the grasp frame B, whose
origin is the grasp point, so ``|v| / |omega|`` is the distance from the grasp point to a revolute axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

JointType = Literal["revolute", "prismatic"]

PRISMATIC_OMEGA_THRESHOLD = 0.01
"""The paper's check: a twist scaled to unit norm with |omega| below this is prismatic (axis >~ 100 m away)."""

_SMALL_ANGLE = 1e-8  # [rad] below this, series expansions replace the closed forms


def _as_vec(x: np.ndarray, n: int, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}")
    return x


def hat3(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of ``w``: ``hat3(w) @ p == cross(w, p)``. (3,) -> (3, 3)."""
    w = _as_vec(w, 3, "w")
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def vee3(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat3`. (3, 3) -> (3,)."""
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


def hat(xi: np.ndarray) -> np.ndarray:
    """The se(3) matrix ``[[hat3(omega), v], [0, 0]]`` of a twist ``xi = (v, omega)``. (6,) -> (4, 4)."""
    xi = _as_vec(xi, 6, "xi")
    X = np.zeros((4, 4))
    X[:3, :3] = hat3(xi[3:])
    X[:3, 3] = xi[:3]
    return X


def vee(X: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (4, 4) -> ``(v, omega)`` (6,)."""
    return np.concatenate([X[:3, 3], vee3(X[:3, :3])])


def to_gtsam_order(xi: np.ndarray) -> np.ndarray:
    """``(v, omega)`` -> GTSAM's ``[omega; v]``. Works on (..., 6) arrays."""
    xi = np.asarray(xi, dtype=np.float64)
    return np.concatenate([xi[..., 3:], xi[..., :3]], axis=-1)


def from_gtsam_order(xi_gtsam: np.ndarray) -> np.ndarray:
    """GTSAM's ``[omega; v]`` -> ``(v, omega)``. Works on (..., 6) arrays."""
    xi_gtsam = np.asarray(xi_gtsam, dtype=np.float64)
    return np.concatenate([xi_gtsam[..., 3:], xi_gtsam[..., :3]], axis=-1)


def covariance_from_gtsam_order(cov_gtsam: np.ndarray) -> np.ndarray:
    """(6, 6) a twist covariance in GTSAM's ``[omega; v]`` order reordered to ``(v, omega)``."""
    order = [3, 4, 5, 0, 1, 2]
    return np.asarray(cov_gtsam, dtype=np.float64)[np.ix_(order, order)]


def _rotation_series(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) with their Taylor series near t = 0."""
    t2 = theta * theta
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    sin, cos = np.sin(safe), np.cos(safe)
    a = np.where(small, 1 - t2 / 6, sin / safe)
    b = np.where(small, 0.5 - t2 / 24, (1 - cos) / (safe * safe))
    c = np.where(small, 1 / 6 - t2 / 120, (safe - sin) / (safe * safe * safe))
    return a, b, c


def hat3_batch(w: np.ndarray) -> np.ndarray:
    """(K, 3) -> (K, 3, 3) skew matrices."""
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return W


def exp_batch(xi_theta: np.ndarray) -> np.ndarray:
    """``exp(hat(x))`` for a batch of twists already multiplied by theta: (K, 6) ``(v, omega)`` -> (K, 4, 4)."""
    x = np.asarray(xi_theta, dtype=np.float64)
    v, w = x[:, :3], x[:, 3:]
    a, b, c = _rotation_series(np.sqrt(np.einsum("ki,ki->k", w, w)))
    W = hat3_batch(w)
    W2 = W @ W
    T = np.zeros((len(x), 4, 4))
    T[:, :3, :3] = a[:, None, None] * W + b[:, None, None] * W2
    T[:, 0, 0] += 1.0
    T[:, 1, 1] += 1.0
    T[:, 2, 2] += 1.0
    V = b[:, None, None] * W + c[:, None, None] * W2  # V - I
    T[:, :3, 3] = v + (V @ v[:, :, None])[:, :, 0]
    T[:, 3, 3] = 1.0
    return T


def exp(xi: np.ndarray, theta: float = 1.0) -> np.ndarray:
    """The exponential map ``exp(hat(xi) * theta)`` in SE(3) for any twist (6,), as a (4, 4) transform.

    For ``|omega| = 1`` this is the paper's closed form
    ``[[exp(hat(omega) theta), (I - exp(hat(omega) theta)) (omega x v) + omega omega^T v theta], [0, 1]]``.
    """
    xi = _as_vec(xi, 6, "xi")
    return exp_batch((xi * float(theta))[None])[0]


def log_batch(T: np.ndarray) -> np.ndarray:
    """Logarithm of a batch of rigid transforms: (K, 4, 4) -> (K, 6) ``(v, omega)`` with ``|omega| <= pi``."""
    T = np.asarray(T, dtype=np.float64)
    R, p = T[:, :3, :3], T[:, :3, 3]
    cos_t = np.clip((R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1) / 2, -1.0, 1.0)
    t = np.arccos(cos_t)
    axial = np.empty((len(T), 3))
    axial[:, 0] = R[:, 2, 1] - R[:, 1, 2]
    axial[:, 1] = R[:, 0, 2] - R[:, 2, 0]
    axial[:, 2] = R[:, 1, 0] - R[:, 0, 1]
    sin_t = np.sin(t)
    regular = sin_t > 1e-6
    # t / (2 sin t), and its first-order limit 1/2 for tiny rotations (R - R^T = 2 hat(w))
    w = axial * np.where(regular, t / (2 * np.where(regular, sin_t, 1.0)), 0.5)[:, None]
    for k in np.flatnonzero(~regular & (t > 1.0)):  # rotation by ~pi: axis from the symmetric part
        B = (R[k] + np.eye(3)) / 2
        i = int(np.argmax(np.diag(B)))
        axis = B[:, i] / np.sqrt(max(B[i, i], 1e-12))
        if axis @ axial[k] < 0:
            axis = -axis
        w[k] = axis * t[k]
    a, b, _ = _rotation_series(t)
    # V^-1 = I - W/2 + (1/t^2)(1 - a / (2b)) W^2
    small = t < 1e-4
    t_safe = np.where(small, 1.0, t)
    d = np.where(small, 1 / 12 + t * t / 720, (1 - a / (2 * b)) / (t_safe * t_safe))
    W = hat3_batch(w)
    Wp = (W @ p[:, :, None])[:, :, 0]
    v = p - 0.5 * Wp + d[:, None] * (W @ Wp[:, :, None])[:, :, 0]
    out = np.empty((len(T), 6))
    out[:, :3], out[:, 3:] = v, w
    return out


def log(T: np.ndarray) -> np.ndarray:
    """Logarithm of one rigid transform: (4, 4) -> (6,) ``(v, omega)``, so that ``exp(log(T)) == T``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T must have shape (4, 4), got {T.shape}")
    return log_batch(T[None])[0]


def inverse_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    out = np.empty(T.shape)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])  # -R^T t
    out[..., 3, :3] = 0.0
    out[..., 3, 3] = 1.0
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a rigid transform (4, 4) for twists (v, omega): a twist in frame b, expressed in a, is
    ``adjoint(T_a_b) @ xi_b`` (v_a = R v_b + p x R omega_b, omega_a = R omega_b)."""
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3], Ad[3:, 3:] = R, R
    Ad[:3, 3:] = hat3(p) @ R
    return Ad


def check_rigid_transform(T: np.ndarray, name: str, tol: float = 1e-6) -> np.ndarray:
    """Return ``T`` as float64 (4, 4), or raise ``ValueError`` naming ``name`` if it is not a rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) rigid transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or inf: {T.tolist()}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1) > tol:
        raise ValueError(f"{name} has a rotation block that is not orthonormal with det +1: {R.tolist()}")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {T[3].tolist()}")
    return T


# --------------------------------------------------------------------------------------------------------------
# Joint parameters <-> twist


@dataclass(frozen=True)
class JointParameters:
    """A screw joint described geometrically, in the frame its twist is expressed in."""

    joint_type: JointType
    """"revolute" or "prismatic" (a revolute joint with nonzero pitch is a helical screw)."""
    axis_direction: np.ndarray
    """(3,) unit: the rotation axis (revolute) or the translation direction (prismatic), opening sign."""
    axis_point: np.ndarray
    """(3,) [m] the point of a revolute axis closest to the frame origin; the origin for prismatic joints."""
    pitch: float
    """[m/rad] translation per radian along the axis (0 for a pure hinge); 0 for prismatic joints."""


def is_prismatic(xi: np.ndarray, threshold: float = PRISMATIC_OMEGA_THRESHOLD) -> bool:
    """The paper's prismatic check ``|omega| < 0.01``, applied to the twist scaled to unit norm.

    Scaling first makes the check independent of the arbitrary scale of ``xi`` (``(xi s, theta / s)`` give the
    same motion). With the twist in the grasp frame, ``|v| = r |omega|`` for an axis at distance ``r`` from the
    grasp point, so the threshold 0.01 calls a joint prismatic when its axis is more than ~100 m away.
    """
    xi = _as_vec(xi, 6, "xi")
    norm = np.linalg.norm(xi)
    if norm == 0:
        raise ValueError("xi is zero: a zero twist describes no motion and has no joint type")
    return bool(np.linalg.norm(xi[3:]) / norm < threshold)


def normalize_twist(xi: np.ndarray, threshold: float = PRISMATIC_OMEGA_THRESHOLD) -> tuple[np.ndarray, float]:
    """Scale ``xi`` to the label convention; returns ``(xi_normalized, scale)`` with ``xi = xi_normalized * scale``.

    Prismatic (per :func:`is_prismatic`): ``omega = 0`` and ``|v| = 1``. Otherwise ``|omega| = 1``. A motion
    ``theta`` along ``xi`` is the motion ``theta * scale`` along ``xi_normalized``.
    """
    xi = _as_vec(xi, 6, "xi")
    if is_prismatic(xi, threshold):
        scale = float(np.linalg.norm(xi[:3]))
        return np.concatenate([xi[:3] / scale, np.zeros(3)]), scale
    scale = float(np.linalg.norm(xi[3:]))
    return xi / scale, scale


def twist_from_joint(
    joint_type: JointType, axis_direction: np.ndarray, axis_point: np.ndarray | None = None, pitch: float = 0.0
) -> np.ndarray:
    """The normalised twist (6,) ``(v, omega)`` of a joint; ``axis_point`` (3,) is needed for revolute joints."""
    d = _as_vec(axis_direction, 3, "axis_direction")
    d = d / np.linalg.norm(d)
    if joint_type == "prismatic":
        return np.concatenate([d, np.zeros(3)])
    if joint_type != "revolute":
        raise ValueError(f"joint_type must be 'revolute' or 'prismatic', got {joint_type!r}")
    if axis_point is None:
        raise ValueError("a revolute joint needs axis_point, a point on its axis")
    q = _as_vec(axis_point, 3, "axis_point")
    return np.concatenate([-np.cross(d, q) + pitch * d, d])


def joint_from_twist(xi: np.ndarray, threshold: float = PRISMATIC_OMEGA_THRESHOLD) -> JointParameters:
    """Geometric joint parameters of a twist (6,) ``(v, omega)``, any scale; inverse of :func:`twist_from_joint`."""
    xi_n, _ = normalize_twist(xi, threshold)
    v, w = xi_n[:3], xi_n[3:]
    if not w.any():
        return JointParameters("prismatic", v.copy(), np.zeros(3), 0.0)
    return JointParameters("revolute", w.copy(), np.cross(w, v), float(w @ v))


def project_theta(log_B_A: np.ndarray, xi: np.ndarray) -> float:
    """[rad or m] least-squares configuration theta with ``log_B_A ~ theta xi`` (both (6,), (v, omega)): how far
    along the screw ``xi`` a pose whose log relative to the base frame is ``log_B_A`` lies."""
    xi = np.asarray(xi, dtype=np.float64)
    return float(np.asarray(log_B_A, dtype=np.float64) @ xi / max(float(xi @ xi), 1e-12))


def velocity_at(xi: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Velocity ``v + omega x p`` of points (M, 3) moving with twist ``xi`` (6,), both in one frame -> (M, 3)."""
    xi = _as_vec(xi, 6, "xi")
    points = np.asarray(points, dtype=np.float64)
    return xi[:3] + np.cross(xi[3:], points)


def tangent_similarity(xi_true: np.ndarray, xi_est: np.ndarray, contact_points: np.ndarray) -> float:
    """The hand-guiding metric: mean over contact points (M, 3) of ``v_true/|v_true| . v_est/|v_est|``.

    ``v = v + omega x c`` is the velocity of the contact point ``c`` under each twist; both twists and points in
    one frame. With the points sampled uniformly in theta along the true trajectory this is the paper's integral
    ``1/(theta_max - theta_min) * integral of the cosine``. 1 means identical directions, 0 perpendicular.
    """
    u_true = velocity_at(xi_true, contact_points)
    u_est = velocity_at(xi_est, contact_points)
    n_true = np.linalg.norm(u_true, axis=1)
    n_est = np.linalg.norm(u_est, axis=1)
    if np.any(n_true == 0):
        raise ValueError("a contact point lies on the true axis, where the direction of motion is undefined")
    cos = np.einsum("ij,ij->i", u_true, u_est) / (n_true * np.maximum(n_est, 1e-300))
    return float(np.mean(cos))
