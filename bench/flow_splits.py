"""The flow network's prior on the rendered test splits, per family and per source: does it carry over to objects it
never saw, and does it hedge where vision cannot tell?

The test splits of ``python -m sim.flow_data`` hold, never trained on: other instances of the seen procedural
families and of the look-alike cabinets (identical fronts, random motions), the benchmarks' own scene-synthesizer
objects (a seen source), and whole held-out families (microwave, wall flap) and sources (Meta-World, the Franka
kitchen). For each family and each weights file: the flow's cosine with the truth, the Gaussian NLL per part point
(the paper's loss; lower is better), and the z-score RMS -- the error over the predicted std, 1 for a calibrated
prior, 10 for one ten times too sure of itself. Several weights files side by side compare trainings on the same
views.

    .venv/bin/python -m bench.flow_splits [--weights a.pt b.pt] [--quick]     # about a minute per weights file

Writes bench/results/flow_splits.{md,json} (under ``quick/`` for a quick run).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

from bench import results_name
from pipeline.perception.flow import WEIGHTS, FlowNet, likeliest, load_weights
from pipeline.perception.flow_train import centred

RESULTS = Path(__file__).resolve().parent / "results"
SPLITS = ("test_seen", "test_unseen")


@dataclass
class Args:
    data: Path = Path("data/flow")
    """The rendered dataset (python -m sim.flow_data --out data/flow)."""
    weights: tuple[Path, ...] = (WEIGHTS,)
    """Weights files to compare (default: the committed ones)."""
    quick: bool = False
    """At most 6 views per family; without ``data``'s files, a tiny set rendered here first (QUICK_DATA, about a
    minute, into data/flow-quick: one view of each of 10 objects a family, no outside objects)."""
    batch: int = 16


def family_figures(model: FlowNet, points, mask, flow, batch: int) -> dict[str, float]:
    """Cosine, NLL per part point and z-score RMS over the part points of views (B, N, 3), (B, N), (B, N, 3)."""
    cos_sum = nll_sum = z2_sum = std_sum = 0.0
    count = 0
    with torch.no_grad():
        for i in range(0, len(points), batch):
            x = torch.from_numpy(centred(points[i : i + batch], mask[i : i + batch]))
            target = torch.from_numpy(flow[i : i + batch])
            predicted, log_std = likeliest(*model(x))
            part = x[..., 3] > 0.5
            std = torch.exp(log_std)
            z = (target - predicted) / std
            nll = 0.5 * (z**2).sum(-1) + log_std.sum(-1) + 1.5 * np.log(2 * np.pi)
            cos = torch.nn.functional.cosine_similarity(predicted, target, dim=-1, eps=1e-9)
            cos_sum += float(cos[part].sum())
            nll_sum += float(nll[part].sum())
            z2_sum += float((z**2).mean(-1)[part].sum())
            std_sum += float(std.mean(-1)[part].sum())
            count += int(part.sum())
    return {"cosine": cos_sum / count, "nll": nll_sum / count, "z_rms": float(np.sqrt(z2_sum / count)),
            "std_mm": 1e3 * std_sum / count}  # fmt: skip


QUICK_DATA = Path("data/flow-quick")
"""Where a quick run without the rendered dataset renders its own tiny one (git-ignored, as data/ is)."""


def quick_data() -> Path:
    """A tiny dataset (sim.flow_data) for a quick run where the real one was not rendered: it checks the bench's
    path, not the network (its figures are from one view of a family's few held-out objects)."""
    from sim.flow_data import FlowDataConfig, generate

    config = FlowDataConfig(objects_per_family=10, views_per_object=1, lookalike_objects=10, lookalike_views_per_door=1,
                            outside_train_seeds=(), outside_views_per_part=0, fixed_views_per_part=1)  # fmt: skip
    print(f"bench.flow_splits --quick: no rendered dataset, rendering a tiny one into {QUICK_DATA}", file=sys.stderr)
    generate(config, QUICK_DATA)
    return QUICK_DATA


def main(args: Args) -> dict:
    torch.set_num_threads(2)
    if args.quick and not all((args.data / f"{split}.npz").exists() for split in SPLITS):
        args = Args(**{**args.__dict__, "data": quick_data()})
    models = {}
    for path in args.weights:
        w = load_weights(path)
        model = FlowNet(w.config)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in w.state.items()})
        models[os.path.relpath(path)] = model.eval()  # (a name, not this machine's absolute path)
    rows = []
    for split in SPLITS:
        path = args.data / f"{split}.npz"
        if not path.exists():
            raise FileNotFoundError(f"{path} not found: render the data (python -m sim.flow_data --out {args.data})")
        with np.load(path) as data:
            names = [str(n) for n in data["family_names"]]
            family, points, mask, flow = data["family"], data["points"], data["mask"], data["flow"]
        for f in tqdm(sorted(set(family.tolist())), desc=split, file=sys.stderr):
            index = np.flatnonzero(family == f)
            if args.quick:
                index = index[np.linspace(0, len(index) - 1, min(6, len(index))).round().astype(int)]
            row = {"split": split, "family": names[f], "views": int(len(index))}
            for name, model in models.items():
                row[name] = family_figures(model, points[index], mask[index], flow[index], args.batch)
            rows.append(row)
    name = results_name("flow_splits", args.quick)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps({"weights": list(models), "rows": rows}, indent=1))
    head = "| split | family | views | " + " | ".join(
        f"{Path(w).name}: cosine / NLL / z-rms / std [mm]" for w in models
    ) + " |"  # fmt: skip
    lines = [f"# Flow prior on the rendered test splits ({args.data})", "", head,
             "|" + "---|" * (3 + len(models))]  # fmt: skip
    for row in rows:
        cells = [f"{row[w]['cosine']:.2f} / {row[w]['nll']:.1f} / {row[w]['z_rms']:.1f} / {row[w]['std_mm']:.1f}"
                 for w in models]  # fmt: skip
        lines.append(f"| {row['split']} | {row['family']} | {row['views']} | " + " | ".join(cells) + " |")
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    def mean_nll(w: str, split: str) -> float | None:  # None: the split holds no views (PartNet-Mobility absent)
        nll = [r[w]["nll"] for r in rows if r["split"] == split]
        return float(np.mean(nll)) if nll else None

    summary = {w: {s: mean_nll(w, s) for s in SPLITS} for w in models}
    print(json.dumps({"mean_family_nll": summary}))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
