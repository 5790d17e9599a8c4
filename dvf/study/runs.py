"""Engine runs for the study: where in an episode the cost falls, under several evaluation explorations.

A job is one grid with a batch of runs; it learns once and then evaluates once per evaluation
exploration rate, each from a copy of the learned engine (so the first rate's cost series is the one
`dvf table` records, bit for bit). Jobs run on worker processes, or on a Dask cluster's workers
(--cluster), and are cached on disk by content, so an interrupted study resumes where it stopped; on a
cluster the client writes the cache, as each job's result comes back.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvf.config import ExperimentConfig
from dvf.engine import cluster as dask_cluster
from dvf.engine.local import LocalEngine, RunSpec
from dvf.results import cost_sha256
from dvf.ticks import Timeline
from plant.grid import Grid, load_grid

BUCKETS = (0, 5, 10, 30)  # first tick within the episode of each cost bucket; the last runs to the episode's end


def bucket_edges(episode_steps: int) -> list[tuple[int, int]]:
    """[lo, hi) ticks within an episode of each bucket (those that fit in an episode)."""
    lo = [b for b in BUCKETS if b < episode_steps]
    return list(zip(lo, [*lo[1:], episode_steps], strict=True))


def bucket_costs(cost_eval: np.ndarray, eval_start: int, episode_steps: int) -> list[float]:
    """Mean cost per tick of each bucket of episode ticks, over an evaluation series starting at tick eval_start."""
    k = (np.arange(cost_eval.size) + eval_start) % episode_steps
    return [float(cost_eval[(k >= lo) & (k < hi)].mean()) if ((k >= lo) & (k < hi)).any() else float("nan")
            for lo, hi in bucket_edges(episode_steps)]


@dataclass(frozen=True)
class Job:
    """One grid's runs: learn once, evaluate under each rate of `eval_epsilons` (the first is cfg's own)."""

    grid_file: str
    cfg: ExperimentConfig
    specs: tuple[RunSpec, ...]
    eval_epsilons: tuple[float, ...]

    def key(self) -> str:
        """Content key of the job's result: grid bytes, config, runs and rates."""
        doc = {"grid": hashlib.sha256(Path(self.grid_file).read_bytes()).hexdigest(),
               "cfg": dataclasses.asdict(self.cfg), "runs": [(s.algorithm, s.trial) for s in self.specs],
               "eps": list(self.eval_epsilons)}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:20]

    @property
    def run_ticks(self) -> int:
        """Ticks the job steps, over all its runs and evaluations."""
        p = self.cfg.protocol
        return len(self.specs) * (p.learn_steps + p.eval_steps * len(self.eval_epsilons))


def with_eval_epsilon(cfg: ExperimentConfig, eps: float) -> ExperimentConfig:
    """The config with another evaluation exploration rate."""
    return dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, eval_epsilon=eps))


def run_job(job: Job, grid: Grid | None = None) -> list[dict]:
    """Every run of the job: its grid, algorithm, trial, and per evaluation rate the mean and bucket costs.

    grid: the job's grid, already loaded (on a cluster's worker, from the bytes the client sent).
    """
    grid = load_grid(job.grid_file) if grid is None else grid
    p = job.cfg.protocol
    engine = LocalEngine(grid, with_eval_epsilon(job.cfg, job.eval_epsilons[0]), list(job.specs))
    while engine.tick < p.learn_steps:
        engine.step()
    out = [{"grid": grid.name, "algorithm": s.algorithm, "trial": s.trial,
            "learn_avg_cost": float(engine.cost[k, : p.learn_steps].mean()) if p.learn_steps else None, "eval": {}}
           for k, s in enumerate(job.specs)]
    for n, eps in enumerate(job.eval_epsilons):
        fork = engine if n == len(job.eval_epsilons) - 1 else copy.deepcopy(engine)
        fork.agents.timeline = Timeline(p, with_eval_epsilon(job.cfg, eps).learning)
        cost = fork.run()
        for k, rec in enumerate(out):
            ev = cost[k, p.learn_steps :]
            rec["eval"][f"{eps:g}"] = {"mean": float(ev.mean()), "buckets": bucket_costs(ev, p.learn_steps,
                                                                                         p.episode_steps)}
            if n == 0:
                rec["cost_series_sha256"] = cost_sha256(cost[k])
    return out


def _store(path: Path, res: list[dict]) -> None:
    """Write a job's result to its cache file whole or not at all."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res))
    os.replace(tmp, path)


def _run_cached(args: tuple[Job, str]) -> tuple[int, list[dict]]:
    job, path = args
    res = run_job(job)
    _store(Path(path), res)
    return job.run_ticks, res


def _cluster_job(grid: dask_cluster.GridBlob, cfg: dask_cluster.Blob, specs: tuple[RunSpec, ...],
                 eval_epsilons: tuple[float, ...]) -> list[dict]:
    """On a Dask worker: run_job from the grid's and config's bytes."""
    job = Job(grid.source, dask_cluster.open_config(cfg), specs, eval_epsilons)
    return run_job(job, dask_cluster.open_grid(grid))


def _on_cluster(cluster: dask_cluster.Cluster, jobs: list[Job], todo: list[int], paths: list[Path]):
    """(k, run-ticks, result) of the jobs `todo` as the cluster finishes them, each cached here on arrival."""
    grids: dict[str, dask_cluster.GridBlob] = {}
    for k in todo:
        if jobs[k].grid_file not in grids:
            grids[jobs[k].grid_file] = dask_cluster.grid_blob(load_grid(jobs[k].grid_file))
    cfgs = {id(jobs[k].cfg): dask_cluster.config_blob(jobs[k].cfg) for k in todo}
    args = [(grids[jobs[k].grid_file], cfgs[id(jobs[k].cfg)], jobs[k].specs, jobs[k].eval_epsilons) for k in todo]
    sizes = [len(todo) - rank for rank in range(len(todo))]  # todo is biggest first already
    for i, res in cluster.run(_cluster_job, args, sizes):
        k = todo[i]
        _store(paths[k], res)
        yield k, jobs[k].run_ticks, res


def run_jobs(jobs: list[Job], cache_dir: Path, workers: int, label: str, progress: bool = True,
             cluster: dask_cluster.Cluster | None = None) -> list[list[dict]]:
    """Results of every job, from the cache where a job ran before; progress on stderr unless not `progress`.

    cluster: run the jobs on its workers instead of `workers` local processes (the same results and cache).
    """
    cache_dir.mkdir(parents=True, exist_ok=True)
    paths = [cache_dir / f"{j.key()}.json" for j in jobs]
    results: list[list[dict] | None] = [json.loads(p.read_text()) if p.exists() else None for p in paths]
    todo = [k for k, r in enumerate(results) if r is None]
    total = sum(jobs[k].run_ticks for k in todo)
    if not todo:
        return results  # type: ignore[return-value]
    say = print if progress else (lambda *a, **k: None)
    where = cluster.describe() if cluster is not None else f"{workers} worker(s)"
    say(f"study {label}: {len(todo)} of {len(jobs)} jobs to run, {total / 1e6:,.1f} M run-ticks "
        f"on {where}", file=sys.stderr, flush=True)
    t0, done = time.perf_counter(), 0
    # Biggest first: the workers finish together.
    todo.sort(key=lambda k: -jobs[k].run_ticks * load_grid(jobs[k].grid_file).n_lines)
    args = [(jobs[k], str(paths[k])) for k in todo]
    pool = None
    if cluster is not None:
        it = _on_cluster(cluster, jobs, todo, paths)
    elif workers <= 1:
        it = ((k, *_run_cached(a)) for k, a in zip(todo, args, strict=True))
    else:
        pool = mp.get_context("spawn").Pool(workers)  # never fork: see engine.experiment
        it = ((k, *r) for k, r in zip(todo, pool.imap(_run_cached, args), strict=True))
    try:
        for k, ticks, res in it:
            results[k] = res
            done += ticks
            el = time.perf_counter() - t0
            eta = el * (total - done) / max(done, 1)
            say(f"study {label}: {done / total:6.1%} {done / max(el, 1e-9) / 1e3:,.0f} k run-ticks/s, "
                  f"{el:,.0f} s, about {eta:,.0f} s to go", file=sys.stderr, flush=True)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        if cluster is not None:
            it.close()  # cancels what is still on the cluster
    return results  # type: ignore[return-value]


def grid_jobs(grid_file: str, cfg: ExperimentConfig, algorithms, trials: int, eval_epsilons: tuple[float, ...],
              parts: int = 1) -> list[Job]:
    """The runs of a grid (algorithms x trials) as `parts` jobs."""
    specs = [RunSpec(a, t) for a in algorithms for t in range(trials)]
    return [Job(grid_file, cfg, tuple(specs[i] for i in chunk), eval_epsilons)
            for chunk in np.array_split(np.arange(len(specs)), min(parts, len(specs)))]
