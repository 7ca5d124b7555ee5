"""Click-prompted segmentation of the part to open (docs/architecture.md, step 2 of the data flow).

A click segmenter returns the (H, W) bool mask of the articulated part under the operator's click: the door or
drawer front and the handle on it. Backends by name (:data:`SEGMENTERS`; :data:`DEFAULT_SEGMENTER` is the one the
app and the trials use; docs/segmentation.md measures them on the same clicks):

- ``"fused"`` (the default) and ``"network"``: the learned click segmenter (pipeline.perception.segment_net), alone or
  with the geometric one giving the edges where it finds the same part.
- ``"geometric"``, :class:`GeometricSegmenter` (no learned weights; :func:`segment` calls it): the part's front is
  the plane around the click
  (fitted by the surface each pixel covers, so that a front seen at a grazing angle still outweighs a face seen
  square-on beside it; in a wider ring where a long bar standing far out of its door fills the narrow one). Its
  pixels are the ones on that plane, facing the same way, in the component that holds most of the click's
  neighbourhood, bounded by depth and colour edges; the gaps around a door (a few millimetres:
  two or three pixels at a metre) are such edges, a one-pixel morphological opening cuts whatever thin bridge is
  left across them, and a gap the image shows only in stretches (seen at a grazing angle it projects to less than
  a pixel) is continued straight across the region. The handles are what stands out of the plane, toward the
  camera: the one under the click and the small ones the front borders.
- ``"sam"``, :class:`SamSegmenter`: Segment Anything through the optional ``segment-anything`` package, prompted
  with the click, when the user passes a checkpoint path.
- The simulator's ground truth lives in ``sim`` (ablations only; never the default).

Bad clicks (outside the image, on a depth hole, on the robot, on the background, on a region too small or too large
to be a part) raise :class:`SegmentationError` with the reason; no trial starts from them.

Frames: pixel (u, v) = (column, row); camera points in the OpenCV optical frame (x right, y down, z forward) [m].
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
    around the handle the operator clicked, on the front it is mounted on..."""
    wide_neighbourhood: tuple[float, float] = (0.08, 0.2)
    """[m] ... or, where too little of that ring lies on one plane, this wider one: a long bar or a bow handle
    standing 5-10 cm out of its front (a sliding cabinet's, a sash window's) fills most of the narrow ring."""
    plane_tolerance: float = 0.005
    """[m] a pixel within this of the plane is on the part's front..."""
    normal_tolerance: float = math.radians(30)
    """[rad] ... and its surface normal within this of the plane's."""
    normal_step: int = 2
    """[px] pixel step of the finite differences normals are taken from."""
    depth_edge: float = 0.02
    """[1] neighbouring pixels whose depths differ by more than this fraction of their depth are an edge."""
    colour_edge: float = 30.0
    """[grey levels] Canny's upper threshold on the grey image (lower: half of it); 0 disables colour edges. Low
    enough to find, on its own, the faint one-pixel line a gap seen at a grazing angle leaves (~9 grey levels:
    a Sobel response of ~36)."""
    opening: int = 1
    """[px] radius of the morphological opening that cuts thin bridges across the gaps around a part."""
    gap_min_length: int = 12
    """[px] a straight run this long of thin slits in the front's region (other pixels with the region on both
    sides; dashes up to half this apart joined) is the gap to a neighbour in the same plane, seen in part..."""
    gap_extension: float = 2.0
    """[1] ... and it is continued, up to this many times its length at either end, to where the region ends: seen
    at a grazing angle a 4 mm gap projects to less than a pixel and the image samples it only in stretches."""
    handle_depth: float = 0.1
    """[m] a handle stands at most this far out of the part's front..."""
    max_handle_fraction: float = 0.25
    """... and covers at most this share of the front's pixels (a larger thing standing out of it, say a sliding
    door on an outer track, is a neighbour)."""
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
    """A mask, or the front in it, with fewer pixels is too small to act on."""
    max_image_fraction: float = 0.35
    """A mask covering more of the image than this is background, not a part."""
    min_plane_inliers: float = 0.4
    """Share of the click's neighbourhood (of its surface area) that must lie on one plane: a curved surface (the
    robot) is no part front."""
    ransac_iterations: int = 64
    seed: int = 0
    """Seed of the plane fit's random sampling (the mask is deterministic for a given image and click)."""


class Segmenter(Protocol):
    """A click segmenter: (H, W) bool mask of the part under the click, or SegmentationError with the reason."""

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float]
    ) -> np.ndarray: ...


def _geometric(config: SegmentConfig | None = None, exclude: np.ndarray | None = None, checkpoint=None,
               truth=None) -> Segmenter:  # fmt: skip
    return GeometricSegmenter(config, exclude)


def _sam(config: SegmentConfig | None = None, exclude: np.ndarray | None = None, checkpoint=None,
         truth=None) -> Segmenter:  # fmt: skip
    return SamSegmenter(checkpoint, config=config)  # SAM sees the robot as it sees everything: no exclude


def _network(config: SegmentConfig | None = None, exclude: np.ndarray | None = None, checkpoint=None,
             truth=None) -> Segmenter:  # fmt: skip
    from pipeline.perception.segment_net import WEIGHTS, NetworkSegmenter

    return NetworkSegmenter(checkpoint if checkpoint is not None else WEIGHTS, exclude)


DEFAULT_SEGMENTER = "fused"
"""The click segmenter the app, the headless trials and the benchmarks use unless told otherwise
(bench.segment compares them on the same clicks: docs/segmentation.md)."""
LEARNED_SEGMENTERS = ("network", "fused")
"""The segmenters that run the network of pipeline/perception/weights/segment.pt (its file is checked, its first
call warmed up, before the first click)."""


def _fused(config: SegmentConfig | None = None, exclude: np.ndarray | None = None, checkpoint=None,
           truth=None) -> Segmenter:  # fmt: skip
    from pipeline.perception.segment_net import WEIGHTS, FusedSegmenter

    return FusedSegmenter(checkpoint if checkpoint is not None else WEIGHTS, exclude, config)


SEGMENTERS: dict[str, Callable[..., Segmenter]] = {  # adding a segmenter is adding a line here
    "geometric": _geometric,
    "network": _network,
    "fused": _fused,
    "sam": _sam,
}
"""Click segmenters by name; each factory takes (config, exclude, checkpoint, truth) as keywords and uses what it
needs (``truth``: the simulator's ground truth, for a segmenter built on it; None on a robot)."""


def register_segmenter(name: str, factory: Callable[..., Segmenter]) -> None:
    """Make ``factory`` available as segmenter ``name`` (from outside pipeline/: the simulator's own mask,
    sim.perception)."""
    if name in SEGMENTERS and SEGMENTERS[name] is not factory:
        raise ValueError(f"a segmenter named {name!r} is already registered")
    SEGMENTERS[name] = factory


def check_segmenter_name(name: str, what: str = "segmenter") -> None:
    """ValueError naming the known segmenters when ``name`` is not one (``what``: how the caller calls it)."""
    if name not in SEGMENTERS:
        raise ValueError(f"unknown {what} {name!r}; known: {sorted(SEGMENTERS)}")


def make_segmenter(name: str, **options) -> Segmenter:
    """The segmenter ``name`` (:data:`SEGMENTERS`) built with ``options`` (config, exclude, checkpoint, truth)."""
    check_segmenter_name(name)
    return SEGMENTERS[name](**options)


def segment(
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    click_uv: tuple[float, float],
    config: SegmentConfig | None = None,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """The geometric backend: (H, W) bool mask of the part under ``click_uv`` = (u, v) [px] in an RGB image (H, W, 3)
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
        exclude = robot_pixels(self.exclude, (h, w), (u, v))
        valid = depth > 0
        seed_uv = depth_at_click(valid, u, v)
        seed_uv = _nearer_side(depth, valid & ~exclude, seed_uv, c.depth_edge)
        points = _backproject_image(depth, K)
        normals = _normals(points, valid, c.normal_step, c.depth_edge)
        p_click = points[seed_uv[1], seed_uv[0]]
        for ring in (c.neighbourhood, c.wide_neighbourhood):
            plane = self._fit_plane(points, normals, valid & ~exclude, K, seed_uv, p_click, ring)
            if plane is not None:
                break
        if plane is None:
            raise SegmentationError("no flat part front under the click (a curved or cluttered surface)")
        n, d0 = plane
        if n @ p_click - d0 > c.handle_depth or n @ p_click - d0 < -c.plane_tolerance * 3:
            raise SegmentationError("the click is behind the part's front or too far out of it")
        distance = points @ n.astype(np.float32) - np.float32(d0)  # signed: + toward the camera (n faces it)
        facing = normals @ n.astype(np.float32) > math.cos(c.normal_tolerance)
        surface = valid & ~exclude & (np.abs(distance) < c.plane_tolerance) & facing
        edges = self._edges(rgb, depth, valid)
        surface &= ~edges
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * c.opening + 1, 2 * c.opening + 1))
        opened = cv2.morphologyEx(surface.astype(np.uint8), cv2.MORPH_OPEN, kernel) if c.opening else surface
        _, labels = cv2.connectedComponents(np.asarray(opened, np.uint8), connectivity=4)
        label = self._front_label(labels, points, K, p_click, *seed_uv, ring)
        if label is None:
            raise SegmentationError("no part front around the click")
        region = labels == label
        cut = self._continued_gaps(region)
        if cut.any():  # the gap to a coplanar neighbour, where the view lost it, is continued across the region
            _, labels = cv2.connectedComponents(np.asarray(region & ~cut, np.uint8), connectivity=4)
            region = labels == self._front_label(labels, points, K, p_click, *seed_uv, ring)
        # give back the rim the opening took, but only pixels of the same surface
        region = cv2.dilate(region.astype(np.uint8), kernel).astype(bool) & surface
        if np.count_nonzero(region) < c.min_pixels:  # before the handles and edges added to it outweigh it
            raise SegmentationError(
                f"the part's front under the click has only {np.count_nonzero(region)} pixels: too small to be a part"
            )
        region |= self._handles(distance, valid & ~exclude, surface, region, *seed_uv)
        near_plane = valid & ~exclude & (distance > -c.rim_depth) & (distance < c.plane_tolerance)
        small = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
        # the front's outline: edge pixels next to it, but not those next to another front in its plane too
        grown = cv2.dilate(region.astype(np.uint8), small).astype(bool)
        neighbours = cv2.dilate((surface & ~grown).astype(np.uint8), small).astype(bool)
        region |= grown & edges & near_plane & ~neighbours
        rim = near_plane & ~facing & (distance < c.plane_tolerance / 5)  # behind the front: not the floor before it
        for _ in range(c.rim_width):
            region |= cv2.dilate(region.astype(np.uint8), small).astype(bool) & rim
        region = _fill_holes(region)
        self._check_size(region, points, (h, w))
        return region

    # ------------------------------------------------------------------------------------------------ steps
    def _fit_plane(self, points, normals, valid, K, click_uv, p_click, ring):
        """RANSAC plane (unit normal toward the camera, offset) of the valid points in the ``ring`` (inner, outer
        radius [m]) about the click point that has the click on it or in front of it (on a handle), or None when too
        little of the ring lies on one plane. Points count by the surface they cover, not by pixels: seen at a grazing
        angle the front fills few pixels of the ring, and a face seen square-on beside it (a carcass side) many."""
        c = self.config
        window = self._ring_window(K, p_click, click_uv, ring[1])
        pts, ok = points[window], valid[window]
        r = np.linalg.norm(pts - p_click, axis=-1)
        in_ring = ok & (r > ring[0]) & (r < ring[1])
        candidates = pts[in_ring].astype(np.float64)
        if len(candidates) < 30:
            return None
        # [m^2 per focal length^2] each pixel's footprint: depth^2 over the cosine between its normal and its ray
        ray_cos = np.abs(np.einsum("nk,nk->n", normals[window][in_ring], candidates))
        ray_cos /= np.linalg.norm(candidates, axis=1)
        ray_cos[~(ray_cos > 0)] = 1.0  # no normal (at an edge): as if seen square-on
        area = candidates[:, 2] ** 2 / np.maximum(ray_cos, 0.15)
        rng = np.random.default_rng(c.seed)
        cumulative = np.cumsum(area)  # samples drawn by area (a repeated point gives no plane and is skipped)
        samples = np.searchsorted(cumulative, rng.random((c.ransac_iterations, 3)) * cumulative[-1])
        best, best_count = None, 0.0
        for a, b, e in candidates[np.minimum(samples, len(candidates) - 1)]:
            n = np.cross(b - a, e - a)
            norm = np.linalg.norm(n)
            if norm < 1e-9:
                continue
            n /= norm
            if n @ a > 0:  # face the camera (at the origin)
                n = -n
            if not -3 * c.plane_tolerance <= n @ (p_click - a) <= c.handle_depth:
                continue  # the click is on the front or on what stands out of it: not a face seen beside it
            count = float(area[np.abs((candidates - a) @ n) < c.plane_tolerance / 2].sum())
            if count > best_count:
                best, best_count = (n, a), count
        if best is None or best_count < c.min_plane_inliers * area.sum():
            return None
        n, a = best
        inliers = candidates[np.abs((candidates - a) @ n) < c.plane_tolerance / 2]
        centroid = inliers.mean(axis=0)  # refit to all inliers
        n = np.linalg.svd(inliers - centroid, full_matrices=False)[2][-1]
        if n @ centroid > 0:  # face the camera (at the origin)
            n = -n
        return n, float(n @ centroid)

    def _ring_window(self, K, p_click, click_uv, radius: float) -> tuple[slice, slice]:
        """The image window holding every pixel that can be within ``radius`` [m] of the click point (on a surface
        at least half as far as the click)."""
        half = int(np.ceil(2 * radius * max(K[0, 0], K[1, 1]) / max(p_click[2], 1e-3)))
        u, v = click_uv
        return np.s_[max(0, v - half) : v + half + 1, max(0, u - half) : u + half + 1]

    def _front_label(self, labels, points, K, p_click, u, v, ring) -> int | None:
        """The label (of ``labels``, (H, W) int, 0: none) of the front the click's handle is mounted on: the
        component holding most of the surface within the ``ring``'s outer radius [m] of the click point --
        where the plane was fitted. Not simply the component nearest the click: seen at a grazing angle a handle
        hides most of the front on one side of it, and what shows there is a sliver that the edges around the
        handle cut off from the rest of its front. None when no component is near the click."""
        window = self._ring_window(K, p_click, (u, v), ring[1])
        offset = points[window] - p_click.astype(np.float32)
        near = (labels[window] > 0) & (np.einsum("hwk,hwk->hw", offset, offset) < ring[1] ** 2)
        if near.any():
            return int(np.argmax(np.bincount(labels[window][near])))
        start = _nearest_valid(labels > 0, u, v, radius=40)
        return None if start is None else int(labels[start[1], start[0]])

    def _continued_gaps(self, region: np.ndarray) -> np.ndarray:
        """(H, W) bool lines that cut ``region`` (H, W) bool along the straight slits in it: thin runs of other pixels
        with the region on both sides (the gap to a neighbouring front in the same plane, where the image shows it),
        each continued straight on at both ends, within ``gap_extension`` times its length, to where the region
        ends. Empty where there is no such slit."""
        c = self.config
        cut = np.zeros(region.shape, dtype=np.uint8)
        closed = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) > 0
        slits = closed & ~region
        within = _fill_holes(closed)  # the region's outline, with what lies on it (handles, slits) inside
        # straight runs of slit pixels, dashed ones joined: a gap at a grazing angle shows in stretches
        segments = cv2.HoughLinesP(
            slits.astype(np.uint8), 1, np.pi / 180, c.gap_min_length, minLineLength=c.gap_min_length,
            maxLineGap=c.gap_min_length // 2,
        )  # fmt: skip
        for x0, y0, x1, y1 in np.zeros((0, 4)) if segments is None else segments.reshape(-1, 4):
            a, b = np.array([x0, y0], np.float64), np.array([x1, y1], np.float64)
            length = np.linalg.norm(b - a)
            direction = (b - a) / max(length, 1e-9)
            ends = [_walk_across(region, within, a, -direction, c.gap_extension * length),
                    _walk_across(region, within, b, direction, c.gap_extension * length)]  # fmt: skip
            if ends[0] is not None and ends[1] is not None:
                cv2.line(cut, ends[0], ends[1], 1, 1)
        return cut.astype(bool) & region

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

    def _handles(self, distance, valid, surface, region, u, v) -> np.ndarray:
        """(H, W) bool pixels standing out of the front toward the camera, inside the front's image bounds: the
        handle connected to the click, and those the front's pixels border more than any other surface's (small
        beside the front). Seen at a grazing angle a handle reaches past its front's outline, so that it is no
        hole in the front that filling would close."""
        c = self.config
        proud = valid & (distance >= c.plane_tolerance) & (distance < c.handle_depth)
        if not region.any():
            return np.zeros_like(region)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(proud.astype(np.uint8), connectivity=8)
        small = np.ones((3, 3), np.uint8)
        touching = np.unique(labels[cv2.dilate(region.astype(np.uint8), small).astype(bool) & proud])
        keep = np.zeros(count, dtype=bool)
        if proud[v, u]:
            keep[labels[v, u]] = True
        max_area = c.max_handle_fraction * region.sum()
        for k in touching[~keep[touching]]:
            x0, y0, bw, bh, area = stats[k]
            if area > max_area:
                continue
            box = np.s_[max(0, y0 - 2) : y0 + bh + 2, max(0, x0 - 2) : x0 + bw + 2]
            blob = labels[box] == k
            ring = cv2.dilate(blob.astype(np.uint8), small, iterations=2).astype(bool) & ~blob & surface[box]
            keep[k] = np.count_nonzero(ring & region[box]) > 0.5 * np.count_nonzero(ring)
        keep[0] = False
        rows, cols = np.nonzero(region)
        inside = np.zeros_like(region)
        inside[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1] = True
        return keep[labels] & inside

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
        extent = point_extent(points[region])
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
def robot_pixels(exclude: np.ndarray | None, shape: tuple[int, int], click_uv: tuple[int, int]) -> np.ndarray:
    """(H, W) bool the pixels that are never a part (``exclude``; none if None), checked against the image's
    ``shape``; SegmentationError when the click (u, v) [px] is on one of them (the robot)."""
    if exclude is None:
        return np.zeros(shape, dtype=bool)
    exclude = np.asarray(exclude, dtype=bool)
    if exclude.shape != tuple(shape):
        raise ValueError(f"exclude has shape {exclude.shape}, the image is {tuple(shape)}")
    if exclude[click_uv[1], click_uv[0]]:
        raise SegmentationError("the click is on the robot, not on a part")
    return exclude


def point_extent(points: np.ndarray) -> float:
    """[m] about the full length of a point set (N, 3) along its longest direction (4 sigma: the length of a
    uniform rectangle); 0 for fewer than 3 points."""
    if len(points) < 3:
        return 0.0
    p = points - points.mean(axis=0)
    return float(4.0 * np.sqrt(max(np.linalg.eigvalsh(p.T @ p / len(p))[-1], 0.0)))


def depth_at_click(valid: np.ndarray, u: int, v: int) -> tuple[int, int]:
    """(u, v) [px] of the ``valid`` (H, W) bool pixel nearest the click within 3 px; SegmentationError (a depth
    hole) when there is none."""
    seed = _nearest_valid(valid, u, v, radius=3)
    if seed is None:
        raise SegmentationError("no depth at the click (a depth hole): click again on the part's surface")
    return seed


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


def _nearer_side(depth: np.ndarray, valid: np.ndarray, uv: tuple[int, int], depth_edge: float) -> tuple[int, int]:
    """(u, v) [px] of the nearest-to-the-camera valid pixel next to ``uv`` (3 x 3) when ``uv`` is on a depth edge
    (a jump over ``depth_edge`` of the depth there), else ``uv``: a click on a silhouette is on what stands in
    front -- seen at a grazing angle a handle's face is a pixel or two wide, and the pixel beside it shows whatever
    lies far behind."""
    u, v = uv
    window = np.s_[max(0, v - 1) : v + 2, max(0, u - 1) : u + 2]
    z = np.where(valid[window], depth[window], np.inf)
    if not np.isfinite(z.min()) or depth[v, u] - z.min() <= depth_edge * depth[v, u]:
        return uv
    row, col = np.unravel_index(int(np.argmin(z)), z.shape)
    return max(0, u - 1) + int(col), max(0, v - 1) + int(row)


def _walk_across(region, within, start, direction, max_steps) -> tuple[int, int] | None:
    """(x, y) [px] where a line from ``start`` (x, y) along unit ``direction`` leaves ``region`` (H, W) bool: past
    the pixels off the region it starts on while they lie ``within`` (H, W) bool the region's outline (a gap the
    image lost beside a handle, the handle itself), the last region pixel before the next pixel off it; ``start``
    itself where the line leaves ``within`` first (the slit reaches the outline). None when the region runs on for
    more than ``max_steps`` pixels."""
    h, w = region.shape
    last = (int(round(start[0])), int(round(start[1])))
    on_region = 0
    for step in range(1, 4 * int(max_steps) + 2):
        x, y = (int(round(q)) for q in start + step * direction)
        inside = 0 <= x < w and 0 <= y < h
        if inside and region[y, x]:
            on_region, last = on_region + 1, (x, y)
            if on_region > max_steps:
                return None
        elif on_region or not inside or not within[y, x]:
            return last
    return None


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
