"""Train the click segmenter network (pipeline.perception.segment_net) on the simulator's labelled renders
(sim.segment_data), reproducibly from a seed, on the CPU. The committed pipeline/perception/weights/segment.pt came
from the commands in docs/segmentation.md and carries the exact command, the data's config and the final metrics
inside (``load_weights(...).meta``).

Each step draws a batch of (view, click): a source uniformly (so the many procedural objects do not outweigh the
rest), an object and a view of it, then a click -- on a stored handle click (where a person grasps), anywhere on a
visible part, or on something that does not move (the body, the floor; the target is then empty: such a click is
refused). The depth gets fresh RealSense-like noise (pipeline.perception.depth_noise) every time it is drawn, the
colour a random gain per part and per body, a grain texture and sensor noise, and the view is mirrored left-right
at random. Loss: binary cross-entropy plus a soft Dice term on clicks on a part.

The weights kept are those of the evaluation with the highest mean IoU on the validation objects (every tenth
object of each source, never trained on); the held-out source (PartNet-Mobility) is measured by bench.segment, not
here.

Run from the repo root:  .venv/bin/python -m pipeline.perception.segment_train --data data/segment
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import tyro
from tqdm import tqdm

from pipeline.perception.depth_noise import DepthNoiseConfig, d435_depth
from pipeline.perception.segment_net import (
    WEIGHTS,
    SegmentNet,
    SegmentNetConfig,
    load_weights,
    network_input,
    padded,
    save_weights,
)

LABEL_ROBOT = 255
"""The robot's pixels' label in the stored views (sim.segment_data writes them)."""


@dataclass
class Args:
    data: Path = Path("data/segment")
    """The rendered views (python -m sim.segment_data --out DIR)."""
    out: Path = WEIGHTS
    results: Path = Path(__file__).resolve().parent.parent.parent / "bench" / "results"
    """Where the training curve (segment_training.png) goes."""
    minutes: float = 60.0
    """[min] wall-clock budget: the run stops at the first of this and ``steps``."""
    steps: int = 6000
    """Training steps (the learning rate anneals over them)."""
    batch: int = 8
    lr: float = 2e-3
    handle_share: float = 0.45
    """Share of the clicks on a stored handle click..."""
    negative_share: float = 0.15
    """... on something that does not move (the rest: anywhere on a visible part)..."""
    near_part_share: float = 0.0
    """... and of those, the share drawn near a part (3-15 px of the stored view from its outline along the rows
    and columns, up to 21 px diagonally: the carcass
    around a door, the frame between two, the worktop above a drawer) rather than anywhere off the parts, where
    the floor's many pixels take most draws."""
    eval_every: int = 250
    seed: int = 0
    threads: int = 2
    data_scale: float = 0.5
    """The scale of the camera's image the views were stored at (sim.segment_data.SCALE)."""
    init: Path | None = None
    """Start from these weights (their network shape; their meta is kept under "init") instead of at random."""
    network: SegmentNetConfig = field(default_factory=SegmentNetConfig)
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)


# ------------------------------------------------------------------------------------------------ data
def load_shards(root: Path, sources: tuple[str, ...] | None = None) -> list[dict]:
    """Every shard listed in ``root``/manifest.json (sim.segment_data) as a dict of arrays, optionally only those
    of ``sources``. FileNotFoundError saying how to make them when there are none."""
    manifest_path = Path(root) / "manifest.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{manifest_path} not found: render them (python -m sim.segment_data --out {root})")
    manifest = json.loads(manifest_path.read_text())
    out = []
    for rel in manifest["shards"]:
        with np.load(Path(root) / rel) as data:
            shard = {k: data[k] for k in data.files}
        if sources is None or str(shard["source"]) in sources:
            out.append(shard)
    return out


def split(shards: list[dict], every: int = 10) -> tuple[list[dict], list[dict]]:
    """(train, validation): every ``every``-th object of each source is validation."""
    train, val, seen = [], [], {}
    for shard in shards:
        k = seen[str(shard["source"])] = seen.get(str(shard["source"]), -1) + 1
        (val if k % every == every - 1 else train).append(shard)
    return train, val


@dataclass(frozen=True)
class Sample:
    x: np.ndarray
    """(11, H, W) network input."""
    target: np.ndarray
    """(H, W) float32 1 on the clicked part."""
    on_part: bool


def draw_click(
    shard: dict, view: int, rng: np.random.Generator, handle_share: float, negative_share: float,
    near_part_share: float = 0.0,
):  # fmt: skip
    """((u, v) [px], label clicked (0: nothing that moves)) for one view, or None when the draw finds no pixel."""
    label = shard["label"][view]
    depth = shard["depth_mm"][view]
    r = rng.random()
    clicks = shard["clicks"][shard["clicks"][:, 0] == view]
    if r < handle_share and len(clicks):
        _, u, v, k = clicks[rng.integers(len(clicks))]
        return (float(u + rng.normal(0, 0.7)), float(v + rng.normal(0, 0.7))), int(k)
    if r < handle_share + negative_share:
        still = (label == 0) & (depth > 0)
        if rng.random() < near_part_share:
            parts = ((label > 0) & (label < LABEL_ROBOT)).astype(np.uint8)
            near = cv2.dilate(parts, np.ones((31, 31), np.uint8)) > 0
            still &= near & ~(cv2.dilate(parts, np.ones((5, 5), np.uint8)) > 0)
        rows, cols = np.nonzero(still)
        if len(rows) == 0:
            return None
        i = rng.integers(len(rows))
        return (float(cols[i]), float(rows[i])), 0
    parts = [k for k in np.unique(label) if 0 < k < LABEL_ROBOT and np.count_nonzero(label == k) >= 30]
    if not parts:
        return None
    k = int(parts[rng.integers(len(parts))])
    inner = cv2.erode((label == k).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    rows, cols = np.nonzero(inner & (depth > 0))
    if len(rows) == 0:
        return None
    i = rng.integers(len(rows))
    return (float(cols[i]), float(rows[i])), k


def augment_colour(
    rgb: np.ndarray, label: np.ndarray, rng: np.random.Generator, grain_chance: float = 0.5
) -> np.ndarray:
    """(H, W, 3) uint8: a random colour gain per labelled region (parts may look like their body, or not at all),
    a grain texture over all (wood, laminate), brightness and sensor noise."""
    img = rgb.astype(np.float32)
    for k in np.unique(label):
        if rng.random() < 0.6:
            img[label == k] *= rng.uniform(0.6, 1.4, 3).astype(np.float32)
    if rng.random() < grain_chance:  # a faint grain, finer along one direction (wood), as printed laminate
        h, w = label.shape
        cells = int(rng.integers(3, 16)), int(rng.integers(3, 16))
        coarse = rng.normal(0, 1, (max(2, h // cells[0]), max(2, w // cells[1])))
        grain = cv2.resize(coarse.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        img *= (1.0 + rng.uniform(0.02, 0.08) * grain)[..., None]
    img = img * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)
    img += rng.normal(0, rng.uniform(0, 6), img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def make_sample(shard: dict, rng: np.random.Generator, args: Args, augment: bool = True) -> Sample | None:
    view = int(rng.integers(len(shard["rgb"])))
    drawn = draw_click(shard, view, rng, args.handle_share, args.negative_share, args.near_part_share)
    if drawn is None:
        return None
    (u, v), k = drawn
    label = shard["label"][view]
    rgb = shard["rgb"][view]
    depth = shard["depth_mm"][view].astype(np.float32) / 1000.0
    K = shard["K"]
    step = int(round(args.data_scale / args.network.scale))
    if step > 1:  # the network looks at a smaller image than was stored: as NetworkSegmenter shrinks the camera's
        rgb = cv2.resize(rgb, (rgb.shape[1] // step, rgb.shape[0] // step), interpolation=cv2.INTER_AREA)
        depth, label = depth[::step, ::step], label[::step, ::step]
        K = K.copy()
        K[:2] /= step
        u, v = u / step, v / step
    if augment:
        rgb = augment_colour(rgb, label, rng)
        depth = d435_depth(depth, rgb, float(K[0, 0]), rng, args.noise)
        if rng.random() < 0.5:  # mirror left-right: a left hinge becomes a right one
            rgb, depth, label = rgb[:, ::-1].copy(), depth[:, ::-1].copy(), label[:, ::-1].copy()
            u = depth.shape[1] - 1 - u
            K = K.copy()
            K[0, 2] = depth.shape[1] - 1 - K[0, 2]
    ui, vi = int(round(u)), int(round(v))
    h, w = depth.shape
    if not (0 <= ui < w and 0 <= vi < h) or not np.any(depth[max(0, vi - 2) : vi + 3, max(0, ui - 2) : ui + 3] > 0):
        return None  # the noise left the click on a hole: the segmenter refuses such clicks
    x = network_input(rgb, depth, K, (u, v), args.network)
    target = (label == k).astype(np.float32) if k > 0 else np.zeros(label.shape, np.float32)
    return Sample(x, target, k > 0)


def batch_of(shards_by_source: list[list[dict]], n: int, rng: np.random.Generator, args: Args, augment: bool = True):
    xs, ts, on = [], [], []
    while len(xs) < n:
        source = shards_by_source[rng.integers(len(shards_by_source))]
        sample = make_sample(source[rng.integers(len(source))], rng, args, augment)
        if sample is None:
            continue
        x, _ = padded(sample.x)
        t, _ = padded(sample.target[None])
        xs.append(x)
        ts.append(t)
        on.append(sample.on_part)
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ts)), torch.tensor(on)


def loss_fn(logits: torch.Tensor, target: torch.Tensor, on_part: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """BCE over the image (padding excluded) + soft Dice on the clicks on a part."""
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
    bce = (bce * valid).sum() / valid.sum()
    p = torch.sigmoid(logits) * valid
    inter = (p * target).sum((1, 2, 3))
    dice = 1 - (2 * inter + 1) / (p.sum((1, 2, 3)) + target.sum((1, 2, 3)) + 1)
    dice = (dice * on_part).sum() / on_part.sum().clamp(min=1)
    return bce + dice


def evaluate(model: SegmentNet, samples: list[tuple], batch: int = 8) -> dict[str, float]:
    """Mean IoU on the clicks on a part (mask = logit > 0) and the share of non-part clicks given no pixel."""
    model.eval()
    ious, empty = [], []
    with torch.no_grad():
        for i in range(0, len(samples), batch):
            x, t, on = (torch.cat([s[j] for s in samples[i : i + batch]]) for j in range(3))
            pred = model(x) > 0
            for p, tt, o in zip(pred, t, on, strict=True):
                if o:
                    inter = (p & (tt > 0.5)).sum().item()
                    ious.append(inter / max((p | (tt > 0.5)).sum().item(), 1))
                else:
                    empty.append(float(p.sum().item() < 20))
    model.train()
    return {"iou": float(np.mean(ious)) if ious else float("nan"), "non_part_empty": float(np.mean(empty))}


def start_from(trained: SegmentNet, config: SegmentNetConfig) -> SegmentNet:
    """A network of ``config`` in training mode holding ``trained``'s weights: the layers must match (same
    ``widths`` and ``head``); the input's geometry (``scale``, ``click_sigma``, ``depth_unit``) may differ -- a
    network trained at a quarter of the camera's resolution is fine-tuned at half of it, say."""
    if (tuple(config.widths), config.head) != (tuple(trained.config.widths), trained.config.head):
        raise ValueError(
            f"--init weights have widths {trained.config.widths} and head {trained.config.head}, the run asks for "
            f"{config.widths} and {config.head}: pass the same shape (--network.widths, --network.head)"
        )
    model = SegmentNet(config)
    model.load_state_dict(trained.state_dict())
    return model.train()


def main(args: Args) -> dict:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    shards = load_shards(args.data)
    train, val = split(shards)
    sources = sorted({str(s["source"]) for s in train})
    by_source = [[s for s in train if str(s["source"]) == src] for src in sources]
    val_rng = np.random.default_rng(12345)
    val_by_source = [[s for s in val if str(s["source"]) == src] for src in sources if any(
        str(s["source"]) == src for s in val)]  # fmt: skip
    val_samples = [batch_of(val_by_source, 1, val_rng, args, augment=True) for _ in range(160)]
    print(f"[segment_train] {len(train)} train / {len(val)} val objects, sources {sources}", file=sys.stderr)
    if args.init is not None:
        start = load_weights(args.init)
        model, init_meta = start_from(start.model, args.network), start.meta
    else:
        model, init_meta = SegmentNet(args.network), None
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, args.lr, total_steps=args.steps, pct_start=0.05)
    history: dict[str, list] = {"step": [], "loss": [], "val_iou": [], "val_non_part_empty": []}
    best, best_iou, losses = None, -1.0, []
    started = time.perf_counter()
    bar = tqdm(range(args.steps), desc="segment_train", file=sys.stderr)
    for step in bar:
        x, t, on = batch_of(by_source, args.batch, rng, args)
        valid = torch.zeros_like(t)
        valid[..., : x.shape[2], : x.shape[3]] = 1.0
        loss = loss_fn(model(x), t, on.float(), valid)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        losses.append(float(loss))
        last = step == args.steps - 1 or (time.perf_counter() - started) / 60 > args.minutes
        if (step + 1) % args.eval_every == 0 or last:
            metrics = evaluate(model, val_samples)
            history["step"].append(step + 1)
            history["loss"].append(float(np.mean(losses[-args.eval_every :])))
            history["val_iou"].append(metrics["iou"])
            history["val_non_part_empty"].append(metrics["non_part_empty"])
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}", iou=f"{metrics['iou']:.3f}")
            if metrics["iou"] > best_iou:
                best_iou, best = metrics["iou"], {k: v.clone() for k, v in model.state_dict().items()}
                _save(args, model, best, history, time.perf_counter() - started, len(train), sources, init_meta)
        if last:
            break
    plot_history(history, args.results / "segment_training.png")
    return {"best_val_iou": best_iou, "steps": history["step"][-1], "minutes": (time.perf_counter() - started) / 60}


def plot_history(history: dict, path: Path) -> None:
    """The training loss and the validation IoU against the step, as a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=110)
    ax.plot(history["step"], history["loss"], color="tab:red", label="training loss (BCE + Dice)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    twin = ax.twinx()
    twin.plot(history["step"], history["val_iou"], color="tab:blue", label="validation IoU (mean)")
    twin.set_ylabel("IoU")
    twin.set_ylim(0, 1)
    fig.legend(loc="upper center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _portable(path: Path) -> str:
    """``path`` relative to the working directory where it lies under it (no machine's folders in the weights)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _save(args: Args, model: SegmentNet, state: dict, history: dict, seconds: float, n_train: int, sources,
          init_meta: dict | None) -> None:  # fmt: skip
    manifest = json.loads((Path(args.data) / "manifest.json").read_text())
    meta = {
        "command": "python -m pipeline.perception.segment_train " + " ".join(sys.argv[1:]),
        "data_config": manifest["config"],
        "train_objects": n_train,
        "train_sources": list(sources),
        "args": {k: (_portable(v) if isinstance(v, Path) else v) for k, v in asdict(args).items()},
        "history": history,
        "seconds": round(seconds, 1),
        "best_val_iou": max(history["val_iou"]),
        "init": init_meta,
    }
    keep = {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(state)
    save_weights(args.out, model, meta)
    model.load_state_dict(keep)
    if math.isfinite(meta["best_val_iou"]):
        print(f"[segment_train] saved {args.out} (val IoU {meta['best_val_iou']:.3f})", file=sys.stderr)


if __name__ == "__main__":
    print(json.dumps(main(tyro.cli(Args))))
