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


@pytest.mark.slow
def test_bench_open_cabinet_on_ray_has_the_local_pools_figures():
    """One trial on each cabinet door, on two local processes and on a two-worker local Ray cluster: the same rows
    and figures, to the last bit. (Before the IK ran proxsuite's portable build (pipeline.control.qp) a trial was
    not bit-reproducible across processes, and this test compared to 5 %: door 1's largest force was 26.67 N on the
    process pool and 28.59 N on Ray in one run.)"""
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
    assert results["local"] == results[None]
    assert results[None][1]["trials"] == 4 and results[None][1]["cabinet_success_rate"] == 1.0
