"""Worker pools for sweeps over simulations: a local process pool, or a Ray cluster through the same calls.

The benches (``bench.open_cabinet``, ``bench.open_external``) and the flow data renderer (``sim.flow_data``) hand
their trials to :func:`worker_pool` and call ``map`` / ``imap`` / ``imap_unordered`` on what it yields, whichever
engine runs them: with ``ray=None`` a ``multiprocessing`` pool of spawned processes on this machine; with
``ray="local"`` a Ray cluster started here for the run (and stopped after it); with ``ray="HOST:PORT"`` (or
``"auto"``, or ``"ray://HOST:10001"``) the Ray cluster already running there. Ray's own ``multiprocessing.Pool``
does the scheduling: one Ray actor per worker, tasks in order of submission, results in the order asked for.

On a cluster every node runs the worker functions from its own checkout of this repository, at the same path as
the driver's, set up with ``bash scripts/setup.sh`` (the same packages) and with the same ``data/`` (outside models,
flow data) where the sweep reads it: each worker works in the driver's directory, so relative paths mean the same.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
"""The repository the workers import the project from (and start in)."""


@dataclass
class WorkerPool:
    """A running pool: ``map`` / ``imap`` (results in input order) and ``imap_unordered``, as multiprocessing's."""

    engine: str
    """"process" (a local multiprocessing pool) or "ray"."""
    workers: int
    """Processes (or Ray actors) the tasks are spread over."""
    _pool: Any

    def map(self, fn: Callable, items: Iterable) -> list:
        return self._pool.map(fn, list(items))

    def imap(self, fn: Callable, items: Iterable) -> Iterator:
        return self._pool.imap(fn, list(items))

    def imap_unordered(self, fn: Callable, items: Iterable) -> Iterator:
        return self._pool.imap_unordered(fn, list(items))

    @property
    def ray_workers(self) -> int:
        """Ray workers the run used (0 for a local process pool): the benches' JSON field ``ray_workers``."""
        return self.workers if self.engine == "ray" else 0


def _enter(cwd: str, root: str) -> None:
    """Each Ray worker's initialiser: work in the driver's directory ``cwd`` (relative paths mean the same) and
    import the project from ``root`` (a spawned local process inherits both)."""
    os.chdir(cwd)
    if root not in sys.path:
        sys.path.insert(0, root)


@contextmanager
def worker_pool(workers: int, ray: str | None = None) -> Iterator[WorkerPool]:
    """A pool of ``workers`` processes on this machine (``ray=None``), or of Ray actors on the cluster at ``ray``
    (``"local"``: start one here for the run; an address: connect to it; ``workers`` <= 0 there means one per
    CPU the cluster has). Raises ValueError for a bad worker count and says what to do when Ray is not installed
    or the cluster cannot be reached."""
    if ray is None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1 for a local pool, got {workers}")
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            yield WorkerPool("process", workers, pool)
        return
    try:
        import ray as ray_module
        from ray.util.multiprocessing import Pool as RayPool
    except ImportError as err:
        raise RuntimeError("--ray needs Ray: bash scripts/setup.sh installs it (ray in pyproject.toml)") from err
    started = False
    if not ray_module.is_initialized():
        if ray == "local":
            if workers < 1:
                raise ValueError(f"workers must be >= 1 for a local Ray cluster, got {workers}")
            ray_module.init(num_cpus=workers, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
        else:
            try:
                ray_module.init(address=ray, logging_level="ERROR", log_to_driver=False)
            except ConnectionError as err:
                raise RuntimeError(f"no Ray cluster at {ray!r} ({err}); start one with `ray start --head`") from err
        started = True
    try:
        count = workers if workers > 0 else max(1, int(ray_module.cluster_resources().get("CPU", 1)))
        pool = RayPool(processes=count, initializer=_enter, initargs=(os.getcwd(), str(ROOT)))
        try:
            yield WorkerPool("ray", count, pool)
        finally:
            pool.terminate()
    finally:
        if started:
            ray_module.shutdown()
