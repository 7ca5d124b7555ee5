"""The simulator's ground-truth segmentation as a click segmenter, for ablations and for scoring the real one
(bench.segment). Never the default of the app or the controller: a real camera has no segmentation ids."""

from __future__ import annotations

import numpy as np

from pipeline.perception.segment import SegmentationError, check_inputs
from pipeline.robot_interface import RGBDFrame, project
from sim.world import World


class GroundTruthSegmenter:
    """``segment``'s interface over one rendered frame: the mask of the part whose segmentation id is under the
    click. ``part_ids`` are, per articulated part, the ids of its links (anything else under the click is not a
    part)."""

    def __init__(self, frame: RGBDFrame, part_ids: list[list[int]]) -> None:
        if frame.segmentation is None:
            raise ValueError("the ground-truth segmenter needs a simulated frame with segmentation ids")
        self.segmentation = np.asarray(frame.segmentation)
        self.part_ids = [[int(i) for i in ids] for ids in part_ids]

    def __call__(self, rgb, depth, intrinsics, click_uv) -> np.ndarray:
        _, _, _, (u, v) = check_inputs(rgb, depth, intrinsics, click_uv)
        label = int(self.segmentation[v, u])
        for ids in self.part_ids:
            if label in ids:
                return np.isin(self.segmentation, ids)
        raise SegmentationError("the click is not on an articulated part (ground truth)")


def part_mask(world: World, frame: RGBDFrame, index: int) -> np.ndarray:
    """(H, W) bool ground-truth pixels of part ``index`` in ``frame``."""
    return np.isin(np.asarray(frame.segmentation), world.built.part_segmentation_ids[index])


def floor_mask(world: World, frame: RGBDFrame) -> np.ndarray:
    """(H, W) bool pixels of the world's ground (the floor) in ``frame``, where the depth is valid."""
    return (np.asarray(frame.segmentation) == world.ground.per_scene_id) & (np.asarray(frame.depth) > 0)


def body_mask(world: World, frame: RGBDFrame) -> np.ndarray:
    """(H, W) bool pixels of the object's body (the links that do not move: carcass, frame, worktop) in ``frame``."""
    return np.isin(np.asarray(frame.segmentation), list(world.built.base_segmentation_ids)) & (frame.depth > 0)


def robot_mask(world: World, frame: RGBDFrame) -> np.ndarray:
    """(H, W) bool pixels of the robot (and its gripper): what a real robot knows from its own model."""
    seg = np.asarray(frame.segmentation)
    parts = [i for ids in world.built.part_segmentation_ids for i in ids]
    others = {0, *world.built.base_segmentation_ids, *parts, world.ground.per_scene_id}
    return (seg > 0) & ~np.isin(seg, list(others))


def click_pixel(frame: RGBDFrame, point_world: np.ndarray) -> tuple[float, float]:
    """(u, v) [px] of a world point (3,) [m] in the frame, e.g. an emulated click on a handle."""
    u, v = project(frame, np.asarray(point_world, dtype=np.float64)[None])[0]
    return float(u), float(v)
