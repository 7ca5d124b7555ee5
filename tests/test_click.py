"""From a click to a grasp (issue 31): a click on a part's front far from its handle, or on a part with none, takes
hold where it was clicked instead of being refused; a bad segmenter name is refused at once."""

from __future__ import annotations

import pytest

from pipeline.perception.click import ClickConfig


def test_a_bad_segmenter_name_is_refused_naming_the_known_ones():
    with pytest.raises(ValueError, match="unknown ClickConfig.segmenter 'magic'; known: .*fused.*geometric.*network"):
        ClickConfig(segmenter="magic")


@pytest.mark.slow
def test_a_click_on_a_front_far_from_its_handle_takes_hold_where_it_was_clicked():
    """Door 0 of the cabinet clicked on its front more than 15 cm from its handle (ClickConfig.max_handle_distance):
    the click was refused ("the nearest handle is .. cm from the click"); now the hand takes hold at the click."""
    import numpy as np

    from pipeline.perception.click import interpret_click
    from pipeline.robot_interface import pixel_point
    from sim import objects
    from sim.segmentation import part_mask, robot_mask
    from sim.world import World

    world = World(objects.ambiguous_cabinet())
    frame = world.read_camera()
    handle = world.handle_world(0)
    rows, cols = np.nonzero(part_mask(world, frame, 0) & ~robot_mask(world, frame))
    points = np.array([pixel_point(frame, int(c), int(r)) for r, c in zip(rows[::7], cols[::7], strict=True)])
    far = np.linalg.norm(points - handle, axis=1) > 0.2
    k = np.flatnonzero(far)[len(np.flatnonzero(far)) // 2]
    uv = (float(cols[::7][k]), float(rows[::7][k]))
    clicked = interpret_click(frame, uv, np.random.default_rng(0), exclude=robot_mask(world, frame))
    assert not clicked.on_handle
    np.testing.assert_allclose(clicked.grasp_world, points[k], atol=1e-6)
