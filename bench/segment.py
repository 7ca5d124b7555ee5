"""Segmentation benchmark: click segmenters (pipeline.perception.segment.SEGMENTERS) against the simulator's
ground-truth mask, every segmenter on the same clicks, on two kinds of scene:

- ``own``: every door of the ambiguous cabinet and held-out procedural objects (sim.objects), as they have always
  been measured here (the clicks: sim.trial.emulated_click on each handle, and a point on each front from the
  procedural spec's boxes);
- ``external``: furniture no one here made (sim.external_objects: scene-synthesizer, the Franka kitchen,
  Meta-World, PartNet-Mobility where present; grouped by ``ExternalObject.source``), one world per part with the
  part turned to the robot (sim.placement.natural_placement). Handle clicks are sim.trial.emulated_click made
  visible (sim.trial.click_in_view: the arm waits raised or swung aside); a part the camera cannot see from any
  waiting posture is listed as not visible, not counted as a refusal. Front clicks are pixels of the part's
  ground-truth mask well inside its outline and away from the handle clicks.

A click a segmenter refuses (SegmentationError) scores IoU 0: every handle and front click is on a real part. Each
part's frame also gets ``--floor-clicks`` clicks on the floor and ``--body-clicks`` on the furniture's body (its
carcass: sides, top, frame), which every segmenter should refuse (the figures ``floor_accepted_fraction`` and
``body_accepted_fraction``: a segmenter that takes every click would otherwise score best). ``--depth-noise``
gives the segmenters RealSense-D435-like depth (pipeline.perception.depth_noise) instead of the renderer's exact one.

Run from the repo root:  .venv/bin/python -m bench.segment [--quick] [--source own|external|all] [--depth-noise]
The external sources need pip install -e '.[objects]'. Progress on stderr; stdout ends with one JSON line.
Writes bench/results/segment.md and segment_<k>.png overlays (--depth-noise: segment_depth_noise.*; --quick: under
bench/results/quick/).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name
from pipeline.perception import segment as segment_module
from pipeline.perception.segment import SegmentationError, make_segmenter
from pipeline.robot_interface import RGBDFrame
from sim import objects
from sim.articulated import load_model
from sim.placement import natural_placement
from sim.segmentation import body_mask, click_pixel, floor_mask, part_mask, robot_mask
from sim.trial import click_in_view, emulated_click, visible_click
from sim.world import World, WorldConfig

RESULTS = Path(__file__).parent / "results"
HELDOUT_SEED_START = 60_000
"""Held-out objects are random_object(seed) from here (not the controller's held-out seeds, not 1000-1023)."""
CABINET = "ambiguous cabinet"
HELDOUT = "held-out procedural"
"""The own scenes' two sources."""
FRONT_INSET = 6.0
"""[px] a front click lies at least this far inside the part's ground-truth outline..."""
FRONT_HANDLE_GAP = 15.0
"""[px] ... and at least this far from every handle click's pixel."""
FLOOR_INSET = 10.0
"""[px] a floor or body click lies at least this far from any pixel that is not floor (or body): the object's foot,
the robot's base, a part's outline."""
NON_PART = ("floor", "body")
"""The clicks on what does not move: every segmenter should refuse them."""
DEFAULT = getattr(segment_module, "DEFAULT_SEGMENTER", "geometric")
"""The segmenter the app and the trials use unless told otherwise: its figures are also the summary's top level."""


@dataclass
class Args:
    source: Literal["own", "external", "all"] = "all"
    """Scenes: the own cabinet and held-out procedural objects, the outside furniture, or both."""
    segmenters: tuple[str, ...] = ("geometric", "network", "fused")
    """Click segmenters to compare (pipeline.perception.segment.SEGMENTERS); one that cannot be built here (no
    weights, no package) is skipped with a note."""
    heldout: int = 24
    """Held-out procedural objects (one per seed)."""
    handle_clicks: int = 3
    """Clicks along each handle."""
    front_clicks: int = 2
    """Clicks on each part's front, away from the handle."""
    floor_clicks: int = 1
    """Clicks on the floor in each part's frame: every one should be refused (``floor_accepted_fraction``)..."""
    body_clicks: int = 1
    """... and on the furniture's body (``body_accepted_fraction``)."""
    depth_noise: bool = False
    """Give the segmenters D435-like depth (pipeline.perception.depth_noise.d435_depth), not the exact one."""
    max_parts_per_object: int = 3
    """At most this many parts of one outside object (bench.open_external's rule: a kitchen island's drawers would
    outweigh every other model)."""
    tabletop_scale: float = 0.25
    """The outside objects of ``tabletop_sources`` are also measured shrunk to this size: 0.2-0.25 m tabletop
    cabinets and boxes with 0.1 m drawer fronts (each such set is a source of its own, "<source> tabletop")..."""
    tabletop_sources: tuple[str, ...] = ("partnet-mobility", "scene-synthesizer")
    """... these sources (none: no tabletop sets)."""
    out: Path = Path("data/external")
    """Where the outside models are generated (sim.external_objects' cache, not committed)."""
    overlays: int = 6
    """Overlay images of the own scenes to save (each external source adds its worst and a typical click)."""
    quick: bool = False
    """6 held-out objects; the quick outside set (one object of each scene-synthesizer kind)."""


@dataclass
class Shot:
    """One part in one camera frame, with the clicks every segmenter is given."""

    kind: Literal["own", "external"]
    source: str
    scene: str
    """The object (own: with its seed)."""
    part: str
    frame: RGBDFrame
    """The frame the segmenters see (depth noisy with --depth-noise)."""
    exclude: np.ndarray
    """(H, W) bool the robot's pixels (what a real robot knows from its own model)."""
    truth: np.ndarray
    """(H, W) bool the part's ground-truth pixels."""
    clicks: list[tuple[str, tuple[float, float]]]
    """("handle", "front", "floor" or "body", (u, v) [px]); floor and body clicks are on what does not move and
    must be refused."""


@dataclass
class Unscored:
    """An outside part no click was made on: the camera does not see it, or its model did not load."""

    source: str
    scene: str
    part: str
    reason: str
    not_visible: bool
    """True: hidden from every waiting posture; False: the model or its world failed to load."""


# ------------------------------------------------------------------------------------------------ clicks
def front_click(world: World, spec: objects.ObjectSpec, index: int, rng: np.random.Generator) -> np.ndarray:
    """(3,) [m] a point on part ``index``'s front face, at least 4 cm from its edges and 3 cm from its handle (the
    procedural spec's boxes: where the generator put them)."""
    part = spec.parts[index]
    (cx, cy, cz), (hx, hy, hz) = part.panel
    (kx, ky, kz), (kx_half, ky_half, kz_half) = part.handle
    for _ in range(100):
        y, z = rng.uniform(cy - hy + 0.04, cy + hy - 0.04), rng.uniform(cz - hz + 0.04, cz + hz - 0.04)
        if abs(y - ky) > ky_half + 0.03 or abs(z - kz) > kz_half + 0.03:
            break
    return (world.config.T_world_object @ np.array([cx + hx, y, z, 1.0]))[:3]


def front_pixels(
    truth: np.ndarray, handle_uv: list[tuple[float, float]], count: int, rng: np.random.Generator
) -> list[tuple[float, float]]:
    """Up to ``count`` (u, v) [px] pixels of the part's mask ``truth`` (H, W) bool at least FRONT_INSET inside its
    outline (the image's border counts as outline) and FRONT_HANDLE_GAP from every pixel of ``handle_uv``; fewer
    (maybe none) where not enough qualify."""
    padded = np.pad(truth.astype(np.uint8), 1)
    inside = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1] >= FRONT_INSET
    v, u = np.nonzero(inside)
    keep = np.ones(len(u), dtype=bool)
    for hu, hv in handle_uv:
        keep &= np.hypot(u - hu, v - hv) >= FRONT_HANDLE_GAP
    u, v = u[keep], v[keep]
    chosen = rng.choice(len(u), size=min(count, len(u)), replace=False) if len(u) else []
    return [(float(u[k]), float(v[k])) for k in chosen]


def external_clicks(
    world: World, index: int, rng: np.random.Generator, args: Args
) -> tuple[RGBDFrame, list[tuple[str, tuple[float, float]]]]:
    """(the frame, clicks) on part ``index``: ``args.handle_clicks`` visible points along its handle (the arm in
    the first waiting posture that shows the first; the others on the same frame) and ``args.front_clicks`` front
    pixels (:func:`front_pixels`). Raises SegmentationError when no waiting posture shows the handle."""
    frame, first = click_in_view(world, index, rng)
    points = [first]
    for _ in range(args.handle_clicks - 1):
        try:
            points.append(visible_click(world, frame, index, rng))
        except SegmentationError:
            break  # seen at one point only: the first one stands
    handle = [click_pixel(frame, p) for p in points[: args.handle_clicks]]
    front = front_pixels(part_mask(world, frame, index), handle, args.front_clicks, rng)
    return frame, [("handle", uv) for uv in handle] + [("front", uv) for uv in front]


def inset_pixels(
    region: np.ndarray, exclude: np.ndarray, truth: np.ndarray, count: int, rng: np.random.Generator
) -> list[tuple[float, float]]:
    """Up to ``count`` (u, v) [px] pixels of ``region`` (H, W) bool (the floor, the furniture's body), off the
    robot's pixels ``exclude`` and the part's ``truth``, at least FLOOR_INSET from anything else: clicks a segmenter
    must refuse ("the floor or a wall", "the furniture's body")."""
    region = region & ~exclude & ~truth
    inside = cv2.distanceTransform(np.pad(region.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1] >= FLOOR_INSET
    v, u = np.nonzero(inside)
    chosen = rng.choice(len(u), size=min(count, len(u)), replace=False) if len(u) else []
    return [(float(u[k]), float(v[k])) for k in chosen]


def non_part_clicks(
    world: World, frame: RGBDFrame, exclude: np.ndarray, truth: np.ndarray, args: Args, rng: np.random.Generator
) -> list[tuple[str, tuple[float, float]]]:
    """``args.floor_clicks`` clicks on the floor and ``args.body_clicks`` on the furniture's body in ``frame``."""
    floor = inset_pixels(floor_mask(world, frame), exclude, truth, args.floor_clicks, rng)
    body = inset_pixels(body_mask(world, frame), exclude, truth, args.body_clicks, rng)
    return [("floor", uv) for uv in floor] + [("body", uv) for uv in body]


def _with_depth_noise(frame: RGBDFrame, seed: int) -> RGBDFrame:
    """``frame`` with D435-like depth (pipeline.perception.depth_noise), drawn from ``seed``."""
    from pipeline.perception.depth_noise import d435_depth

    depth = d435_depth(frame.depth, frame.rgb, float(frame.intrinsics[0, 0]), np.random.default_rng(seed))
    return dataclasses.replace(frame, depth=depth)


def _seed(text: str) -> int:
    """A seed from a name: the same object's clicks whichever other objects run."""
    return zlib.crc32(text.encode())


# ------------------------------------------------------------------------------------------------ scenes
def own_shots(args: Args) -> Iterator[Shot]:
    """The ambiguous cabinet's and the held-out objects' parts with today's clicks (one frame per object, the arm
    in the world's default posture; one click generator over all, seed 0)."""
    heldout = 6 if args.quick else args.heldout
    rng = np.random.default_rng(0)
    scenes = [(CABINET, CABINET, objects.ambiguous_cabinet(), None)]
    for seed in range(HELDOUT_SEED_START, HELDOUT_SEED_START + heldout):
        spec = objects.random_object(seed)
        scenes.append((HELDOUT, f"{spec.name} (seed {seed})", spec, natural_placement(objects.model(spec), 0)))
    for source, label, spec, stance in tqdm(scenes, desc="own scenes", file=sys.stderr):
        config = WorldConfig() if stance is None else stance.world_config(WorldConfig())
        world = World(spec, config)
        frame = world.read_camera()
        exclude = robot_mask(world, frame)
        seen = _with_depth_noise(frame, _seed(label)) if args.depth_noise else frame
        for index in range(len(world.model.parts)):
            points = [("handle", emulated_click(world, index, rng)) for _ in range(args.handle_clicks)]
            points += [("front", front_click(world, spec, index, rng)) for _ in range(args.front_clicks)]
            clicks = [(where, click_pixel(frame, p)) for where, p in points]
            truth = part_mask(world, frame, index)
            rng_non_part = np.random.default_rng(_seed(f"{label}/{index}/floor"))  # the part clicks' draws unchanged
            clicks += non_part_clicks(world, frame, exclude, truth, args, rng_non_part)
            yield Shot("own", source, label, world.model.parts[index].name, seen, exclude, truth, clicks)


def external_shots(args: Args, unscored: list[Unscored]) -> Iterator[Shot]:
    """Every outside object's parts (at most ``args.max_parts_per_object`` each), one world per part with the part
    turned to the robot; parts with no clicks are appended to ``unscored``."""
    from sim.external_objects import external_objects

    objects = external_objects(args.out, quick=args.quick)
    jobs = [(obj, part, 1.0, obj.source) for obj in objects for part in obj.parts[: args.max_parts_per_object]]
    jobs += [(obj, part, args.tabletop_scale, f"{obj.source} tabletop") for obj in objects
             if obj.source in args.tabletop_sources for part in obj.parts[: args.max_parts_per_object]]  # fmt: skip
    for obj, part, scale, source in tqdm(jobs, desc="external parts", file=sys.stderr):
        obj = dataclasses.replace(obj, source=source, name=obj.name if scale == 1.0 else f"{obj.name} x{scale:g}")
        try:
            model = load_model(obj.path, scale=scale, closed={p.joint: p.closed for p in obj.parts})
            index = model.part_index(part.joint)
            world = World(model, natural_placement(model, index).world_config(WorldConfig()))
        except Exception as err:  # noqa: BLE001 -- a model that does not load is listed with its error, not lost
            unscored.append(Unscored(obj.source, obj.name, part.joint, f"failed to load: {err!r}", False))
            continue
        name = model.parts[index].name
        try:
            frame, clicks = external_clicks(world, index, np.random.default_rng(_seed(f"{obj.name}/{part.joint}")),
                                            args)  # fmt: skip
        except SegmentationError as err:
            unscored.append(Unscored(obj.source, obj.name, name, err.reason, True))
            continue
        seen = _with_depth_noise(frame, _seed(f"{obj.name}/{part.joint}/depth")) if args.depth_noise else frame
        exclude, truth = robot_mask(world, frame), part_mask(world, frame, index)
        rng = np.random.default_rng(_seed(f"{obj.name}/{part.joint}/floor"))
        clicks += non_part_clicks(world, frame, exclude, truth, args, rng)
        yield Shot("external", obj.source, obj.name, name, seen, exclude, truth, clicks)


# ------------------------------------------------------------------------------------------------ scoring
def available_segmenters(names: tuple[str, ...]) -> tuple[list[str], dict[str, str]]:
    """(the segmenters of ``names`` that can be built here, {name: why not} for the others: their weights or their
    package missing). ValueError for a name not in SEGMENTERS."""
    ready, skipped = [], {}
    for name in dict.fromkeys(names):
        try:
            make_segmenter(name, exclude=None)
            ready.append(name)
        except (FileNotFoundError, ImportError) as err:
            skipped[name] = f"{type(err).__name__}: {err}"
            print(f"[bench.segment] segmenter {name!r} skipped: {skipped[name]}", file=sys.stderr)
    return ready, skipped


def score_shot(shot: Shot, segmenters: list[str]) -> list[dict]:
    """One row per click and segmenter: IoU with the truth, time [ms], the refusal's reason ("" if none); for the
    overlays the colour image and the mask and the truth packed (np.packbits: the frame itself is let go)."""
    frame, truth, rows = shot.frame, np.packbits(shot.truth), []
    for name in segmenters:
        segmenter = make_segmenter(name, exclude=shot.exclude)
        for where, uv in shot.clicks:
            start = time.perf_counter()
            try:
                mask, reason = np.asarray(segmenter(frame.rgb, frame.depth, frame.intrinsics, uv), dtype=bool), ""
            except SegmentationError as err:
                mask, reason = np.zeros_like(shot.truth), err.reason
            ms = 1e3 * (time.perf_counter() - start)
            iou = float((mask & shot.truth).sum() / max((mask | shot.truth).sum(), 1))
            rows.append(
                {"kind": shot.kind, "source": shot.source, "scene": shot.scene, "part": shot.part, "where": where,
                 "uv": uv, "segmenter": name, "iou": iou, "ms": ms, "refused": reason,
                 "truth_px": int(shot.truth.sum()), "_rgb": frame.rgb, "_truth": truth, "_mask": np.packbits(mask)}
            )  # fmt: skip
    return rows


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def _p10(values: list[float]) -> float | None:
    return float(np.percentile(values, 10)) if len(values) else None


def _refused(rows: list[dict]) -> float | None:
    return float(np.mean([bool(r["refused"]) for r in rows])) if rows else None


def _accepted(rows: list[dict]) -> float | None:
    return float(np.mean([not r["refused"] for r in rows])) if rows else None


def summarise(rows: list[dict], unscored: list[Unscored]) -> dict:
    """The figures of one segmenter's ``rows`` (IoU medians, refusals, time per mask [ms])."""
    non_part = {where: [r for r in rows if r["where"] == where] for where in NON_PART}
    rows = [r for r in rows if r["where"] not in NON_PART]
    own = [r for r in rows if r["kind"] == "own"]
    ext = [r for r in rows if r["kind"] == "external"]
    sources = sorted({r["source"] for r in ext} | {u.source for u in unscored})

    def ious(group: list[dict]) -> list[float]:
        return [r["iou"] for r in group]

    return {
        "iou_median": _median(ious(own)),
        "iou_p10": _p10(ious(own)),
        "iou_median_cabinet": _median(ious([r for r in own if r["source"] == CABINET])),
        "iou_median_heldout": _median(ious([r for r in own if r["source"] == HELDOUT])),
        "refused": int(sum(bool(r["refused"]) for r in own)),
        "clicks": len(own),
        "iou_median_external": _median(ious(ext)),
        "iou_p10_external": _p10(ious(ext)),
        "refused_fraction_external": _refused(ext),
        "iou_median_per_source": {s: _median(ious([r for r in ext if r["source"] == s])) for s in sources},
        "refused_per_source": {s: _refused([r for r in ext if r["source"] == s]) for s in sources},
        "clicks_external": len(ext),
        "not_visible_external": sum(u.not_visible for u in unscored),
        "load_failures_external": sum(not u.not_visible for u in unscored),
        **{f"{where}_clicks": len(group) for where, group in non_part.items()},
        **{f"{where}_accepted_fraction": _accepted(group) for where, group in non_part.items()},
        "ms_per_mask_median": _median([r["ms"] for r in rows]),
        "ms_per_mask_max": float(np.max([r["ms"] for r in rows])) if rows else None,
    }


def main(args: Args) -> dict:
    start = time.perf_counter()
    segmenters, skipped = available_segmenters(args.segmenters)
    if not segmenters:
        raise SystemExit(f"bench.segment: none of the segmenters {list(args.segmenters)} can be built here")
    rows: list[dict] = []
    unscored: list[Unscored] = []
    if args.source in ("own", "all"):
        for shot in own_shots(args):
            rows += score_shot(shot, segmenters)
    if args.source in ("external", "all"):
        for shot in external_shots(args, unscored):
            rows += score_shot(shot, segmenters)
    per = {name: summarise([r for r in rows if r["segmenter"] == name], unscored) for name in segmenters}
    top = DEFAULT if DEFAULT in per else segmenters[0]
    summary = {"segmenters": per, "default": DEFAULT, "top_level": top, "skipped_segmenters": skipped,
               "source": args.source, "depth_noise": args.depth_noise, **per[top],
               "wall_s": time.perf_counter() - start}  # fmt: skip
    _write(rows, unscored, summary, args, top)
    return summary


# ------------------------------------------------------------------------------------------------ results
def _overlay(r: dict) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the frame with the mask against the truth (green right, red extra, blue missed) and
    the click (cross)."""
    image = r["_rgb"].copy()
    size, shape = image.shape[0] * image.shape[1], image.shape[:2]
    truth = np.unpackbits(r["_truth"], count=size).reshape(shape).astype(bool)
    mask = np.unpackbits(r["_mask"], count=size).reshape(shape).astype(bool)
    image[mask & truth] = (0.5 * image[mask & truth] + [0, 127, 0]).astype(np.uint8)  # green: right
    image[mask & ~truth] = (0.5 * image[mask & ~truth] + [127, 0, 0]).astype(np.uint8)  # red: extra
    image[truth & ~mask] = (0.5 * image[truth & ~mask] + [0, 0, 127]).astype(np.uint8)  # blue: missed
    u, v = (int(round(x)) for x in r["uv"])
    cv2.drawMarker(image, (u, v), (255, 255, 0), cv2.MARKER_CROSS, 14, 2)
    return image


def overlay_rows(rows: list[dict], shown: str, args: Args) -> list[tuple[str, dict]]:
    """(caption, row) of the clicks to draw, all of segmenter ``shown``: the own scenes' as ever (the first
    handle click on each cabinet door, then the worst), then each outside source's worst and median click."""
    mine = [r for r in rows if r["segmenter"] == shown]
    own = [r for r in mine if r["kind"] == "own"]
    worst = sorted(own, key=lambda r: r["iou"])[: args.overlays // 2]
    cabinet = [r for r in own if r["source"] == CABINET and r["where"] == "handle"][:: max(args.handle_clicks, 1)]
    chosen = [("", r) for r in cabinet[: args.overlays - len(worst)]] + [("worst: ", r) for r in worst]
    for source in sorted({r["source"] for r in mine if r["kind"] == "external"}):
        group = sorted((r for r in mine if r["source"] == source), key=lambda r: r["iou"])
        chosen += [(f"{source}, worst: ", group[0]), (f"{source}, typical: ", group[len(group) // 2])]
    return chosen


def _command(args: Args) -> str:
    """The command line that ran (the options that differ from the defaults)."""
    words = ["python -m bench.segment"]
    for field in dataclasses.fields(Args):
        value, flag = getattr(args, field.name), "--" + field.name.replace("_", "-")
        if value == field.default:
            continue
        if isinstance(value, bool):
            words.append(flag)
        elif isinstance(value, tuple):
            words.append(" ".join([flag, *map(str, value)]))
        else:
            words.append(f"{flag} {value}")
    return " ".join(words)


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def _source_table(rows: list[dict], segmenters: list[str]) -> list[str]:
    lines = ["| source | segmenter | clicks | IoU median | IoU p10 | refused |", "|---|---|---|---|---|---|"]
    sources = list(dict.fromkeys(r["source"] for r in rows if r["kind"] == "own"))
    sources += sorted({r["source"] for r in rows if r["kind"] == "external"})
    for source in sources:
        for name in segmenters:
            g = [r for r in rows if r["source"] == source and r["segmenter"] == name]
            iou = [r["iou"] for r in g]
            lines.append(f"| {source} | {name} | {len(g)} | {_fmt(_median(iou))} | {_fmt(_p10(iou))} | "
                         f"{_fmt(_refused(g), '.2f')} |")  # fmt: skip
    return lines


def _part_table(rows: list[dict]) -> list[str]:
    lines = ["| source | scene | part | segmenter | clicks | IoU median | IoU min | refused |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["source"], r["scene"], r["part"], r["segmenter"]), []).append(r)
    for (source, scene, part, name), g in groups.items():
        iou = [r["iou"] for r in g]
        refused = sum(bool(r["refused"]) for r in g)
        lines.append(f"| {source} | {scene} | {part} | {name} | {len(g)} | {np.median(iou):.3f} | {min(iou):.3f} | "
                     f"{refused} |")  # fmt: skip
    return lines


def _write(rows: list[dict], unscored: list[Unscored], summary: dict, args: Args, shown: str) -> None:
    """bench/results/<name>.md and <name>_<k>.png overlays (name: segment, or segment_depth_noise; quick: under
    quick/); older overlays of the same name are removed."""
    non_part = [r for r in rows if r["where"] in NON_PART]
    rows = [r for r in rows if r["where"] not in NON_PART]
    stem = "segment_depth_noise" if args.depth_noise else "segment"
    name = results_name(stem, args.quick)
    folder = (RESULTS / name).parent
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob(f"{stem}_[0-9]*.png"):
        old.unlink()
    images = []
    for k, (caption, r) in enumerate(overlay_rows(rows, shown, args)):
        cv2.imwrite(str(folder / f"{stem}_{k}.png"), _overlay(r)[:, :, ::-1])
        refused = f" (refused: {r['refused']})" if r["refused"] else ""
        images.append(f"![{r['scene']} {r['part']}]({stem}_{k}.png) {caption}{r['scene']}, {r['part']}, "
                      f"{r['where']} click: IoU {r['iou']:.3f}{refused}")  # fmt: skip
    segmenters = list(summary["segmenters"])
    lines = [
        f"# Click segmentation (`{_command(args)}`)",
        "",
        f"Segmenters {', '.join(segmenters)} against the simulator's mask, on the same clicks: along each handle and",
        "on each front; a refused click scores IoU 0 (and one on the floor and the body, to refuse). Own scenes: the",
        "ambiguous cabinet and held-out procedural objects; external: furniture no one here made",
        "(sim.external_objects), one world per part turned to the robot.",
        f"Depth: {'D435-like noise (pipeline.perception.depth_noise)' if args.depth_noise else 'exact'}.",
        f"Overlays ({shown}): green = right, red = extra, blue = missed, cross = click.",
        "",
    ]
    lines += [f"Skipped segmenter {k}: {v}" for k, v in summary["skipped_segmenters"].items()]
    lines += ["", *_source_table(rows, segmenters), "", "Per part:", "", *_part_table(rows), ""]
    lines += ["Outside parts not scored (no click made: not counted as refusals):", ""]
    lines += [f"- {u.source}, {u.scene}, {u.part}: {'not visible' if u.not_visible else 'not loaded'}: {u.reason}"
              for u in unscored] or ["- none"]  # fmt: skip
    lines += ["", "Refused clicks:", ""]
    lines += [f"- {r['segmenter']}: {r['source']}, {r['scene']}, {r['part']}, {r['where']} at "
              f"{r['uv'][0]:.0f},{r['uv'][1]:.0f}: {r['refused']}"
              for r in rows if r["refused"]] or ["- none"]  # fmt: skip
    lines += ["", "Clicks on the floor and on the furniture's body (each should be refused):", ""]
    for where in NON_PART:
        for segmenter in segmenters:
            group = [r for r in non_part if r["where"] == where and r["segmenter"] == segmenter]
            lines.append(f"- {where}, {segmenter}: {sum(not r['refused'] for r in group)} of {len(group)} accepted")
    lines += [f"  - {r['where']} click accepted by {r['segmenter']}: {r['source']}, {r['scene']}, at "
              f"{r['uv'][0]:.0f},{r['uv'][1]:.0f}" for r in non_part if not r["refused"]]  # fmt: skip
    lines += ["", *images, "", "```json", json.dumps(summary, indent=1), "```", ""]
    (RESULTS / f"{name}.md").write_text("\n".join(lines))


if __name__ == "__main__":
    result = main(tyro.cli(Args))
    print(json.dumps(result))
