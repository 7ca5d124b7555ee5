"""Batched SE(3) maps in GTSAM's conventions, for K poses at once in numpy.

The batch solver (:mod:`.batch`) evaluates K articulation factors and pose priors per linearisation; GTSAM's
scalar maps cost a Python round trip each. These are the same maps on stacked arrays:

- twists in GTSAM order ``[omega; v]`` (rad, m), shape (K, 6);
- poses as homogeneous matrices (K, 4, 4);
- ``expmap`` / ``logmap`` as ``gtsam.Pose3.Expmap`` / ``Logmap``, with Pose3's retraction ``T exp(delta)``;
- ``expmap_derivative`` the right Jacobian Jr(x) (``Pose3.ExpmapDerivative``), ``logmap_derivative`` its
  inverse at ``Logmap(T)`` (``Pose3.LogmapDerivative``), ``adjoint`` as ``Pose3.AdjointMap``.

Small angles use Taylor series where the closed forms cancel; near-pi rotations (rare: residuals of a far start)
go through GTSAM's own Rot3.Logmap one by one. tests/test_batch.py checks every map against GTSAM to 1e-12.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

_SERIES_BELOW = 1e-2
"""[rad] below this rotation angle the coefficients are Taylor series (error < angle^6 / 5040 < 1e-15)."""


_SKEW_INDEX = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])
_ROW, _COL = np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3)
_EYE9 = np.eye(3).reshape(9)
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
# Small (K, 3) and (K, 9) arrays: one gather and one product beat broadcasting over an inner axis of 3, and
# np.cross, several times over (measured at K = 300).


def skew(w: np.ndarray) -> np.ndarray:
    """(K, 3) -> (K, 3, 3) with ``skew(w)[k] @ p == cross(w[k], p)``."""
    return _skew9(w).reshape(-1, 3, 3)


def _skew9(w: np.ndarray) -> np.ndarray:
    """(K, 3) -> (K, 9) skew matrices, row-major."""
    return w[:, _SKEW_INDEX] * _SKEW_SIGN


def _outer9(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 3), (K, 3) -> (K, 9) outer products ``a b^T``, row-major."""
    return a[:, _ROW] * b[:, _COL]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (K, 3) arrays."""
    return a[:, _NEXT] * b[:, _PREV] - a[:, _PREV] * b[:, _NEXT]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (K,) of (K, 3) arrays."""
    return np.einsum("ki,ki->k", a, b)


class _Coefficients:
    """The scalar coefficients (K,) of the SO(3) and SE(3) series at squared angles ``theta2`` (K,) [rad^2]:

    a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3 (exp and Jr), d = 1 / t^2 - (1 + cos t) / (2 t
    sin t) (Jr^-1 and Logmap), c2 = (1 - t^2 / 2 - cos t) / t^4 and c4 = (t - sin t - t^3 / 6) / t^5 (Q).
    Taylor series below ``_SERIES_BELOW``, closed forms above; only the branches some row needs are computed.
    """

    def __init__(self, theta2: np.ndarray) -> None:
        self.theta2 = theta2
        small = theta2 < _SERIES_BELOW**2
        self._all_small, self._none_small = bool(small.all()), not small.any()
        self._small = small
        if not self._all_small:
            t = np.sqrt(np.where(small, 1.0, theta2))  # 1 in the rows the series covers: no division by zero
            self._t, self._t2, self._sin, self._cos = t, t * t, np.sin(t), np.cos(t)

    def _pick(self, series, exact) -> np.ndarray:
        if self._all_small:
            return series(self.theta2)
        if self._none_small:
            return exact()
        return np.where(self._small, series(self.theta2), exact())

    @property
    def a(self) -> np.ndarray:
        return self._pick(lambda x: 1.0 - x / 6.0 + x * x / 120.0, lambda: self._sin / self._t)

    @property
    def b(self) -> np.ndarray:
        return self._pick(lambda x: 0.5 - x / 24.0 + x * x / 720.0, lambda: (1.0 - self._cos) / self._t2)

    @property
    def c(self) -> np.ndarray:
        return self._pick(
            lambda x: 1.0 / 6.0 - x / 120.0 + x * x / 5040.0, lambda: (self._t - self._sin) / (self._t2 * self._t)
        )

    @property
    def d(self) -> np.ndarray:
        return self._pick(
            lambda x: 1.0 / 12.0 + x / 720.0 + x * x / 30240.0,
            lambda: 1.0 / self._t2 - (1.0 + self._cos) / (2.0 * self._t * self._sin),
        )

    def c2_c4(self, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c2, c4) given b and c: ``c2 = (b - 1/2) / t^2`` and ``c4 = (c - 1/6) / t^2`` above the series."""
        c2 = self._pick(lambda x: -1.0 / 24.0 + x / 720.0 - x * x / 40320.0, lambda: (b - 0.5) / self._t2)
        c4 = self._pick(lambda x: -1.0 / 120.0 + x / 5040.0 - x * x / 362880.0, lambda: (c - 1.0 / 6.0) / self._t2)
        return c2, c4


_MUL_A = np.array([3 * i + m for i in range(3) for j in range(3) for m in range(3)])
_MUL_B = np.array([3 * m + j for i in range(3) for j in range(3) for m in range(3)])


def _matmul9(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Row-wise 3x3 products of (K, 9) row-major matrices -> (K, 9) (a batched @ of 3x3 costs twice this)."""
    return (A[:, _MUL_A] * B[:, _MUL_B]).reshape(-1, 9, 3).sum(axis=2)


def _q_matrix9(w: np.ndarray, v: np.ndarray, k: _Coefficients) -> np.ndarray:
    """(K, 9) GTSAM's ``Pose3::ComputeQforExpmapDerivative`` at ``[w; v]``: the lower-left block of the right
    Jacobian of SE(3), Barfoot's Q with the odd terms' signs flipped,

        Q = -V/2 + c (WV + VW - WVW) + c2 (WWV + VWW - 3 WVW) - (c2 - 3 c4)/2 (WVWW + WWVW),

    with W = hat(w), V = hat(v), written with WV = v w^T - (w.v) I, WVW = -(w.v) W, WWV + VWW = hat(w x (w x v))
    - 2 (w.v) W and W^2 = w w^T - |w|^2 I, so that only vectors are multiplied."""
    c = k.c
    c2, c4 = k.c2_c4(k.b, c)
    wv = _dot(w, v)
    W = _skew9(w)
    sym = _outer9(v, w) + _outer9(w, v) - 2.0 * wv[:, None] * _EYE9  # WV + VW
    W2 = _outer9(w, w) - k.theta2[:, None] * _EYE9
    return (
        -0.5 * _skew9(v)
        + c[:, None] * (sym + wv[:, None] * W)
        + c2[:, None] * (_skew9(_cross(w, _cross(w, v))) + wv[:, None] * W)
        + ((c2 - 3.0 * c4) * wv)[:, None] * W2
    )


def expmap(x: np.ndarray) -> np.ndarray:
    """``Pose3.Expmap`` of twists (K, 6) ``[omega; v]`` -> (K, 4, 4)."""
    w, v = x[:, :3], x[:, 3:]
    theta2 = _dot(w, w)
    k = _Coefficients(theta2)
    b = k.b[:, None]
    wxv = _cross(w, v)
    T = np.zeros((len(x), 4, 4))
    T[:, :3, :3] = (k.a[:, None] * _skew9(w) + b * (_outer9(w, w) - theta2[:, None] * _EYE9) + _EYE9).reshape(-1, 3, 3)
    T[:, :3, 3] = v + b * wxv + k.c[:, None] * _cross(w, wxv)
    T[:, 3, 3] = 1.0
    return T


def expmap_derivative(x: np.ndarray) -> np.ndarray:
    """``Pose3.ExpmapDerivative``: the right Jacobian Jr(x) (K, 6, 6) of twists (K, 6),
    ``Exp(x + dx) ~ Exp(x) Exp(Jr(x) dx)``."""
    w = x[:, :3]
    theta2 = _dot(w, w)
    k = _Coefficients(theta2)
    Jr = (_EYE9 - k.b[:, None] * _skew9(w) + k.c[:, None] * (_outer9(w, w) - theta2[:, None] * _EYE9)).reshape(-1, 3, 3)
    J = np.zeros((len(x), 6, 6))
    J[:, :3, :3] = Jr
    J[:, 3:, 3:] = Jr
    J[:, 3:, :3] = _q_matrix9(w, x[:, 3:], k).reshape(-1, 3, 3)
    return J


def _ray_basis(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The fixed matrices of :func:`expmap_along` for ``xi = [w; v]`` (6,), built from Python floats (a dozen numpy
    calls on 3-vectors cost more than all K rows): ``(basis (7, 9) = [W, W^2, hat(v), WV + VW, W, hat(w x (w x v)),
    W^2] row-major, translation basis (3, 3) = [v, w x v, w x (w x v)], |w|^2, w . v)``."""
    w0, w1, w2, v0, v1, v2 = (float(c) for c in xi)
    ww, wv = w0 * w0 + w1 * w1 + w2 * w2, w0 * v0 + w1 * v1 + w2 * v2
    c0, c1, c2 = w1 * v2 - w2 * v1, w2 * v0 - w0 * v2, w0 * v1 - w1 * v0  # w x v
    d0, d1, d2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0  # w x (w x v)
    W = [0.0, -w2, w1, w2, 0.0, -w0, -w1, w0, 0.0]
    W2 = [w0 * w0 - ww, w0 * w1, w0 * w2, w1 * w0, w1 * w1 - ww, w1 * w2, w2 * w0, w2 * w1, w2 * w2 - ww]
    V = [0.0, -v2, v1, v2, 0.0, -v0, -v1, v0, 0.0]
    sym = [2 * w0 * v0 - 2 * wv, v0 * w1 + w0 * v1, v0 * w2 + w0 * v2,
           v1 * w0 + w1 * v0, 2 * w1 * v1 - 2 * wv, v1 * w2 + w1 * v2,
           v2 * w0 + w2 * v0, v2 * w1 + w2 * v1, 2 * w2 * v2 - 2 * wv]  # fmt: skip
    S = [0.0, -d2, d1, d2, 0.0, -d0, -d1, d0, 0.0]
    basis = np.array([W, W2, V, sym, W, S, W2])
    translation = np.array([[v0, v1, v2], [c0, c1, c2], [d0, d1, d2]])
    return basis, translation, ww, wv


def _expmap_along_closed(th: np.ndarray, basis: np.ndarray, translation: np.ndarray, ww: float) -> np.ndarray:
    """:func:`expmap_along`'s poses (K, 4, 4) by the closed forms in ``phi = t |w|``: ``a t = sin(phi) / |w|``,
    ``b t^2 = (1 - cos phi) / |w|^2``, ``c t^3 = (phi - sin phi) / |w|^3`` -- no division by the angle, so no
    series near 0 (their absolute error stays at round-off); ``w = 0`` is a translation."""
    K = len(th)
    T = np.zeros((K, 4, 4))
    T[:, 3, 3] = 1.0
    if ww == 0.0:
        T[:, 0, 0] = T[:, 1, 1] = T[:, 2, 2] = 1.0
        T[:, :3, 3] = th[:, None] * translation[0]
        return T
    n = math.sqrt(ww)
    phi = th * n
    s, c = np.sin(phi), np.cos(phi)
    coefficients = np.empty((K, 3))
    coefficients[:, 0] = s / n  # a t
    coefficients[:, 1] = (1.0 - c) / ww  # b t^2
    coefficients[:, 2] = (phi - s) / (ww * n)  # c t^3
    T[:, :3, :3] = (coefficients[:, :2] @ basis[:2] + _EYE9).reshape(K, 3, 3)
    coefficients[:, 0] = th
    T[:, :3, 3] = coefficients @ translation
    return T


def expmap_along(xi: np.ndarray, theta: np.ndarray, derivative: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """``Pose3.Expmap`` (K, 4, 4) and ``ExpmapDerivative`` (K, 6, 6) of the twists ``theta_k xi`` on one ray:
    ``xi`` (6,) ``[omega; v]``, ``theta`` (K,). The same maps as :func:`expmap` and :func:`expmap_derivative`,
    but every matrix is a per-k scalar times a fixed matrix of ``xi``, so one small product builds all K:
    ``R = I + a t W + b t^2 W^2``, ``Jr = I - b t W + c t^2 W^2``, ``t = t v + b t^2 w x v + c t^3 w x (w x v)``
    and Q (see _q_matrix9) with ``w -> t w``, ``v -> t v``. Without ``derivative`` the Jacobian is None."""
    basis, translation, ww, wv = _ray_basis(xi)
    th = np.asarray(theta, dtype=np.float64)
    if not derivative:
        return _expmap_along_closed(th, basis, translation, ww), None
    t2 = th * th
    t3 = t2 * th
    k = _Coefficients(t2 * ww)
    a, b, c = k.a, k.b, k.c
    K = len(th)
    T = np.zeros((K, 4, 4))
    T[:, :3, :3] = (np.stack([a * th, b * t2], 1) @ basis[:2] + _EYE9).reshape(K, 3, 3)
    T[:, :3, 3] = np.stack([th, b * t2, c * t3], 1) @ translation
    T[:, 3, 3] = 1.0
    if not derivative:
        return T, None
    c2, c4 = k.c2_c4(b, c)
    coefficients = np.zeros((K, 2, 7))  # rows: Jr - I, Q over the 7 basis matrices
    coefficients[:, 0, 0], coefficients[:, 0, 1] = -b * th, c * t2
    coefficients[:, 1, 2], coefficients[:, 1, 3] = -0.5 * th, c * t2
    coefficients[:, 1, 4], coefficients[:, 1, 5] = (c + c2) * t3 * wv, c2 * t3
    coefficients[:, 1, 6] = (c2 - 3.0 * c4) * t2 * t2 * wv
    blocks = (coefficients.reshape(2 * K, 7) @ basis).reshape(K, 2, 3, 3)
    blocks[:, 0] += np.eye(3)
    J = np.zeros((K, 6, 6))
    J[:, :3, :3] = blocks[:, 0]
    J[:, 3:, 3:] = blocks[:, 0]
    J[:, 3:, :3] = blocks[:, 1]
    return T, J


def rot_logmap(R: np.ndarray) -> np.ndarray:
    """``Rot3.Logmap`` of rotations (K, 3, 3) -> (K, 3) [rad]: GTSAM's trace formula, with its second-order series
    where the trace is within 1e-6 of 3; near pi (trace + 1 < 1e-3) GTSAM itself, one rotation at a time."""
    tr = np.trace(R, axis1=1, axis2=2)
    tr_3 = tr - 3.0
    normal = tr_3 < -1e-6
    theta = np.arccos(np.clip(np.where(normal, (tr - 1.0) / 2.0, 0.0), -1.0, 1.0))
    magnitude = np.where(
        normal, theta / (2.0 * np.sin(np.where(normal, theta, 1.0))), 0.5 - tr_3 / 12.0 + tr_3**2 / 60.0
    )
    omega = magnitude[:, None] * np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1
    )
    for k in np.flatnonzero(tr + 1.0 < 1e-3):
        omega[k] = gtsam.Rot3.Logmap(gtsam.Rot3(R[k]))
    return omega


def logmap(T: np.ndarray) -> np.ndarray:
    """``Pose3.Logmap`` of poses (K, 4, 4) -> twists (K, 6) ``[omega; v]``."""
    w = rot_logmap(T[:, :3, :3])
    t = T[:, :3, 3]
    d = _Coefficients(_dot(w, w)).d
    wxt = _cross(w, t)
    u = t - 0.5 * wxt + d[:, None] * _cross(w, wxt)
    return np.concatenate([w, u], axis=1)


def logmap_derivative(xi: np.ndarray) -> np.ndarray:
    """``Pose3.LogmapDerivative`` at ``T = Exp(xi)``, given ``xi = Logmap(T)`` (K, 6): Jr(xi)^-1 (K, 6, 6)."""
    w, v = xi[:, :3], xi[:, 3:]
    theta2 = _dot(w, w)
    k = _Coefficients(theta2)
    Jw = _EYE9 + 0.5 * _skew9(w) + k.d[:, None] * (_outer9(w, w) - theta2[:, None] * _EYE9)
    J = np.zeros((len(xi), 6, 6))
    J[:, :3, :3] = Jw.reshape(-1, 3, 3)
    J[:, 3:, 3:] = J[:, :3, :3]
    if theta2.max(initial=0.0) < _SERIES_BELOW**2:
        # Jr^-1 = I + ad/2 + ad^2/12 - ad^4/720 + ad^6/30240 ..., ad = [[W, 0], [V, W]], whose lower-left block is
        # V/2 + S/12 - (S W^2 + W^2 S)/720 with S = WV + VW, up to |v| |w|^5 / 5040 (< 2e-14 |v| below 1e-2 rad)
        wv = _dot(w, v)
        S = _outer9(v, w) + _outer9(w, v) - 2.0 * wv[:, None] * _EYE9
        W2 = _outer9(w, w) - theta2[:, None] * _EYE9
        J[:, 3:, :3] = (0.5 * _skew9(v) + S / 12.0 - (_matmul9(S, W2) + _matmul9(W2, S)) / 720.0).reshape(-1, 3, 3)
    else:
        J[:, 3:, :3] = -_matmul9(_matmul9(Jw, _q_matrix9(w, v, k)), Jw).reshape(-1, 3, 3)
    return J


def adjoint(T: np.ndarray) -> np.ndarray:
    """``Pose3.AdjointMap`` (K, 6, 6) of poses (K, 4, 4), GTSAM order: ``[[R, 0], [hat(t) R, R]]``."""
    R = T[:, :3, :3]
    Ad = np.zeros((len(T), 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = skew(T[:, :3, 3]) @ R
    return Ad


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (K, 4, 4)."""
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -(T[:, :3, :3] * T[:, :3, 3, None]).sum(axis=1)  # -R^T t
    out[:, 3, 3] = 1.0
    return out
