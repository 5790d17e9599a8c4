"""Experiments with the in-process engine: many grids, algorithms and trials over worker processes."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time

import numpy as np

from dvf.config import ExperimentConfig
from dvf.engine import cluster as dask_cluster
from dvf.engine.local import LocalEngine, RunSpec
from dvf.results import CURVE_STRIDE, RunRecord, record
from node_agent.agent import wants_sparse
from plant.grid import Grid, load_grid

# Runs in a cluster batch at least (unless a grid has fewer): a batch of one runs interpreted, and the
# engine's cost per run-tick falls with the batch (docs/performance.md), so splitting finer than this
# buys parallelism at too high a price.
MIN_BATCH = 5
# Share of a worker's memory limit that a batch's dense Q tables may take (Dask pauses a worker at 80 %
# and restarts it at 95 %; the rest is the engine's other arrays and the worker itself).
DENSE_SHARE = 0.5


def _job_weight(job) -> float:
    """Rough cost of a job: runs x views of its grid (kernels scale with both)."""
    g = load_grid(job[0])
    return len(job[1]) * (len(g.view_table) + g.n_dist)


def _job(args) -> tuple[list[RunRecord], np.ndarray]:
    grid_file, cfg, specs, queue = args
    return _batch(load_grid(grid_file), cfg, specs, queue)


def _cluster_job(grid: dask_cluster.GridBlob, cfg: dask_cluster.Blob, specs: list[RunSpec],
                 ticks: dask_cluster.Ticks) -> tuple[list[RunRecord], np.ndarray]:
    """On a Dask worker: a batch of runs from its grid's and config's bytes."""
    return _batch(dask_cluster.open_grid(grid), dask_cluster.open_config(cfg), specs, ticks)


def _batch(grid: Grid, cfg: ExperimentConfig, specs: list[RunSpec], queue) -> tuple[list[RunRecord], np.ndarray]:
    """Records and cumulative-cost curves of a batch of runs on one grid; run-ticks go to queue.put as they pass."""
    engine = LocalEngine(grid, cfg, specs)
    last = [0]

    def progress(tick: int) -> None:
        if queue is not None:
            queue.put((tick - last[0]) * len(specs))
        last[0] = tick

    cost = engine.run(progress)
    curves = np.cumsum(cost, axis=1)[:, CURVE_STRIDE - 1 :: CURVE_STRIDE]
    return [record(grid.name, s.algorithm, s.trial, cfg, cost[k]) for k, s in enumerate(specs)], curves


def default_workers() -> int:
    """Worker processes when none is asked for: one per core, at most 8."""
    return min(os.cpu_count() or 1, 8)


def plan(grids, algorithms, trials: int, workers: int) -> list[tuple[str, list[RunSpec]]]:
    """Split the runs into jobs: one per grid, or per part of a grid when cores outnumber grids."""
    parts = max(1, -(-workers // len(grids)))
    jobs = []
    for g in grids:
        specs = [RunSpec(a, t) for a in algorithms for t in range(trials)]
        for chunk in np.array_split(np.arange(len(specs)), min(parts, len(specs))):
            jobs.append((g, [specs[i] for i in chunk]))
    return jobs


def dense_runs_cap(grid: Grid, cfg: ExperimentConfig, memory_limit: int | None) -> int | None:
    """Most runs of a grid one batch may hold so that its dense tables fit a worker (None: no bound)."""
    entries = (grid.n_states * grid.n_actions).tolist()
    if memory_limit is None or wants_sparse(entries, 1, cfg.learning.table_budget_mib):
        return None  # sparse tables grow with the states visited, which no plan can know
    per_run = sum(entries) * (4 + (cfg.learning.q_first_update == "replace"))
    return max(1, int(DENSE_SHARE * memory_limit // per_run))


def cluster_plan(grids: list[Grid], cfg: ExperimentConfig, algorithms, trials: int, slots: int,
                 memory_limit: int | None = None) -> list[tuple[Grid, list[RunSpec]]]:
    """Batches for a cluster of `slots` threads: as plan() splits, never below MIN_BATCH runs, within memory."""
    parts = max(1, -(-slots // len(grids)))
    jobs = []
    for g in grids:
        specs = [RunSpec(a, t) for a in algorithms for t in range(trials)]
        k = min(parts, max(1, len(specs) // MIN_BATCH))
        cap = dense_runs_cap(g, cfg, memory_limit)
        if cap is not None:
            k = max(k, -(-len(specs) // cap))
        for chunk in np.array_split(np.arange(len(specs)), min(k, len(specs))):
            jobs.append((g, [specs[i] for i in chunk]))
    return jobs


def run_experiment(cfg: ExperimentConfig, grids, algorithms, trials: int, workers: int | None = None,
                   show_progress: bool = True, cluster: dask_cluster.Cluster | None = None,
                   ) -> tuple[list[RunRecord], dict[str, np.ndarray], float]:
    """Run every (grid, algorithm, trial); returns records, cumulative-cost curves by grid name, wall seconds.

    `grids` are names or paths; records and curves carry each grid's `name`. With a `cluster`, the runs go
    to its workers in batches (cluster_plan) instead of to local worker processes; the results are the same.
    """
    if cluster is not None:
        return _run_on_cluster(cfg, grids, algorithms, trials, cluster, show_progress)
    workers = workers or default_workers()
    jobs = plan(grids, algorithms, trials, workers)
    total = sum(len(s) for _, s in jobs) * cfg.protocol.total_steps
    t0 = time.perf_counter()
    bar = _bar(total, show_progress)
    results = []
    if workers == 1 or len(jobs) == 1:
        q = _Counter(bar)
        results = [_job((g, cfg, s, q)) for g, s in jobs]
    else:
        ctx = mp.get_context("spawn")  # never fork: a forked zenoh session hangs, and spawn is clean
        with ctx.Manager() as mgr:
            q = mgr.Queue()
            with ctx.Pool(min(workers, len(jobs))) as pool:
                # Biggest jobs first, one at a time: the workers finish together.
                order = sorted(range(len(jobs)), key=lambda k: -_job_weight(jobs[k]))
                pending = pool.map_async(_job, [(jobs[k][0], cfg, jobs[k][1], q) for k in order], chunksize=1)
                while not pending.ready() or not q.empty():
                    try:
                        bar.update(q.get(timeout=0.2))
                    except Exception:  # noqa: BLE001 - queue.Empty from a manager proxy
                        pass
                results = [None] * len(jobs)
                for k, res in zip(order, pending.get(), strict=True):
                    results[k] = res
    bar.close()
    return (*_gather(results), time.perf_counter() - t0)


def _gather(results) -> tuple[list[RunRecord], dict[str, np.ndarray]]:
    """Every job's records in the jobs' order, and the curves of each grid stacked in that order."""
    records, curves = [], {}
    for recs, cur in results:
        records += recs
        name = recs[0].grid
        curves[name] = np.concatenate([curves[name], cur]) if name in curves else cur
    return records, curves


def _run_on_cluster(cfg: ExperimentConfig, grids, algorithms, trials: int, cluster: dask_cluster.Cluster,
                    show_progress: bool) -> tuple[list[RunRecord], dict[str, np.ndarray], float]:
    """run_experiment on a Dask cluster: batches by cluster_plan, grids and config by value, results to here."""
    loaded = [load_grid(g) for g in grids]
    jobs = cluster_plan(loaded, cfg, algorithms, trials, cluster.slots, cluster.memory_limit)
    blobs = {id(g): dask_cluster.grid_blob(g) for g in loaded}
    cfg_blob = dask_cluster.config_blob(cfg)
    steps = cfg.protocol.total_steps
    t0 = time.perf_counter()
    bar = ClusterBar(sum(len(s) for _, s in jobs), steps, show_progress)
    results: list = [None] * len(jobs)
    args = [(blobs[id(g)], cfg_blob, specs) for g, specs in jobs]
    sizes = [len(s) * (len(g.view_table) + g.n_dist) for g, s in jobs]
    try:
        for k, res in cluster.run(_cluster_job, args, sizes, on_ticks=bar.partial):
            results[k] = res
            bar.finished(k, len(jobs[k][1]))
    finally:
        bar.close()
    return (*_gather(results), time.perf_counter() - t0)


class ClusterBar:
    """A cluster sweep's progress: a bar over completed runs, with run-ticks/s over the cluster and time to go.

    The rate counts the run-ticks of running batches as their workers report them, so it moves before
    the first batch ends.
    """

    def __init__(self, runs: int, steps_per_run: int, show: bool) -> None:
        from tqdm import tqdm

        self.steps, self.total = steps_per_run, runs * steps_per_run
        self.done, self.running, self.t0 = 0, {}, time.perf_counter()
        self.lock = threading.Lock()  # partial() comes from the Dask client's thread
        self.bar = tqdm(total=runs, unit="run", disable=not show, dynamic_ncols=True, desc="runs",
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    def partial(self, index: int, ticks: int) -> None:
        """A running batch's run-ticks so far."""
        with self.lock:
            self.running[index] = ticks
            self._show()

    def finished(self, index: int, runs: int) -> None:
        """A batch of `runs` runs has come back."""
        with self.lock:
            self.running.pop(index, None)
            self.done += runs * self.steps
            self.bar.update(runs)
            self._show()

    def _show(self) -> None:
        el = time.perf_counter() - self.t0
        ticks = self.done + sum(self.running.values())
        rate = ticks / max(el, 1e-9)
        eta = (self.total - ticks) / rate if rate > 0 else float("nan")
        self.bar.set_postfix_str(f"{rate:,.0f} run-ticks/s, about {eta:,.0f} s to go" if rate > 0 else
                                 "waiting for the first report", refresh=True)

    def close(self) -> None:
        """End the bar's line."""
        self.bar.close()


class _Counter:
    def __init__(self, bar) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _bar(total: int, show: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="step", unit_scale=True, disable=not show, smoothing=0.1,
                desc="run-ticks", dynamic_ncols=True)
