"""pipeline.perception.depth_noise: the D435-like depth model's noise, holes and range on scenes with known answers."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from pipeline.perception.depth_noise import DepthNoiseConfig, d435_depth

FX = 600.0  # [px] a D435's depth camera at 640x480 (about 600-640)
H, W = 480, 640
BRIGHT = 200  # [0-255] grey of a surface the projector's pattern shows up on

QUIET = DepthNoiseConfig(edge_dropout=0.0, dark_dropout=0.0, grazing_dropout=0.0, shadow=False)
"""Noise alone: no random holes and no shadow."""


def _wall(z: float, h: int = H, w: int = W) -> tuple[np.ndarray, np.ndarray]:
    """A bright fronto-parallel wall at z [m]: depth (h, w) float32 [m], rgb (h, w, 3) uint8."""
    return np.full((h, w), z, np.float32), np.full((h, w, 3), BRIGHT, np.uint8)


def _sigma_z(z: float, fx: float = FX, cfg: DepthNoiseConfig = QUIET) -> float:
    """[m] the depth std a disparity std of cfg.subpixel gives at z [m]."""
    return z**2 * cfg.subpixel / (fx * cfg.baseline)


def _box_scene() -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """A bright box face at 0.7 m in front of a wall at 1.2 m: depth, rgb and the face's (top, bottom, left, right)
    pixel rows/columns (inclusive top/left, exclusive bottom/right)."""
    depth, rgb = _wall(1.2)
    top, bottom, left, right = 140, 340, 200, 440
    depth[top:bottom, left:right] = 0.7
    return depth, rgb, (top, bottom, left, right)


def test_depth_std_grows_with_the_square_of_distance(rng):
    """On a flat wall the depth error's std is z^2 subpixel / (fx baseline): 4 times as large at 2 m as at 1 m."""
    stds = []
    for z in (1.0, 2.0):
        depth, rgb = _wall(z)
        noisy = d435_depth(depth, rgb, FX, rng)  # default config: a bright flat wall has no holes
        valid = noisy > 0
        assert valid.mean() > 0.999
        error = noisy[valid].astype(np.float64) - z
        expected = _sigma_z(z)
        assert abs(error.std() / expected - 1.0) < 0.25, (z, error.std(), expected)
        assert abs(error.mean()) < 0.05 * expected  # unbiased
        stds.append(error.std())
    assert 3.6 < stds[1] / stds[0] < 4.4, stds


def test_noise_is_spatially_correlated_but_not_smeared(rng):
    """Neighbouring pixels' errors correlate (a D435's noise is not white), far ones do not."""
    depth, rgb = _wall(1.5)
    error = d435_depth(depth, rgb, FX, rng, QUIET).astype(np.float64) - 1.5
    neighbour = np.corrcoef(error[:, 1:].ravel(), error[:, :-1].ravel())[0, 1]
    far = np.corrcoef(error[:, 8:].ravel(), error[:, :-8].ravel())[0, 1]
    assert 0.5 < neighbour < 0.95, neighbour
    assert abs(far) < 0.05, far


def test_dark_surface_loses_about_dark_dropout(rng):
    """A dark square on a bright wall loses about dark_dropout of its pixels; the bright wall away from it keeps
    (nearly) all of its own."""
    cfg = DepthNoiseConfig()
    depth, rgb = _wall(1.0)
    dark = np.zeros((H, W), bool)
    dark[180:300, 260:380] = True
    rgb[dark] = 10  # luminance 0.04 < dark_threshold 0.08
    noisy = d435_depth(depth, rgb, FX, rng, cfg)
    lost = noisy == 0
    assert abs(lost[dark].mean() - cfg.dark_dropout) < 0.06, lost[dark].mean()
    far_bright = ~cv2.dilate(dark.view(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    assert (~lost[far_bright]).mean() >= 0.99


def test_just_dark_enough(rng):
    """The threshold is on luminance: a grey just above it keeps its depth, one just below loses about half."""
    cfg = DepthNoiseConfig()
    depth, rgb = _wall(1.0)
    grey = round(cfg.dark_threshold * 255)  # 20
    rgb[:, : W // 2] = grey + 2
    rgb[:, W // 2 :] = grey - 2
    lost = d435_depth(depth, rgb, FX, rng, cfg) == 0
    assert lost[:, : W // 2 - 5].mean() < 0.001
    assert abs(lost[:, W // 2 + 5 :].mean() - cfg.dark_dropout) < 0.06


def test_dark_is_luminance_of_rgb(rng):
    """Luminance weighs blue least: (0, 0, 150) is dark (0.067), (150, 0, 0) is not (0.176)."""
    cfg = DepthNoiseConfig()
    depth, colour = _wall(1.0)
    colour[:, : W // 2] = (0, 0, 150)
    colour[:, W // 2 :] = (150, 0, 0)
    lost = d435_depth(depth, colour, FX, rng, cfg) == 0
    assert abs(lost[:, : W // 2 - 5].mean() - cfg.dark_dropout) < 0.06
    assert lost[:, W // 2 + 5 :].mean() < 0.001


def _band(top: int, bottom: int, left: int, right: int, near: int, far: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels `near`..`far` px (1: the pixel beside it) from the box face's top, bottom and right edges, on the face
    and on the wall, at least 10 px from its corners: (face pixels, wall pixels) (H, W) bool."""
    face, wall = np.zeros((H, W), bool), np.zeros((H, W), bool)
    cols, rows = slice(left + 10, right - 10), slice(top + 10, bottom - 10)
    face[top + near - 1 : top + far, cols] = True
    face[bottom - far : bottom - near + 1, cols] = True
    face[rows, right - far : right - near + 1] = True
    wall[top - far : top - near + 1, cols] = True
    wall[bottom + near - 1 : bottom + far, cols] = True
    wall[rows, right + near - 1 : right + far] = True
    return face, wall


def test_discontinuity_loses_about_edge_dropout(rng):
    """Around a box face in front of a wall, the pixels within edge_width of the jump lose depth at about
    edge_dropout, on both sides of it; pixels a few px from it lose none."""
    cfg = DepthNoiseConfig(shadow=False)
    depth, rgb, box = _box_scene()
    lost = d435_depth(depth, rgb, FX, rng, cfg) == 0
    face, wall = _band(*box, near=1, far=cfg.edge_width)
    assert abs(lost[face].mean() - cfg.edge_dropout) < 0.08, lost[face].mean()
    assert abs(lost[wall].mean() - cfg.edge_dropout) < 0.08, lost[wall].mean()
    face, wall = _band(*box, near=cfg.edge_width + 1, far=40)
    assert lost[face | wall].mean() < 0.001


def test_edge_band_scales_with_image_width(rng):
    """At 320x240 the band is edge_width * 320 / 640 = 1 px: the second pixel from the jump keeps its depth."""
    depth = np.full((240, 320), 1.2, np.float32)
    depth[:, 160:] = 0.7
    rgb = np.full((240, 320, 3), BRIGHT, np.uint8)
    lost = d435_depth(depth, rgb, FX / 2, rng, DepthNoiseConfig(shadow=False)) == 0
    assert abs(lost[:, 159:161].mean() - 0.6) < 0.08
    assert lost[:, 155:159].mean() < 0.001 and lost[:, 161:165].mean() < 0.001


def test_stereo_shadow_left_of_near_edges(rng):
    """The right IR camera cannot see the wall just left of the box: fx b (1/0.7 - 1/1.2) = 17.9 px of it lose all
    depth; the wall right of the box is seen."""
    cfg = DepthNoiseConfig(edge_dropout=0.0)
    depth, rgb, (top, bottom, left, right) = _box_scene()
    lost = d435_depth(depth, rgb, FX, rng, cfg) == 0
    width = FX * cfg.baseline * (1 / 0.7 - 1 / 1.2)
    rows = slice(top + 5, bottom - 5)
    assert lost[rows, left - int(width) : left].all()
    assert not lost[rows, left - int(width) - 3 : left - int(width) - 1].any()
    assert not lost[rows, right : right + 30].any()
    assert not lost[top - 30 : top, left + 30 : right - 30].any()  # above the box: no shadow


def _tilted_plane(alpha: float, z0: float, h: int, w: int, fx: float) -> tuple[np.ndarray, np.ndarray]:
    """A plane through (0, 0, z0) whose normal is alpha [rad] from the optical axis (turned about the vertical):
    depth (h, w) float32 [m] and the angle (h, w) [rad] between its normal and each pixel's ray."""
    rx = ((np.arange(w) - (w - 1) / 2) / fx)[None, :]
    ry = ((np.arange(h) - (h - 1) / 2) / fx)[:, None]
    normal = np.array([-math.sin(alpha), 0.0, math.cos(alpha)])
    n_dot_r = normal[0] * rx + normal[2] + 0.0 * ry  # (h, w)
    depth = z0 * math.cos(alpha) / n_dot_r
    angle = np.arccos(np.abs(n_dot_r) / np.sqrt(rx**2 + ry**2 + 1.0))
    return depth.astype(np.float32), angle


@pytest.mark.parametrize("degrees, lost_share", [(80.0, 0.7), (70.0, 0.0)])
def test_grazing_plane_loses_about_grazing_dropout(rng, degrees, lost_share):
    """A plane seen at 80° (beyond grazing_angle, 75°) loses about grazing_dropout; at 70° it loses nothing. A long
    lens, so every pixel sees it within 2.3° of that."""
    fx = 4000.0
    depth, angle = _tilted_plane(math.radians(degrees), 1.5, 240, 320, fx)
    assert np.abs(angle - math.radians(degrees)).max() < math.radians(2.5)
    rgb = np.full((240, 320, 3), BRIGHT, np.uint8)
    lost = d435_depth(depth, rgb, fx, rng) == 0
    assert abs(lost.mean() - lost_share) < 0.05, lost.mean()


def test_grazing_follows_each_pixels_ray(rng):
    """With a D435's wide lens a plane turned 60° from the optical axis is seen at 32-87° across the image: only
    the pixels whose ray meets it beyond 75° lose depth (normals from the depth with the ray through each pixel)."""
    depth, angle = _tilted_plane(math.radians(60.0), 0.6, H, W, FX)
    rgb = np.full((H, W, 3), BRIGHT, np.uint8)
    lost = d435_depth(depth, rgb, FX, rng, DepthNoiseConfig(max_depth=100.0)) == 0
    oblique = (angle > math.radians(77)) & (angle < math.radians(84))
    seen = angle < math.radians(73)
    assert oblique.sum() > 5000 and seen.sum() > 5000
    assert abs(lost[oblique].mean() - 0.7) < 0.06, lost[oblique].mean()
    assert lost[seen].mean() < 0.001


def test_grazing_is_against_the_ray_not_the_optical_axis(rng):
    """A fronto-parallel wall through a very wide lens (fx = 60 px at 640x480, a fisheye's focal length): its
    corners are seen up to 81° from their rays and lose depth beyond 75°, its centre keeps it."""
    fx = 60.0
    depth, rgb = _wall(1.0)
    rx = ((np.arange(W) - (W - 1) / 2) / fx)[None, :]
    ry = ((np.arange(H) - (H - 1) / 2) / fx)[:, None]
    angle = np.arccos(1.0 / np.sqrt(rx**2 + ry**2 + 1.0))
    lost = d435_depth(depth, rgb, fx, rng) == 0
    assert (angle > math.radians(77)).sum() > 5000
    assert abs(lost[angle > math.radians(77)].mean() - 0.7) < 0.06
    assert lost[angle < math.radians(73)].mean() < 0.001


def test_range_limits(rng):
    """True depth nearer than min_depth or beyond max_depth has no depth; inside the range everything is kept."""
    cfg = DepthNoiseConfig()
    depth, rgb = _wall(1.0)
    depth[:, :200] = 0.25
    depth[:, 440:] = 4.5
    noisy = d435_depth(depth, rgb, FX, rng, cfg)
    assert (noisy[:, :200] == 0).all() and (noisy[:, 440:] == 0).all()
    assert (noisy[:, 210:430] > 0).all()
    depth, rgb = _wall(0.2)
    assert (d435_depth(depth, rgb, FX, rng, cfg) == 0).all()


def test_no_return_stays_no_return(rng):
    """Input zeros stay exactly 0 (with no hole model at all, too); the rest keeps a depth."""
    depth, rgb = _wall(1.0)
    none = rng.random((H, W)) < 0.1
    depth[none] = 0.0
    for cfg in (QUIET, dataclasses.replace(QUIET, min_depth=0.0)):
        noisy = d435_depth(depth, rgb, FX, rng, cfg)
        assert (noisy[none] == 0).all() and (noisy[~none] > 0).all()
    noisy = d435_depth(depth, rgb, FX, rng, DepthNoiseConfig())  # the holes grow around them, as at any edge
    assert (noisy[none] == 0).all()


def test_deterministic_and_inputs_untouched():
    """The same generator state gives the same image, another seed another; the inputs are not written to."""
    depth, rgb, _ = _box_scene()
    rgb[:100, :100] = 5
    depth_copy, rgb_copy = depth.copy(), rgb.copy()
    a = d435_depth(depth, rgb, FX, np.random.default_rng(7))
    b = d435_depth(depth, rgb, FX, np.random.default_rng(7))
    c = d435_depth(depth, rgb, FX, np.random.default_rng(8))
    assert a.dtype == np.float32 and a.shape == (H, W)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(depth, depth_copy) and np.array_equal(rgb, rgb_copy)


def test_float64_depth_gives_the_same_image():
    """A float64 depth is read as float32: the same image as its float32 copy."""
    depth, rgb, _ = _box_scene()
    a = d435_depth(depth, rgb, FX, np.random.default_rng(3))
    b = d435_depth(depth.astype(np.float64), rgb, FX, np.random.default_rng(3))
    assert np.array_equal(a, b)


def _run_length(mask: np.ndarray) -> float:
    """[px] mean length of the runs of True along the rows of a (H, W) bool mask."""
    starts = np.diff(np.pad(mask.astype(np.int8), ((0, 0), (1, 1))), axis=1) == 1
    return mask.sum() / max(int(starts.sum()), 1)


def test_speckle_makes_blobs_not_more_holes(rng):
    """speckle makes holes come in blobs (longer runs than single pixels' 1 / (1 - p)) at the same share."""
    depth, _ = _wall(1.0)
    rgb = np.full((H, W, 3), 10, np.uint8)  # all dark: every pixel drops with dark_dropout = 0.5
    single = d435_depth(depth, rgb, FX, rng, DepthNoiseConfig(speckle=0)) == 0
    blobs = d435_depth(depth, rgb, FX, rng, DepthNoiseConfig(speckle=4)) == 0
    assert abs(single.mean() - 0.5) < 0.01 and abs(blobs.mean() - 0.5) < 0.02
    assert abs(_run_length(single) - 2.0) < 0.1
    assert _run_length(blobs) > 5.0


def test_causes_combine_as_independent_chances(rng):
    """A dark pixel in the edge band drops with 1 - (1 - 0.6) (1 - 0.5) = 0.8."""
    cfg = DepthNoiseConfig(shadow=False)
    depth, rgb, box = _box_scene()
    rgb[:] = 10
    lost = d435_depth(depth, rgb, FX, rng, cfg) == 0
    face, wall = _band(*box, near=1, far=cfg.edge_width)
    assert abs(lost[face | wall].mean() - 0.8) < 0.06


@pytest.mark.parametrize(
    "depth, rgb, fx, rng_, config",
    [
        (np.ones((4, 4, 1), np.float32), np.zeros((4, 4, 3), np.uint8), FX, None, None),  # depth 3-D
        (np.ones((4, 4), np.int32), np.zeros((4, 4, 3), np.uint8), FX, None, None),  # integer depth
        ([[1.0, 1.0], [1.0, 1.0]], np.zeros((2, 2, 3), np.uint8), FX, None, None),  # not an array
        (np.ones((4, 4), np.float32), np.zeros((4, 5, 3), np.uint8), FX, None, None),  # rgb of another size
        (np.ones((4, 4), np.float32), np.zeros((4, 4), np.uint8), FX, None, None),  # rgb without channels
        (np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.float32), FX, None, None),  # float rgb
        (np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.uint8), 0.0, None, None),  # fx = 0
        (np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.uint8), -600.0, None, None),  # fx < 0
        (np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.uint8), math.nan, None, None),  # fx NaN
        (np.full((4, 4), np.nan, np.float32), np.zeros((4, 4, 3), np.uint8), FX, None, None),  # NaN depth
        (-np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.uint8), FX, None, None),  # negative depth
        (np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.uint8), FX, 42, None),  # a seed, not a generator
        (np.ones((4, 4), np.float32), np.zeros((4, 4, 3), np.uint8), FX, None, {"subpixel": 0.1}),  # a dict
    ],
)
def test_malformed_input_raises(depth, rgb, fx, rng_, config):
    with pytest.raises(ValueError):
        d435_depth(depth, rgb, fx, np.random.default_rng(0) if rng_ is None else rng_, config)


@pytest.mark.parametrize(
    "field, value",
    [
        ("baseline", 0.0),
        ("subpixel", -0.1),
        ("edge_dropout", 1.5),
        ("dark_dropout", -0.1),
        ("edge_width", -1),
        ("speckle", 1.5),
        ("grazing_angle", 0.0),
        ("min_depth", 5.0),
    ],
)
def test_malformed_config_raises(field, value):
    with pytest.raises(ValueError):
        DepthNoiseConfig(**{field: value})
