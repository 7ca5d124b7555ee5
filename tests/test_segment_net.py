"""The learned click segmenter (issue 31): its input, its weights file, and what it does on rendered scenes -- a
click on a handle selects that part (the ambiguous cabinet's look-alike doors, a small tabletop drawer), a click on
the floor, the robot or a depth hole is refused with the reason."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.perception.segment import DEFAULT_SEGMENTER, SEGMENTERS, SegmentationError, make_segmenter
from pipeline.perception.segment_net import (
    IN_CHANNELS,
    WEIGHTS,
    NetworkSegmenter,
    SegmentNet,
    SegmentNetConfig,
    load_weights,
    network_input,
)

K = np.array([[307.5, 0, 160.0], [0, 307.5, 120.0], [0, 0, 1]])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_the_network_input_marks_the_click_and_the_metric_offsets_from_it():
    depth = np.full((240, 320), 2.0, np.float32)
    rgb = np.zeros((240, 320, 3), np.uint8)
    x = network_input(rgb, depth, K, (100.0, 60.0), SegmentNetConfig())
    assert x.shape == (IN_CHANNELS, 240, 320) and x.dtype == np.float32
    assert np.unravel_index(np.argmax(x[8]), x[8].shape) == (60, 100)  # the click's Gaussian peaks at the click
    assert x[9, 60, 100] == pytest.approx(0.0) and x[10, 60, 100] == pytest.approx(0.0)
    assert x[9, 0, 101] - x[9, 0, 100] == pytest.approx(2.0 / 307.5, rel=1e-5)  # [m] per pixel at the click's depth
    assert np.allclose(x[3], 0.0)  # a flat wall at the click's depth
    np.testing.assert_allclose(x[5:8, 120, 160], [0, 0, -1], atol=1e-5)  # its normal faces the camera


def test_the_network_refuses_inputs_of_the_wrong_shape():
    net = SegmentNet()
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.zeros(1, IN_CHANNELS, 240, 320))
    with pytest.raises(ValueError, match=str(IN_CHANNELS)):
        net(torch.zeros(1, 3, 256, 320))


def test_fine_tuning_keeps_the_weights_and_takes_the_new_input_scale():
    from pipeline.perception.segment_train import start_from

    trained = SegmentNet(SegmentNetConfig(scale=0.25)).eval()
    tuned = start_from(trained, SegmentNetConfig(scale=0.5, click_sigma=4.0))
    assert tuned.training and tuned.config.scale == 0.5 and tuned.config.click_sigma == 4.0
    for (name, a), b in zip(trained.state_dict().items(), tuned.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="widths"):
        start_from(trained, SegmentNetConfig(widths=(8, 16, 32, 64, 96)))


class _FixedLogits(NetworkSegmenter):
    """The network's mask rules on logits given by the test instead of the network's."""

    def __init__(self, logits: np.ndarray, **kwargs) -> None:
        super().__init__(**kwargs)
        self.fixed = logits

    def logits(self, rgb, depth, intrinsics, click_uv) -> np.ndarray:
        return self.fixed


def test_a_part_the_network_is_unsure_of_is_taken_where_it_was_clicked_and_nothing_else():
    from pipeline.perception.segment_net import NetworkSegmenterConfig

    h, w = 240, 320
    depth = np.full((h, w), 1.5, np.float32)  # a flat front 1.5 m away
    rgb = np.full((h, w, 3), 128, np.uint8)
    logits = np.full((h, w), -6.0, np.float32)  # sure: nothing that moves
    logits[60:160, 100:200] = -0.5  # unsure: probably a part (0.33 m x 0.49 m)
    part = logits > -1.0
    unsure = _FixedLogits(logits, config=NetworkSegmenterConfig(snap=False))
    np.testing.assert_array_equal(unsure(rgb, depth, K, (150.0, 110.0)), part)
    with pytest.raises(SegmentationError, match="not on a part|does not move"):
        unsure(rgb, depth, K, (40.0, 200.0))  # far below the unsure threshold: refused as before
    sure_only = _FixedLogits(logits, config=NetworkSegmenterConfig(snap=False, unsure_threshold=-0.2))
    with pytest.raises(SegmentationError, match="not on a part|does not move"):
        sure_only(rgb, depth, K, (150.0, 110.0))
    tiny = np.full((h, w), -6.0, np.float32)
    tiny[100:103, 100:103] = -0.5  # 9 unsure pixels: fails the part checks, so the click is refused as not a part
    with pytest.raises(SegmentationError, match="not on a part|does not move"):
        _FixedLogits(tiny, config=NetworkSegmenterConfig(snap=False))(rgb, depth, K, (101.0, 101.0))


def test_negative_clicks_near_a_part_land_on_its_surroundings_not_on_it():
    import cv2

    from pipeline.perception.segment_train import draw_click

    label = np.zeros((120, 160), np.uint8)
    label[40:80, 60:100] = 1  # one part; around it the carcass and, far off, the floor (all label 0)
    shard = {"label": label[None], "depth_mm": np.full((1, 120, 160), 1500, np.uint16),
             "clicks": np.zeros((0, 4), np.float32)}  # fmt: skip
    rng = np.random.default_rng(0)
    distance = cv2.distanceTransform((label == 0).astype(np.uint8), cv2.DIST_L2, 5)
    near = [draw_click(shard, 0, rng, 0.0, 1.0, near_part_share=1.0) for _ in range(200)]
    assert all(k == 0 for _, k in near)
    d = np.array([distance[int(v), int(u)] for (u, v), _ in near])
    assert d.min() >= 2.0 and d.max() <= 15 * np.sqrt(2) + 1  # beside the part (a square ring), never on it
    anywhere = [draw_click(shard, 0, rng, 0.0, 1.0) for _ in range(200)]
    assert np.mean([distance[int(v), int(u)] > 16 for (u, v), _ in anywhere]) > 0.5  # mostly far off


def test_missing_or_foreign_weights_say_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="segment_train"):
        load_weights(tmp_path / "none.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a segmentation weights file"):
        load_weights(bad)


def test_the_committed_weights_are_small_and_say_how_they_were_made():
    assert WEIGHTS.stat().st_size <= 10 * 2**20
    trained = load_weights(WEIGHTS)
    assert trained.meta["command"].startswith("python -m pipeline.perception.segment_train")
    assert "partnet-mobility" not in trained.meta["train_sources"]  # the held-out source is never trained on
    assert "network" in SEGMENTERS


# ------------------------------------------------------------------------------------------------ rendered scenes
@pytest.fixture(scope="module")
def cabinet_view():
    from sim import objects
    from sim.world import World

    world = World(objects.ambiguous_cabinet())
    return world, world.read_camera()


@pytest.mark.parametrize("door", range(4))
def test_the_default_segmenter_selects_the_clicked_one_of_four_look_alike_doors(cabinet_view, door):
    """The network alone, at a quarter of the image's resolution, cannot see the cabinet's 4 mm gaps and takes the
    doors together (IoU 0.24, bench.segment); the default's geometric half finds the door within that and gives it."""
    from sim.segmentation import click_pixel, part_mask, robot_mask
    from sim.trial import emulated_click

    world, frame = cabinet_view
    truth = part_mask(world, frame, door)
    segmenter = make_segmenter(DEFAULT_SEGMENTER, exclude=robot_mask(world, frame))
    rng = np.random.default_rng(door)
    for _ in range(3):
        uv = click_pixel(frame, emulated_click(world, door, rng))
        mask = segmenter(frame.rgb, frame.depth, frame.intrinsics, uv)
        assert _iou(mask, truth) >= 0.9, (door, uv, _iou(mask, truth))


def test_a_click_on_the_floor_on_the_robot_or_on_a_depth_hole_is_refused_with_the_reason(cabinet_view):
    from sim.segmentation import robot_mask

    world, frame = cabinet_view
    robot = robot_mask(world, frame)
    segmenter = NetworkSegmenter(exclude=robot)
    floor = frame.segmentation == world.ground.per_scene_id
    v, u = np.argwhere(floor)[len(np.argwhere(floor)) // 2]
    with pytest.raises(SegmentationError, match="floor"):
        segmenter(frame.rgb, frame.depth, frame.intrinsics, (float(u), float(v)))
    v, u = np.argwhere(robot)[len(np.argwhere(robot)) // 2]
    with pytest.raises(SegmentationError, match="robot"):
        segmenter(frame.rgb, frame.depth, frame.intrinsics, (float(u), float(v)))
    depth = frame.depth.copy()
    depth[200:260, 300:360] = 0.0
    with pytest.raises(SegmentationError, match="depth hole"):
        segmenter(frame.rgb, depth, frame.intrinsics, (330.0, 230.0))


@pytest.mark.slow
def test_a_small_tabletop_drawer_is_accepted_and_segmented():
    """A procedural drawer shrunk to a third of its size (a 0.1-0.2 m front, as a tabletop cabinet's; 1200 pixels),
    seen from the robot's camera: the geometric segmenter refuses the click on its handle ("82 % of the image: the
    floor, a wall"); the default takes it, and its mask is mostly the drawer (IoU 0.63 measured: the network's
    quarter-resolution edges on a small part)."""
    from sim import objects
    from sim.articulated import load_urdf
    from sim.placement import natural_placement
    from sim.segmentation import click_pixel, part_mask, robot_mask
    from sim.trial import click_in_view
    from sim.world import World, WorldConfig

    base = objects.model(objects.random_object(7, "drawer"))
    model = load_urdf(base.urdf_path, scale=0.35, name="small drawer")
    world = World(model, natural_placement(model, 0).world_config(WorldConfig()))
    frame, click = click_in_view(world, 0, np.random.default_rng(0))
    uv, exclude = click_pixel(frame, click), robot_mask(world, frame)
    with pytest.raises(SegmentationError, match="floor, a wall"):
        make_segmenter("geometric", exclude=exclude)(frame.rgb, frame.depth, frame.intrinsics, uv)
    mask = make_segmenter(DEFAULT_SEGMENTER, exclude=exclude)(frame.rgb, frame.depth, frame.intrinsics, uv)
    assert _iou(mask, part_mask(world, frame, 0)) >= 0.5
