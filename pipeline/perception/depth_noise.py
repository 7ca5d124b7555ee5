"""A RealSense-D435-like depth model over a simulator's perfect depth image (training and benchmark images).

``d435_depth`` turns the renderer's depth (exact, dense) into what an active-stereo camera reports:

- **disparity noise**: stereo measures the disparity ``d = fx * baseline / z`` [px]; its error is Gaussian with std
  ``subpixel`` [px], so the depth error grows with the square of the distance, ``sigma_z = z^2 * subpixel / (fx *
  baseline)``. A real sensor's error is not white (its matching window and post-filters smooth it): the noise field
  is blurred with a Gaussian of ``_NOISE_SIGMA`` px and rescaled to keep its per-pixel std.
- **holes at depth discontinuities** (``edge_*``): a pixel within ``edge_width`` pixels of a neighbour pair whose
  depths differ by more than ``edge_jump`` (relative) loses its depth with probability ``edge_dropout``.
- **stereo shadow** (``shadow``): the depth is in the left IR camera's frame and the right one sits ``baseline``
  to its right; surface the right camera cannot see -- left of a near object, as wide as the two depths' disparity
  difference -- has no match and no depth.
- **holes on dark surfaces** (``dark_*``): luminance below ``dark_threshold`` returns too little of the projector's
  pattern; such pixels lose depth with probability ``dark_dropout``.
- **holes on grazing surfaces** (``grazing_*``): a surface whose normal is more than ``grazing_angle`` from the
  viewing ray loses depth with probability ``grazing_dropout`` (normals from the perfect depth's finite differences,
  never across a discontinuity).
- **range**: nearer than ``min_depth`` or beyond ``max_depth`` (true depth) -> no depth.

The random holes come in blobs about ``speckle`` px across: a pixel drops when a smooth unit Gaussian field (white
noise blurred over ``speckle``, rescaled to unit std) falls below the normal quantile of its dropout probability.
That keeps each pixel's probability exactly the configured one (a dilated mask would raise it, and spill over
into pixels with none) while neighbouring pixels drop together. A pixel with several causes drops with the
probability of any of them, ``1 - prod(1 - p_i)``.

Cost: two normal draws of the image's size (most of the time), three small blurs and a few dozen vectorised
passes: 8.3 ms for 640x480 and 2.1 ms for 320x240 (median of 100 on a busy 2-core machine).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np

_NOISE_SIGMA = 1.0
"""[px] spatial correlation of the disparity noise (std of the Gaussian blurring the white noise field)."""
_SPECKLE_SIGMA_PER_PX = 0.4
"""The dropout field's blur [px] per ``speckle`` px: a hole's mean run along a row is then about ``speckle`` px
at a dropout probability of 0.2 (0.05: 0.75 of it, 0.5: 1.8 times it; white noise's runs are 1 / (1 - p))."""
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
"""A pixel and its 4-neighbours."""


@dataclass(frozen=True)
class DepthNoiseConfig:
    """How far a D435's depth is from the truth (the defaults: a D435 at 640x480 indoors)."""

    baseline: float = 0.050
    """[m] stereo baseline (D435: 50 mm)."""
    subpixel: float = 0.08
    """[px] std of the disparity (D435 spec: ~0.08 px RMS)."""
    edge_dropout: float = 0.6
    """[1] probability a pixel next to a depth discontinuity loses its depth."""
    edge_jump: float = 0.03
    """[1] a neighbour whose depth differs by more than this fraction (of the nearer) is a discontinuity."""
    edge_width: int = 2
    """[px] the band around discontinuities where dropouts happen (scaled with image width / 640; 0: none)."""
    shadow: bool = True
    """Stereo occlusion shadow: pixels the other IR camera cannot see (left of near edges) lose depth."""
    dark_threshold: float = 0.08
    """[0-1 luminance] darker pixels ..."""
    dark_dropout: float = 0.5
    """... lose depth with this probability (holes on dark surfaces)."""
    grazing_angle: float = math.radians(75)
    """[rad] surfaces seen more obliquely than this (normal to viewing ray) ..."""
    grazing_dropout: float = 0.7
    """... lose depth with this probability."""
    min_depth: float = 0.28
    """[m] D435 min range: nearer -> 0."""
    max_depth: float = 4.0
    """[m] beyond -> 0."""
    speckle: int = 2
    """[px] holes come in blobs about this size (a smooth dropout field), 0: single pixels."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.baseline) and self.baseline > 0):
            raise ValueError(f"baseline must be > 0 m, got {self.baseline}")
        if not (math.isfinite(self.subpixel) and self.subpixel >= 0):
            raise ValueError(f"subpixel must be >= 0 px, got {self.subpixel}")
        for name in ("edge_dropout", "dark_dropout", "grazing_dropout"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")
        if not (math.isfinite(self.edge_jump) and self.edge_jump > 0):
            raise ValueError(f"edge_jump must be > 0, got {self.edge_jump}")
        if not 0.0 < self.grazing_angle <= math.pi / 2:
            raise ValueError(f"grazing_angle must be in (0, pi/2] rad, got {self.grazing_angle}")
        if not (0.0 <= self.min_depth < self.max_depth):
            raise ValueError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        for name in ("edge_width", "speckle"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise ValueError(f"{name} must be an int >= 0 px, got {value!r}")


def d435_depth(
    depth: np.ndarray,
    rgb: np.ndarray,
    fx: float,
    rng: np.random.Generator,
    config: DepthNoiseConfig | None = None,
) -> np.ndarray:
    """(H, W) float32 [m] noisy depth of a perfect depth (H, W) [m] (0: no return) seen with colour rgb (H, W, 3)
    uint8 by a camera of focal length fx [px]; 0 marks pixels with no depth.

    The principal point is taken at the image centre and fy = fx (only the grazing test uses either). The inputs
    are not modified; the same ``rng`` state gives the same output. Raises ValueError on a malformed input.
    """
    cfg = DepthNoiseConfig() if config is None else config
    if not isinstance(cfg, DepthNoiseConfig):
        raise ValueError(f"config must be a DepthNoiseConfig, got {type(cfg).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    depth, rgb, fx = _check_inputs(depth, rgb, fx)
    H, W = depth.shape
    z = depth.astype(np.float32, copy=False)  # read only: nothing below writes into it (it may be the caller's)
    valid = z > 0
    fb = np.float32(fx * cfg.baseline)  # [px m]
    # Both random fields are always drawn, in this order, whatever the image holds (the same draws for any scene).
    noise = _smooth_normal(rng, H, W, _NOISE_SIGMA)
    field = _smooth_normal(rng, H, W, _SPECKLE_SIGMA_PER_PX * cfg.speckle)

    # Disparity [px] (0 where there is no return: infinitely far, it occludes nothing).
    disparity = np.divide(fb, z, out=np.zeros_like(z), where=valid)

    # Pixels beside a depth discontinuity: a 4-neighbour more than `edge_jump` (relative to the nearer) away,
    # or a return next to none (|a - b| > e min(a, b) is max > (1 + e) min: the neighbourhood's max and min tell).
    grow = np.float32(1.0 + cfg.edge_jump)
    edge = cv2.dilate(z, _CROSS) > grow * z
    edge |= cv2.erode(z, _CROSS) * grow < z

    # Dropout probability per pixel: a code of its causes (1 edge, 2 dark, 4 grazing), the field's threshold per code.
    causes = np.zeros((H, W), np.uint8)
    width = 0 if cfg.edge_width == 0 else max(1, round(cfg.edge_width * W / 640))
    if width > 0 and cfg.edge_dropout > 0:
        band = edge.view(np.uint8)
        if width > 1:  # the pixels beside the jump are the band's first; it reaches `width` pixels from the jump
            band = cv2.dilate(band, np.ones((2 * width - 1, 2 * width - 1), np.uint8))
        causes |= band
    if cfg.dark_dropout > 0:
        luminance = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)  # 0.299 R + 0.587 G + 0.114 B, uint8
        causes |= (luminance < np.float32(cfg.dark_threshold * 255.0)).view(np.uint8) << 1
    if cfg.grazing_dropout > 0:
        causes |= _grazing(z, edge, fx, cfg.grazing_angle).view(np.uint8) << 2
    p = (cfg.edge_dropout, cfg.dark_dropout, cfg.grazing_dropout)
    thresholds = np.array(
        [_quantile(1.0 - math.prod(1.0 - p[i] for i in range(3) if code >> i & 1)) for code in range(8)], np.float32
    )
    drop = field < thresholds[causes]

    if cfg.shadow:
        drop |= _shadow(disparity)
    drop |= z < np.float32(cfg.min_depth)
    drop |= z > np.float32(cfg.max_depth)

    # Noisy disparity -> depth. At 4 m a D435 still has d ~ 7 px against 0.08 px of noise: d stays positive, but a
    # caller's config might not, so a non-positive disparity is no depth.
    disparity += np.float32(cfg.subpixel) * noise
    keep = disparity > 0
    keep &= valid
    keep &= ~drop
    return np.divide(fb, disparity, out=np.zeros_like(z), where=keep)


def _check_inputs(depth: np.ndarray, rgb: np.ndarray, fx: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The inputs as arrays with a float fx [px], or ValueError saying what is wrong with them."""
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            "depth must be an (H, W) float array [m], got "
            + (f"{depth.dtype} {depth.shape}" if isinstance(depth, np.ndarray) else type(depth).__name__)
        )
    if depth.shape[0] < 2 or depth.shape[1] < 2:
        raise ValueError(f"depth must be at least 2x2 pixels, got {depth.shape}")
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != (*depth.shape, 3):
        raise ValueError(
            f"rgb must be a ({depth.shape[0]}, {depth.shape[1]}, 3) uint8 array, got "
            + (f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__)
        )
    if isinstance(fx, bool) or not isinstance(fx, int | float | np.integer | np.floating):
        raise ValueError(f"fx must be a number [px], got {type(fx).__name__}")
    fx = float(fx)
    if not (math.isfinite(fx) and fx > 0):
        raise ValueError(f"fx must be a finite focal length > 0 px, got {fx}")
    if not np.isfinite(depth).all():
        raise ValueError("depth must be finite (0 marks no return, not NaN or inf)")
    if (depth < 0).any():
        raise ValueError("depth must be >= 0 m (0 marks no return)")
    return depth, np.ascontiguousarray(rgb), fx


def _smooth_normal(rng: np.random.Generator, H: int, W: int, sigma: float) -> np.ndarray:
    """(H, W) float32 unit-std normal field correlated over ``sigma`` [px] (0: white): white noise blurred with a
    Gaussian and divided by the blur's gain. Drawn with a margin and cropped, so the border pixels are no different."""
    if sigma <= 0:
        return rng.standard_normal((H, W), dtype=np.float32)
    r = max(1, math.ceil(3 * sigma))
    white = rng.standard_normal((H + 2 * r, W + 2 * r), dtype=np.float32)
    kernel = cv2.getGaussianKernel(2 * r + 1, sigma, cv2.CV_32F)
    gain = float(np.sum(kernel.astype(np.float64) ** 2))  # std of the 2D blur of unit white noise: sqrt(sum k2d^2)
    blurred = cv2.sepFilter2D(white, cv2.CV_32F, kernel, kernel)[r:-r, r:-r]
    blurred *= np.float32(1.0 / gain)
    return blurred


def _grazing(z: np.ndarray, edge: np.ndarray, fx: float, angle: float) -> np.ndarray:
    """(H, W) bool pixels whose surface normal is more than ``angle`` [rad] from the viewing ray, from the depth
    z (H, W) [m]'s central differences (one-sided at the image's border); never a pixel of ``edge`` (H, W) bool,
    beside a discontinuity, whose difference would span it (nor one without a return).

    With r = ((u - cx) / fx, (v - cy) / fx, 1) the ray of pixel (u, v) and P = z r, the normal dP/du x dP/dv is
    proportional to n = (-fx z_u, -fx z_v, fx (z_u r_x + z_v r_y) + z) with n . r = z, so the angle's cosine is
    z / (|n| |r|)."""
    H, W = z.shape
    rx, ry, r2_cos2 = _rays(H, W, fx, angle)
    a = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=1, scale=fx / 2, borderType=cv2.BORDER_REPLICATE)  # fx z_u
    b = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=1, scale=fx / 2, borderType=cv2.BORDER_REPLICATE)  # fx z_v
    for d in (a[:, 0], a[:, -1], b[0], b[-1]):  # the border's one-sided difference, not half of it
        d *= np.float32(2.0)
    n_z = a * rx
    n_z += b * ry
    n_z += z
    n_z *= n_z
    a *= a
    b *= b
    n_z += a
    n_z += b  # |n|^2
    n_z *= r2_cos2
    # cos < cos(angle)  <=>  z^2 < cos(angle)^2 |n|^2 |r|^2 (no square roots); a pixel without a return is not.
    grazing = np.multiply(z, z, out=a) < n_z
    grazing &= z > 0
    return np.greater(grazing, edge)  # grazing and not beside a discontinuity


@functools.lru_cache(maxsize=8)
def _rays(H: int, W: int, fx: float, angle: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays of an (H, W) image of focal length fx [px] with its principal point at the centre: r_x (1, W),
    r_y (H, 1) [1] and |r|^2 cos(angle)^2 (H, W), read-only (cached: a camera keeps its image size)."""
    rx = ((np.arange(W, dtype=np.float64) - (W - 1) / 2) / fx)[None, :]
    ry = ((np.arange(H, dtype=np.float64) - (H - 1) / 2) / fx)[:, None]
    r2_cos2 = (rx * rx + ry * ry + 1.0) * math.cos(angle) ** 2
    arrays = tuple(x.astype(np.float32) for x in (rx, ry, r2_cos2))
    for x in arrays:
        x.flags.writeable = False
    return arrays


def _shadow(disparity: np.ndarray) -> np.ndarray:
    """(H, W) bool pixels the right IR camera (``baseline`` to the left one's right) cannot see: pixel u of a row
    lands at u - d(u) in its image, and is hidden when a pixel further right lands left of it (a nearer surface,
    its disparity larger by more than their distance apart). ``disparity`` (H, W) [px], 0: no return."""
    H, W = disparity.shape
    landing = np.arange(W, dtype=np.float32)[None, :] - disparity  # (H, W) [px] column in the right camera
    nearest_right = np.empty_like(landing)  # min of the landings strictly right of each pixel
    nearest_right[:, -1] = np.inf
    np.minimum.accumulate(landing[:, :0:-1], axis=1, out=nearest_right[:, -2::-1])
    return nearest_right < landing


def _quantile(p: float) -> float:
    """The standard normal quantile of probability p (0: -inf, 1: inf): a unit normal falls below it with p."""
    if p <= 0.0:
        return -math.inf
    if p >= 1.0:
        return math.inf
    return NormalDist().inv_cdf(p)
