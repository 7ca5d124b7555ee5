"""Training data for the articulation-flow network (pipeline.perception.flow): point clouds of procedural objects
rendered by the RGB-D camera from randomised viewpoints and part states -- the scene around the part as the camera sees
it: the part, its base and the floor -- with a mask channel (articulated part vs the rest) and the ground-truth flow of
every point (DESIGN.md's label convention, :data:`pipeline.estimation.factors.AFFORDANCE_THETA`):

    f_i = exp(xi^ * 0.05) p_i - p_i,   |omega| = 1 (revolute) or |v| = 1 (prismatic), in the opening direction

zero on the base. Points and flow are in the world frame (z up), as the robot sees them.

Splits: whole families held out (``heldout_families``: never trained on, the "unseen" test), and within the seen
families a fraction of the object instances (all their views) held out as the "seen" test and another as the
validation split the trainer picks its step on. Everything follows
from the seed; the result is cached as one .npz per split under the cache directory.

    .venv/bin/python -m sim.flow_data --out data/flow      # about 22 minutes on this 2-core CPU
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from pipeline import screw
from pipeline.estimation.factors import AFFORDANCE_THETA
from pipeline.perception.flow import PART_SHARE, PROUD_SHARE, scene_points
from pipeline.robot_interface import backproject
from sim import objects
from sim.articulated import ArticulatedModel
from sim.placement import natural_placement
from sim.world import World, sapien_pose


@dataclass(frozen=True)
class FlowDataConfig:
    """What is rendered."""

    objects_per_family: int = 30
    views_per_object: int = 12
    points: int = 1024
    """Points per sample (drawn from the object's pixels)."""
    min_part_points: int = 64
    """A view whose part shows fewer sampled points is drawn again (the part hidden or edge-on)."""
    neighbourhood: float = 0.6
    """[m] the sample is the scene's points (part, base, floor) within this of the part's centroid."""
    heldout_families: tuple[str, ...] = ("microwave", "wall flap")
    """Families never trained on (the unseen test)."""
    test_fraction: float = 0.15
    """Of each seen family's instances, held out as the seen test."""
    val_fraction: float = 0.1
    """Of each seen family's instances, held out for choosing the training step (pipeline.perception.flow_train)."""
    closed_fraction: float = 0.3
    """Share of views with the part exactly closed (flush with its base: the hardest views, and how every trial
    starts); the others are drawn uniformly in [0, max_open] of the joint range."""
    max_open: float = 0.8
    part_share: float = PART_SHARE
    """Of the ``points``, the share drawn on the part (pipeline.perception.flow.scene_points)."""
    proud_share: float = PROUD_SHARE
    """Of the part's points, the share drawn from those standing out of its plane: the handle."""
    camera_distance: tuple[float, float] = (0.9, 1.8)
    """[m] from the part's handle."""
    camera_azimuth: tuple[float, float] = (-55.0, 55.0)
    """[deg] about the vertical, 0 straight in front of the part."""
    camera_elevation: tuple[float, float] = (5.0, 45.0)
    """[deg] above the handle."""
    seed: int = 0
    seed_start: int = 70_000
    """Objects are random_object(seed_start + k): not the benchmarks' seeds (50000+, 60000+)."""


def part_flow(world: World, index: int, points_world: np.ndarray) -> np.ndarray:
    """(N, 3) [m] ground-truth flow of world points on part ``index``: a step of AFFORDANCE_THETA along the part's
    unit twist, opening. The joint's axis is fixed in the base, so the world twist holds at every part state."""
    xi_world = screw.adjoint(world.config.T_world_object) @ world.model.parts[index].twist_O()
    T = screw.exp(xi_world, AFFORDANCE_THETA)
    return points_world @ T[:3, :3].T + T[:3, 3] - points_world


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) SAPIEN camera entity pose (x forward, y left, z up) at ``eye`` looking at ``target``."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    left = np.cross([0.0, 0.0, 1.0], forward)
    left /= np.linalg.norm(left)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([forward, left, np.cross(forward, left)])
    T[:3, 3] = eye
    return T


def object_scene(spec: objects.ObjectSpec | ArticulatedModel, index: int = 0) -> World:
    """``spec`` at part ``index``'s natural stance (sim.placement: its outward face toward the robot, the grasp point
    0.7 m ahead) with the robot moved out of the camera's picture."""
    import sapien

    model = objects.model(spec) if isinstance(spec, objects.ObjectSpec) else spec
    if not 0 <= index < len(model.parts):
        raise IndexError(f"{model.name}: part {index} asked for, the model has parts 0..{len(model.parts) - 1}")
    world = World(model, natural_placement(model, index).world_config())
    world.robot.set_root_pose(sapien.Pose([0.0, 0.0, -20.0]))
    return world


def aim_camera(world: World, distance: float, azimuth: float, elevation: float, target_offset=(0.0, 0.0, 0.0)):
    """Put the camera ``distance`` [m] from part 0's handle, ``azimuth`` [rad] about the vertical from straight in
    front of it and ``elevation`` [rad] above it, looking at the handle (+ ``target_offset`` [m])."""

    T_world_O = world.config.T_world_object
    handle = (T_world_O @ np.r_[world.model.parts[0].handle_center_O, 1.0])[:3]
    heading = np.arctan2(T_world_O[1, 0], T_world_O[0, 0]) + azimuth  # the object's front faces +x of O
    _place_camera(world, handle, heading, distance, elevation, handle + np.asarray(target_offset))


def aim_at_part(world: World, index: int, distance: float, azimuth: float, elevation: float) -> None:
    """Put the camera ``distance`` [m] from part ``index``'s grasp point, ``azimuth`` [rad] about the vertical from
    straight in front of the part's outward face and ``elevation`` [rad] above it, looking at the grasp point
    (aim_camera for any part: "in front" is the face's normal, not O's +x, which an outside model's
    file need not point out of its front; a face looking up or down, a lid, is seen from O's +x)."""
    T_world_O = world.config.T_world_object
    part = world.model.parts[index]
    handle = (T_world_O @ np.r_[part.grasp_O, 1.0])[:3]
    normal = T_world_O[:3, :3] @ part.normal_O
    if np.hypot(normal[0], normal[1]) >= 0.7:
        front = np.arctan2(normal[1], normal[0])
    else:
        front = np.arctan2(T_world_O[1, 0], T_world_O[0, 0])
    _place_camera(world, handle, front + azimuth, distance, elevation, handle)


def _place_camera(world: World, around: np.ndarray, heading: float, distance: float, elevation: float,
                  target: np.ndarray) -> None:  # fmt: skip
    """The camera ``distance`` [m] from ``around`` (3,) at ``heading`` [rad] about the vertical and ``elevation``
    [rad] above it, looking at ``target`` (3,)."""
    eye = around + distance * np.array(
        [np.cos(elevation) * np.cos(heading), np.cos(elevation) * np.sin(heading), np.sin(elevation)]
    )
    world._camera.set_entity_pose(sapien_pose(_look_at(eye, target)))


def render_views(spec: objects.ObjectSpec, config: FlowDataConfig, rng: np.random.Generator):
    """Yield (points (N, 3) float32, mask (N,) bool, flow (N, 3) float32) views of ``spec``'s part 0."""
    world = object_scene(spec)
    part = world.model.parts[0]
    part_ids = world.built.part_segmentation_ids[0]
    made, tries = 0, 0
    while made < config.views_per_object and tries < 4 * config.views_per_object:
        tries += 1
        closed = rng.uniform() < config.closed_fraction
        q = 0.0 if closed else rng.uniform(0.0, config.max_open) * part.limits[1]
        world.set_part_positions(np.array([q]))
        azimuth = np.radians(rng.uniform(*config.camera_azimuth))
        elevation = np.radians(rng.uniform(*config.camera_elevation))
        distance = rng.uniform(*config.camera_distance)
        aim_camera(world, distance, azimuth, elevation, rng.normal(0.0, 0.05, 3))
        frame = world.read_camera()
        on_part_px = np.isin(frame.segmentation, part_ids)
        if on_part_px.sum() < config.min_part_points:
            continue
        # the scene around the part, as a robot cuts it out at run time: part, base and floor near the part
        seen = frame.depth > 0
        points, on_part = scene_points(backproject(frame, seen), on_part_px[seen], rng, config.points,
                                       config.neighbourhood, config.part_share, config.proud_share)  # fmt: skip
        if on_part.sum() < config.min_part_points:
            continue
        flow = np.where(on_part[:, None], part_flow(world, 0, points), 0.0)
        made += 1
        yield points.astype(np.float32), on_part, flow.astype(np.float32)


def generate(config: FlowDataConfig, out: Path) -> dict[str, Path]:
    """Render the dataset into ``out``/{train,val,test_seen,test_unseen}.npz (skipped when already there with the
    same config). Returns the split files."""
    out.mkdir(parents=True, exist_ok=True)
    files = {split: out / f"{split}.npz" for split in ("train", "val", "test_seen", "test_unseen")}
    stamp = out / "config.txt"
    if all(f.exists() for f in files.values()) and stamp.exists() and stamp.read_text() == repr(asdict(config)):
        return files
    rng = np.random.default_rng(config.seed)
    families = sorted(objects.FAMILIES)
    jobs = []
    for family in families:
        n_test = int(round(config.test_fraction * config.objects_per_family))
        n_val = int(round(config.val_fraction * config.objects_per_family))
        for k in range(config.objects_per_family):
            seed = config.seed_start + 1000 * families.index(family) + k
            if family in config.heldout_families:
                split = "test_unseen"
            else:
                split = "test_seen" if k < n_test else ("val" if k < n_test + n_val else "train")
            jobs.append((family, seed, split))
    samples: dict[str, list] = {split: [] for split in files}
    for family, seed, split in tqdm(jobs, desc="rendering objects", file=sys.stderr):
        spec = objects.random_object(seed, family)
        for points, mask, flow in render_views(spec, config, rng):
            samples[split].append((points, mask, flow, families.index(family), seed))
    for split, rows in samples.items():
        np.savez_compressed(
            files[split],
            points=np.stack([r[0] for r in rows]),
            mask=np.stack([r[1] for r in rows]),
            flow=np.stack([r[2] for r in rows]),
            family=np.array([r[3] for r in rows], dtype=np.int16),
            instance=np.array([r[4] for r in rows], dtype=np.int32),
            family_names=np.array(families),
        )
    stamp.write_text(repr(asdict(config)))
    return files


@dataclass
class Args:
    out: Path = Path("data/flow")
    """Cache directory (not committed)."""
    config: FlowDataConfig = FlowDataConfig()


if __name__ == "__main__":
    args = tyro.cli(Args)
    for split, path in generate(args.config, args.out).items():
        with np.load(path) as data:
            print(f"{split}: {len(data['points'])} samples -> {path}")
