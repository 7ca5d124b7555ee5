"""sim.pool: a sweep on a local Ray cluster gives the same results as on the local process pool."""

from __future__ import annotations

import os

import pytest

from sim.pool import worker_pool


def test_a_local_ray_cluster_maps_like_the_process_pool(tmp_path, monkeypatch):
    """Results in input order (map, imap), all of them (imap_unordered), and relative paths resolved where the
    driver works. (The tasks are library functions: a Ray worker imports the project, not the test modules.)"""
    monkeypatch.chdir(tmp_path)
    names = [f"part{k}.npz" for k in range(7)]
    with worker_pool(2, None) as local:
        expected = local.map(os.path.abspath, names)
        assert (local.engine, local.ray_workers) == ("process", 0)
    assert expected == [str(tmp_path / n) for n in names]
    with worker_pool(2, "local") as ray:
        assert (ray.engine, ray.workers, ray.ray_workers) == ("ray", 2, 2)
        assert ray.map(os.path.abspath, names) == expected
        assert list(ray.imap(abs, [-3, 1, -2])) == [3, 1, 2]
        assert sorted(ray.imap_unordered(abs, [-2, 4, -9])) == [2, 4, 9]


def test_a_bad_worker_count_is_a_clear_error():
    with pytest.raises(ValueError, match="workers must be >= 1"), worker_pool(0, None):
        pass
    with pytest.raises(ValueError, match="workers must be >= 1"), worker_pool(-1, "local"):
        pass


def _same_within_rerun_spread(a, b, path="") -> None:
    """Equal up to the spread of one trial rerun in a fresh process: decisions (success, joint type, counts, the
    reason's kind) exactly, measured floats to 5 % or 0.05. A trial is not bit-reproducible across processes:
    recorded twice, door 0 seed 0's commanded joints differ by 1e-14 from the approach on (the IK's floating-point
    sums, not traced further), and contact amplifies that to axis errors of 0.3639-0.3647 deg and largest forces
    of 23.800-23.802 N over three runs. The graph marginal's figures (marginal_*) are left out: its z sits near
    its 3-sigma threshold, so its coverage flags flip between reruns. A largest force (a contact peak) is held to 15 %:
    door 1's was 26.67 N on the process pool and 28.59 N on Ray in one run of this test (7 %)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            if not key.startswith("marginal_"):
                _same_within_rerun_spread(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_within_rerun_spread(x, y, f"{path}[{k}]")
    elif isinstance(a, str):
        assert a.split(";")[0].split(":")[0] == b.split(";")[0].split(":")[0], (path, a, b)
    elif isinstance(a, bool) or isinstance(a, int) or a is None:
        assert a == b, (path, a, b)
    elif path.rsplit(".", 1)[-1] in ("max_force", "max_force_n"):
        assert a == pytest.approx(b, rel=0.15), (path, a, b)
    else:
        assert a == pytest.approx(b, rel=0.05, abs=0.05), (path, a, b)


@pytest.mark.slow
def test_bench_open_cabinet_on_ray_has_the_local_pools_figures():
    """One trial on each cabinet door, on two local processes and on a two-worker local Ray cluster: the same rows
    and figures (to a trial's rerun spread)."""
    from bench.open_cabinet import figures, sweep
    from sim.trial import TrialConfig

    config = TrialConfig(runs_dir=None)
    results = {}
    for engine in (None, "local"):
        with worker_pool(2, engine) as pool:
            rows, skipped = sweep(1, 0, config, pool)
        for row in rows:
            row.pop("wall_s")  # the only field that depends on the machine's load
        results[engine] = (rows, figures(rows, skipped, config.prior))
    _same_within_rerun_spread(results["local"], results[None])
    assert results[None][1]["trials"] == 4 and results[None][1]["cabinet_success_rate"] == 1.0
