"""Segmentation benchmark: the default click segmenter (pipeline.perception.segment) against the simulator's
ground-truth mask, for clicks along the handle and on the front of every door of the ambiguous cabinet and of held-out
procedural objects, and the time per mask.

A click the segmenter refuses (SegmentationError) scores IoU 0: every click here is on a real part.

Run from the repo root:  .venv/bin/python -m bench.segment [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/segment.md and segment_*.png overlays.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from bench import results_name
from pipeline.perception.segment import SegmentationError, segment
from sim import objects
from sim.placement import natural_placement
from sim.segmentation import click_pixel, part_mask, robot_mask
from sim.trial import emulated_click
from sim.world import World, WorldConfig

RESULTS = Path(__file__).parent / "results"
HELDOUT_SEED_START = 60_000
"""Held-out objects are random_object(seed) from here (not the controller's held-out seeds, not 1000-1023)."""


@dataclass
class Args:
    heldout: int = 24
    """Held-out procedural objects (one per seed)."""
    handle_clicks: int = 3
    """Clicks along each handle."""
    front_clicks: int = 2
    """Clicks on each part's front, away from the handle."""
    overlays: int = 6
    """Overlay images to save."""
    quick: bool = False
    """6 held-out objects."""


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


def score_scene(world: World, spec: objects.ObjectSpec, label: str, rng: np.random.Generator, args: Args) -> list[dict]:
    frame = world.read_camera()
    exclude = robot_mask(world, frame)
    rows = []
    for index in range(len(world.model.parts)):
        truth = part_mask(world, frame, index)
        clicks = [("handle", emulated_click(world, index, rng)) for _ in range(args.handle_clicks)]
        clicks += [("front", front_click(world, spec, index, rng)) for _ in range(args.front_clicks)]
        for where, point in clicks:
            uv = click_pixel(frame, point)
            start = time.perf_counter()
            try:
                mask = segment(frame.rgb, frame.depth, frame.intrinsics, uv, exclude=exclude)
                reason = ""
            except SegmentationError as err:
                mask, reason = np.zeros_like(truth), err.reason
            ms = 1e3 * (time.perf_counter() - start)
            iou = float((mask & truth).sum() / max((mask | truth).sum(), 1))
            rows.append(
                {"scene": label, "part": world.model.parts[index].name, "where": where, "uv": uv, "iou": iou,
                 "ms": ms, "refused": reason, "truth_px": int(truth.sum()), "_overlay": (frame.rgb, mask, truth)}
            )  # fmt: skip
    return rows


def main(args: Args) -> dict:
    heldout = 6 if args.quick else args.heldout
    rng = np.random.default_rng(0)
    scenes = [("ambiguous cabinet", objects.ambiguous_cabinet(), None)]
    for seed in range(HELDOUT_SEED_START, HELDOUT_SEED_START + heldout):
        spec = objects.random_object(seed)
        scenes.append((f"{spec.name} (seed {seed})", spec, natural_placement(objects.model(spec), 0)))
    rows = []
    for label, spec, stance in tqdm(scenes, desc="scenes", file=sys.stderr):
        config = WorldConfig()
        if stance is not None:
            config = stance.world_config(config)
        rows += score_scene(World(spec, config), spec, label, rng, args)
    ious = np.array([r["iou"] for r in rows])
    cabinet = [r["iou"] for r in rows if r["scene"] == "ambiguous cabinet"]
    held = [r["iou"] for r in rows if r["scene"] != "ambiguous cabinet"]
    summary = {
        "iou_median": float(np.median(ious)),
        "iou_p10": float(np.percentile(ious, 10)),
        "iou_median_cabinet": float(np.median(cabinet)),
        "iou_median_heldout": float(np.median(held)) if held else None,
        "refused": int(sum(bool(r["refused"]) for r in rows)),
        "clicks": len(rows),
        "ms_per_mask_median": float(np.median([r["ms"] for r in rows])),
        "ms_per_mask_max": float(np.max([r["ms"] for r in rows])),
    }
    RESULTS.mkdir(exist_ok=True)
    _write(rows, summary, args)
    return summary


def _write(rows: list[dict], summary: dict, args: Args) -> None:
    import cv2

    worst = sorted(rows, key=lambda r: r["iou"])[: args.overlays // 2]
    cabinet = [r for r in rows if r["scene"] == "ambiguous cabinet" and r["where"] == "handle"][:: args.handle_clicks]
    names = []
    for k, r in enumerate(cabinet[: args.overlays - len(worst)] + worst):
        rgb, mask, truth = r["_overlay"]
        image = rgb.copy()
        image[mask & truth] = (0.5 * image[mask & truth] + [0, 127, 0]).astype(np.uint8)  # green: right
        image[mask & ~truth] = (0.5 * image[mask & ~truth] + [127, 0, 0]).astype(np.uint8)  # red: extra
        image[truth & ~mask] = (0.5 * image[truth & ~mask] + [0, 0, 127]).astype(np.uint8)  # blue: missed
        u, v = (int(round(x)) for x in r["uv"])
        cv2.drawMarker(image, (u, v), (255, 255, 0), cv2.MARKER_CROSS, 14, 2)
        name = f"segment_{k}.png"
        cv2.imwrite(str(RESULTS / name), image[:, :, ::-1])
        names.append((name, r))
    lines = [
        "# Click segmentation (`python -m bench.segment" + (" --quick" if args.quick else "") + "`)",
        "",
        "Default geometric segmenter against the simulator's mask. Clicks: along each handle and on each front;",
        "a refused click scores IoU 0. Overlays: green = right, red = extra, blue = missed, cross = click.",
        "",
        "| scene | part | clicks | IoU median | IoU min | refused |",
        "|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["part"]), []).append(r)
    for (scene, part), g in groups.items():
        iou = [r["iou"] for r in g]
        refused = sum(bool(r["refused"]) for r in g)
        lines.append(f"| {scene} | {part} | {len(g)} | {np.median(iou):.3f} | {min(iou):.3f} | {refused} |")
    lines += ["", "Refused clicks:", ""]
    lines += [f"- {r['scene']}, {r['part']}, {r['where']} at {r['uv'][0]:.0f},{r['uv'][1]:.0f}: {r['refused']}"
              for r in rows if r["refused"]] or ["- none"]  # fmt: skip
    lines += [""] + [f"![{r['scene']} {r['part']}]({name}) IoU {r['iou']:.3f}" for name, r in names]
    lines += ["", "```json", json.dumps(summary, indent=1), "```", ""]
    (RESULTS / f"{results_name('segment', args.quick)}.md").write_text("\n".join(lines))


if __name__ == "__main__":
    result = main(tyro.cli(Args))
    print(json.dumps(result))
