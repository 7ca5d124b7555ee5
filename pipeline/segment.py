"""Click-prompted segmentation of the part to open (DESIGN.md, step 2 of the data flow).

``segment(rgb, depth, intrinsics, click_uv) -> mask`` returns the (H, W) bool mask of the articulated part under the
operator's click: the door or drawer front and the handle on it. Backends:

- :class:`GeometricSegmenter` (the default; no learned weights): the part's front is the plane around the click.
  Its pixels are the ones on that plane, facing the same way, connected to the click without crossing a depth or
  colour edge; the gaps around a door (a few millimetres: two or three pixels at a metre) are such edges, and a
  one-pixel morphological opening cuts whatever thin bridge is left across them. The handle is what stands out of
  the plane, toward the camera, under the click.
- :class:`SamSegmenter`: Segment Anything through the optional ``segment-anything`` package, prompted with the click,
  when the user passes a checkpoint path.
- The simulator's ground truth lives in ``sim`` (ablations only; never the default).

Bad clicks (outside the image, on a depth hole, on the robot, on the background, on a region too small or too large
to be a part) raise :class:`SegmentationError` with the reason; no trial starts from them.

Frames: pixel (u, v) = (column, row); camera points in the OpenCV optical frame (x right, y down, z forward) [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np


class SegmentationError(ValueError):
    """The click does not select a part; ``reason`` says why, for the operator."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class SegmentConfig:
    """Geometric segmenter settings."""

    neighbourhood: tuple[float, float] = (0.04, 0.1)
    """[m] the part's front plane is fitted to the pixels between these distances from the click point: a ring
    around the handle the operator clicked, on the front it is mounted on."""
    plane_tolerance: float = 0.005
    """[m] a pixel within this of the plane is on the part's front..."""
    normal_tolerance: float = math.radians(30)
    """[rad] ... and its surface normal within this of the plane's."""
    normal_step: int = 2
    """[px] pixel step of the finite differences normals are taken from."""
    depth_edge: float = 0.02
    """[1] neighbouring pixels whose depths differ by more than this fraction of their depth are an edge."""
    colour_edge: float = 40.0
    """[grey levels] Canny's upper threshold on the grey image (lower: half of it); 0 disables colour edges."""
    opening: int = 1
    """[px] radius of the morphological opening that cuts thin bridges across the gaps around a part."""
    handle_depth: float = 0.1
    """[m] a handle stands at most this far out of the part's front."""
    rim_depth: float = 0.016
    """[m] the part's own edges (a door's sides) reach this far behind its front; the body it is set in lies
    further back (an 18 mm door stands in front of its carcass)."""
    rim_width: int = 6
    """[px] the edges are grown this far from the front, over pixels not facing the camera like the front."""
    min_extent: float = 0.06
    """[m] a part is at least this long along its longest side..."""
    max_extent: float = 1.6
    """[m] ... and at most this (the floor or a wall run further)."""
    min_pixels: int = 150
    """A mask with fewer pixels is too small to act on."""
    max_image_fraction: float = 0.35
    """A mask covering more of the image than this is background, not a part."""
    min_plane_inliers: float = 0.4
    """Share of the click's neighbourhood that must lie on one plane: a curved surface (the robot) is no part front."""
    ransac_iterations: int = 64
    seed: int = 0
    """Seed of the plane fit's random sampling (the mask is deterministic for a given image and click)."""


class Segmenter(Protocol):
    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float]
    ) -> np.ndarray: ...


def segment(
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    click_uv: tuple[float, float],
    config: SegmentConfig | None = None,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """The default backend: (H, W) bool mask of the part under ``click_uv`` = (u, v) [px] in an RGB image (H, W, 3)
    uint8 with its depth (H, W) [m] along the optical axis (0 or NaN: no return) and pinhole ``intrinsics`` (3, 3).
    ``exclude`` (H, W) bool marks pixels that are never a part (the robot's own body, from its model).
    Raises :class:`SegmentationError` for a bad click, ``ValueError`` for malformed images."""
    return GeometricSegmenter(config, exclude)(rgb, depth, intrinsics, click_uv)


class GeometricSegmenter:
    """Plane + edges region growing from the click (see the module docstring). ``exclude`` as for :func:`segment`."""

    def __init__(self, config: SegmentConfig | None = None, exclude: np.ndarray | None = None) -> None:
        self.config = config if config is not None else SegmentConfig()
        self.exclude = exclude

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float]
    ) -> np.ndarray:
        c = self.config
        rgb, depth, K, (u, v) = check_inputs(rgb, depth, intrinsics, click_uv)
        h, w = depth.shape
        if self.exclude is not None:
            exclude = np.asarray(self.exclude, dtype=bool)
            if exclude.shape != (h, w):
                raise ValueError(f"exclude has shape {exclude.shape}, the image is {(h, w)}")
            if exclude[v, u]:
                raise SegmentationError("the click is on the robot, not on a part")
        else:
            exclude = np.zeros((h, w), dtype=bool)
        valid = depth > 0
        seed_uv = _nearest_valid(valid, u, v, radius=3)
        if seed_uv is None:
            raise SegmentationError("no depth at the click (a depth hole): click again on the part's surface")
        points = _backproject_image(depth, K)
        normals = _normals(points, valid, c.normal_step, c.depth_edge)
        p_click = points[seed_uv[1], seed_uv[0]]
        plane = self._fit_plane(points, valid & ~exclude, K, seed_uv, p_click)
        if plane is None:
            raise SegmentationError("no flat part front under the click (a curved or cluttered surface)")
        n, d0 = plane
        if n @ p_click - d0 > c.handle_depth or n @ p_click - d0 < -c.plane_tolerance * 3:
            raise SegmentationError("the click is behind the part's front or too far out of it")
        distance = points @ n.astype(np.float32) - np.float32(d0)  # signed: + toward the camera (n faces it)
        facing = normals @ n.astype(np.float32) > math.cos(c.normal_tolerance)
        surface = valid & ~exclude & (np.abs(distance) < c.plane_tolerance) & facing
        surface &= ~self._edges(rgb, depth, valid)
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * c.opening + 1, 2 * c.opening + 1))
        opened = cv2.morphologyEx(surface.astype(np.uint8), cv2.MORPH_OPEN, kernel) if c.opening else surface
        start = _nearest_valid(opened.astype(bool), u, v, radius=40)
        if start is None:
            raise SegmentationError("no part front around the click")
        _, labels = cv2.connectedComponents(np.asarray(opened, np.uint8), connectivity=4)
        region = labels == labels[start[1], start[0]]
        # give back the rim the opening took, but only pixels of the same surface
        region = cv2.dilate(region.astype(np.uint8), kernel).astype(bool) & surface
        region |= self._handle(distance, valid & ~exclude, region, u, v)
        rim = valid & ~exclude & ~facing & (distance > -c.rim_depth) & (distance < c.plane_tolerance)
        small = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
        for _ in range(c.rim_width):
            region |= cv2.dilate(region.astype(np.uint8), small).astype(bool) & rim
        region = _fill_holes(region)
        self._check_size(region, points, (h, w))
        return region

    # ------------------------------------------------------------------------------------------------ steps
    def _fit_plane(self, points, valid, K, click_uv, p_click):
        """RANSAC plane (unit normal toward the camera, offset) of the valid points in the ``neighbourhood`` ring
        about the click point, or None when too few of them lie on one plane."""
        c = self.config
        # only the pixels that can be within the ring's outer radius (a surface at least half as far as the click)
        half = int(np.ceil(2 * c.neighbourhood[1] * max(K[0, 0], K[1, 1]) / max(p_click[2], 1e-3)))
        u, v = click_uv
        window = np.s_[max(0, v - half) : v + half + 1, max(0, u - half) : u + half + 1]
        pts, ok = points[window], valid[window]
        r = np.linalg.norm(pts - p_click, axis=-1)
        candidates = pts[ok & (r > c.neighbourhood[0]) & (r < c.neighbourhood[1])].astype(np.float64)
        if len(candidates) < 30:
            return None
        rng = np.random.default_rng(c.seed)
        best, best_count = None, 0
        for _ in range(c.ransac_iterations):
            a, b, e = candidates[rng.choice(len(candidates), 3, replace=False)]
            n = np.cross(b - a, e - a)
            norm = np.linalg.norm(n)
            if norm < 1e-9:
                continue
            n /= norm
            count = int(np.count_nonzero(np.abs((candidates - a) @ n) < c.plane_tolerance / 2))
            if count > best_count:
                best, best_count = (n, a), count
        if best is None or best_count < c.min_plane_inliers * len(candidates):
            return None
        n, a = best
        inliers = candidates[np.abs((candidates - a) @ n) < c.plane_tolerance / 2]
        centroid = inliers.mean(axis=0)  # refit to all inliers
        n = np.linalg.svd(inliers - centroid, full_matrices=False)[2][-1]
        if n @ centroid > 0:  # face the camera (at the origin)
            n = -n
        return n, float(n @ centroid)

    def _edges(self, rgb, depth, valid) -> np.ndarray:
        """(H, W) bool depth and colour edges."""
        c = self.config
        z = np.where(valid, depth, 0.0)
        edge = np.zeros(depth.shape, dtype=bool)
        for dz in (np.abs(np.diff(z, axis=1)), np.abs(np.diff(z, axis=0))):
            jump = dz > c.depth_edge * np.maximum(z[: dz.shape[0], : dz.shape[1]], 1e-3)
            if dz.shape[1] < z.shape[1]:
                edge[:, :-1] |= jump
                edge[:, 1:] |= jump
            else:
                edge[:-1] |= jump
                edge[1:] |= jump
        if c.colour_edge > 0:
            grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            edge |= cv2.Canny(grey, c.colour_edge / 2, c.colour_edge, L2gradient=True) > 0
        return edge

    def _handle(self, distance, valid, region, u, v) -> np.ndarray:
        """(H, W) bool pixels standing out of the front toward the camera, connected to the click, inside the
        front's image bounds: the handle."""
        c = self.config
        proud = valid & (distance >= c.plane_tolerance) & (distance < c.handle_depth)
        if not proud[v, u] or not region.any():
            return np.zeros_like(region)
        _, labels = cv2.connectedComponents(proud.astype(np.uint8), connectivity=8)
        handle = labels == labels[v, u]
        rows, cols = np.nonzero(region)
        inside = np.zeros_like(region)
        inside[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1] = True
        return handle & inside

    def _check_size(self, region, points, shape) -> None:
        c = self.config
        count = int(region.sum())
        if count > c.max_image_fraction * shape[0] * shape[1]:
            raise SegmentationError(
                f"the region under the click covers {100 * count / (shape[0] * shape[1]):.0f} % of the image: "
                "that is the floor, a wall or the background, not a part"
            )
        if count < c.min_pixels:
            raise SegmentationError(f"the region under the click has only {count} pixels: too small to be a part")
        p = points[region]
        p = p - p.mean(axis=0)
        extent = 4.0 * np.sqrt(np.linalg.eigvalsh(p.T @ p / len(p))[-1])  # ~ full length of a uniform rectangle
        if extent > c.max_extent:
            raise SegmentationError(
                f"the region under the click is {extent:.1f} m long: too large to be a part (the floor or a wall?)"
            )
        if extent < c.min_extent:
            raise SegmentationError(f"the region under the click is {100 * extent:.0f} cm long: too small")


class SamSegmenter:
    """Segment Anything (the optional ``segment-anything`` package) prompted with the click; the best-scoring of
    its multimask outputs. ``checkpoint`` is a SAM .pth file; ``model=None`` builds it from the checkpoint by
    ``model_type``. A prebuilt ``model`` (a ``segment_anything.modeling.Sam``) can be passed instead."""

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        model_type: str = "vit_b",
        model=None,
        config: SegmentConfig | None = None,
    ) -> None:
        try:
            from segment_anything import SamPredictor, sam_model_registry
        except ImportError as err:
            raise ImportError(
                "the SAM backend needs the optional segment-anything package: pip install -e '.[sam]'"
            ) from err
        if model is None:
            if checkpoint is None:
                raise ValueError("SamSegmenter needs a checkpoint path (or a built model)")
            path = Path(checkpoint)
            if not path.is_file():
                raise FileNotFoundError(f"SAM checkpoint {path} does not exist")
            if model_type not in sam_model_registry:
                raise ValueError(f"unknown SAM model_type {model_type!r}; known: {sorted(sam_model_registry)}")
            try:
                model = sam_model_registry[model_type](checkpoint=str(path))
            except Exception as err:  # a truncated or mismatched file: say which
                raise ValueError(f"cannot load SAM checkpoint {path} as {model_type}: {err}") from err
        self.predictor = SamPredictor(model.eval())
        self.config = config if config is not None else SegmentConfig()

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float]
    ) -> np.ndarray:
        rgb, depth, K, (u, v) = check_inputs(rgb, depth, intrinsics, click_uv)
        if not depth[v, u] > 0 and _nearest_valid(depth > 0, u, v, radius=3) is None:
            raise SegmentationError("no depth at the click (a depth hole): click again on the part's surface")
        self.predictor.set_image(rgb)
        masks, scores, _ = self.predictor.predict(
            point_coords=np.array([[u, v]], dtype=np.float32), point_labels=np.array([1]), multimask_output=True
        )
        mask = np.asarray(masks[int(np.argmax(scores))], dtype=bool)
        GeometricSegmenter(self.config)._check_size(mask & (depth > 0), _backproject_image(depth, K), depth.shape)
        return mask


# ------------------------------------------------------------------------------------------------ helpers
def check_inputs(rgb, depth, intrinsics, click_uv):
    """Validated (rgb (H, W, 3) uint8, depth (H, W) float64 with NaN/inf/negative as 0, K (3, 3), (u, v) int)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth has shape {depth.shape}, the rgb image {rgb.shape[:2]}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics must be a finite (3, 3) pinhole matrix with fx, fy > 0, got {K!r}")
    try:
        u_f, v_f = (float(x) for x in click_uv)
    except (TypeError, ValueError) as err:
        raise SegmentationError(f"a click is two pixel coordinates (u, v), got {click_uv!r}") from err
    if not (np.isfinite(u_f) and np.isfinite(v_f)):
        raise SegmentationError(f"the click ({u_f}, {v_f}) is not a finite pixel")
    u, v = int(round(u_f)), int(round(v_f))
    h, w = depth.shape
    if not (0 <= u < w and 0 <= v < h):
        raise SegmentationError(f"the click ({u_f:.0f}, {v_f:.0f}) is outside the {w}x{h} image")
    return rgb, depth, K, (u, v)


def _backproject_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 camera-frame points [m] of every pixel (zeros where depth is 0)."""
    h, w = depth.shape
    z = depth.astype(np.float32)
    x = ((np.arange(w, dtype=np.float32) - K[0, 2]) / K[0, 0])[None, :] * z
    y = ((np.arange(h, dtype=np.float32) - K[1, 2]) / K[1, 1])[:, None] * z
    return np.stack([x, y, z], axis=-1)


def _normals(points: np.ndarray, valid: np.ndarray, step: int, depth_edge: float) -> np.ndarray:
    """(H, W, 3) float32 unit normals toward the camera from central differences ``step`` px apart (zero where a
    neighbour has no depth or is across a depth edge). Component-wise float32 arithmetic: this is the segmenter's
    hot loop over every pixel."""
    p = points
    h, w = valid.shape
    dx = np.zeros_like(p)
    dy = np.zeros_like(p)
    dx[:, step:-step] = p[:, 2 * step :] - p[:, : -2 * step]
    dy[step:-step] = p[2 * step :] - p[: -2 * step]
    z = p[..., 2]
    ok = np.zeros((h, w), dtype=bool)
    ok[step:-step, step:-step] = True
    tolerance = 2 * step * depth_edge * np.maximum(z, 1e-3)
    ok[:, step:-step] &= (
        valid[:, 2 * step :] & valid[:, : -2 * step] & (np.abs(dx[:, step:-step, 2]) < tolerance[:, step:-step])
    )
    ok[step:-step] &= valid[2 * step :] & valid[: -2 * step] & (np.abs(dy[step:-step, :, 2]) < tolerance[step:-step])
    ax, ay, az = dx[..., 0], dx[..., 1], dx[..., 2]
    bx, by, bz = dy[..., 0], dy[..., 1], dy[..., 2]
    n = np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)
    norm = np.sqrt(np.einsum("hwk,hwk->hw", n, n))
    ok &= norm > 1e-12
    n /= np.where(ok, norm, 1.0)[..., None]
    flip = np.einsum("hwk,hwk->hw", n, p) > 0  # orient toward the camera at the origin
    n[flip] *= -1
    n[~ok] = 0.0
    return n


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every region it encloses (not connected to the image border outside it) filled in."""
    h, w = mask.shape
    outside = np.zeros((h + 2, w + 2), dtype=np.uint8)
    outside[1:-1, 1:-1] = mask
    flood = outside.copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    return (flood[1:-1, 1:-1] != 2) | mask


def _nearest_valid(mask: np.ndarray, u: int, v: int, radius: int) -> tuple[int, int] | None:
    """(u, v) of the mask pixel nearest (u, v) within ``radius`` px, or None."""
    h, w = mask.shape
    v0, v1, u0, u1 = max(0, v - radius), min(h, v + radius + 1), max(0, u - radius), min(w, u + radius + 1)
    rows, cols = np.nonzero(mask[v0:v1, u0:u1])
    if len(rows) == 0:
        return None
    k = int(np.argmin((rows + v0 - v) ** 2 + (cols + u0 - u) ** 2))
    return int(cols[k] + u0), int(rows[k] + v0)
