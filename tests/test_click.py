"""Where a part with no handle is grasped (issue 31): at its free edge -- the points the visual prior moves
furthest -- nearest the click; where the prior moves every point alike (a drawer), at the click."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.perception.click import ClickConfig, free_edge_grasp
from pipeline.perception.prior import AffordancePrior


def _door_prior(hinge_x: float) -> AffordancePrior:
    """A 0.5 x 0.6 m door in the plane y = 0, hinged about the vertical line x = ``hinge_x``: each point's flow is
    its distance from the hinge, out of the plane (-y)."""
    x, z = np.meshgrid(np.linspace(0.0, 0.5, 26), np.linspace(0.0, 0.6, 31))
    points = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    flow = np.zeros_like(points)
    flow[:, 1] = -0.1 * np.abs(points[:, 0] - hinge_x)
    return AffordancePrior(points, flow, np.full_like(points, 0.01))


@pytest.mark.parametrize("hinge_x, free_x", [(0.0, 0.5), (0.5, 0.0)])
def test_a_door_without_a_handle_is_grasped_at_its_free_edge_at_the_clicks_height(hinge_x, free_x):
    click = np.array([0.25, 0.0, 0.42])  # the door's middle
    grasp = free_edge_grasp(_door_prior(hinge_x), click)
    assert abs(grasp[0] - free_x) <= 0.08  # within the 15 % of the width the opening moves furthest
    assert abs(grasp[2] - 0.42) <= 0.02  # at the height the operator pointed at


def test_a_drawer_without_a_pull_is_grasped_where_it_was_clicked():
    prior = _door_prior(0.0)
    drawer = AffordancePrior(prior.points_world, np.tile([0.0, -0.05, 0.0], (len(prior.points_world), 1)),
                             prior.std_world)  # fmt: skip
    click = np.array([0.1, 0.0, 0.3])
    np.testing.assert_allclose(free_edge_grasp(drawer, click), [0.1, 0.0, 0.3], atol=0.011)


def test_a_bad_share_or_segmenter_name_is_refused():
    with pytest.raises(ValueError, match="free_edge_share"):
        free_edge_grasp(_door_prior(0.0), np.zeros(3), share=0.0)
    with pytest.raises(ValueError, match="unknown ClickConfig.segmenter 'magic'"):
        ClickConfig(segmenter="magic")
