"""Training data for the articulation-flow network (pipeline.perception.flow): point clouds rendered by the RGB-D
camera from randomised viewpoints and part states -- the scene around the part as the camera sees it: the part, its
base and the floor -- with a mask channel (articulated part vs the rest) and the ground-truth flow of every point
(docs/architecture.md's label convention, :data:`pipeline.estimation.factors.AFFORDANCE_THETA`):

    f_i = exp(xi^ * 0.05) p_i - p_i,   |omega| = 1 (revolute) or |v| = 1 (prismatic), in the opening direction

zero on the base. Points and flow are in the world frame (z up), as the robot sees them.

Four kinds of object:

- the procedural families (sim.objects.FAMILIES), part 0 of each;
- look-alike cabinets (sim.objects.lookalike_cabinet): four identical fronts whose motions are drawn at random, every
  door rendered -- what a door looks like says nothing there of how it moves, so the network learns to split its
  weight between hypotheses (pipeline.perception.flow.mixture_nll);
- scene-synthesizer furniture (sim.external_objects) at hundreds of seeds, one object of each kind per seed,
  generated where the job runs; the benchmarks' own set (seed 0) is the seen-source test;
- the outside files that are the same at every seed: the Franka kitchen and Meta-World (trained on) and
  PartNet-Mobility where located (held out whole: the unseen-source test).

Every view gets RealSense-D435-like depth (pipeline.perception.depth_noise), the part closed or part-way open, and
a share of the views is taken from the robot's own camera. Splits: the held-out source as the "unseen" test; within
the procedural and look-alike objects a fraction of the instances (all their views) as the "seen" test and another
as the validation split the trainer picks its step on; every tenth scene-synthesizer seed validates.
Everything follows from the seed; each job's views are cached under ``out``/chunks (a killed run resumes), the
splits as one .npz each, the counts and minutes in ``out``/summary.json.

    .venv/bin/python -m sim.flow_data --out data/flow20k   # 1275 jobs, 27,126 views, 48 min on this 2-core CPU
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from pipeline import screw
from pipeline.estimation.factors import AFFORDANCE_THETA
from pipeline.perception.depth_noise import d435_depth
from pipeline.perception.flow import PART_SHARE, PROUD_SHARE, scene_points
from pipeline.robot_interface import backproject
from sim import objects
from sim.articulated import ArticulatedModel
from sim.placement import natural_placement
from sim.world import World


@dataclass(frozen=True)
class FlowDataConfig:
    """What is rendered."""

    objects_per_family: int = 120
    views_per_object: int = 12
    points: int = 1024
    """Points per sample (drawn from the object's pixels)."""
    min_part_points: int = 64
    """A view whose part shows fewer sampled points is drawn again (the part hidden or edge-on)."""
    neighbourhood: float = 0.6
    """[m] the sample is the scene's points (part, base, floor) within this of the part's centroid."""
    heldout_families: tuple[str, ...] = ()
    """Procedural families never trained on (an unseen-family test; none by default: the unseen test is a whole
    outside source, ``outside_heldout_sources``)."""
    test_fraction: float = 0.1
    """Of each seen family's instances, held out as the seen test."""
    val_fraction: float = 0.05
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
    robot_camera_fraction: float = 0.3
    """Share of the views taken from the robot's own camera (sim.world.CameraConfig's position beside the arm's
    base, jittered) at the part's natural stance, looking at the part's grasp point: the viewpoint of every trial."""
    depth_noise: bool = True
    """RealSense-D435-like depth (pipeline.perception.depth_noise: holes at edges, on dark and grazing surfaces,
    stereo shadow, disparity noise) on every view, drawn from the view's random stream; False: the exact depth."""
    seed: int = 0
    seed_start: int = 70_000
    """Objects are random_object(seed_start + 1000 * family + k): not the benchmarks' seeds (50000+, 60000+, 80000+)."""
    lookalike_objects: int = 80
    """Look-alike cabinets (sim.objects.lookalike_cabinet: identical fronts, each door's motion drawn at random),
    split by instance like a seen family; every door is rendered."""
    lookalike_seed_start: int = 80_000
    lookalike_views_per_door: int = 3
    outside_train_seeds: tuple[int, ...] = tuple(range(1, 201))
    """scene-synthesizer seeds whose objects are trained on (sim.external_objects, one object of each kind per
    seed: its quick set; every tenth seed validates)."""
    outside_test_seed: int = 0
    """The benchmarks' scene-synthesizer seed: its objects are the seen-source test, never trained on."""
    outside_heldout_sources: tuple[str, ...] = ("partnet-mobility",)
    """Outside sources never trained on: the unseen test (PartNet-Mobility, where located: the furniture furthest
    from anything generated here). The installed MJCF furniture (the Franka kitchen, Meta-World) is trained on."""
    outside_views_per_part: int = 4
    """Views of each part of a scene-synthesizer object (a training seed's, or the benchmarks' set; 0: no outside
    objects at all)."""
    fixed_views_per_part: int = 30
    """Views of each part of the outside files that are the same whatever the seed (the MJCF furniture, trained on;
    PartNet-Mobility, the unseen test)."""


def part_flow(world: World, index: int, points_world: np.ndarray) -> np.ndarray:
    """(N, 3) [m] ground-truth flow of world points on part ``index``: a step of AFFORDANCE_THETA along the part's
    unit twist, opening. The joint's axis is fixed in the base, so the world twist holds at every part state."""
    xi_world = screw.adjoint(world.config.T_world_object) @ world.model.parts[index].twist_O()
    T = screw.exp(xi_world, AFFORDANCE_THETA)
    return points_world @ T[:3, :3].T + T[:3, 3] - points_world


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


def aim_from_robot_camera(world: World, index: int, rng: np.random.Generator) -> None:
    """Put the camera where the robot's is (sim.world.CameraConfig's position, beside the arm's base, jittered by
    about 0.15-0.3 m and mirrored to the arm's other side half the time), looking at part ``index``'s grasp point:
    the view of every trial at the part's natural stance. Raises ValueError where it cannot look there."""
    from sim.world import CameraConfig

    eye = np.array(CameraConfig().position) + rng.normal(0.0, [0.15, 0.3, 0.15])
    eye[1] *= rng.choice([-1.0, 1.0])
    T_world_O = world.config.T_world_object
    target = (T_world_O @ np.r_[world.model.parts[index].grasp_O, 1.0])[:3]
    world.camera.aim(eye, target + rng.normal(0.0, 0.05, 3))


def _place_camera(world: World, around: np.ndarray, heading: float, distance: float, elevation: float,
                  target: np.ndarray) -> None:  # fmt: skip
    """The camera ``distance`` [m] from ``around`` (3,) at ``heading`` [rad] about the vertical and ``elevation``
    [rad] above it, looking at ``target`` (3,)."""
    eye = around + distance * np.array(
        [np.cos(elevation) * np.cos(heading), np.cos(elevation) * np.sin(heading), np.sin(elevation)]
    )
    world.camera.aim(eye, target)


def render_views(spec: objects.ObjectSpec | ArticulatedModel, config: FlowDataConfig, rng: np.random.Generator,
                 index: int = 0, views: int | None = None, world: World | None = None):  # fmt: skip
    """Yield (points (N, 3) float32, mask (N,) bool, flow (N, 3) float32) views of ``spec``'s part ``index``
    (``views`` of them, default config.views_per_object), the other parts closed. A procedural spec's part 0 is
    framed by aim_camera as the data always was, any other part by aim_at_part; ``world`` reuses a scene of
    ``spec`` already built (object_scene)."""
    world = object_scene(spec) if world is None else world
    part = world.model.parts[index]
    part_ids = world.built.part_segmentation_ids[index]
    legacy = isinstance(spec, objects.ObjectSpec) and index == 0
    views = config.views_per_object if views is None else views
    made, tries = 0, 0
    while made < views and tries < 4 * views:
        tries += 1
        closed = rng.uniform() < config.closed_fraction
        opening = np.zeros(len(world.model.parts))
        opening[index] = 0.0 if closed else rng.uniform(0.0, config.max_open) * part.limits[1]
        world.set_part_positions(opening)
        azimuth = np.radians(rng.uniform(*config.camera_azimuth))
        elevation = np.radians(rng.uniform(*config.camera_elevation))
        distance = rng.uniform(*config.camera_distance)
        if rng.uniform() < config.robot_camera_fraction:
            try:
                aim_from_robot_camera(world, index, rng)
            except ValueError:
                continue
        elif legacy:
            aim_camera(world, distance, azimuth, elevation, rng.normal(0.0, 0.05, 3))
        else:
            aim_at_part(world, index, distance, azimuth, elevation)
        frame = world.read_camera()
        if config.depth_noise:
            frame = replace(frame, depth=d435_depth(frame.depth, frame.rgb, float(frame.intrinsics[0, 0]), rng))
        seen = frame.depth > 0
        on_part_px = np.isin(frame.segmentation, part_ids)
        if (on_part_px & seen).sum() < config.min_part_points:
            continue  # the part hidden, edge-on, or its depth lost to the sensor's holes
        # the scene around the part, as a robot cuts it out at run time: part, base and floor near the part
        points, on_part = scene_points(backproject(frame, seen), on_part_px[seen], rng, config.points,
                                       config.neighbourhood, config.part_share, config.proud_share)  # fmt: skip
        if on_part.sum() < config.min_part_points:
            continue
        flow = np.where(on_part[:, None], part_flow(world, index, points), 0.0)
        made += 1
        yield points.astype(np.float32), on_part, flow.astype(np.float32)


SPLITS = ("train", "val", "test_seen", "test_unseen")


@dataclass(frozen=True)
class _Job:
    """One object (or one scene-synthesizer seed's objects) to render: its family (the label per-family figures group
    by), its split and how to build it."""

    family: str
    split: str
    seed: int
    """The object's seed (procedural and look-alike objects are drawn from it) and its views' random stream."""
    kind: str
    """"procedural", "lookalike", "outside" (one outside file) or "outside-seed" (generate the scene-synthesizer
    objects of ``synth_seed`` and render them all)."""
    path: str = ""
    """An outside model's file."""
    closed: tuple[tuple[str, float], ...] = ()
    """An outside model's closed joint values (sim.external_objects)."""
    joints: tuple[str, ...] = ()
    """An outside model's parts to render, by joint name."""
    synth_seed: int = -1
    """An "outside-seed" job's scene-synthesizer seed."""

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.family}-{self.seed}".replace(" ", "_").replace("/", "_").replace(":", "")


def _instance_split(k: int, n: int, config: FlowDataConfig) -> str:
    n_test = int(round(config.test_fraction * n))
    n_val = int(round(config.val_fraction * n))
    return "test_seen" if k < n_test else ("val" if k < n_test + n_val else "train")


def _outside_family(obj) -> str:
    return f"{obj.source}: {obj.name.rstrip('0123456789').rstrip('_')}"


def _jobs(config: FlowDataConfig, outside_test: list) -> list[_Job]:
    """Every object of the dataset with its split. ``outside_test``: the outside objects of the benchmarks' set
    (sim.external_objects at ``outside_test_seed``: its scene-synthesizer objects are the seen-source test; the MJCF
    furniture is trained on; a held-out source's objects are the unseen test). Each training seed of
    scene-synthesizer is one job, its objects generated where it runs; every tenth seed validates."""
    families = sorted(objects.FAMILIES)
    jobs = []
    for family in families:
        for k in range(config.objects_per_family):
            held_out = family in config.heldout_families
            split = "test_unseen" if held_out else _instance_split(k, config.objects_per_family, config)
            jobs.append(_Job(family, split, config.seed_start + 1000 * families.index(family) + k, "procedural"))
    for k in range(config.lookalike_objects):
        jobs.append(_Job(objects.LOOKALIKE, _instance_split(k, config.lookalike_objects, config),
                         config.lookalike_seed_start + k, "lookalike"))  # fmt: skip
    if config.outside_views_per_part <= 0:
        return jobs
    for seed in config.outside_train_seeds:
        if seed == config.outside_test_seed:
            raise ValueError(f"outside_train_seeds holds the benchmarks' seed {seed}: it is the seen-source test")
        split = "val" if seed % 10 == 0 else "train"
        jobs.append(_Job("scene-synthesizer", split, 100_000 * (seed + 1), "outside-seed", synth_seed=seed))
    for k, obj in enumerate(outside_test):
        if obj.source in config.outside_heldout_sources:
            split = "test_unseen"
        elif obj.source == "scene-synthesizer":
            split = "test_seen"  # the benchmarks' own outside objects: a seen source, never trained on
        else:
            split = "train"  # the MJCF furniture: the same files whatever the seed
        jobs.append(_Job(_outside_family(obj), split, 100_000 * (config.outside_test_seed + 1) + k, "outside",
                         str(obj.path), tuple((p.joint, float(p.closed)) for p in obj.parts),
                         tuple(p.joint for p in obj.parts)))  # fmt: skip
    return jobs


_LAST_SCENE: list[World] = []
"""The last job's scene, kept alive until the next one is built: SAPIEN tears its renderer down with the last scene
and building it again costs about 6 s per object on this CPU (measured: 7.9 s a cupboard's 12 views from cold, 1.5 s
warm)."""

View = tuple[np.ndarray, np.ndarray, np.ndarray, str]
"""(points (N, 3), mask (N,), flow (N, 3), family) of one rendered view."""


def _render_job(job: _Job, config: FlowDataConfig, objects_dir: Path) -> list[View]:
    """Every view of one job's object(s): (points, mask, flow, family) per view (render_views), every part of a
    multi-part object in turn."""
    rng = np.random.default_rng([config.seed, job.seed])
    if job.kind == "procedural":
        spec = objects.random_object(job.seed, job.family)
        world = _keep(object_scene(spec))
        return [(*v, job.family) for v in render_views(spec, config, rng, world=world)]
    if job.kind == "lookalike":
        spec = objects.lookalike_cabinet(job.seed)
        world = _keep(object_scene(spec))
        return [(*view, job.family) for i in range(len(spec.parts))
                for view in render_views(spec, config, rng, i, config.lookalike_views_per_door, world)]  # fmt: skip
    from sim.articulated import load_model

    if job.kind == "outside":
        model = load_model(Path(job.path), closed=dict(job.closed))
        synth = job.family.startswith("scene-synthesizer")
        views = config.outside_views_per_part if synth else config.fixed_views_per_part
        return _render_parts(model, job.joints, job.family, config, rng, views)
    from sim.external_objects import external_objects

    where = objects_dir.with_name(f"{objects_dir.name}-seed{job.synth_seed}")
    views = []
    for obj in external_objects(where, quick=True, seed=job.synth_seed, partnet_roots=[]):
        if obj.source != "scene-synthesizer" or not obj.parts:
            continue  # the MJCF files come with every seed: rendered once, from the benchmarks' set
        model = load_model(obj.path, closed={p.joint: float(p.closed) for p in obj.parts})
        joints = tuple(p.joint for p in obj.parts)
        views += _render_parts(model, joints, _outside_family(obj), config, rng, config.outside_views_per_part)
    return views


def _render_parts(model: ArticulatedModel, joints: tuple[str, ...], family: str, config: FlowDataConfig,
                  rng: np.random.Generator, views: int) -> list[View]:  # fmt: skip
    world = _keep(object_scene(model))
    return [(*v, family) for joint in joints for v in render_views(model, config, rng, model.part_index(joint), views,
                                                                   world)]  # fmt: skip


def _keep(world: World) -> World:
    _LAST_SCENE[:] = [world]
    return world


def _render_chunk(job: _Job, config: FlowDataConfig, chunk: Path, objects_dir: Path) -> Path:
    """Render one job into ``chunk`` (.npz) unless it is there already (a killed run resumes); returns it."""
    if not chunk.exists():
        views = _render_job(job, config, objects_dir)
        tmp = chunk.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp,
            points=np.array([v[0] for v in views], dtype=np.float32).reshape(-1, config.points, 3),
            mask=np.array([v[1] for v in views], dtype=bool).reshape(-1, config.points),
            flow=np.array([v[2] for v in views], dtype=np.float32).reshape(-1, config.points, 3),
            family=np.array([v[3] for v in views], dtype=str),
        )
        tmp.rename(chunk)
    return chunk


def generate(config: FlowDataConfig, out: Path, objects_dir: Path = Path("data/external"),
             workers: int = 1, ray: str | None = None) -> dict[str, Path]:  # fmt: skip
    """Render the dataset into ``out``/{train,val,test_seen,test_unseen}.npz (skipped when already there with the
    same config), one job per object (or scene-synthesizer seed) on ``workers`` processes (or, with ``ray``, Ray
    workers: sim.pool), each job's views cached under ``out``/chunks so a run cut short resumes. The benchmarks'
    outside set is generated or read under ``objects_dir``, each training seed's under ``objects_dir``-seed<k>
    (sim.external_objects). Returns the split files."""
    from sim.external_objects import external_objects
    from sim.pool import worker_pool

    out.mkdir(parents=True, exist_ok=True)
    files = {split: out / f"{split}.npz" for split in SPLITS}
    stamp = out / "config.txt"
    if all(f.exists() for f in files.values()) and stamp.exists() and stamp.read_text() == repr(asdict(config)):
        return files
    test_set = external_objects(objects_dir, seed=config.outside_test_seed) if config.outside_views_per_part else []
    jobs = _jobs(config, test_set)
    chunks = out / "chunks" / hashlib.sha1(repr(asdict(config)).encode()).hexdigest()[:12]
    chunks.mkdir(parents=True, exist_ok=True)
    paths = [chunks / f"{job.name}.npz" for job in jobs]
    todo = [(job, config, path, objects_dir) for job, path in zip(jobs, paths, strict=True) if not path.exists()]
    todo.sort(key=lambda task: task[0].kind != "outside-seed")  # the slowest jobs first: the pool ends together
    started = time.monotonic()
    progress = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="rendering objects", file=sys.stderr)
    if workers > 1 or ray is not None:
        with worker_pool(workers, ray) as pool:
            for _ in pool.imap_unordered(_render_chunk_star, todo):
                progress.update(1)
    else:
        for task in todo:
            _render_chunk(*task)
            progress.update(1)
    progress.close()
    counts = {}
    loaded = []
    for job, chunk in zip(jobs, paths, strict=True):
        with np.load(chunk) as data:
            loaded.append((job, {key: data[key] for key in ("points", "mask", "flow", "family")}))
    names = sorted({str(f) for _, r in loaded for f in r["family"]})
    for split, path in files.items():
        rows = [(job, r) for job, r in loaded if job.split == split]
        empty = {"points": np.zeros((0, config.points, 3), np.float32), "mask": np.zeros((0, config.points), bool),
                 "flow": np.zeros((0, config.points, 3), np.float32), "family": np.zeros(0, str)}  # fmt: skip
        rows = rows or [(None, empty)]
        counts[split] = sum(len(r["points"]) for _, r in rows)
        np.savez_compressed(
            path,
            points=np.concatenate([r["points"] for _, r in rows]),
            mask=np.concatenate([r["mask"] for _, r in rows]),
            flow=np.concatenate([r["flow"] for _, r in rows]),
            family=np.concatenate([np.searchsorted(names, r["family"]).astype(np.int16) for _, r in rows]),
            instance=np.concatenate([np.full(len(r["points"]), job.seed if job else 0, np.int32) for job, r in rows]),
            family_names=np.array(names),
        )
    stamp.write_text(repr(asdict(config)))
    (out / "summary.json").write_text(
        json.dumps(
            {
                "samples": counts,
                "jobs": len(jobs),
                "rendered_now": len(todo),
                "minutes_rendering": round((time.monotonic() - started) / 60, 1),
            }
        )
    )
    return files


def _render_chunk_star(task) -> Path:
    return _render_chunk(*task)


@dataclass
class Args:
    out: Path = Path("data/flow")
    """Cache directory (not committed)."""
    objects_dir: Path = Path("data/external")
    """Where the outside models are generated (sim.external_objects): the test seed here, the training seeds in
    <this>-seed<k>."""
    workers: int = 2
    """Processes rendering objects in parallel."""
    ray: str | None = None
    """Render on Ray (sim.pool): "local" starts a Ray cluster here, an address (HOST:PORT, auto) joins one."""
    config: FlowDataConfig = FlowDataConfig()


if __name__ == "__main__":
    args = tyro.cli(Args)
    for split, path in generate(args.config, args.out, args.objects_dir, args.workers, args.ray).items():
        with np.load(path) as data:
            print(f"{split}: {len(data['points'])} samples -> {path}")
