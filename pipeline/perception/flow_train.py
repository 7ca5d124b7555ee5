"""Train the articulation-flow network (pipeline.perception.flow) on the rendered dataset (sim.flow_data), reproducibly
from a seed, on the CPU (or a GPU when there is one). The weights committed in pipeline/perception/weights/flow.pt came
from a run from scratch and two fine-tunes on more look-alike cabinets (their slides, then with exact depth too):

    .venv/bin/python -m sim.flow_data --out data/flow20k
    .venv/bin/python -m pipeline.perception.flow_train --data data/flow20k --minutes 85 --max-steps 40000 \
        --eval-every 400 --out data/flow_base.pt
    .venv/bin/python -m sim.flow_data --out data/flow-lookalike --config.objects-per-family 0 \
        --config.lookalike-objects 400 --config.lookalike-seed-start 90000 --config.outside-views-per-part 0 \
        --config.closed-fraction 0.5
    .venv/bin/python -m pipeline.perception.flow_train --data data/flow20k --init data/flow_base.pt \
        --extra-data data/flow-lookalike --extra-repeat 3 --lr 3e-4 --minutes 35 --max-steps 12000 \
        --eval-every 400 --out data/flow_ft.pt
    .venv/bin/python -m sim.flow_data --out data/flow-lookalike-exact --config.objects-per-family 0 \
        --config.lookalike-objects 200 --config.lookalike-seed-start 95000 --config.outside-views-per-part 0 \
        --config.closed-fraction 0.5 --config.no-depth-noise
    .venv/bin/python -m pipeline.perception.flow_train --data data/flow20k --init data/flow_ft.pt \
        --extra-data data/flow-lookalike data/flow-lookalike-exact --extra-repeat 2 --lr 2e-4 --minutes 16 \
        --max-steps 5000 --eval-every 400 --out pipeline/perception/weights/flow.pt

and carry the exact command, the data's config and the final metrics inside (``FlowPredictor(...).meta``; a
fine-tune's ``meta["init"]`` holds those of the weights it started from, and so on back to the first run).
Writes the weights, the loss curves (bench/results/flow_training.png) and their numbers (flow_training.json).
Progress on stderr. The weights kept are those of the evaluation with the lowest NLL on the validation split (other
instances of the seen families); the test splits report, they do not choose.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

from pipeline.perception.flow import (
    WEIGHTS,
    FlowNet,
    FlowNetConfig,
    MixtureLoss,
    load_weights,
    mixture_nll,
    mode_nll,
    save_weights,
    select_mode,
)

LOOKALIKE = "look-alike cabinet"
"""The family sim.flow_data gives the look-alike cabinets' doors (sim.objects.LOOKALIKE; pipeline/ does not import
sim/, a test pins the two)."""
RESULTS = Path(__file__).resolve().parents[2] / "bench" / "results"
"""The repository's bench/results (this file is pipeline/perception/flow_train.py)."""


@dataclass
class Args:
    data: Path = Path("data/flow")
    """Directory of train.npz, val.npz, test_seen.npz, test_unseen.npz (python -m sim.flow_data)."""
    out: Path = WEIGHTS
    results: Path = RESULTS
    """Where the loss curves (flow_training.png) and their numbers (flow_training.json) go."""
    minutes: float = 120.0
    """[min] wall-clock training budget (the run stops at the first of this and max_steps)."""
    max_steps: int = 15_000
    """Training steps (the learning rate anneals over them): about 45 min on this 2-core CPU, so the run is the
    same whatever else the machine does."""
    batch: int = 16
    lr: float = 1e-3
    rotate_deg: float = 30.0
    """[deg] random rotation of each sample about the vertical (points and flow alike)."""
    jitter: float = 0.002
    """[m] std of the noise added to the points."""
    mirror: float = 0.5
    """Probability a sample is mirrored across the vertical plane through its part centroid (points and flow
    alike): a left hinge becomes a right hinge with its handle on the other edge, so the handle's side, not a
    family's habit, is what tells the network where the hinge is."""
    eval_every: int = 200
    """Steps between evaluations on the validation and test splits."""
    seed: int = 0
    threads: int = 2
    init: Path | None = None
    """Start from these weights (a fine-tune: the network's shape is theirs and ``network`` is ignored; the learning
    rate anneals from ``lr`` as in a fresh run). The weights then carry this command and the one that made ``init``."""
    extra_data: tuple[Path, ...] = ()
    """More rendered datasets (python -m sim.flow_data --out DIR) whose train splits join the training set."""
    extra_repeat: int = 1
    """Times each sample of ``extra_data`` is drawn per epoch (oversampling: a few hundred look-alike cabinets
    against twenty thousand views of everything else)."""
    network: FlowNetConfig = FlowNetConfig()
    mixture: MixtureLoss = MixtureLoss()


def load_split(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: render the data (python -m sim.flow_data --out {path.parent})")
    with np.load(path) as data:
        split = {k: data[k] for k in ("points", "mask", "flow", "family")}
        split["family_names"] = data["family_names"] if "family_names" in data else np.array([])
        return split


def joined(splits: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Several splits (load_split) as one, their family indices mapped onto the union of their family names."""
    names = sorted({str(n) for split in splits for n in split["family_names"]})
    family = [np.array([names.index(str(n)) for n in split["family_names"]], dtype=np.int64)[split["family"]]
              if len(split["family_names"]) else split["family"] for split in splits]  # fmt: skip
    out = {k: np.concatenate([split[k] for split in splits]) for k in ("points", "mask", "flow")}
    return {**out, "family": np.concatenate(family), "family_names": np.array(names)}


def family_subset(split: dict[str, np.ndarray], family: str) -> dict[str, np.ndarray]:
    """The samples of one family of a split (load_split)."""
    names = [str(n) for n in split["family_names"]]
    keep = split["family"] == (names.index(family) if family in names else -1)
    return {k: (v[keep] if k != "family_names" else v) for k, v in split.items()}


def centred(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(B, N, 4) network input: xyz minus each sample's part centroid, and the mask."""
    weight = mask[..., None].astype(np.float32)
    centre = (points * weight).sum(1, keepdims=True) / weight.sum(1, keepdims=True)
    return np.concatenate([points - centre, weight], axis=-1).astype(np.float32)


def augment(
    x: np.ndarray, flow: np.ndarray, rng: np.random.Generator, rotate_deg: float, jitter: float, mirror: float = 0.0
):
    """Rotate each sample (B, N, 4) about z (its flow (B, N, 3) rotates with it), mirror it across the vertical
    plane x = 0 with probability ``mirror`` (the rotation then turns that plane any way), jitter the points."""
    angles = np.radians(rng.uniform(-rotate_deg, rotate_deg, len(x)))
    c, s = np.cos(angles), np.sin(angles)
    flip = np.where(rng.uniform(size=len(x)) < mirror, -1.0, 1.0)
    R = np.zeros((len(x), 3, 3), dtype=np.float32)  # rotation @ diag(flip, 1, 1)
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = flip * c, -s, flip * s, c, 1.0
    x = x.copy()
    x[..., :3] = np.einsum("bij,bnj->bni", R, x[..., :3]) + rng.normal(0, jitter, x[..., :3].shape)
    return x.astype(np.float32), np.einsum("bij,bnj->bni", R, flow).astype(np.float32)


def evaluate(model: FlowNet, split: dict[str, np.ndarray], batch: int, device, limit: int = 240,
             loss: MixtureLoss | None = None) -> dict[str, float]:  # fmt: skip
    """On the part points of (up to ``limit``) samples of a split, spread evenly over it (a split is stored object by
    object, family by family: its first samples would be one family), means per sample of:

    - ``nll``: the mixture's NLL per part point, -log(sum_k pi_k exp(-n nll_k)) / n (n: the loss's effective
      points; with one mode, the Gaussian NLL);
    - ``cosine``: the likeliest mode's flow cosine with the truth (what the estimator centres on);
    - ``cosine_best``, ``nll_best``: those of the mode nearest the truth (lowest NLL), and ``weight_best`` its
      probability."""
    loss = MixtureLoss() if loss is None else loss
    model.eval()
    n = min(limit, len(split["points"]))
    chosen = np.unique(np.linspace(0, len(split["points"]) - 1, n).round().astype(int))
    sums: dict[str, float] = {"nll": 0.0, "cosine": 0.0, "cosine_best": 0.0, "nll_best": 0.0, "weight_best": 0.0}
    count = 0
    with torch.no_grad():
        for i in range(0, len(chosen), batch):
            index = chosen[i : i + batch]
            x = torch.from_numpy(centred(split["points"][index], split["mask"][index])).to(device)
            target = torch.from_numpy(split["flow"][index]).to(device)
            mask = x[..., 3] > 0.5
            flow, log_std, logits = model(x)
            nll = mode_nll(flow, log_std, target, mask)  # (B, K)
            log_pi = torch.log_softmax(logits, dim=-1)
            e = loss.effective_points
            mixture = -torch.logsumexp(log_pi - e * nll, dim=-1) / e
            best, likeliest = nll.argmin(-1), log_pi.argmax(-1)
            rows = torch.arange(len(x), device=x.device)
            weight = mask.to(flow.dtype)
            for name, pick in (("cosine", likeliest), ("cosine_best", best)):
                cos = torch.nn.functional.cosine_similarity(select_mode(flow, pick), target, dim=-1, eps=1e-9)
                sums[name] += float(((cos * weight).sum(1) / weight.sum(1).clamp(min=1.0)).sum())  # per sample
            sums["nll"] += float(mixture.sum())
            sums["nll_best"] += float(nll[rows, best].sum())
            sums["weight_best"] += float(log_pi[rows, best].exp().sum())
            count += len(x)
    model.train()
    return {key: value / count for key, value in sums.items()}


def main(args: Args) -> dict:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    train = load_split(args.data / "train.npz")
    n_base = len(train["points"])
    if args.extra_data:
        train = joined([train, *(load_split(Path(extra) / "train.npz") for extra in args.extra_data)])
    tests = {"val": load_split(args.data / "val.npz")}
    tests.update({name: load_split(args.data / f"test_{name}.npz") for name in ("seen", "unseen")})
    extra_tests = [load_split(Path(extra) / "test_seen.npz") for extra in args.extra_data]
    if args.extra_data:  # the extras' validation splits choose the step too; their seen tests report
        tests["val"] = joined([tests["val"], *(load_split(Path(extra) / "val.npz") for extra in args.extra_data)])
    lookalike = family_subset(joined([tests["seen"], *extra_tests]), LOOKALIKE)
    if len(lookalike["points"]):
        tests["lookalike"] = lookalike  # the seen tests' look-alike doors: where only the modes' weights can tell
    if args.init is not None:
        start_from = load_weights(args.init)
        model = FlowNet(start_from.config).to(device)
        model.load_state_dict(start_from.state)
        args.network, init_meta = start_from.config, start_from.meta  # read now: --out may be the same file
    else:
        model, init_meta = FlowNet(args.network).to(device), None
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    n = len(train["points"])
    # every base sample once an epoch, every extra one extra_repeat times
    pool = np.concatenate([np.arange(n_base), np.tile(np.arange(n_base, n), max(1, args.extra_repeat))])
    steps_per_epoch = math.ceil(len(pool) / args.batch)
    history: dict[str, list] = {"step": [], "train_nll": []}
    start, step, running, best = time.monotonic(), 0, [], None
    budget = 60.0 * args.minutes
    progress = tqdm(total=args.max_steps, desc="training", file=sys.stderr, mininterval=5.0)
    done = False
    while not done:
        order = rng.permutation(pool)
        for b in range(steps_per_epoch):
            index = order[b * args.batch : (b + 1) * args.batch]
            x, flow = augment(centred(train["points"][index], train["mask"][index]), train["flow"][index], rng,
                              args.rotate_deg, args.jitter, args.mirror)  # fmt: skip
            x, target = torch.from_numpy(x).to(device), torch.from_numpy(flow).to(device)
            # cosine-annealed learning rate over the run: max_steps, or the time budget if that ends it first
            fraction = min(1.0, max(step / args.max_steps, (time.monotonic() - start) / budget))
            for group in optimiser.param_groups:
                group["lr"] = args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * fraction)))
            predicted, log_std, logits = model(x)
            loss = mixture_nll(predicted, log_std, logits, target, x[..., 3] > 0.5, args.mixture)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimiser.step()
            running.append(loss.item())
            step += 1
            progress.update(1)
            last = step >= args.max_steps or time.monotonic() - start > budget
            if step % args.eval_every == 0 or last:
                metrics = {name: evaluate(model, split, args.batch, device, loss=args.mixture)
                           for name, split in tests.items()}  # fmt: skip
                history["step"].append(step)
                history["train_nll"].append(float(np.mean(running)))
                for name in tests:
                    for key, value in metrics[name].items():
                        history.setdefault(f"{name}_{key}", []).append(value)
                running = []
                improved = best is None or metrics["val"]["nll"] < history["val_nll"][best]
                if improved:
                    best = len(history["step"]) - 1
                progress.set_postfix(train=f"{history['train_nll'][-1]:.2f}", val=f"{metrics['val']['nll']:.2f}",
                                     best=history["step"][best], cos=f"{metrics['unseen']['cosine']:.2f}")  # fmt: skip
                _save(args, model, history, best, improved, time.monotonic() - start, n, init_meta)
            if last:
                done = True
                break
    progress.close()
    return {k: v[best] for k, v in history.items()}


def _save(
    args: Args,
    model: FlowNet,
    history: dict,
    best: int,
    improved: bool,
    seconds: float,
    n_train: int,
    init_meta: dict | None = None,
) -> None:
    """Curves and their numbers so far, and the weights when this evaluation is the best on the validation split
    (a run cut short still leaves its best state). ``best`` indexes the history."""
    config_file = args.data / "config.txt"
    meta = {
        "command": "python -m pipeline.perception.flow_train " + " ".join(sys.argv[1:]),
        "data_config": config_file.read_text() if config_file.exists() else "?",
        "train_args": {k: str(v) for k, v in asdict(args).items()},
        "steps": history["step"][best],
        "steps_run": history["step"][-1],
        "train_seconds": round(seconds),
        "train_samples": n_train,
        "final": {k: v[best] for k, v in history.items()},
    }
    if init_meta is not None:
        meta["init"] = init_meta  # how the weights fine-tuned from were made
    if improved:
        save_weights(args.out, model, meta)
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "flow_training.json").write_text(json.dumps({"meta": meta, "history": history}, indent=1))
    plot_history(history, best, seconds, args.results / "flow_training.png", "" if init_meta is None else "fine-tune, ")


def plot_history(history: dict, best: int, seconds: float, path: Path, title: str = "") -> None:
    """The loss and cosine curves of a run (flow_training.json's history; ``best`` indexes it) into ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot(history["step"], history["train_nll"], label="train (augmented)")
    ax1.plot(history["step"], history["val_nll"], label="validation (seen sources)")
    ax1.plot(history["step"], history["seen_nll"], label="test, seen sources")
    ax1.plot(history["step"], history["unseen_nll"], label="test, unseen source")
    ax1.set_xlabel("step")
    ax1.set_ylabel("Gaussian NLL per part point")
    values = [v for key in ("train_nll", "val_nll", "seen_nll", "unseen_nll") for v in history[key]]
    if max(values) - min(values) > 20:  # a run from scratch starts far above where it ends
        ax1.set_yscale("symlog")
    ax1.legend()
    for ax in (ax1, ax2):
        ax.axvline(history["step"][best], color="grey", ls=":", label="kept (lowest validation NLL)")
    ax2.plot(history["step"], history["seen_cosine"], label="seen sources, likeliest mode")
    ax2.plot(history["step"], history["unseen_cosine"], label="unseen source, likeliest mode")
    ax2.plot(history["step"], history["unseen_cosine_best"], ls="--", label="unseen source, nearest mode")
    if "lookalike_weight_best" in history:
        ax2.plot(history["step"], history["lookalike_cosine_best"], ls="--", label="look-alike doors, nearest mode")
        ax2.plot(history["step"], history["lookalike_weight_best"], label="look-alike doors: nearest mode's weight")
    ax2.set_xlabel("step")
    ax2.set_ylabel("flow cosine similarity / weight")
    ax2.set_ylim(-0.1, 1.0)
    ax2.legend(fontsize="small")
    fig.suptitle(
        f"flow network training ({title}{history['step'][-1]} steps, {seconds / 60:.0f} min; "
        f"kept step {history['step'][best]})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    print(json.dumps(main(tyro.cli(Args))))
