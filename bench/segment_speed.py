"""How long a click's mask takes on this CPU: every click segmenter (pipeline.perception.segment.SEGMENTERS) and the
learned one's stages -- the network's input, inference and upsampling (``logits``), the image's edge regions its mask
is snapped to -- interleaved round by round on the same frames, so the comparison holds on a machine whose load varies.

The frames are real renders: the ambiguous cabinet and held-out procedural objects from the robot's camera, a
click on each part's handle. Times are medians per mask [ms].

Run from the repo root:  .venv/bin/python -m bench.segment_speed [--quick]
Progress on stderr; stdout ends with one JSON line. Writes bench/results/segment_speed.json (``quick/`` for --quick).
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

RESULTS = Path(__file__).parent / "results"
TARGET_MS = 60.0
"""The learned segmenter's CPU inference budget (issue 31)."""


@dataclass
class Args:
    scenes: int = 6
    """Held-out procedural objects beside the cabinet."""
    rounds: int = 10
    """Times every segmenter runs on every click."""
    quick: bool = False
    """One procedural object, three rounds."""
    baseline_weights: Path | None = None
    """Also time the network's inference with these weights (``network_logits_baseline``): a network of another
    shape or input scale against the committed one, in the same run."""


def clicks(n_scenes: int) -> list[tuple]:
    """(frame, robot pixels, click (u, v) [px]) on every part's handle of the cabinet and ``n_scenes`` objects."""
    from sim import objects
    from sim.placement import natural_placement
    from sim.segmentation import click_pixel, robot_mask
    from sim.trial import click_in_view
    from sim.world import World, WorldConfig

    out = []
    specs = [(objects.ambiguous_cabinet(), None)] + [
        (spec := objects.random_object(70_000 + s), natural_placement(objects.model(spec), 0)) for s in range(n_scenes)
    ]
    for spec, stance in tqdm(specs, desc="scenes", file=sys.stderr):
        world = World(spec, WorldConfig() if stance is None else stance.world_config(WorldConfig()))
        for index in range(len(world.model.parts)):
            frame, click = click_in_view(world, index, np.random.default_rng(index))
            out.append((frame, robot_mask(world, frame), click_pixel(frame, click)))
    return out


def _run(name: str, frame, exclude: np.ndarray, uv: tuple[float, float], baseline: Path | None = None) -> None:
    """One mask (or one stage of the learned segmenter's) for the click ``uv`` [px] in ``frame``."""
    from pipeline.perception.segment import make_segmenter
    from pipeline.perception.segment_net import NetworkSegmenter, image_regions

    if name == "network: logits":
        NetworkSegmenter(exclude=exclude).logits(frame.rgb, frame.depth, frame.intrinsics, uv)
    elif name == "network: logits baseline":
        NetworkSegmenter(baseline, exclude=exclude).logits(frame.rgb, frame.depth, frame.intrinsics, uv)
    elif name == "network: edge regions":
        image_regions(frame.rgb, frame.depth, frame.intrinsics)
    else:
        make_segmenter(name, exclude=exclude)(frame.rgb, frame.depth, frame.intrinsics, uv)


def main(args: Args) -> dict:
    import torch

    from pipeline.perception.segment import SEGMENTERS, SegmentationError

    shots = clicks(1 if args.quick else args.scenes)
    rounds = 3 if args.quick else args.rounds
    from sim.perception import GROUND_TRUTH

    # SAM needs a checkpoint of the user's; the simulator's own mask (registered when sim.perception is imported,
    # as bench.segment does) needs the simulator's truth and is no segmenter to time
    names = sorted(n for n in SEGMENTERS if n not in ("sam", GROUND_TRUTH))
    stages = ["network: logits", "network: edge regions"]
    stages += ["network: logits baseline"] if args.baseline_weights else []
    times: dict[str, list[float]] = {n: [] for n in [*names, *stages]}
    for r in tqdm(range(rounds + 1), desc="rounds", file=sys.stderr):
        for frame, exclude, uv in shots:
            for name in times:
                start = time.perf_counter()
                try:
                    _run(name, frame, exclude, uv, args.baseline_weights)
                except SegmentationError:
                    pass  # a refusal costs its time too
                if r > 0:  # round 0 warms up (torch builds its kernels on the first call)
                    times[name].append(1e3 * (time.perf_counter() - start))
    summary = {f"ms_median_{name.replace('network: ', 'network_').replace(' ', '_')}": float(np.median(t))
               for name, t in times.items()}  # fmt: skip
    if args.baseline_weights:
        summary["baseline_weights"] = str(args.baseline_weights)
    summary.update({"target_ms": TARGET_MS, "torch_threads": torch.get_num_threads(), "clicks": len(shots),
                    "rounds": rounds})  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{results_name('segment_speed', args.quick)}.json").write_text(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    print(json.dumps(main(tyro.cli(Args))))
