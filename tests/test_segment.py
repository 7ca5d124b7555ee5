"""Click-prompted segmentation (issue 5): a synthetic two-door scene, the rendered ambiguous cabinet, bad clicks."""

import numpy as np
import pytest

from pipeline.perception.segment import GeometricSegmenter, SegmentationError, segment

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _two_doors(gap_px: int = 3):
    """A wall-like carcass front 1.2 m away (plane z = 1.2 + 0.2 x: turned a little) with two doors standing
    18 mm proud of it, side by side with a ``gap_px`` gap showing the inside (0.4 m deeper), a handle 3 cm proud
    on the left door, a far background. Returns (rgb, depth, left door + handle truth, right door truth, handle
    pixel)."""
    h, w = 480, 640
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    x_ray = (u - K[0, 2]) / K[0, 0]

    def plane_depth(z0):  # z = z0 + 0.2 x along the ray (x_ray z, ., z)
        return z0 / (1.0 - 0.2 * x_ray)

    depth = np.full((h, w), 3.0)  # background
    cabinet = (u > 120) & (u < 520) & (v > 80) & (v < 400)
    depth = np.where(cabinet, plane_depth(1.2), depth)
    left = (u > 130) & (u < 320 - gap_px // 2 - gap_px % 2) & (v > 90) & (v < 390)
    right = (u >= 320 + gap_px // 2) & (u < 510) & (v > 90) & (v < 390)
    gap = cabinet & (v > 90) & (v < 390) & (u >= 320 - gap_px // 2 - gap_px % 2) & (u < 320 + gap_px // 2)
    depth = np.where(gap, plane_depth(1.6), depth)
    depth = np.where(left | right, plane_depth(1.2 - 0.018), depth)
    handle = (u > 270) & (u < 290) & (v > 200) & (v < 280)
    depth = np.where(handle, plane_depth(1.2 - 0.048), depth)
    rgb = np.full((h, w, 3), 150, np.uint8)
    rgb[cabinet] = (140, 110, 90)
    rgb[left | right] = (140, 110, 90)  # the doors look the same as each other and as the carcass
    rgb[handle] = (40, 40, 40)
    return rgb, depth, left | handle, right, (280.0, 240.0)


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_a_click_on_a_handle_selects_its_door_and_not_the_identical_one_beside_it():
    rgb, depth, truth, other, click = _two_doors(gap_px=3)
    mask = segment(rgb, depth, K, click)
    assert _iou(mask, truth) > 0.95
    assert (mask & other).sum() < 0.01 * other.sum()
    assert mask[int(click[1]), int(click[0])]  # the handle itself is part of the part


def test_the_right_door_is_found_from_a_click_on_its_front():
    rgb, depth, _, other, _ = _two_doors(gap_px=3)
    assert _iou(segment(rgb, depth, K, (420.0, 240.0)), other) > 0.95


def test_the_same_click_gives_the_same_mask():
    rgb, depth, _, _, click = _two_doors()
    np.testing.assert_array_equal(segment(rgb, depth, K, click), segment(rgb, depth, K, click))


@pytest.mark.parametrize(
    "click,reason",
    [
        ((700.0, 10.0), "outside"),
        ((-1.0, 240.0), "outside"),
        ((float("nan"), 240.0), "finite"),
        ((10.0, 10.0), "image"),  # the flat background fills the view: not a part
    ],
)
def test_bad_clicks_say_why(click, reason):
    rgb, depth, _, _, _ = _two_doors()
    with pytest.raises(SegmentationError, match=reason):
        segment(rgb, depth, K, click)


def test_a_click_on_a_depth_hole_says_so_and_nan_depth_is_a_hole():
    rgb, depth, _, _, click = _two_doors()
    u, v = int(click[0]), int(click[1])
    depth[v - 8 : v + 8, u - 8 : u + 8] = np.nan
    with pytest.raises(SegmentationError, match="depth hole"):
        segment(rgb, depth, K, click)
    mask = segment(rgb, depth, K, (420.0, 240.0))  # NaNs elsewhere do not break the rest of the image
    assert mask.sum() > 1000


def test_a_click_on_the_robot_is_refused_when_the_robot_is_known():
    rgb, depth, _, _, click = _two_doors()
    robot = np.zeros(depth.shape, bool)
    robot[220:260, 260:300] = True
    with pytest.raises(SegmentationError, match="robot"):
        GeometricSegmenter(exclude=robot)(rgb, depth, K, click)


def test_a_region_too_small_to_be_a_part_is_refused():
    rgb, depth, _, _, _ = _two_doors()
    depth[:] = 3.0
    depth[100:106, 100:106] = 1.0  # a 6 x 6 px patch: 1 cm at 1 m
    with pytest.raises(SegmentationError):
        segment(rgb, depth, K, (103.0, 103.0))


def test_malformed_images_are_value_errors():
    rgb, depth, _, _, click = _two_doors()
    with pytest.raises(ValueError, match="rgb"):
        segment(rgb[..., :2], depth, K, click)
    with pytest.raises(ValueError, match="depth"):
        segment(rgb, depth[:-1], K, click)
    with pytest.raises(ValueError, match="intrinsics"):
        segment(rgb, depth, np.eye(2), click)


# ------------------------------------------------------------------------------------------------ simulated camera
from sim import objects  # noqa: E402
from sim.segmentation import GroundTruthSegmenter, click_pixel, part_mask, robot_mask  # noqa: E402
from sim.trial import emulated_click  # noqa: E402
from sim.world import World, WorldConfig  # noqa: E402


@pytest.fixture(scope="module")
def cabinet_view():
    world = World(objects.ambiguous_cabinet())
    return world, world.read_camera()


@pytest.mark.parametrize("door", range(4))
def test_each_cabinet_door_is_segmented_from_clicks_along_its_handle(cabinet_view, door):
    """Identical-looking doors 4 mm apart: clicks along the handle select the clicked door, IoU >= 0.9 against the
    simulator's mask."""
    world, frame = cabinet_view
    truth = part_mask(world, frame, door)
    rng = np.random.default_rng(door)
    for _ in range(3):
        uv = click_pixel(frame, emulated_click(world, door, rng))
        mask = segment(frame.rgb, frame.depth, frame.intrinsics, uv, exclude=robot_mask(world, frame))
        assert _iou(mask, truth) >= 0.9, (door, uv, _iou(mask, truth))


def _turned_about_the_vertical(T_world_object: np.ndarray, degrees: float) -> np.ndarray:
    """(4, 4) ``T_world_object`` turned by ``degrees`` about the vertical through its frame's origin (the middle of
    the cabinet's front, on the floor)."""
    a = np.radians(degrees)
    turned = T_world_object.copy()
    turned[:2, :3] = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ T_world_object[:2, :3]
    return turned


@pytest.mark.slow
@pytest.mark.parametrize("degrees", [20.0, -20.0])
def test_a_cabinet_turned_about_the_vertical_is_segmented_door_by_door(degrees):
    """Turned +20 deg its fronts are seen at ~77 deg to the line of sight (the camera stands to the robot's left):
    the gap between the two top doors shows only in stretches, a handle hides most of the drawer's front on one side
    of it (the click's nearest front pixels were a sliver: "only 85 pixels: too small to be a part") and the
    handle's faces are a pixel or two wide. Clicks along each handle still select that door, IoU >= 0.85 against
    the simulator's mask (the cabinet as it stands: 0.96)."""
    T_world_object = _turned_about_the_vertical(WorldConfig().T_world_object, degrees)
    world = World(objects.ambiguous_cabinet(), WorldConfig(T_world_object=T_world_object))
    frame = world.read_camera()
    exclude = robot_mask(world, frame)
    rng = np.random.default_rng(0)
    for door in range(4):
        truth = part_mask(world, frame, door)
        for _ in range(3):
            uv = click_pixel(frame, emulated_click(world, door, rng))
            mask = segment(frame.rgb, frame.depth, frame.intrinsics, uv, exclude=exclude)
            assert _iou(mask, truth) >= 0.85, (degrees, door, uv, _iou(mask, truth))


def test_clicks_on_the_floor_and_on_the_robot_start_nothing(cabinet_view):
    world, frame = cabinet_view
    robot = robot_mask(world, frame)
    floor = frame.segmentation == world.ground.per_scene_id
    v, u = np.argwhere(floor)[len(np.argwhere(floor)) // 2]
    with pytest.raises(SegmentationError):
        segment(frame.rgb, frame.depth, frame.intrinsics, (float(u), float(v)), exclude=robot)
    v, u = np.argwhere(robot)[len(np.argwhere(robot)) // 2]
    with pytest.raises(SegmentationError, match="robot"):
        segment(frame.rgb, frame.depth, frame.intrinsics, (float(u), float(v)), exclude=robot)


def test_the_ground_truth_backend_is_the_simulators_mask_and_refuses_non_parts(cabinet_view):
    world, frame = cabinet_view
    backend = GroundTruthSegmenter(frame, world.built.part_segmentation_ids)
    uv = click_pixel(frame, emulated_click(world, 2, np.random.default_rng(0)))
    np.testing.assert_array_equal(backend(frame.rgb, frame.depth, frame.intrinsics, uv), part_mask(world, frame, 2))
    with pytest.raises(SegmentationError, match="not on an articulated part"):
        backend(frame.rgb, frame.depth, frame.intrinsics, (5.0, 5.0))
