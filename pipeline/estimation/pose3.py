"""gtsam.Pose3's maps for K poses at once in numpy: GTSAM's side of the project's one twist-order boundary.

The project has one SE(3) module, :mod:`pipeline.screw`, with the paper's twist order ``(v, omega)``; GTSAM's
tangent order is ``[omega; v]``, and :func:`pipeline.screw.to_gtsam_order` / :func:`pipeline.screw.from_gtsam_order`
convert at that boundary and nowhere else. The estimator's graphs and its numpy batch solver live on GTSAM's side:
these are GTSAM's own maps, Jacobians included, in GTSAM's order because they must match GTSAM's to 1e-11 (the
solver's and GTSAM's solutions are compared, and episodes replay to the bit). Nothing outside
``pipeline/estimation/`` uses them; order-free helpers (a skew matrix, a rigid inverse) are screw's.

The batch solver (:mod:`.batch`) evaluates K articulation factors and pose priors per linearisation; GTSAM's
scalar maps cost a Python round trip each. These are the same maps on stacked arrays:

- twists in GTSAM order ``[omega; v]`` (rad, m), shape (K, 6);
- poses as homogeneous matrices (K, 4, 4);
- ``expmap`` / ``logmap`` as ``gtsam.Pose3.Expmap`` / ``Logmap``, with Pose3's retraction ``T exp(delta)``;
- ``expmap_derivative`` the right Jacobian Jr(x) (``Pose3.ExpmapDerivative``), ``logmap_derivative`` its
  inverse at ``Logmap(T)`` (``Pose3.LogmapDerivative``), ``adjoint`` as ``Pose3.AdjointMap``;
- for the batch solver's linearisation: ``adjoint_inverse`` (``Ad(T^-1)`` without inverting T) and
  ``right_jacobian_along`` (``Jr(theta_k xi)`` on one ray as coefficients over seven fixed matrices).

Angles below 0.5 rad use Taylor series (to x^3 or x^7 in x = angle^2, as the largest needs), larger ones the
closed forms; near-pi rotations (rare: residuals of a far start) go through GTSAM's own Rot3.Logmap one by one.
tests/test_batch.py checks every map against GTSAM to 1e-11 or better.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from pipeline import screw

_SERIES_BELOW = 1e-2
"""[rad] below this rotation angle the coefficients are Taylor series (error < angle^6 / 5040 < 1e-15)."""


_SKEW_INDEX = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_SKEW_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])
_ROW, _COL = np.repeat(np.arange(3), 3), np.tile(np.arange(3), 3)
_EYE9 = np.eye(3).reshape(9)
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])
# Small (K, 3) and (K, 9) arrays: one gather and one product beat broadcasting over an inner axis of 3, and
# np.cross, several times over (measured at K = 300).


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


_TAYLOR_BELOW = 0.25
"""[rad^2] below this squared angle (0.5 rad) every coefficient is its Taylor series to x^7, x = angle^2 (truncation
error < 1e-16 for all six)."""

_TAYLOR = np.array(
    [
        [1, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800, 1 / 6227020800, -1 / 1307674368000],  # a
        [1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600, 1 / 87178291200, -1 / 20922789888000],
        [1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800, 1 / 1307674368000,
         -1 / 355687428096000],  # c
        [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000, 1 / 74724249600,
         3617 / 10670622842880000],  # d
        [-1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600, 1 / 87178291200, -1 / 20922789888000,
         1 / 6402373705728000],  # c2
        [-1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800, 1 / 1307674368000, -1 / 355687428096000,
         1 / 121645100408832000],  # c4
    ]
).T  # fmt: skip
"""(8, 6) Taylor coefficients in x = angle^2 of a, b, c, d, c2, c4 (see _Coefficients), columns in that order."""


def _taylor_powers(x: np.ndarray, top: float) -> np.ndarray:
    """(K, 4 or 8) powers ``x^0 ..`` of squared angles x (K,) below ``_TAYLOR_BELOW``, as many as the largest
    (``top``) needs: the first term left out of any _TAYLOR series is below 1e-16 relative."""
    terms = 4 if top < 1e-3 else 8
    powers = np.empty((len(x), terms))
    powers[:, 0] = 1.0
    powers[:, 1] = x
    x2 = x * x
    powers[:, 2:4] = powers[:, :2] * x2[:, None]
    if terms > 4:
        powers[:, 4:8] = powers[:, :4] * (x2 * x2)[:, None]
    return powers


class _Coefficients:
    """The scalar coefficients (K,) of the SO(3) and SE(3) series at squared angles ``theta2`` (K,) [rad^2]:

    a = sin t / t, b = (1 - cos t) / t^2, c = (t - sin t) / t^3 (exp and Jr), d = 1 / t^2 - (1 + cos t) / (2 t
    sin t) (Jr^-1 and Logmap), c2 = (1 - t^2 / 2 - cos t) / t^4 and c4 = (t - sin t - t^3 / 6) / t^5 (Q).
    All rows below ``_TAYLOR_BELOW``: the Taylor series to x^3 or x^7, x = t^2, as many terms as the largest angle
    needs (the usual case: residuals and steps are small). Otherwise short Taylor series below ``_SERIES_BELOW``,
    closed forms above; only the branches some row needs are computed.
    """

    def __init__(self, theta2: np.ndarray) -> None:
        self.theta2 = theta2
        top = float(theta2.max(initial=0.0))
        self._taylor = False
        if top < _TAYLOR_BELOW:
            self._terms = 4 if top < 1e-3 else 8  # the first term left out is below 1e-16 relative
            self._taylor = True
            return
        small = theta2 < _SERIES_BELOW**2
        self._all_small, self._none_small = False, float(theta2.min()) >= _SERIES_BELOW**2
        self._small = small
        t = np.sqrt(np.where(small, 1.0, theta2))  # 1 in the rows the series covers: no division by zero
        self._t, self._t2, self._sin, self._cos = t, t * t, np.sin(t), np.cos(t)

    def _series(self, column: int) -> np.ndarray:
        """Coefficient ``column`` of _TAYLOR by Horner's rule in x = theta2, to ``self._terms`` terms."""
        table, x = _TAYLOR[: self._terms, column], self.theta2
        out = table[-1] * x + table[-2]
        for coefficient in table[-3::-1]:
            out *= x
            out += coefficient
        return out

    def _pick(self, series, exact) -> np.ndarray:
        if self._none_small:
            return exact()
        return np.where(self._small, series(self.theta2), exact())

    @property
    def a(self) -> np.ndarray:
        if self._taylor:
            return self._series(0)
        return self._pick(lambda x: 1.0 - x / 6.0 + x * x / 120.0, lambda: self._sin / self._t)

    @property
    def b(self) -> np.ndarray:
        if self._taylor:
            return self._series(1)
        return self._pick(lambda x: 0.5 - x / 24.0 + x * x / 720.0, lambda: (1.0 - self._cos) / self._t2)

    @property
    def c(self) -> np.ndarray:
        if self._taylor:
            return self._series(2)
        return self._pick(
            lambda x: 1.0 / 6.0 - x / 120.0 + x * x / 5040.0, lambda: (self._t - self._sin) / (self._t2 * self._t)
        )

    @property
    def d(self) -> np.ndarray:
        if self._taylor:
            return self._series(3)
        return self._pick(
            lambda x: 1.0 / 12.0 + x / 720.0 + x * x / 30240.0,
            lambda: 1.0 / self._t2 - (1.0 + self._cos) / (2.0 * self._t * self._sin),
        )

    def c2_c4(self, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c2, c4) given b and c: ``c2 = (b - 1/2) / t^2`` and ``c4 = (c - 1/6) / t^2`` above the series."""
        if self._taylor:
            return self._series(4), self._series(5)
        c2 = self._pick(lambda x: -1.0 / 24.0 + x / 720.0 - x * x / 40320.0, lambda: (b - 0.5) / self._t2)
        c4 = self._pick(lambda x: -1.0 / 120.0 + x / 5040.0 - x * x / 362880.0, lambda: (c - 1.0 / 6.0) / self._t2)
        return c2, c4


_R16 = np.array([0, 1, 2, 4, 5, 6, 8, 9, 10])  # the rotation of a row-major 4x4 pose, row-major
_T16 = TRANSLATION16 = np.array([3, 7, 11])  # its translation
_AXIAL_PLUS, _AXIAL_MINUS = np.array([7, 2, 3]), np.array([5, 6, 1])  # R - R^T = 2 sin(t) hat(axis), row-major 3x3
_TRANSPOSE9 = np.array([0, 3, 6, 1, 4, 7, 2, 5, 8])
# (w x [w; v]^T).reshape(18): w w^T at 6 i + j, w v^T at 6 i + 3 + j (i, j < 3)
_WW18 = np.array([6 * i + j for i in range(3) for j in range(3)])
_DIAG18, _WV_DIAG18 = np.array([0, 7, 14]), np.array([3, 10, 17])
_SKEW_MAP = np.zeros((3, 9))  # w @ _SKEW_MAP = hat(w) row-major
for _c, _i, _j, _s in ((2, 0, 1, -1), (1, 0, 2, 1), (2, 1, 0, 1), (0, 1, 2, -1), (1, 2, 0, -1), (0, 2, 1, 1)):
    _SKEW_MAP[_c, 3 * _i + _j] = _s
_CROSS_MAP18 = np.zeros((18, 3))  # (w [w; v]^T).reshape(18) @ _CROSS_MAP18 = w x v
for _i in range(3):
    _CROSS_MAP18[6 * ((_i + 1) % 3) + 3 + (_i + 2) % 3, _i] = 1.0
    _CROSS_MAP18[6 * ((_i + 2) % 3) + 3 + (_i + 1) % 3, _i] = -1.0
_RT16 = _R16[_TRANSPOSE9]  # the transposed rotation of a row-major 4x4 pose


def _hat_t_r_transposed() -> np.ndarray:
    """(27, 9): ``(t R9).reshape(27) @ map`` = ``(hat(t) R)^T`` row-major, for t (3,) and R (3, 3) row-major."""
    out = np.zeros((3, 9, 9))
    for i in range(3):
        for j in range(3):
            for m in range(3):  # (hat(t) R)_ij = sum_m hat(t)_im R_mj; its transpose's entry (j, i)
                component, sign = {(0, 1): (2, -1), (0, 2): (1, 1), (1, 0): (2, 1), (1, 2): (0, -1),
                                   (2, 0): (1, -1), (2, 1): (0, 1)}.get((i, m), (None, 0))  # fmt: skip
                if component is not None:
                    out[component, 3 * m + j, 3 * j + i] += sign
    return out.reshape(27, 9)


_HAT_T_R_T = _hat_t_r_transposed()
_UL36 = np.array([6 * i + j for i in range(3) for j in range(3)])  # blocks of a row-major 6x6
_LR36, _LL36 = _UL36 + 21, _UL36 + 18
_UR36 = _UL36 + 3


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
    """``Pose3.Expmap`` of twists (K, 6) ``[omega; v]`` -> (K, 4, 4): ``R = I + a W + b W^2`` and ``t = v + b w x v
    + c w x (w x v)``, with ``W^2 = w w^T - |w|^2 I`` and ``w x (w x v) = w (w . v) - |w|^2 v``; ``W`` and
    ``w x v`` as products with constant maps of ``w`` and of ``w v^T``."""
    n = len(x)
    w, v = x[:, :3], x[:, 3:]
    products = (w[:, :, None] * x[:, None, :]).reshape(n, 18)  # w w^T and w v^T, row-major
    theta2 = products[:, _DIAG18].sum(axis=1)
    k = _Coefficients(theta2)
    a, b, c = k.a[:, None], k.b[:, None], k.c[:, None]
    T = np.empty((n, 4, 4))
    flat = T.reshape(n, 16)
    flat[:, _R16] = a * (w @ _SKEW_MAP) + b * (products[:, _WW18] - theta2[:, None] * _EYE9) + _EYE9
    wv = products[:, _WV_DIAG18].sum(axis=1)[:, None]
    flat[:, _T16] = v + b * (products @ _CROSS_MAP18) + c * (w * wv - theta2[:, None] * v)
    flat[:, 12:15] = 0.0
    flat[:, 15] = 1.0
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


def right_jacobian_along(xi: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Pose3.ExpmapDerivative`` of ``theta_k xi`` on one ray in factored form: ``Jr(theta_k xi) = I + sum_j
    coefficients[k, j] basis[j]``, coefficients (K, 7) and basis (7, 6, 6) -- the same terms as
    :func:`expmap_along`'s Jacobian (``Jr - I`` on the diagonal blocks over ``W, W^2``, Q over
    ``hat(v), WV + VW, W, hat(w x (w x v)), W^2``). A product ``Jr M`` with a fixed (6, m) matrix M is then one
    (K, 7) x (7, 6 m) product: ``M + coefficients @ (basis @ M)``."""
    basis9, _, ww, wv = _ray_basis(xi)
    th = np.asarray(theta, dtype=np.float64)
    t2 = th * th
    x = t2 * ww
    top = float(x.max(initial=0.0))
    if top < _TAYLOR_BELOW:
        # coefficient j = theta^p_j times a series in x: columns -b, c, -1/2, c, (c + c2) wv, c2, (c2 - 3 c4) wv
        # of the Taylor table, one product for all seven
        powers = _taylor_powers(x, top)
        table = _TAYLOR[: powers.shape[1]]
        series = np.empty((len(table), 7))
        series[:, 0], series[:, 1] = -table[:, 1], table[:, 2]
        series[:, 2] = 0.0
        series[0, 2] = -0.5
        series[:, 3] = table[:, 2]
        series[:, 4] = (table[:, 2] + table[:, 4]) * wv
        series[:, 5] = table[:, 4]
        series[:, 6] = (table[:, 4] - 3.0 * table[:, 5]) * wv
        theta_powers = np.empty((len(th), 7))  # theta^[1, 2, 1, 2, 3, 3, 4]
        theta_powers[:, 0] = theta_powers[:, 2] = th
        theta_powers[:, 1] = theta_powers[:, 3] = t2
        theta_powers[:, 4] = theta_powers[:, 5] = t2 * th
        theta_powers[:, 6] = t2 * t2
        coefficients = (powers @ series) * theta_powers
    else:
        t3 = t2 * th
        k = _Coefficients(x)
        b, c = k.b, k.c
        c2, c4 = k.c2_c4(b, c)
        coefficients = np.empty((len(th), 7))
        coefficients[:, 0], coefficients[:, 1] = -b * th, c * t2
        coefficients[:, 2], coefficients[:, 3] = -0.5 * th, c * t2
        coefficients[:, 4], coefficients[:, 5] = (c + c2) * t3 * wv, c2 * t3
        coefficients[:, 6] = (c2 - 3.0 * c4) * t2 * t2 * wv
    blocks = basis9.reshape(7, 3, 3)
    basis = np.zeros((7, 6, 6))
    basis[:2, :3, :3] = blocks[:2]
    basis[:2, 3:, 3:] = blocks[:2]
    basis[2:, 3:, :3] = blocks[2:]
    return coefficients, basis


def rot_logmap(R: np.ndarray) -> np.ndarray:
    """``Rot3.Logmap`` of rotations (K, 3, 3) -> (K, 3) [rad]: GTSAM's trace formula, with its second-order series
    where the trace is within 1e-6 of 3; near pi (trace + 1 < 1e-3) GTSAM itself, one rotation at a time."""
    return _rot_logmap(np.ascontiguousarray(R).reshape(-1, 9))[0]


def _rot_logmap(flat: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`rot_logmap` of rotations (K, 9) row-major and, where every rotation took the trace formula away from
    pi, its angle (K,) [rad] (else None)."""
    tr = flat[:, 0] + flat[:, 4] + flat[:, 8]
    axial = flat[:, _AXIAL_PLUS] - flat[:, _AXIAL_MINUS]  # 2 sin(theta) omega_hat
    lo, hi = float(tr.min(initial=3.0)), float(tr.max(initial=-1.0))
    theta = None
    if hi - 3.0 < -1e-6 and lo + 1.0 >= 1e-3:  # all rows: the trace formula, no clipping needed
        theta = np.arccos((tr - 1.0) * 0.5)
        omega = axial * (theta / (2.0 * np.sin(theta)))[:, None]
        return omega, theta
    tr_3 = tr - 3.0
    normal = tr_3 < -1e-6
    angle = np.arccos(np.clip(np.where(normal, (tr - 1.0) / 2.0, 0.0), -1.0, 1.0))
    magnitude = np.where(
        normal, angle / (2.0 * np.sin(np.where(normal, angle, 1.0))), 0.5 - tr_3 / 12.0 + tr_3**2 / 60.0
    )
    omega = magnitude[:, None] * axial
    for k in np.flatnonzero(tr + 1.0 < 1e-3):
        omega[k] = gtsam.Rot3.Logmap(gtsam.Rot3(flat[k].reshape(3, 3)))
    return omega, theta


def logmap(T: np.ndarray) -> np.ndarray:
    """``Pose3.Logmap`` of poses (K, 4, 4) -> twists (K, 6) ``[omega; v]``: ``u = t - w x t / 2 + d w x (w x t)``
    with ``w x (w x t) = w (w . t) - |w|^2 t``."""
    flat = T.reshape(-1, 16) if T.flags.c_contiguous else np.ascontiguousarray(T).reshape(-1, 16)
    w, _ = _rot_logmap(flat[:, _R16])
    t = flat[:, _T16]
    theta2 = np.einsum("ki,ki->k", w, w)
    d = _Coefficients(theta2).d[:, None]
    wt = np.einsum("ki,ki->k", w, t)[:, None]
    out = np.empty((len(T), 6))
    out[:, :3] = w
    out[:, 3:] = t - 0.5 * _cross(w, t) + d * (w * wt - theta2[:, None] * t)
    return out


def _ad_matrices() -> tuple[np.ndarray, np.ndarray]:
    """Constant maps of a twist ``x = [w; v]`` (6,) to ``ad(x) = [[W, 0], [V, W]]`` (6, 6) row-major: ``G1`` (6, 36)
    with ``ad(x) = x @ G1``, and ``G2`` (36, 36) with ``ad(x)^2 = (x x^T).reshape(36) @ G2``."""
    G1 = np.zeros((6, 6, 6))  # [component, row, column]
    for block_row, block_col, offset in ((0, 0, 0), (1, 1, 0), (1, 0, 3)):
        for i, j, component, sign in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1),
                                      (2, 1, 0, 1)):  # fmt: skip
            G1[offset + component, 3 * block_row + i, 3 * block_col + j] = sign
    G2 = np.einsum("aij,bjk->abik", G1, G1).reshape(36, 36)
    return G1.reshape(6, 36), G2


_G1, _G2 = _ad_matrices()
_EYE36 = np.eye(6).reshape(36)


def logmap_derivative(xi: np.ndarray) -> np.ndarray:
    """``Pose3.LogmapDerivative`` at ``T = Exp(xi)``, given ``xi = Logmap(T)`` (K, 6): Jr(xi)^-1 (K, 6, 6).

    Rows below 1e-2 rad: the series ``Jr^-1 = I + ad/2 + ad^2/12 - ad^4/720 + ad^6/30240 ...`` to ad^4 (``ad =
    [[W, 0], [V, W]]``, ad^2 one product of ``xi xi^T`` with a constant map, ad^4 its square), exact to
    ``|w|^4 / 30240 |w|^2`` on the rotation blocks and ``|v| |w|^5 / 5040`` (< 2e-14 |v|) below them. Rows above:
    ``Jw = I + W/2 + d W^2`` and ``-Jw Q Jw``, for those rows only."""
    w, v = xi[:, :3], xi[:, 3:]
    theta2 = np.einsum("ki,ki->k", w, w)
    n = len(xi)
    ad2 = (xi[:, :, None] * xi[:, None, :]).reshape(n, 36) @ _G2
    ad4 = ad2.reshape(n, 6, 6) @ ad2.reshape(n, 6, 6)
    J = (xi @ (0.5 * _G1) + ad2 * (1.0 / 12.0) + _EYE36).reshape(n, 6, 6) - ad4 * (1.0 / 720.0)
    if theta2.max(initial=0.0) >= _SERIES_BELOW**2:
        big = np.flatnonzero(theta2 >= _SERIES_BELOW**2)
        w_big, v_big, theta2_big = w[big], v[big], theta2[big]
        k = _Coefficients(theta2_big)
        Jw = _EYE9 + 0.5 * _skew9(w_big) + k.d[:, None] * (_outer9(w_big, w_big) - theta2_big[:, None] * _EYE9)
        J_big = np.empty((len(big), 36))
        J_big[:, _UL36] = Jw
        J_big[:, _LR36] = Jw
        J_big[:, _LL36] = -_matmul9(_matmul9(Jw, _q_matrix9(w_big, v_big, k)), Jw)
        J_big[:, _UR36] = 0.0
        J[big] = J_big.reshape(-1, 6, 6)
    return J


def adjoint(T: np.ndarray) -> np.ndarray:
    """``Pose3.AdjointMap`` (K, 6, 6) of poses (K, 4, 4), GTSAM order: ``[[R, 0], [hat(t) R, R]]``."""
    R = T[:, :3, :3]
    Ad = np.zeros((len(T), 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = screw.hat3_batch(T[:, :3, 3]) @ R
    return Ad


def adjoint_inverse(T: np.ndarray) -> np.ndarray:
    """``Pose3.AdjointMap`` of the inverses (K, 6, 6) of poses (K, 4, 4), without inverting them:
    ``Ad(T^-1) = [[R^T, 0], [-R^T hat(t), R^T]]``, and ``-R^T hat(t) = (hat(t) R)^T``."""
    n = len(T)
    flat = T.reshape(n, 16) if T.flags.c_contiguous else np.ascontiguousarray(T).reshape(n, 16)
    Rt = flat[:, _RT16]  # R^T row-major
    # (hat(t) R)^T row-major: bilinear in t and R, one product of their outer product with a constant map
    lower = (flat[:, _T16, None] * flat[:, None, _R16]).reshape(n, 27) @ _HAT_T_R_T
    Ad = np.empty((n, 36))
    Ad[:, _UL36] = Rt
    Ad[:, _LR36] = Rt
    Ad[:, _LL36] = lower
    Ad[:, _UR36] = 0.0
    return Ad.reshape(n, 6, 6)
