"""A learned click segmenter: a small click-conditioned U-Net on RGB-D, trained on the simulator's labelled renders
(sim.segment_data, pipeline.perception.segment_train). Registered as ``"network"`` in
pipeline.perception.segment.SEGMENTERS.

Input (:func:`network_input`): the frame at the scale the weights were trained at (``SegmentNetConfig.scale``: the
committed weights take a quarter, 160 x 120 for the 640 x 480 camera; ``segment_train --init`` fine-tunes weights
at another scale) as 11 channels -- colour (3), depth relative to the click's [0.25 m units] (1), a valid-depth
flag (1), surface normals from the depth (3), a Gaussian at the click (1) and each pixel's metric offset from the
click across the image (x, y [m at the click's depth]; 2). The offsets give the network the click's place and the
image's scale: a 0.1 m jewellery-box drawer and a 1 m fridge door are told apart by how far their edges lie in
metres, not in pixels. Output: one logit per pixel that it belongs to the clicked movable part (the front, its
handle, its visible edges); a click on something that does not move (a carcass, the floor, a wall) should give no
part at all, and is refused.

:class:`NetworkSegmenter` turns the logits into the mask: upsampled to the full image, thresholded, snapped to the
image's edge regions (:func:`snap_to_edges`), the connected component at the click (the robot's own pixels
removed), holes filled. The refusals and their reasons are those of :mod:`pipeline.perception.segment`: off the
image, a depth hole, the robot, nothing that moves under the click (the floor, a wall, a cabinet's body), a region
too large to be a part.

Frames: pixel (u, v) = (column, row); depth along the optical axis [m].
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from pipeline.perception.segment import (
    GeometricSegmenter,
    SegmentationError,
    _backproject_image,
    _fill_holes,
    _nearest_valid,
    _normals,
    check_inputs,
    depth_at_click,
    point_extent,
    robot_pixels,
)

WEIGHTS = Path(__file__).resolve().parent / "weights" / "segment.pt"
"""The weights trained by this project's own code (the command that made them is stored inside)."""
FORMAT = "ajar-segnet-1"
IN_CHANNELS = 11


@dataclass(frozen=True)
class SegmentNetConfig:
    """Network shape and its input's geometry."""

    widths: tuple[int, ...] = (16, 32, 64, 96, 128)
    """Channels at strides 2, 4, 8, 16, 32 of the network input."""
    head: int = 8
    """Channels of the full-resolution (network input) head that sharpens the edges."""
    scale: float = 0.25
    """The network sees the camera image at this scale (0.25: 160 x 120 for the 640 x 480 camera); its mask is
    snapped to the full image's edges (NetworkSegmenterConfig.snap)."""
    click_sigma: float = 2.0
    """[px at the network's scale] std of the Gaussian marking the click."""
    depth_unit: float = 0.25
    """[m] depth relative to the click is given in these units, clipped to +-4 of them."""


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
    )  # fmt: skip


class SegmentNet(nn.Module):
    """(B, 11, H, W) network input -> (B, 1, H, W) logits that a pixel is on the clicked part; H, W multiples of 32.

    A U-Net whose decoder compares every pixel with the click: at each scale the features at the click (found as
    the peak of the click channel) multiply the whole map, and the product joins the block's input -- "looks like
    what is under the click" is then one channel-wise product away, whatever the part's size in pixels."""

    def __init__(self, config: SegmentNetConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else SegmentNetConfig()
        w = self.config.widths
        self.down = nn.ModuleList(
            [_block(IN_CHANNELS, w[0], 2)] + [_block(a, b, 2) for a, b in zip(w[:-1], w[1:], strict=True)]
        )
        self.up = nn.ModuleList([_block(2 * b + a, a) for a, b in zip(w[:-1], w[1:], strict=True)])
        self.head_in = nn.Sequential(nn.Conv2d(IN_CHANNELS, self.config.head, 3, 1, 1), nn.ReLU(inplace=True))
        self.head = nn.Sequential(
            nn.Conv2d(2 * w[0] + self.config.head, self.config.head, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(self.config.head, 1, 1),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != IN_CHANNELS or x.shape[2] % 32 or x.shape[3] % 32:
            raise ValueError(
                f"SegmentNet takes (B, {IN_CHANNELS}, H, W), H and W multiples of 32; got {tuple(x.shape)}"
            )
        b, _, H, W = x.shape
        peak = x[:, 8].reshape(b, -1).argmax(dim=1)
        rows, cols, batch = (peak // W).float() / H, (peak % W).float() / W, torch.arange(b)
        skips = []
        y = x
        for layer in self.down:
            y = layer(y)
            skips.append(y)

        def with_click(y: torch.Tensor) -> torch.Tensor:
            h, w = y.shape[2:]
            query = y[batch, :, (rows * h).long(), (cols * w).long()]  # (B, C) the features under the click
            return torch.cat([y, y * query[:, :, None, None]], dim=1)

        for k in range(len(self.up) - 1, -1, -1):
            y = nn.functional.interpolate(y, size=skips[k].shape[2:], mode="bilinear", align_corners=False)
            y = self.up[k](torch.cat([with_click(y), skips[k]], dim=1))
        y = nn.functional.interpolate(y, size=x.shape[2:], mode="bilinear", align_corners=False)
        return self.head(torch.cat([with_click(y), self.head_in(x)], dim=1))


# ------------------------------------------------------------------------------------------------ input
def resize_frame(rgb: np.ndarray, depth: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (h, w, 3) uint8, depth (h, w) float32 [m]) at ``scale`` of (H, W): colour averaged over the pixels it
    covers, depth sampled (an average across a silhouette would invent a surface between the two)."""
    h, w = int(round(depth.shape[0] * scale)), int(round(depth.shape[1] * scale))
    if (h, w) == depth.shape:
        return rgb, depth.astype(np.float32)
    small_rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    step = int(round(1 / scale))
    if abs(1 / scale - step) < 1e-6:  # an integer factor: the pixel at the centre of each block (its top left + 0)
        small_depth = depth[::step, ::step][:h, :w]
    else:
        small_depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    return small_rgb, np.ascontiguousarray(small_depth, dtype=np.float32)


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals toward the camera of a depth image (H, W) [m] (0: none) with pinhole ``K`` (3, 3):
    the geometric segmenter's (central differences one pixel apart, zero across a jump of 5 % of the depth)."""
    return _normals(_backproject_image(depth, K), depth > 0, 1, 0.05)


def network_input(
    rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float], config: SegmentNetConfig
) -> np.ndarray:
    """(11, H, W) float32 network input of an image already at the network's scale: rgb (H, W, 3) uint8, depth
    (H, W) [m] (0: none), pinhole ``intrinsics`` (3, 3) at that scale, ``click_uv`` (u, v) [px] at that scale. The
    click's depth is the median of the valid depths within 2 px of it (the caller has checked there are some)."""
    h, w = depth.shape
    fx, fy = intrinsics[0, 0], intrinsics[1, 1]
    u, v = float(click_uv[0]), float(click_uv[1])
    ui, vi = int(round(u)), int(round(v))
    window = depth[max(0, vi - 2) : vi + 3, max(0, ui - 2) : ui + 3]
    z_click = float(np.median(window[window > 0])) if np.any(window > 0) else float(np.median(depth[depth > 0]))
    valid = depth > 0
    x = np.empty((IN_CHANNELS, h, w), dtype=np.float32)
    x[0:3] = (rgb.astype(np.float32).transpose(2, 0, 1) / 255.0 - 0.5) / 0.25
    x[3] = np.where(valid, np.clip((depth - z_click) / config.depth_unit, -4.0, 4.0), 0.0)
    x[4] = valid
    x[5:8] = depth_normals(depth, intrinsics).transpose(2, 0, 1)
    cols = np.arange(w, dtype=np.float32) - u
    rows = np.arange(h, dtype=np.float32) - v
    g = math.sqrt(2.0) * config.click_sigma
    x[8] = np.exp(-((rows[:, None] / g) ** 2) - (cols[None, :] / g) ** 2)
    x[9] = (cols * (z_click / fx))[None, :]  # [m] at the click's depth
    x[10] = (rows * (z_click / fy))[:, None]
    return x


def padded(x: np.ndarray, multiple: int = 32) -> tuple[np.ndarray, tuple[int, int]]:
    """(C, H', W') ``x`` (C, H, W) zero-padded at the bottom and right to multiples of ``multiple``; and (H, W)."""
    c, h, w = x.shape
    H, W = -(-h // multiple) * multiple, -(-w // multiple) * multiple
    if (H, W) == (h, w):
        return x, (h, w)
    out = np.zeros((c, H, W), dtype=x.dtype)
    out[:, :h, :w] = x
    return out, (h, w)


# ------------------------------------------------------------------------------------------------ weights
@dataclass(frozen=True)
class TrainedSegmentNet:
    model: SegmentNet
    meta: dict
    """How they were made: the exact command, the data, the final metrics."""


def save_weights(path: Path, model: SegmentNet, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().half() if v.is_floating_point() else v.cpu() for k, v in model.state_dict().items()}
    torch.save({"format": FORMAT, "config": asdict(model.config), "state": state, "meta": meta}, path)


def load_weights(path: Path = WEIGHTS) -> TrainedSegmentNet:
    """The network stored at ``path`` (eval mode, float32); FileNotFoundError / ValueError saying what to do."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"segmentation weights {path} not found: train them (python -m pipeline.perception.segment_train) or "
            "pick the geometric segmenter"
        )
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 -- a truncated or foreign file: say which
        raise ValueError(f"{path} is not a segmentation weights file ({type(err).__name__}: {err})") from err
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path} is not an {FORMAT} weights file")
    config = blob["config"]
    model = SegmentNet(SegmentNetConfig(**{**config, "widths": tuple(config["widths"])}))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["state"].items()})
    return TrainedSegmentNet(model.eval(), blob.get("meta", {}))


_CACHE: dict[Path, TrainedSegmentNet] = {}


def cached_weights(path: Path = WEIGHTS) -> TrainedSegmentNet:
    """:func:`load_weights`, loaded once per process."""
    path = Path(path).resolve()
    if path not in _CACHE:
        _CACHE[path] = load_weights(path)
    return _CACHE[path]


# ------------------------------------------------------------------------------------------------ segmenter
@dataclass(frozen=True)
class NetworkSegmenterConfig:
    """How the network's logits become a mask, and which masks are parts."""

    thresholds: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)
    """A pixel is on the part where its logit is above the first of these (0: probability 0.5); where that mask is
    too large to be a part (it ran on onto the floor or a wall), the next, surer one is tried."""
    unsure_threshold: float = -1.0
    """Where the first threshold finds no part at the click, the network is asked once more at this, less sure,
    logit (probability 0.27): a person clicked there, and a door the network half-recognises (a fridge's tall
    front filling the view) is taken when that region passes the part checks below. The floor, a wall or a
    cabinet's body stay far below it and are refused as before (bench.segment's floor clicks)."""
    snap: bool = True
    """Snap the mask to the image's edges (:func:`snap_to_edges`): the network's edges are upsampled from its own
    resolution and soft; the image's depth, normal and colour edges are sharp."""
    snap_vote: tuple[float, float] = (0.3, 0.7)
    """A region between edges with less than the first share of its pixels on the part is taken out whole, with more
    than the second taken in whole; in between (no edge splits two parts there) the network's pixels stay."""
    click_radius: int = 6
    """[px, full resolution] a click just off the predicted part (its outline, a handle's gap) takes the part
    within this distance."""
    min_pixels: int = 20
    """A part shows at least this many pixels (a 0.1 m drawer front at 2 m: about 30 x 30 px)."""
    min_extent: float = 0.03
    """[m] ... and is at least this long..."""
    max_extent: float = 2.2
    """[m] ... and at most this (a fridge door is 1.7 m: the floor or a wall run further)."""
    plane_tolerance: float = 0.02
    """[m] describing a refused click: the surface under it is the plane through it within this..."""
    wall_extent: float = 1.6
    """[m] ... and when that plane runs further than this, it is the floor or a wall, not furniture."""


class NetworkSegmenter:
    """The learned click segmenter (see the module docstring); ``exclude`` (H, W) bool marks the robot's own pixels,
    ``weights`` the file (default: the committed one)."""

    def __init__(
        self,
        weights: Path | TrainedSegmentNet = WEIGHTS,
        exclude: np.ndarray | None = None,
        config: NetworkSegmenterConfig | None = None,
    ) -> None:
        self.net = weights if isinstance(weights, TrainedSegmentNet) else cached_weights(weights)
        self.exclude = exclude
        self.config = config if config is not None else NetworkSegmenterConfig()

    def logits(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv) -> np.ndarray:
        """(H, W) float32 the network's logits at full resolution for validated inputs."""
        cfg = self.net.model.config
        small_rgb, small_depth = resize_frame(rgb, depth, cfg.scale)
        s = small_depth.shape[1] / depth.shape[1]
        K = np.array(intrinsics, dtype=np.float64)
        K[:2] *= s
        x, (h, w) = padded(network_input(small_rgb, small_depth, K, (click_uv[0] * s, click_uv[1] * s), cfg))
        with torch.inference_mode():
            logits = self.net.model(torch.from_numpy(x)[None])[0, 0, :h, :w].numpy()
        return cv2.resize(logits, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_LINEAR)

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float]
    ) -> np.ndarray:
        c = self.config
        rgb, depth, K, (u, v) = check_inputs(rgb, depth, intrinsics, click_uv)
        exclude = robot_pixels(self.exclude, depth.shape, (u, v))
        seed = depth_at_click((depth > 0) & ~exclude, u, v)
        logits = self.logits(rgb, depth, K, seed)
        regions = image_regions(rgb, depth, K) if c.snap else None
        points = _backproject_image(depth, K)
        for k, threshold in enumerate(c.thresholds):
            region = self._region_at(logits > threshold, regions, exclude, (u, v))
            if region is None and k == 0:  # nothing sure at the click: the unsure region, if it is a part
                unsure = self._region_at(logits > c.unsure_threshold, regions, exclude, (u, v))
                if unsure is not None and self._size_problem(unsure, points, depth) is None:
                    return unsure
            if region is None:
                raise SegmentationError(self._not_a_part(depth, K, seed))
            problem = self._size_problem(region, points, depth)
            if problem is None:
                return region
            if "too large" not in problem or k == len(c.thresholds) - 1:
                raise SegmentationError(problem)
        raise AssertionError("unreachable: the last threshold returns or raises")

    def _region_at(self, mask: np.ndarray, regions: np.ndarray | None, exclude: np.ndarray, uv: tuple[int, int]):
        """(H, W) bool the connected part of ``mask`` at the click (snapped to the image's ``regions``, the robot's
        pixels out, holes filled), or None when the mask has no pixel within ``click_radius`` of it."""
        mask = mask & ~exclude
        if regions is not None:
            mask = snap_to_edges(mask, regions, self.config.snap_vote) & ~exclude
        start = _nearest_valid(mask, uv[0], uv[1], radius=self.config.click_radius)
        if start is None:
            return None
        _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
        return _fill_holes(labels == labels[start[1], start[0]]) & ~exclude

    def _size_problem(self, region: np.ndarray, points: np.ndarray, depth: np.ndarray) -> str | None:
        """Why ``region`` (H, W) bool is no part -- too few pixels, too long, too short -- or None when it is one;
        ``points`` (H, W, 3) [m] the image backprojected."""
        c = self.config
        seen = region & (depth > 0)
        count = int(np.count_nonzero(seen))
        if count < c.min_pixels:
            return f"the part under the click shows only {count} pixels: zoom in or click its middle"
        extent = point_extent(points[seen])
        if extent > c.max_extent:
            return f"the region under the click is {extent:.1f} m long: too large to be a part (the floor or a wall?)"
        if extent < c.min_extent:
            return f"the region under the click is {100 * extent:.0f} cm long: too small to grasp"
        return None

    def _not_a_part(self, depth: np.ndarray, K: np.ndarray, seed: tuple[int, int]) -> str:
        """Why a click on nothing the network calls a part was refused: the floor or a wall (a plane running on
        past wall_extent through the click), or the furniture's body (a smaller surface)."""
        c = self.config
        step = 2  # a coarse grid is enough to tell a wall from a cabinet's side
        coarse, K_coarse = depth[::step, ::step], np.diag([1 / step, 1 / step, 1.0]) @ K
        points, valid, normals = _backproject_image(coarse, K_coarse), coarse > 0, depth_normals(coarse, K_coarse)
        u, v = seed[0] // step, seed[1] // step
        window = np.s_[max(0, v - 3) : v + 4, max(0, u - 3) : u + 4]
        n = normals[window][np.any(normals[window] != 0, axis=-1)]
        if len(n) == 0:
            return "nothing under the click moves: click on a door, a drawer or a lid"
        n = np.median(n, axis=0)
        n /= max(np.linalg.norm(n), 1e-9)
        on_plane = valid & (np.abs((points - points[v, u]) @ n) < c.plane_tolerance)
        _, labels = cv2.connectedComponents(on_plane.astype(np.uint8), connectivity=4)
        plane = labels == labels[v, u]
        if labels[v, u] > 0 and point_extent(points[plane]) > c.wall_extent:
            return "the click is on the floor or a wall, not on a part that moves: click on a door, a drawer or a lid"
        return "the click is on the furniture's body, which does not move: click on a door, a drawer or a lid"


def image_regions(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, canny: float = 30.0) -> np.ndarray:
    """(H, W) int32 labels of the image cut along its edges: depth jumps (over 2 % of the depth between
    neighbours), creases (neighbouring normals over 30 deg apart), colour edges (Canny, upper threshold ``canny``)
    and depth holes; edge pixels are 0. An over-segmentation: a door's front is one region or a few, a gap of a
    few millimetres between two doors separates theirs."""
    z = depth.astype(np.float32)
    edge = z <= 0
    for axis in (0, 1):
        dz = np.abs(np.diff(z, axis=axis))
        jump = dz > 0.02 * np.maximum(np.minimum(np.delete(z, -1, axis), np.delete(z, 0, axis)), 1e-3)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, 1)
        edge |= np.pad(jump, pad)
        pad[axis] = (1, 0)
        edge |= np.pad(jump, pad)
    n = depth_normals(depth, K)
    for axis in (0, 1):
        a, b = np.delete(n, -1, axis), np.delete(n, 0, axis)
        crease = np.einsum("hwk,hwk->hw", a, b) < np.cos(np.radians(30.0))
        crease &= np.any(a != 0, axis=-1) & np.any(b != 0, axis=-1)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, 1)
        edge |= np.pad(crease, pad)
    edge |= cv2.Canny(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), canny / 2, canny, L2gradient=True) > 0
    _, labels = cv2.connectedComponents((~edge).astype(np.uint8), connectivity=4)
    return labels


def snap_to_edges(mask: np.ndarray, regions: np.ndarray, vote: tuple[float, float] = (0.3, 0.7)) -> np.ndarray:
    """(H, W) bool ``mask`` with each region of ``regions`` (H, W) int labels, 0: edge pixels) taken in whole
    where more than ``vote[1]`` of its pixels are in the mask, out where fewer than ``vote[0]``; edge pixels and
    undecided regions keep the mask's pixels."""
    count = np.bincount(regions.ravel())
    inside = np.bincount(regions.ravel(), weights=mask.ravel().astype(np.float64), minlength=len(count))
    share = inside / np.maximum(count, 1)
    decided = np.where(share > vote[1], 1, np.where(share < vote[0], 0, -1))
    decided[0] = -1
    out = decided[regions]
    return np.where(out < 0, mask, out > 0)


class FusedSegmenter:
    """The network says where the clicked part can be; the geometric segmenter, where it finds a part there,
    says where exactly. Both run on every click: the geometric mask is returned when it accepts the click and lies
    within the network's (``containment`` of its pixels or more) without being a sliver of it (at least
    ``min_share`` of the network's pixels) -- its edges follow the image's depth and colour edges at full
    resolution, where the network, at a quarter of it, cannot see a 4 mm gap between two look-alike doors and
    takes both. Otherwise the network's mask: on a raised-panel door, a bevelled or textured front, a small part,
    the geometric segmenter refuses the click or leaks past the part. A click the network refuses is refused (its
    reason). On bench.segment's clicks (docs/segmentation.md) this beats either alone, own objects and outside
    ones."""

    def __init__(
        self,
        weights: Path | TrainedSegmentNet = WEIGHTS,
        exclude: np.ndarray | None = None,
        config=None,
        containment: float = 0.8,
        min_share: float = 0.15,
    ) -> None:
        self.network = NetworkSegmenter(weights, exclude)
        self.geometric = GeometricSegmenter(config, exclude)
        self.containment, self.min_share = containment, min_share

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, click_uv: tuple[float, float]
    ) -> np.ndarray:
        learned = self.network(rgb, depth, intrinsics, click_uv)
        try:
            planar = self.geometric(rgb, depth, intrinsics, click_uv)
        except SegmentationError:
            return learned
        within = np.count_nonzero(planar & learned) / max(np.count_nonzero(planar), 1)
        share = np.count_nonzero(planar) / max(np.count_nonzero(learned), 1)
        return planar if within >= self.containment and share >= self.min_share else learned
