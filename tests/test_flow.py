"""The articulation-flow network: sampling and grouping, the paper's likelihood, weights files, and that it learns."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.estimation.factors import AFFORDANCE_THETA
from pipeline.perception.flow import (
    FlowNet,
    FlowNetConfig,
    FlowPredictor,
    cached_predictor,
    farthest_point_sample,
    flow_cosine,
    gaussian_nll,
    likeliest,
    load_weights,
    mixture_nll,
    mode_nll,
    proud_of_plane,
    save_weights,
    scene_points,
)

SMALL = FlowNetConfig(sa1_centroids=32, sa2_centroids=8, fp_channels=32, global_mlp=(64, 64))


def test_farthest_point_sampling_spreads_over_the_cloud():
    rng = np.random.default_rng(0)
    cluster = rng.normal(0.0, 0.01, (200, 3))
    outliers = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]])
    xyz = torch.tensor(np.vstack([cluster, outliers]), dtype=torch.float32)[None]
    chosen = set(farthest_point_sample(xyz, 4)[0].tolist())
    assert {200, 201, 202} <= chosen, "the three far points are among the first four picked"


def test_one_cloud_samples_in_numpy_as_a_batch_does_in_torch():
    rng = np.random.default_rng(1)
    clouds = torch.tensor(rng.normal(0.0, 0.3, (3, 500, 3)), dtype=torch.float32)
    batch = farthest_point_sample(clouds, 64)  # torch (B > 1)
    for k in range(3):
        assert torch.equal(farthest_point_sample(clouds[k : k + 1], 64)[0], batch[k])  # numpy (B = 1)


def test_the_cached_predictor_reads_the_weights_again_only_when_they_change(tmp_path):
    path = tmp_path / "flow.pt"
    save_weights(path, FlowNet(SMALL), {"command": "first"})
    first = cached_predictor(path)
    assert cached_predictor(path) is first
    save_weights(path.with_suffix(".new"), FlowNet(SMALL), {"command": "second, a longer command line"})
    path.with_suffix(".new").replace(path)
    second = cached_predictor(path)
    assert second is not first and second.meta["command"].startswith("second")
    path.write_bytes(path.read_bytes()[:1000])  # damaged while the app runs: refused at the next use
    with pytest.raises(ValueError, match="flow.pt"):
        cached_predictor(path)
    with pytest.raises(ValueError, match="not found"):
        cached_predictor(tmp_path / "missing.pt")


def test_the_likelihood_is_the_gaussian_one():
    flow = torch.zeros(1, 2, 3)
    target = torch.tensor([[[0.01, 0.0, 0.0], [5.0, 5.0, 5.0]]])
    log_std = torch.full((1, 2, 3), math.log(0.02))
    mask = torch.tensor([[True, False]])  # the second point is base: not counted
    expected = 0.5 * (0.01 / 0.02) ** 2 + 3 * math.log(0.02) + 1.5 * math.log(2 * math.pi)
    assert float(gaussian_nll(flow, log_std, target, mask)) == pytest.approx(expected, rel=1e-5)
    assert float(flow_cosine(target, target, mask)) == pytest.approx(1.0)


def test_the_network_is_equivariant_to_the_order_of_the_points():
    torch.manual_seed(0)
    model = FlowNet(SMALL).eval()
    x = torch.randn(1, 300, 4) * 0.2
    x[..., 3] = (x[..., 0] > 0).float()
    permutation = torch.randperm(300)
    with torch.no_grad():
        flow, log_std, logits = model(x)
        flow_p, log_std_p, logits_p = model(x[:, permutation])
    k = SMALL.modes
    assert flow.shape == (1, 300, k, 3) and log_std.shape == (1, 300, k, 3) and logits.shape == (1, k)
    assert torch.allclose(logits, logits_p, atol=1e-5)
    low, high = SMALL.log_std_range
    assert float(log_std.min()) >= low and float(log_std.max()) <= high
    assert torch.allclose(flow[:, permutation], flow_p, atol=1e-5)
    assert torch.allclose(log_std[:, permutation], log_std_p, atol=1e-5)
    with pytest.raises(ValueError, match=r"\(B, N, 4\)"):
        model(torch.zeros(1, 10, 3))


def test_weights_round_trip_and_bad_files_name_themselves(tmp_path):
    torch.manual_seed(0)
    model = FlowNet(SMALL)
    path = tmp_path / "flow.pt"
    save_weights(path, model, {"command": "test"})
    predictor = FlowPredictor(path)
    assert predictor.meta["command"] == "test"
    rng = np.random.default_rng(0)
    points = rng.normal(0.0, 0.2, (200, 3))
    mask = points[:, 0] > 0
    flow, std = predictor.predict(points, mask)
    assert flow.shape == (200, 3) and std.shape == (200, 3) and np.all(std > 0)
    with pytest.raises(ValueError, match="at least one part point"):
        predictor.predict(points, np.zeros(200, bool))
    with pytest.raises(ValueError, match="non-finite"):
        predictor.predict(np.full((200, 3), np.nan), mask)
    corrupted = tmp_path / "corrupted.pt"
    corrupted.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="corrupted.pt"):
        load_weights(corrupted)
    foreign = tmp_path / "foreign.pt"
    torch.save({"something": 1}, foreign)
    with pytest.raises(ValueError, match="foreign.pt is not an Ajar"):
        load_weights(foreign)
    with pytest.raises(ValueError, match="not found"):
        load_weights(tmp_path / "missing.pt")
    mismatched = tmp_path / "mismatched.pt"
    blob = torch.load(path, weights_only=True)
    blob["config"]["fp_channels"] = 48  # the shapes in the state no longer fit
    torch.save(blob, mismatched)
    with pytest.raises(ValueError, match="does not match"):
        load_weights(mismatched)


def test_the_scene_cut_draws_a_share_of_the_part_from_its_handle():
    """A handle of 1 % of a tilted panel's points gets PROUD_SHARE of the part's points in the cut (the hinge-side
    cue); a flat panel has no point standing out and is drawn uniformly."""
    rng = np.random.default_rng(1)
    u, v = rng.uniform(-0.3, 0.3, 20000), rng.uniform(-0.4, 0.4, 20000)
    height = np.zeros(20000)
    handle = (np.abs(u - 0.24) < 0.012) & (np.abs(v) < 0.06)  # a bar near one edge, 3 cm proud
    height[handle] = rng.uniform(0.02, 0.03, handle.sum())
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]  # the panel at any orientation
    part = np.column_stack([u, v, height]) @ R.T + [0.5, 0.2, 0.8]
    assert 0.005 < handle.mean() < 0.02
    assert np.array_equal(proud_of_plane(part), handle)
    on_part = np.ones(20000, bool)
    points, mask = scene_points(part, on_part, rng, n=1000)
    drawn_on_handle = np.isin(points, part[handle]).all(axis=1)
    assert 0.2 <= drawn_on_handle.mean() < 0.25  # 20 % on purpose, plus the random draws that land there
    flat = part.copy()
    flat[handle] = np.column_stack([u, v, np.zeros(20000)])[handle] @ R.T + [0.5, 0.2, 0.8]
    assert not proud_of_plane(flat).any()
    with pytest.raises(ValueError, match="proud_share"):
        scene_points(part, on_part, rng, proud_share=1.0)


def test_the_scene_cut_draws_half_its_points_on_the_part():
    """A small part among many scene points still gets its share (with repeats); scene points beyond the
    neighbourhood are left out; a part alone fills the whole cut; bad input is refused."""
    rng = np.random.default_rng(0)
    scene = np.column_stack([rng.uniform(-2, 2, 5000), rng.uniform(-2, 2, 5000), rng.uniform(0, 1, 5000)])
    on_part = np.zeros(5000, bool)
    on_part[:40] = True
    scene[:40] = rng.normal(0.0, 0.05, (40, 3))
    points, mask = scene_points(scene, on_part, rng, n=1024, neighbourhood=0.6)
    assert points.shape == (1024, 3) and mask.sum() == 512
    assert np.all(np.linalg.norm(points - scene[:40].mean(0), axis=1) < 0.6)
    assert len(np.unique(points[mask], axis=0)) == 40
    alone, mask = scene_points(scene[:40], on_part[:40], rng, n=256)
    assert mask.all() and alone.shape == (256, 3)
    with pytest.raises(ValueError, match="at least one point"):
        scene_points(scene, np.zeros(5000, bool), rng)
    with pytest.raises(ValueError, match="part_share"):
        scene_points(scene, on_part, rng, part_share=0.0)


def test_the_trainers_write_their_curves_into_the_repositorys_bench_results():
    from pipeline.perception import flow_train, segment_train

    repo = Path(__file__).resolve().parents[1]
    assert flow_train.RESULTS == repo / "bench" / "results" == segment_train.Args().results
    assert flow_train.Args().results == repo / "bench" / "results"


def _tiny_flow_data(directory: Path, rng: np.random.Generator, family_names: list[str] | None = None) -> Path:
    """A rendered-like dataset of 6 samples a split (a rotation's flow on the points with y > 0)."""
    directory.mkdir()
    names = {} if family_names is None else {"family_names": np.array(family_names)}
    for split in ("train", "val", "test_seen", "test_unseen"):
        points = rng.normal(0.0, 0.2, (6, 128, 3)).astype(np.float32)
        mask = points[..., 1] > 0.0
        flow = np.where(mask[..., None], 0.05 * np.stack([-points[..., 1], points[..., 0], 0 * points[..., 0]], -1), 0)
        family = np.arange(6, dtype=np.int16) % max(1, len(family_names or []))
        np.savez(directory / f"{split}.npz", points=points, mask=mask, flow=flow.astype(np.float32), family=family,
                 **names)  # fmt: skip
    return directory


def test_the_trainer_keeps_the_step_with_the_lowest_validation_nll(tmp_path):
    """pipeline.perception.flow_train on a tiny rendered-like dataset: the weights it writes are those of the
    evaluation with the lowest validation NLL, their metadata says which step, and the curves are written where
    asked."""
    from pipeline.perception import flow_train

    data = _tiny_flow_data(tmp_path / "data", np.random.default_rng(1))
    args = flow_train.Args(data=data, out=tmp_path / "w.pt", results=tmp_path / "results", max_steps=12,
                           eval_every=2, batch=3, network=SMALL)  # fmt: skip
    best = flow_train.main(args)
    history = __import__("json").loads((tmp_path / "results" / "flow_training.json").read_text())["history"]
    k = int(np.argmin(history["val_nll"]))
    meta = load_weights(tmp_path / "w.pt").meta
    assert meta["steps"] == history["step"][k] and meta["steps_run"] == 12
    assert best["val_nll"] == min(history["val_nll"])
    assert (tmp_path / "results" / "flow_training.png").exists()


def test_a_fine_tune_starts_from_its_weights_and_joins_the_extra_data(tmp_path):
    """--init starts from the weights (at a zero learning rate they come out unchanged) whatever --network says,
    and the weights then tell how the ones they started from were made; --extra-data joins its families to the
    base's by name."""
    from pipeline.perception import flow_train

    rng = np.random.default_rng(2)
    base = _tiny_flow_data(tmp_path / "base", rng, ["cupboard", "drawer"])
    extra = _tiny_flow_data(tmp_path / "extra", rng, ["drawer", flow_train.LOOKALIKE])
    both = flow_train.joined([flow_train.load_split(base / "train.npz"), flow_train.load_split(extra / "train.npz")])
    assert list(both["family_names"]) == sorted(["cupboard", "drawer", flow_train.LOOKALIKE])
    named = [str(both["family_names"][f]) for f in both["family"]]
    assert named == ["cupboard", "drawer"] * 3 + ["drawer", flow_train.LOOKALIKE] * 3
    common = dict(data=base, results=tmp_path / "results", max_steps=4, eval_every=2, batch=3)
    flow_train.main(flow_train.Args(out=tmp_path / "first.pt", network=SMALL, **common))
    flow_train.main(flow_train.Args(out=tmp_path / "tuned.pt", init=tmp_path / "first.pt", extra_data=(extra,),
                                    extra_repeat=2, lr=0.0, **common))  # fmt: skip
    first, tuned = load_weights(tmp_path / "first.pt"), load_weights(tmp_path / "tuned.pt")
    assert tuned.config == first.config == SMALL
    assert all(torch.equal(first.state[k], tuned.state[k]) for k in first.state)
    assert tuned.meta["init"]["steps_run"] == 4


def test_the_network_learns_a_hinge_from_points():
    """Doors hinged on their left edge, random sizes: after a short training the predicted flow on an unseen
    door points along the true tangent."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    def door(width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # a panel in the y-z plane (front facing -x), hinge along z at y = -width / 2; base points behind it
        panel = np.column_stack([np.zeros(300), rng.uniform(-width / 2, width / 2, 300), rng.uniform(-0.3, 0.3, 300)])
        base = np.column_stack(
            [rng.uniform(0.02, 0.4, 200), rng.uniform(-0.4, 0.4, 200), rng.uniform(-0.35, 0.35, 200)]
        )
        points = np.vstack([panel, base])
        mask = np.r_[np.ones(300, bool), np.zeros(200, bool)]
        r = points[:, 1] + width / 2  # distance from the hinge
        flow = np.zeros_like(points)
        flow[mask, 0] = -0.05 * r[mask]  # opening swings the free edge toward -x
        points = points - points[mask].mean(0)
        return np.column_stack([points, mask]).astype(np.float32), flow.astype(np.float32), mask

    model = FlowNet(SMALL)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        batch = [door(rng.uniform(0.3, 0.6)) for _ in range(8)]
        x = torch.from_numpy(np.stack([b[0] for b in batch]))
        target = torch.from_numpy(np.stack([b[1] for b in batch]))
        loss = mixture_nll(*model(x), target, x[..., 3] > 0.5)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    x, target, mask = door(0.45)
    with torch.no_grad():
        flow, _ = likeliest(*model(torch.from_numpy(x)[None]))
    cosine = float(flow_cosine(flow, torch.from_numpy(target)[None], torch.from_numpy(mask)[None]))
    assert cosine > 0.9, cosine


@pytest.mark.slow
def test_the_committed_weights_predict_the_flow_of_objects_they_never_saw():
    """The weights in pipeline/perception/weights/flow.pt (trained by pipeline.perception.flow_train) on fresh
    instances of a seen family and on a family held out of training: the predicted flow points along the true flow
    on average, and where it is off its std says so (the z-score RMS, error over std, stays near or below 1: the
    weights hedge rather than be confidently wrong)."""
    from pipeline.perception.flow import WEIGHTS
    from sim import objects
    from sim.flow_data import FlowDataConfig, render_views

    assert WEIGHTS.stat().st_size < 10e6
    predictor = FlowPredictor()
    assert "flow_train" in predictor.meta["command"]
    rng = np.random.default_rng(1)
    config = FlowDataConfig(views_per_object=4)
    # 3 instances x 4 views each; measured cosine means 0.62 / 0.59 / 0.44, z-rms medians 0.41 / 0.56 / 0.72
    for family, first_seed, cosine_min, z_max in [
        ("drawer", 90_001, 0.5, 1.0),
        ("cupboard", 90_002, 0.45, 1.0),
        ("microwave", 90_003, 0.3, 1.5),
    ]:
        cosines, z_rms = [], []
        for seed in (first_seed, first_seed + 10, first_seed + 20):
            for points, mask, flow in render_views(objects.random_object(seed, family), config, rng):
                predicted, std = predictor.predict(points, mask)
                assert np.all(std > 0)
                cos = np.sum(predicted[mask] * flow[mask], axis=1) / (
                    np.linalg.norm(predicted[mask], axis=1) * np.linalg.norm(flow[mask], axis=1) + 1e-12
                )
                cosines.append(float(np.mean(cos)))
                z_rms.append(float(np.sqrt(np.mean(((predicted[mask] - flow[mask]) / std[mask]) ** 2))))
        assert np.mean(cosines) > cosine_min, (family, cosines)
        assert np.median(z_rms) < z_max, (family, z_rms)


@pytest.mark.slow
def test_a_click_can_take_its_prior_from_the_network():
    from pipeline.perception.click import ClickConfig, interpret_click
    from pipeline.robot_interface import backproject
    from sim.segmentation import click_pixel, robot_mask
    from sim.trial import emulated_click
    from sim.world import World

    world = World()
    frame = world.read_camera()
    rng = np.random.default_rng(0)
    uv = click_pixel(frame, emulated_click(world, 2, rng))
    clicked = interpret_click(frame, uv, rng, ClickConfig(prior="network"), exclude=robot_mask(world, frame))
    prior = clicked.prior
    # the network sees 1024 points of the scene around the part; the prior is the ones on the part
    assert 20 <= len(prior.points_world) <= 500 and np.all(prior.std_world > 0)
    # the prior lies on the clicked part and predicts motion (its direction is the estimator's to weigh)
    assert np.linalg.norm(prior.points_world - clicked.points_world.mean(axis=0), axis=1).max() < 0.5
    assert np.linalg.norm(prior.flow_world, axis=1).mean() > 1e-3
    assert prior.std_world.min() >= ClickConfig().network_min_std  # the floor one prediction's weight is held to
    with pytest.raises(ValueError, match="unknown prior 'magic'; known: .*'heuristic'.*'network'"):
        interpret_click(frame, uv, rng, ClickConfig(prior="magic"), exclude=robot_mask(world, frame))
    # the ground-truth-mask ablation builds the same kind of prior on the simulator's mask of the part
    from sim.segmentation import part_mask
    from sim.trial import camera_prior

    truth, normal, _ = camera_prior(world, 2, rng, emulated_click(world, 2, rng), 300, "ground_truth", "network")
    assert len(truth.points_world) == 300 and truth.std_world.min() >= ClickConfig().network_min_std
    on_part = backproject(frame, part_mask(world, frame, 2))
    nearest = np.min(np.linalg.norm(truth.points_world[:, None] - on_part[None], axis=2), axis=1)
    assert nearest.max() < 1e-6 and abs(normal[0]) > 0.9  # every prior point is a pixel of the part


def test_mirroring_a_hinged_door_gives_the_flow_of_the_mirrored_hinge():
    """augment(mirror=1): a door hinged at x = -0.3 about +z becomes one hinged at x = +0.3 about -z -- its flow is
    that joint's flow, not just reflected arrows -- and every sample is mirrored."""
    from pipeline.perception.flow_train import augment

    rng = np.random.default_rng(0)
    door = np.column_stack([rng.uniform(-0.3, 0.3, 200), np.zeros(200), rng.uniform(0, 0.8, 200)])

    def hinge_flow(points, hinge_x, axis_z):
        r = points - [hinge_x, 0.0, 0.0]
        return AFFORDANCE_THETA * np.cross([0.0, 0.0, axis_z], r)  # first order, exact enough for the check

    x = np.concatenate([door, np.ones((200, 1))], axis=1)[None].repeat(3, 0).astype(np.float32)
    flow = hinge_flow(door, -0.3, 1.0)[None].repeat(3, 0).astype(np.float32)
    x2, flow2 = augment(x, flow, rng, rotate_deg=0.0, jitter=0.0, mirror=1.0)
    for b in range(3):
        np.testing.assert_allclose(x2[b, :, 0], -x[b, :, 0], atol=1e-6)
        np.testing.assert_allclose(flow2[b], hinge_flow(x2[b, :, :3], 0.3, -1.0), atol=1e-6)
    kept, _ = augment(x, flow, rng, rotate_deg=0.0, jitter=0.0, mirror=0.0)
    np.testing.assert_allclose(kept, x)


def test_the_data_holds_out_a_whole_source_and_never_trains_on_the_benchmarks_objects():
    """sim.flow_data's split plan (no rendering): the held-out outside source (PartNet-Mobility) only in the unseen
    test, the benchmarks' scene-synthesizer seed only in the seen test, the other seeds' objects trained on (every
    tenth seed validating), the MJCF furniture trained on once, look-alike cabinets split by instance, and every
    job with its own random stream."""
    from types import SimpleNamespace

    from sim.flow_data import FlowDataConfig, _jobs

    def outside(source, name):
        part = SimpleNamespace(joint=f"{name}_joint", closed=0.0)
        return SimpleNamespace(source=source, name=name, path=f"/x/{name}.urdf", parts=(part,))

    config = FlowDataConfig(objects_per_family=10, lookalike_objects=30, outside_train_seeds=tuple(range(1, 21)))
    test_set = [outside("scene-synthesizer", f"ssynth_base_cabinet_{k:02d}") for k in range(10)]
    test_set += [outside("gymnasium-robotics kitchen", "kitchen_microwave"), outside("partnet-mobility", "p_7")]
    jobs = _jobs(config, test_set)
    by_split = {split: [j for j in jobs if j.split == split] for split in ("train", "val", "test_seen", "test_unseen")}
    assert {j.family for j in by_split["test_unseen"]} == {"partnet-mobility: p"}
    seen_outside = {j.family for j in by_split["test_seen"] if j.kind == "outside"}
    assert seen_outside == {"scene-synthesizer: ssynth_base_cabinet"}
    seeds = [j for j in jobs if j.kind == "outside-seed"]
    assert sorted(j.synth_seed for j in seeds) == list(range(1, 21))  # never seed 0, the benchmarks'
    assert {j.synth_seed for j in seeds if j.split == "val"} == {10, 20}
    assert [j.split for j in jobs if "kitchen" in j.family] == ["train"]  # the same file, rendered once
    lookalike = [j for j in jobs if j.kind == "lookalike"]
    assert {j.split for j in lookalike} == {"train", "val", "test_seen"}
    assert len({(j.kind, j.seed) for j in jobs}) == len(jobs) and len({j.name for j in jobs}) == len(jobs)
    with pytest.raises(ValueError, match="benchmarks' seed 0"):
        _jobs(FlowDataConfig(outside_train_seeds=(0, 1)), test_set)
    from pipeline.perception.flow_train import LOOKALIKE
    from sim.objects import LOOKALIKE as SIM_LOOKALIKE

    assert LOOKALIKE == SIM_LOOKALIKE  # the trainer finds the look-alike doors by the family the data gives them


def test_the_mixture_loss_trains_the_mode_nearest_the_truth_and_its_weight():
    """mixture_nll on fixed outputs: the gradient reaches the flow of the mode that explains the sample (and, by the
    spread, a little of the other), and the weights move toward that mode; one mode is the Gaussian NLL."""
    target = torch.zeros(1, 4, 3)
    target[..., 0] = 0.03
    mask = torch.ones(1, 4, dtype=torch.bool)
    flow = torch.zeros(1, 4, 2, 3)
    flow[:, :, 0, 0] = 0.03  # mode 0 right, mode 1 wrong
    flow[:, :, 1, 0] = -0.03
    flow.requires_grad_(True)
    log_std = torch.full((1, 4, 2, 3), math.log(0.01))
    logits = torch.zeros(1, 2, requires_grad=True)
    mixture_nll(flow, log_std, logits, target, mask).backward()
    assert float(flow.grad[:, :, 1].abs().sum()) > 0  # the spread keeps the wrong mode learning ...
    assert float(logits.grad[0, 0]) < 0 < float(logits.grad[0, 1])  # descent raises mode 0's weight
    nll = mode_nll(flow.detach(), log_std, target, mask)
    assert float(nll[0, 0]) < float(nll[0, 1])
    one = mixture_nll(flow.detach()[:, :, :1], log_std[:, :, :1], torch.zeros(1, 1), target, mask)
    assert float(one) == pytest.approx(float(gaussian_nll(flow.detach()[:, :, 0], log_std[:, :, 0], target, mask)))


def test_where_nothing_tells_the_hinge_side_the_mixture_holds_both_hinges():
    """mixture_nll fitting free outputs (no network: what the loss does to whatever predicts them) to doors hinged
    on their left or right edge at random, with nothing in the input to tell which: one mode becomes each hinge,
    each weighted about a half -- where one Gaussian could only fit the average, which no door does."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    y = torch.linspace(-0.25, 0.25, 50)

    def door(side: float) -> torch.Tensor:  # (50, 3): the free edge swings toward -x, faster away from the hinge
        flow = torch.zeros(50, 3)
        flow[:, 0] = -0.05 * (side * y + 0.25)
        return flow

    left, right = door(1.0), door(-1.0)
    flow = (0.01 * torch.randn(1, 50, 2, 3)).requires_grad_(True)
    log_std = torch.full((1, 50, 2, 3), math.log(0.01), requires_grad=True)
    logits = torch.zeros(1, 2, requires_grad=True)
    optimiser = torch.optim.Adam([flow, log_std, logits], lr=3e-3)
    mask = torch.ones(8, 50, dtype=torch.bool)
    for _ in range(600):
        target = torch.stack([left if rng.random() < 0.5 else right for _ in range(8)])
        loss = mixture_nll(flow.expand(8, -1, -1, -1), log_std.expand(8, -1, -1, -1), logits.expand(8, -1), target,
                           mask)  # fmt: skip
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    error = [[float((flow[0, :, k] - t).norm() / t.norm()) for t in (left, right)] for k in range(2)]
    best_left, best_right = int(np.argmin([e[0] for e in error])), int(np.argmin([e[1] for e in error]))
    assert best_left != best_right, error
    assert error[best_left][0] < 0.1 and error[best_right][1] < 0.1, error
    weight = torch.softmax(logits[0], -1).detach().numpy()
    assert np.all(np.abs(weight - 0.5) < 0.15), weight
    one = (0.01 * torch.randn(1, 50, 1, 3)).requires_grad_(True)  # one mode can only fit the average
    optimiser = torch.optim.Adam([one], lr=3e-3)
    for _ in range(600):
        target = torch.stack([left if rng.random() < 0.5 else right for _ in range(8)])
        loss = mixture_nll(one.expand(8, -1, -1, -1), torch.full((8, 50, 1, 3), math.log(0.01)), torch.zeros(8, 1),
                           target, mask)  # fmt: skip
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert min(float((one[0, :, 0] - t).norm() / t.norm()) for t in (left, right)) > 0.3


def test_the_prior_centres_on_the_likeliest_mode_and_keeps_the_likely_rivals():
    """FlowModes.about_likeliest: the likeliest mode's flow with the mixture's spread about it as std (a rival 2 cm
    away at weight 0.3 widens a 1 cm std to sqrt(0.01^2 + 0.3 * 0.02^2)); network_prior hands the estimator that,
    on the part's points, with the modes at least RIVAL_MIN_WEIGHT likely as rivals; bad modes are refused."""
    from pipeline.perception.flow import FlowModes
    from pipeline.perception.prior import RIVAL_MIN_WEIGHT, network_prior

    n = 6
    flow = np.zeros((3, n, 3))
    flow[1, :, 0] = 0.02
    flow[2, :, 1] = 0.5
    weight = np.array([0.68, 0.3, 0.02])
    modes = FlowModes(flow, np.full((3, n, 3), 0.01), weight)
    mean, std = modes.about_likeliest()
    assert np.array_equal(mean, flow[0])
    expected_x = np.sqrt(0.01**2 + 0.3 * 0.02**2 + 0.02 * 0.0)
    expected_y = np.sqrt(0.01**2 + 0.02 * 0.5**2)
    np.testing.assert_allclose(std[:, 0], expected_x, rtol=1e-9)
    np.testing.assert_allclose(std[:, 1], expected_y, rtol=1e-9)

    class Fake:
        def predict_modes(self, points, mask):
            return modes

    points = np.random.default_rng(0).normal(size=(n, 3))
    on_part = np.array([True, True, False, True, False, True])
    prior = network_prior(Fake(), points, on_part)
    assert len(prior.points_world) == 4 and np.array_equal(prior.points_world, points[on_part])
    assert 0.02 < RIVAL_MIN_WEIGHT < 0.3
    assert prior.rival_flows_world.shape == (1, 4, 3) and np.allclose(prior.rival_flows_world[0], flow[1, on_part])
    np.testing.assert_allclose(prior.weights, [0.68, 0.3])
    sub = prior.subsample(2, np.random.default_rng(1))
    assert sub.rival_flows_world.shape == (1, 2, 3)
    with pytest.raises(ValueError, match="descending"):
        FlowModes(flow, np.full((3, n, 3), 0.01), weight[::-1].copy())
    with pytest.raises(ValueError, match="K, N, 3"):
        FlowModes(flow[:, :, :2], np.full((3, n, 2), 0.01), weight)
