"""Labelled RGB-D renders for the learned click segmenter (pipeline.perception.segment_net): the simulator's
per-link segmentation of many objects from many sources, seen from many camera poses with their parts part-way open.

Sources (none of their files committed; generated or located at run time):

- ``procedural``: sim.objects' families (cupboards, flaps, ovens, dishwashers, drawers, sliding doors, fridges,
  microwaves) and look-alike cabinets (several parts side by side), drawn from seeds no benchmark uses;
- ``scene-synthesizer``: NVIDIA's procedural kitchen furniture (sim.external_objects) at seeds other than the
  benchmark's (seed 0 is the test set; training takes seeds 1 and 2);
- ``gymnasium-robotics kitchen`` and ``metaworld``: the installed MJCF furniture.

PartNet-Mobility (sim.partnet_mobility) is held out: the benchmark's unseen source, never trained on.

Every object is rendered at a random size (a share of the objects shrunk to 0.2-0.5 of their size: tabletop cabinets,
jewellery boxes) from ``views`` camera poses: half from around the front at a distance that fits the object, half
from the robot's own camera beside its base. Each view sets every part to closed or a random partial opening and
the arm to a random waiting posture (it occludes, and its pixels are labelled as the robot's). Colour and depth are
stored at half the camera's 640 x 480 (the network shrinks them to its own scale); the depth is the simulator's
exact depth -- the RealSense-like noise (pipeline.perception.depth_noise) is drawn afresh at every training step.
Labels per pixel: 0 = nothing that moves (the object's body, the floor), k + 1 = part k, 255 = the robot. Clicks a
person would make on each visible handle (the grasp points of sim.articulated) are stored per view.

Output: one shard ``<out>/<source>/<object>.npz`` per object (the cache: a shard already there is kept when the
config is the same) and ``<out>/manifest.json``.

Run from the repo root:  .venv/bin/python -m sim.segment_data --out data/segment [--quick]
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.perception.segment_train import LABEL_ROBOT

SCALE = 0.5
"""The stored images are at this scale of the camera's (pipeline.perception.segment_train.Args.data_scale; the
network shrinks them further to its own, SegmentNetConfig.scale)."""
PROCEDURAL_SEED_START = 300_000
"""Procedural objects are random_object(seed) from here (no benchmark or test uses these seeds)."""
LOOKALIKE_SEED_START = 310_000


@dataclass
class Args:
    out: Path = Path("data/segment")
    procedural: int = 220
    """Procedural objects (one random family and seed each)."""
    lookalike: int = 24
    """Look-alike cabinets (four parts side by side)."""
    external: tuple[Path, ...] = (Path("data/external_train1"), Path("data/external_train2"))
    """Folders of sim.external_objects sets to take scene-synthesizer objects from (generated with
    ``python -m sim.external_objects --out DIR --seed 1`` and ``--seed 2`` when absent)."""
    external_seeds: tuple[int, ...] = (1, 2)
    """Their scene-synthesizer seeds (seed 0 is the benchmark's test set)."""
    mjcf_views: int = 24
    """Views of each MJCF object (there are only eight: more views each)."""
    views: int = 8
    """Camera views per object."""
    small_fraction: float = 0.3
    """Share of the objects shrunk to 0.2-0.5 of their size (tabletop cabinets, boxes)."""
    robot_camera_fraction: float = 0.5
    """Share of the views from the robot's camera beside its base (the rest from around the object's front)."""
    seed: int = 0
    quick: bool = False
    """A few objects of each source, two views each: to check the pipeline."""


# ------------------------------------------------------------------------------------------------ objects
def object_jobs(args: Args) -> list[tuple[str, str, dict]]:
    """(source, object name, how to load it) for every object to render."""
    jobs: list[tuple[str, str, dict]] = []
    n_proc, n_look = (4, 1) if args.quick else (args.procedural, args.lookalike)
    jobs += [("procedural", f"random_{s}", {"kind": "random", "seed": s})
             for s in range(PROCEDURAL_SEED_START, PROCEDURAL_SEED_START + n_proc)]  # fmt: skip
    jobs += [("procedural", f"lookalike_{s}", {"kind": "lookalike", "seed": s})
             for s in range(LOOKALIKE_SEED_START, LOOKALIKE_SEED_START + n_look)]  # fmt: skip
    from sim.external_objects import external_objects

    mjcf_done = False
    for folder, seed in zip(args.external, args.external_seeds, strict=True):
        for obj in external_objects(folder, quick=args.quick, seed=seed):
            if obj.source == "partnet-mobility":
                continue  # held out: the benchmark's unseen source
            if obj.format == "mjcf":
                if mjcf_done:
                    continue
            closed = {p.joint: float(p.closed) for p in obj.parts}
            jobs.append((obj.source, obj.name, {"kind": "file", "path": str(obj.path), "closed": closed,
                                                "mjcf": obj.format == "mjcf"}))  # fmt: skip
        mjcf_done = True
    return jobs


def load_job(job: dict, scale: float):
    """The ArticulatedModel of a job at ``scale``."""
    from sim import objects
    from sim.articulated import load_model, load_urdf

    if job["kind"] == "random":
        base = objects.model(objects.random_object(job["seed"]))
    elif job["kind"] == "lookalike":
        base = objects.model(objects.lookalike_cabinet(job["seed"]))
    else:
        return load_model(Path(job["path"]), scale=scale, closed=job["closed"])
    return load_urdf(base.urdf_path, scale=scale, name=base.name)


# ------------------------------------------------------------------------------------------------ views
def _front_view(world, model, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target) [m] world: around the object's front, at a distance that fits it in view."""
    T = world.config.T_world_object
    lo, hi = model.bounds_O
    size = float(max(hi[1] - lo[1], hi[2] - lo[2]))
    target_O = np.array([hi[0], rng.uniform(lo[1], hi[1]), rng.uniform(lo[2], hi[2])])
    target_O = 0.5 * target_O + 0.5 * np.array([hi[0], (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2])
    azimuth, elevation = rng.uniform(-1.0, 1.0), rng.uniform(-0.15, 0.9)  # [rad] about O's +x (the front's normal)
    distance = float(np.clip(rng.uniform(1.0, 2.6) * size, 0.4, 3.2))
    direction_O = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                            np.sin(elevation)])  # fmt: skip
    eye_O = target_O + distance * direction_O
    eye_O[2] = max(eye_O[2], lo[2] + 0.05)
    return (T @ np.r_[eye_O, 1.0])[:3], (T @ np.r_[target_O, 1.0])[:3]


def _robot_view(world, model, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target) [m] world: the robot's camera beside its base (sim.world.CameraConfig), jittered, looking at a
    point of the object's front."""
    from sim.world import CameraConfig

    T = world.config.T_world_object
    lo, hi = model.bounds_O
    target_O = np.array([hi[0], rng.uniform(lo[1], hi[1]), rng.uniform(lo[2], hi[2])])
    eye = np.array(CameraConfig().position) + rng.normal(0.0, [0.25, 0.35, 0.2])
    eye[1] *= rng.choice([-1.0, 1.0])  # the camera to the robot's left or right
    return eye, (T @ np.r_[target_O, 1.0])[:3]


def _posture(rng: np.random.Generator) -> np.ndarray:
    from sim.trial import WAIT_POSTURES

    base = WAIT_POSTURES[rng.integers(len(WAIT_POSTURES))]
    return base + rng.normal(0.0, 0.25, 7)


def _handle_clicks(world, frame, rng: np.random.Generator, clicks_per_part: int = 4) -> list[tuple[int, float, float]]:
    """(part index, u, v) [px, full resolution] of clicks on the parts' grasp sites that the camera sees."""
    from pipeline import screw
    from sim.segmentation import click_pixel, part_mask, robot_mask
    from sim.trial import emulated_click, visible

    robot_px = robot_mask(world, frame)
    out = []
    for index in range(len(world.model.parts)):
        part = world.model.parts[index]
        part_px = part_mask(world, frame, index)
        if part_px.sum() < 20:
            continue
        T_world_link_closed = world.config.T_world_object @ part.T_O_link
        T_now = np.asarray(world.part_links[index].get_entity_pose().to_transformation_matrix(), dtype=np.float64)
        moved = T_now @ screw.inverse_transform(T_world_link_closed)
        for _ in range(clicks_per_part):
            point = (moved @ np.r_[emulated_click(world, index, rng), 1.0])[:3]
            if visible(frame, part_px, robot_px, point):
                u, v = click_pixel(frame, point)
                out.append((index, u, v))
    return out


def render_object(source: str, name: str, job: dict, views: int, args: Args, seed: int) -> dict | None:
    """The stored arrays of one object's views, or None when none shows a part."""
    from pipeline.perception.segment_net import resize_frame
    from sim.placement import natural_placement
    from sim.segmentation import robot_mask
    from sim.world import World, WorldConfig

    rng = np.random.default_rng(seed)
    scale = float(rng.uniform(0.2, 0.5) if rng.random() < args.small_fraction else rng.uniform(0.8, 1.2))
    model = load_job(job, scale)
    stance = natural_placement(model, int(rng.integers(len(model.parts))))
    world = World(model, stance.world_config(WorldConfig()))
    world.scene.set_ambient_light(list(rng.uniform(0.3, 0.7, 3) * np.ones(3)))
    rgbs, depths, labels, clicks = [], [], [], []
    for _ in range(views):
        world.set_part_positions(np.array([0.0 if rng.random() < 0.4 else rng.uniform(0.05, 0.75) * p.limits[1]
                                           for p in model.parts]))  # fmt: skip
        world.set_robot_posture(_posture(rng))
        eye, target = (_robot_view if rng.random() < args.robot_camera_fraction else _front_view)(world, model, rng)
        try:
            world.camera.aim(eye, target)
        except ValueError:
            continue
        frame = world.read_camera()
        seg = np.asarray(frame.segmentation)
        label = np.zeros(seg.shape, np.uint8)
        for k, ids in enumerate(world.built.part_segmentation_ids):
            label[np.isin(seg, ids)] = k + 1
        label[robot_mask(world, frame)] = LABEL_ROBOT
        step = int(round(1 / SCALE))
        small_label = label[::step, ::step]
        visible_parts = [k for k in range(len(model.parts)) if np.count_nonzero(small_label == k + 1) >= 30]
        if not visible_parts:
            continue
        rgb, depth = resize_frame(frame.rgb, frame.depth, SCALE)
        view = len(rgbs)
        rgbs.append(rgb)
        depths.append(np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16))
        labels.append(small_label)
        clicks += [(view, u * SCALE, v * SCALE, k + 1) for k, u, v in _handle_clicks(world, frame, rng)]
    if not rgbs:
        return None
    K = np.array(frame.intrinsics, dtype=np.float64)
    K[:2] *= SCALE
    return {
        "rgb": np.stack(rgbs), "depth_mm": np.stack(depths), "label": np.stack(labels),
        "clicks": np.array(clicks, np.float32).reshape(-1, 4), "K": K, "scale": np.float32(scale),
        "source": np.array(source), "name": np.array(name),
    }  # fmt: skip


def generate(args: Args) -> dict:
    """Render every job to its shard (kept when there already); returns the manifest."""
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = object_jobs(args)
    key = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(args).items() if k != "out"}
    key["external"] = [str(p) for p in args.external]
    manifest_path = args.out / "manifest.json"
    old = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    same_config = {k: v for k, v in old.get("config", {}).items() if k != "quick"} == {
        k: v for k, v in key.items() if k != "quick"
    }
    shards, failures, started = [], [], time.perf_counter()
    for i, (source, name, job) in enumerate(tqdm(jobs, desc="segment data", unit="obj", file=sys.stderr)):
        path = args.out / source.replace(" ", "_") / f"{name}.npz"
        if same_config and path.exists():
            shards.append(str(path.relative_to(args.out)))
            continue
        views = 2 if args.quick else (args.mjcf_views if job.get("mjcf") else args.views)
        try:
            data = render_object(source, name, job, views, args, args.seed * 1_000_003 + i)
        except Exception as err:  # noqa: BLE001 -- one object the loader or simulator cannot take: say so, go on
            failures.append({"object": name, "error": f"{type(err).__name__}: {err}"})
            traceback.print_exc(file=sys.stderr)
            continue
        if data is None:
            failures.append({"object": name, "error": "no view shows a part"})
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **data)
        shards.append(str(path.relative_to(args.out)))
    manifest = {"config": key, "shards": shards, "failures": failures,
                "seconds": round(time.perf_counter() - started, 1)}  # fmt: skip
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return manifest


def main(args: Args) -> None:
    manifest = generate(args)
    counts: dict[str, dict[str, int]] = {}
    from pipeline.perception.segment_train import load_shards

    for shard in load_shards(args.out):
        c = counts.setdefault(str(shard["source"]), {"objects": 0, "views": 0, "handle_clicks": 0})
        c["objects"] += 1
        c["views"] += len(shard["rgb"])
        c["handle_clicks"] += len(shard["clicks"])
    print(json.dumps({"sources": counts, "failures": len(manifest["failures"]), "seconds": manifest["seconds"]}))


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
