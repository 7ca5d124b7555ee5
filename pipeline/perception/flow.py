"""The articulation-flow network with per-point uncertainty (paper section "Uncertainty-aware Articulation
Prediction from Vision"): a PointNet++-style network in pure PyTorch (no custom ops) that takes a point cloud with a
mask channel, (N, 4) = xyz + [point on the articulated part], and predicts per point the flow f (3) -- the point's
displacement for a step of AFFORDANCE_THETA along the part's unit twist, opening (docs/architecture.md's label
convention) -- and its log-std u (3), Sigma = diag(exp(2u)). Trained with the paper's Gaussian negative log-likelihood
(:func:`gaussian_nll`): the flow is supervised, the std learned without labels.

Frames: points and flow in the world frame (z up, as the robot's base sees them), centred on the part's centroid
before they enter the network (:class:`FlowPredictor` does it). Metres throughout.

Architecture (single-scale grouping, slimmed for a 2-core CPU): two set-abstraction levels (farthest-point sampled
centroids, k nearest neighbours within a radius, shared MLP, max-pool), a global feature, and three feature-
propagation levels (inverse-distance interpolation of the 3 nearest) back to every point, then a per-point head.
"""

from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.estimation.factors import AFFORDANCE_THETA
from pipeline.perception.prior import height_over_front, plane_normal


@dataclass(frozen=True)
class FlowNetConfig:
    """Network shape. Radii in metres."""

    sa1_centroids: int = 128
    sa1_radius: float = 0.1
    sa1_neighbours: int = 16
    sa1_mlp: tuple[int, ...] = (48, 48, 96)
    sa2_centroids: int = 48
    sa2_radius: float = 0.25
    sa2_neighbours: int = 16
    sa2_mlp: tuple[int, ...] = (96, 128, 192)
    global_mlp: tuple[int, ...] = (192, 384)
    fp_channels: int = 128
    modes: int = 5
    """K: hypotheses of how the part moves, each a flow field with its per-point std, weighted by a probability the
    network gives from the whole scene (:func:`mixture_nll` trains them). One: a single Gaussian per point (the
    paper's network)."""
    log_std_range: tuple[float, float] = (-6.0, 0.0)
    """u is squashed into this range (std from 2.5 mm to 1 m): keeps the likelihood finite early in training, and
    the floor keeps the network from claiming sub-millimetre certainty on shapes it has never seen."""


ONE_CLOUD_IN_NUMPY = True
"""Farthest-point sampling of a single cloud runs in numpy (bench.flow_speed turns this off to time the torch loop)."""


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """(B, m) indices of ``m`` points of ``xyz`` (B, N, 3), each the farthest from those before (the first: the
    point farthest from the centroid, so the result does not depend on the points' order).

    One cloud at a time (inference) runs the loop in numpy: its per-step overhead is a third of torch's, and the
    loop is ``m`` small steps (128 of 1024 points: 3.7-7 ms against 7-10 ms in torch, measured on this 2-core CPU
    under load); a training batch stays in torch, which is faster there."""
    b, n, _ = xyz.shape
    m = min(m, n)
    if b == 1 and xyz.device.type == "cpu" and ONE_CLOUD_IN_NUMPY:
        return torch.from_numpy(_farthest_point_sample_np(xyz.detach().numpy(), m))
    index = torch.empty(b, m, dtype=torch.long, device=xyz.device)
    distance = torch.full((b, n), float("inf"), device=xyz.device)
    farthest = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1).argmax(1)
    batch = torch.arange(b, device=xyz.device)
    for i in range(m):
        index[:, i] = farthest
        d = ((xyz - xyz[batch, farthest][:, None, :]) ** 2).sum(-1)
        distance = torch.minimum(distance, d)
        farthest = distance.argmax(1)
    return index


def _farthest_point_sample_np(xyz: np.ndarray, m: int) -> np.ndarray:
    """:func:`farthest_point_sample` in numpy: (B, N, 3) -> (B, m) int64."""
    b, n, _ = xyz.shape
    index = np.empty((b, m), dtype=np.int64)
    distance = np.full((b, n), np.inf, dtype=xyz.dtype)
    farthest = ((xyz - xyz.mean(1, keepdims=True)) ** 2).sum(-1).argmax(1)
    rows = np.arange(b)
    for i in range(m):
        index[:, i] = farthest
        diff = xyz - xyz[rows, farthest][:, None, :]
        np.minimum(distance, np.einsum("bnc,bnc->bn", diff, diff), out=distance)
        farthest = distance.argmax(1)
    return index


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, N, C) at index (B, ...) -> (B, ..., C)."""
    b = x.shape[0]
    flat = index.reshape(b, -1)
    out = torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.reshape(*index.shape, x.shape[-1])


class SetAbstraction(nn.Module):
    """Sample centroids, group their k nearest neighbours within ``radius`` (farther ones replaced by the nearest:
    PointNet++'s ball query), run a shared MLP on (relative xyz, features) and max-pool."""

    def __init__(self, centroids: int, radius: float, neighbours: int, in_channels: int, mlp: tuple[int, ...]):
        super().__init__()
        self.centroids, self.radius, self.neighbours = centroids, radius, neighbours
        layers, c = [], in_channels + 3
        for width in mlp:
            layers += [nn.Linear(c, width), nn.LayerNorm(width), nn.ReLU()]
            c = width
        self.mlp = nn.Sequential(*layers)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None):
        centre_index = farthest_point_sample(xyz, self.centroids)
        centres = _gather(xyz, centre_index)  # (B, M, 3)
        d = torch.cdist(centres, xyz)  # (B, M, N)
        d_near, near = d.topk(min(self.neighbours, xyz.shape[1]), dim=-1, largest=False)
        near = torch.where(d_near <= self.radius, near, near[..., :1])
        grouped = (_gather(xyz, near) - centres[:, :, None, :]) / self.radius  # (B, M, K, 3)
        if features is not None:
            grouped = torch.cat([grouped, _gather(features, near)], dim=-1)
        return centres, self.mlp(grouped).max(dim=2).values


class FeaturePropagation(nn.Module):
    """Interpolate coarse features to finer points (inverse distance of the 3 nearest), concatenate the finer
    level's own features, shared MLP."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_channels, out_channels), nn.LayerNorm(out_channels), nn.ReLU(),
            nn.Linear(out_channels, out_channels), nn.LayerNorm(out_channels), nn.ReLU(),
        )  # fmt: skip

    def forward(self, xyz_fine, xyz_coarse, features_fine, features_coarse):
        if xyz_coarse.shape[1] == 1:
            interpolated = features_coarse.expand(-1, xyz_fine.shape[1], -1)
        else:
            d, near = torch.cdist(xyz_fine, xyz_coarse).topk(min(3, xyz_coarse.shape[1]), dim=-1, largest=False)
            weight = 1.0 / (d + 1e-8)
            weight = weight / weight.sum(-1, keepdim=True)
            interpolated = (_gather(features_coarse, near) * weight[..., None]).sum(2)
        if features_fine is not None:
            interpolated = torch.cat([interpolated, features_fine], dim=-1)
        return self.mlp(interpolated)


class FlowNet(nn.Module):
    """(B, N, 4) points (xyz centred on the part [m], mask) -> flow (B, N, 3) [m], log-std (B, N, 3)."""

    def __init__(self, config: FlowNetConfig | None = None):
        super().__init__()
        c = self.config = config if config is not None else FlowNetConfig()
        self.sa1 = SetAbstraction(c.sa1_centroids, c.sa1_radius, c.sa1_neighbours, 1, c.sa1_mlp)
        self.sa2 = SetAbstraction(c.sa2_centroids, c.sa2_radius, c.sa2_neighbours, c.sa1_mlp[-1], c.sa2_mlp)
        layers, width = [], c.sa2_mlp[-1] + 3
        for w in c.global_mlp:
            layers += [nn.Linear(width, w), nn.LayerNorm(w), nn.ReLU()]
            width = w
        self.global_mlp = nn.Sequential(*layers)
        f = c.fp_channels
        self.fp3 = FeaturePropagation(c.global_mlp[-1] + c.sa2_mlp[-1], f)
        self.fp2 = FeaturePropagation(f + c.sa1_mlp[-1], f)
        self.fp1 = FeaturePropagation(f + 1 + 3, f)
        self.head = nn.Sequential(nn.Linear(f, 64), nn.ReLU(), nn.Linear(64, 6 * c.modes))
        self.mode_head = nn.Linear(c.global_mlp[-1], c.modes) if c.modes > 1 else None

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, N, 4) -> flow (B, N, K, 3) [m], log-std (B, N, K, 3), mode logits (B, K) (zeros for K = 1)."""
        if points.ndim != 3 or points.shape[-1] != 4:
            raise ValueError(f"FlowNet takes (B, N, 4) points (xyz, mask), got {tuple(points.shape)}")
        xyz, mask = points[..., :3], points[..., 3:]
        xyz1, f1 = self.sa1(xyz, mask)
        xyz2, f2 = self.sa2(xyz1, f1)
        g = self.global_mlp(torch.cat([xyz2, f2], dim=-1)).max(dim=1, keepdim=True).values  # (B, 1, C)
        f2 = self.fp3(xyz2, xyz.new_zeros(xyz.shape[0], 1, 3), f2, g)
        f1 = self.fp2(xyz1, xyz2, f1, f2)
        f0 = self.fp1(xyz, xyz1, torch.cat([mask, xyz], dim=-1), f1)
        b, n, k = xyz.shape[0], xyz.shape[1], self.config.modes
        out = self.head(f0).reshape(b, n, k, 6)
        low, high = self.config.log_std_range
        log_std = low + (high - low) * torch.sigmoid(out[..., 3:])
        logits = self.mode_head(g[:, 0]) if self.mode_head is not None else xyz.new_zeros(b, 1)
        return AFFORDANCE_THETA * out[..., :3], log_std, logits


def gaussian_nll(flow: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The paper's Gaussian negative log-likelihood per part point, averaged over the part points (``mask`` (B, N)
    bool): 0.5 |(f - f_hat) / sigma|^2 + sum(log sigma) + 1.5 log(2 pi), Sigma = diag(exp(2u))."""
    per_point = _point_nll(flow, log_std, target)
    weight = mask.to(per_point.dtype)
    return (per_point * weight).sum() / weight.sum().clamp(min=1.0)


def _point_nll(flow: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The Gaussian NLL of each point (the last axis dropped): 0.5 |(f - f_hat) / sigma|^2 + sum(log sigma)
    + 1.5 log(2 pi)."""
    z = (target - flow) * torch.exp(-log_std)
    return 0.5 * (z**2).sum(-1) + log_std.sum(-1) + 1.5 * math.log(2 * math.pi)


def mode_nll(flow: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, K) each mode's Gaussian NLL per part point, averaged over each sample's part points: flow, log_std
    (B, N, K, 3), target (B, N, 3), mask (B, N) bool."""
    per_point = _point_nll(flow, log_std, target[:, :, None])  # (B, N, K)
    weight = mask.to(per_point.dtype)[..., None]
    return (per_point * weight).sum(1) / weight.sum(1).clamp(min=1.0)


@dataclass(frozen=True)
class MixtureLoss:
    """How :func:`mixture_nll` shares a sample between the modes."""

    effective_points: float = 20.0
    """A mode's likelihood of a sample is its mean per-point likelihood to this power: the points of one rigid part
    share their errors (a hinge on the wrong edge is wrong at every point), so they count as this many independent
    observations, not hundreds. Larger: harder assignment of each sample to one mode."""
    spread: float = 0.05
    """Share of every sample's weight given evenly to all modes (a relaxed winner-takes-all): a mode no sample
    prefers still learns, so none dies at its random start."""
    weight_loss: float = 0.2
    """Weight of the mode probabilities' cross-entropy against the modes' posterior (which mode explains the
    sample) in the loss, per-point NLL units."""


def mixture_nll(flow: torch.Tensor, log_std: torch.Tensor, logits: torch.Tensor, target: torch.Tensor,
                mask: torch.Tensor, loss: MixtureLoss | None = None) -> torch.Tensor:  # fmt: skip
    """Scalar training loss of K flow hypotheses (flow, log_std (B, N, K, 3), logits (B, K)) against the true flow
    target (B, N, 3) on the part points mask (B, N) bool: an EM step of a mixture over whole-part hypotheses. Each
    sample's posterior over modes, r_k ~ pi_k exp(-n nll_k) (n: ``loss.effective_points``, held fixed), weights
    the modes' per-point NLL (plus ``loss.spread`` evenly), and the mode probabilities pi = softmax(logits) learn
    r by cross-entropy: where vision cannot tell, pi learns how often each motion is the one. K = 1 is the
    paper's Gaussian NLL (:func:`gaussian_nll`)."""
    loss = MixtureLoss() if loss is None else loss
    nll = mode_nll(flow, log_std, target, mask)  # (B, K)
    k = nll.shape[1]
    if k == 1:
        return nll.mean()
    log_pi = torch.log_softmax(logits, dim=-1)
    posterior = torch.softmax(log_pi - loss.effective_points * nll, dim=-1).detach()
    share = (1.0 - loss.spread) * posterior + loss.spread / k
    return (share * nll).sum(-1).mean() - loss.weight_loss * (posterior * log_pi).sum(-1).mean()


def likeliest(flow: torch.Tensor, log_std: torch.Tensor, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sample's likeliest mode of FlowNet's outputs: flow, log_std (B, N, K, 3), logits (B, K) -> flow,
    log_std (B, N, 3)."""
    pick = logits.argmax(-1)
    return select_mode(flow, pick), select_mode(log_std, pick)


def select_mode(x: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
    """x (B, N, K, C) at each sample's mode (B,) long -> (B, N, C)."""
    index = mode[:, None, None, None].expand(-1, x.shape[1], 1, x.shape[3])
    return x.gather(2, index)[:, :, 0]


def flow_cosine(flow: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean cosine similarity between predicted and true flow over the part points (a revolute part's points
    near the axis barely move; they count as much as the rest)."""
    cos = torch.nn.functional.cosine_similarity(flow, target, dim=-1, eps=1e-9)
    weight = mask.to(cos.dtype)
    return (cos * weight).sum() / weight.sum().clamp(min=1.0)


# ---------------------------------------------------------------------------------------------------- weights
WEIGHTS = Path(__file__).parent / "weights" / "flow.pt"
"""The weights trained by this project's own code (the command that reproduced them is stored inside)."""


@dataclass
class TrainedWeights:
    """What a weights file holds."""

    config: FlowNetConfig
    state: dict
    meta: dict = field(default_factory=dict)
    """How they were made: the exact command, data config, final metrics."""


def save_weights(path: Path, model: FlowNet, meta: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to(torch.float16) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    torch.save({"format": "ajar-flownet-1", "config": asdict(model.config), "state": state, "meta": meta}, path)


def load_weights(path: Path) -> TrainedWeights:
    """Read a weights file; a missing, corrupted or mismatched file raises ValueError naming it and what is wrong."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"flow network weights not found: {path} (train them: see pipeline/perception/flow_train.py)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 -- torch raises many kinds on a damaged file
        raise ValueError(f"{path} is not a readable weights file ({type(err).__name__}: {err})") from err
    if not isinstance(blob, dict) or blob.get("format") != "ajar-flownet-1":
        raise ValueError(f"{path} is not an Ajar flow-network weights file (format ajar-flownet-1)")
    try:
        saved = {"modes": 1, **blob["config"]}  # files from before the modes have one
        config = FlowNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})
        model = FlowNet(config)
        state = {k: v.float() if v.is_floating_point() else v for k, v in blob["state"].items()}
        model.load_state_dict(state)
    except (TypeError, KeyError, RuntimeError) as err:
        raise ValueError(f"{path} does not match the flow network ({type(err).__name__}: {err})") from err
    return TrainedWeights(config, state, blob.get("meta", {}))


PART_SHARE = 0.5
"""Of the network's input points, the share drawn on the part (the rest from the scene around it): a small part
(a drawer front 1.5 m away) would otherwise get a few dozen of 1024 points."""
PROUD_SHARE = 0.2
"""Of the part's points, the share drawn from the points that stand out of its front plane (the handle): a handle
is 0.6-2.5 % of a door's pixels, 3-13 of 512 random points -- too few to tell which edge it is on, the only cue to
a closed door's hinge side."""
PROUD_HEIGHT = 0.015
"""[m] a part point this far out of the part's plane (either side) counts as standing out."""


def proud_of_plane(points: np.ndarray, height: float = PROUD_HEIGHT) -> np.ndarray:
    """(M,) bool: the points (M, 3) [m], M >= 3, that lie more than ``height`` [m] from the plane of the bulk of them
    (pipeline.perception.prior.plane_normal, offset to the median point): a handle or knob on a panel. One-sided,
    toward the viewer, the click's handle finder (pipeline.perception.click) does the same."""
    return np.abs(height_over_front(points, plane_normal(points))) > height


def scene_points(
    points_world: np.ndarray, on_part: np.ndarray, rng: np.random.Generator, n: int = 1024,
    neighbourhood: float = 0.6, part_share: float = PART_SHARE, proud_share: float = PROUD_SHARE,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The network's input cut from a scene: ``n`` points (n, 3) [m] within ``neighbourhood`` [m] of the part's
    centroid (part, base, floor -- as sim.flow_data renders them), ``part_share`` of them drawn at random from the
    part and the rest from the scene around it (with repeats where there are too few). Of the part's points,
    ``proud_share`` are drawn from those standing out of its plane (:func:`proud_of_plane`, the handle) when it
    has any. ``on_part`` (M,) bool marks the part. Returns (points (n, 3), on_part (n,))."""
    points_world = np.asarray(points_world, dtype=np.float64)
    on_part = np.asarray(on_part, dtype=bool)
    if points_world.ndim != 2 or points_world.shape[1] != 3 or on_part.shape != (len(points_world),):
        raise ValueError(f"scene_points needs points (M, 3) and on_part (M,), got {points_world.shape}, "
                         f"{on_part.shape}")  # fmt: skip
    if not on_part.any():
        raise ValueError("scene_points needs at least one point on the part")
    if not 0.0 < part_share <= 1.0:
        raise ValueError(f"part_share must be in (0, 1], got {part_share}")
    if not 0.0 <= proud_share < 1.0:
        raise ValueError(f"proud_share must be in [0, 1), got {proud_share}")
    near = np.linalg.norm(points_world - points_world[on_part].mean(axis=0), axis=1) < neighbourhood
    part, rest = np.nonzero(on_part)[0], np.nonzero(near & ~on_part)[0]
    n_part = n if len(rest) == 0 else int(round(part_share * n))
    proud = part[proud_of_plane(points_world[part])] if len(part) >= 8 else part[:0]
    n_proud = int(round(proud_share * n_part)) if len(proud) else 0
    keep = np.concatenate([
        rng.choice(proud, n_proud, replace=len(proud) < n_proud) if n_proud else np.zeros(0, dtype=int),
        rng.choice(part, n_part - n_proud, replace=len(part) < n_part - n_proud),
        rng.choice(rest, n - n_part, replace=len(rest) < n - n_part) if n > n_part else np.zeros(0, dtype=int),
    ])  # fmt: skip
    keep = rng.permutation(keep)
    return points_world[keep], on_part[keep]


_PREDICTORS: dict[Path, tuple[tuple[int, int], FlowPredictor]] = {}
_PREDICTORS_LOCK = threading.Lock()


def cached_predictor(weights: Path = WEIGHTS) -> FlowPredictor:
    """The :class:`FlowPredictor` for the weights file ``weights``, loaded once and again only when the file
    changes (its modification time or size): a click need not re-read the weights, and a file damaged meanwhile
    is read -- and refused -- at the next click."""
    path = Path(weights).resolve()
    try:
        stat = path.stat()
    except OSError:
        return FlowPredictor(path)  # raises the loader's ValueError naming the file
    key = (stat.st_mtime_ns, stat.st_size)
    with _PREDICTORS_LOCK:
        cached = _PREDICTORS.get(path)
        if cached is not None and cached[0] == key:
            return cached[1]
    predictor = FlowPredictor(path)  # raises on a damaged file: nothing cached
    with _PREDICTORS_LOCK:
        _PREDICTORS[path] = (key, predictor)
    return predictor


class FlowPredictor:
    """The trained network on numpy arrays: ``predict(points_world, mask) -> (flow_world, std_world)``."""

    def __init__(self, weights: Path | TrainedWeights = WEIGHTS, threads: int | None = 1) -> None:
        """``threads``: torch's intra-op threads for the whole process (None: leave torch's setting). One by
        default: the network is small, and on this 2-core CPU two threads that share it with the simulator, the
        renderer or another process wait on each other -- a prediction took 313 ms with two threads against 40 ms
        with one, measured side by side under load."""
        w = weights if isinstance(weights, TrainedWeights) else load_weights(weights)
        self.meta = w.meta
        self.model = FlowNet(w.config)
        self.model.load_state_dict(w.state)
        self.model.eval()
        if threads is not None:
            torch.set_num_threads(threads)

    @property
    def modes(self) -> int:
        """K, the hypotheses the network gives (1: one Gaussian per point)."""
        return self.model.config.modes

    def predict(self, points_world: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flow (N, 3) [m] and its std (N, 3) [m] for points (N, 3) [m] (world frame, z up) with ``mask`` (N,)
        bool marking the articulated part (at least one point). Base points get a prediction too; use the part's.
        With several modes: the likeliest mode's flow, its std widened to cover the rivals
        (:meth:`FlowModes.about_likeliest`)."""
        return self.predict_modes(points_world, mask).about_likeliest()

    def predict_modes(self, points_world: np.ndarray, mask: np.ndarray) -> FlowModes:
        """Every hypothesis of the network (:class:`FlowModes`, K of them, likeliest first) for points (N, 3) [m]
        (world frame, z up) with ``mask`` (N,) bool marking the articulated part (at least one point)."""
        points_world = np.asarray(points_world, dtype=np.float64)
        mask = np.asarray(mask, dtype=bool)
        if points_world.ndim != 2 or points_world.shape[1] != 3 or len(points_world) < 8:
            raise ValueError(f"points_world must be (N >= 8, 3), got {points_world.shape}")
        if mask.shape != (len(points_world),) or not mask.any():
            raise ValueError(f"mask must be (N,) bool with at least one part point, got {mask.shape}")
        if not np.isfinite(points_world).all():
            raise ValueError("points_world has non-finite entries")
        centre = points_world[mask].mean(axis=0)
        x = np.concatenate([points_world - centre, mask[:, None]], axis=1).astype(np.float32)
        with torch.inference_mode():
            flow, log_std, logits = self.model(torch.from_numpy(x)[None])
        weight = torch.softmax(logits[0], dim=-1).numpy().astype(np.float64)
        order = np.argsort(-weight, kind="stable")
        flow = flow[0].numpy().astype(np.float64).transpose(1, 0, 2)[order]
        std = np.exp(log_std[0].numpy().astype(np.float64)).transpose(1, 0, 2)[order]
        return FlowModes(flow, std, weight[order])


@dataclass(frozen=True)
class FlowModes:
    """K hypotheses of a part's motion on the same N points, likeliest first: a flow field each with its per-point
    std, and a probability each (summing to 1)."""

    flow: np.ndarray
    """(K, N, 3) [m] each mode's flow (displacement for AFFORDANCE_THETA of the opening twist), world frame."""
    std: np.ndarray
    """(K, N, 3) [m] each mode's std per world axis, > 0."""
    weight: np.ndarray
    """(K,) each mode's probability, descending."""

    def __post_init__(self) -> None:
        k = len(self.weight)
        shape = self.flow.shape
        if self.flow.ndim != 3 or shape[0] != k or shape[2] != 3 or self.std.shape != shape:
            raise ValueError(f"FlowModes needs flow and std (K, N, 3) with K = {k} weights; got {self.flow.shape}, "
                             f"{self.std.shape}")  # fmt: skip
        if k == 0 or abs(float(np.sum(self.weight)) - 1.0) > 1e-6 or np.any(np.diff(self.weight) > 1e-12):
            raise ValueError(f"FlowModes' weights must be probabilities summing to 1, descending; got {self.weight}")

    def rivals(self, min_weight: float) -> list[int]:
        """The modes other than the likeliest at least ``min_weight`` likely, by index."""
        return [k for k in range(1, len(self.weight)) if self.weight[k] >= min_weight]

    def about_likeliest(self) -> tuple[np.ndarray, np.ndarray]:
        """One Gaussian per point for the estimator: the likeliest mode's flow (N, 3) [m], and a std (N, 3) [m] of
        the mixture's spread about it, sqrt(sum_k w_k (std_k^2 + (flow_k - flow_0)^2)) -- the flow of one motion
        (not an average of a hinge and a slide, which no part makes), as unsure as the rivals make it."""
        spread = self.std**2 + (self.flow - self.flow[0]) ** 2
        return self.flow[0].copy(), np.sqrt(np.einsum("k,knc->nc", self.weight, spread))
