"""Experiments with the in-process engine: many grids, algorithms and trials over worker processes."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from orchestrator.config import ExperimentConfig
from orchestrator.engine import LocalEngine, RunSpec
from plant.grid import load_grid

SUMMARY_SCHEMA = 1
CURVE_STRIDE = 100  # ticks between samples of the saved cumulative-cost curves


@dataclass(frozen=True)
class RunRecord:
    """One run's outcome, as written to summary.json."""

    grid: str
    algorithm: str
    trial: int
    seed: int
    learn_steps: int
    eval_steps: int
    eval_avg_cost: float | None
    learn_avg_cost: float | None
    cost_series_sha256: str


def cost_sha256(cost: np.ndarray) -> str:
    """SHA-256 of a per-tick cost series as float64 little-endian bytes."""
    return hashlib.sha256(np.ascontiguousarray(cost, dtype="<f8").tobytes()).hexdigest()


def record(grid: str, spec: RunSpec, cfg: ExperimentConfig, cost: np.ndarray) -> RunRecord:
    """The summary record of one run from its full cost series."""
    p = cfg.protocol
    learn, ev = cost[: p.learn_steps], cost[p.learn_steps :]
    return RunRecord(grid, spec.algorithm, spec.trial, p.seed, p.learn_steps, p.eval_steps,
                     float(ev.mean()) if ev.size else None, float(learn.mean()) if learn.size else None,
                     cost_sha256(cost))


def _job_weight(job) -> float:
    """Rough cost of a job: runs x views of its grid (kernels scale with both)."""
    g = load_grid(job[0])
    return len(job[1]) * (len(g.views) + g.n_dist)


def _job(args) -> tuple[list[RunRecord], np.ndarray]:
    grid_name, cfg, specs, queue = args
    engine = LocalEngine(load_grid(grid_name), cfg, specs)
    last = [0]

    def progress(tick: int) -> None:
        if queue is not None:
            queue.put((tick - last[0]) * len(specs))
        last[0] = tick

    cost = engine.run(progress)
    curves = np.cumsum(cost, axis=1)[:, CURVE_STRIDE - 1 :: CURVE_STRIDE]
    return [record(grid_name, s, cfg, cost[k]) for k, s in enumerate(specs)], curves


def plan(grids, algorithms, trials: int, workers: int) -> list[tuple[str, list[RunSpec]]]:
    """Split the runs into jobs: one per grid, or per part of a grid when cores outnumber grids."""
    parts = max(1, -(-workers // len(grids)))
    jobs = []
    for g in grids:
        specs = [RunSpec(a, t) for a in algorithms for t in range(trials)]
        for chunk in np.array_split(np.arange(len(specs)), min(parts, len(specs))):
            jobs.append((g, [specs[i] for i in chunk]))
    return jobs


def run_experiment(cfg: ExperimentConfig, grids, algorithms, trials: int, workers: int | None = None,
                   show_progress: bool = True) -> tuple[list[RunRecord], dict[str, np.ndarray], float]:
    """Run every (grid, algorithm, trial); returns records, cumulative-cost curves per grid, wall seconds."""
    workers = workers or min(os.cpu_count() or 1, 8)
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
    records, curves = [], {}
    for (g, _), (recs, cur) in zip(jobs, results, strict=True):
        records += recs
        curves[g] = np.concatenate([curves[g], cur]) if g in curves else cur
    return records, curves, time.perf_counter() - t0


class _Counter:
    def __init__(self, bar) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _bar(total: int, show: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="step", unit_scale=True, disable=not show, smoothing=0.1,
                desc="run-ticks", dynamic_ncols=True)


def summarize(records: list[RunRecord]) -> dict[str, dict[str, dict]]:
    """Mean evaluation cost and 95% Student-t CI per grid and algorithm."""
    out: dict[str, dict[str, dict]] = {}
    for r in records:
        out.setdefault(r.grid, {}).setdefault(r.algorithm, {"costs": []})["costs"].append(r.eval_avg_cost)
    for algs in out.values():
        for cell in algs.values():
            c = np.array([x for x in cell.pop("costs") if x is not None], dtype=np.float64)
            cell["n"] = int(c.size)
            cell["mean"] = float(c.mean()) if c.size else None
            half = float(stats.t.ppf(0.975, c.size - 1) * c.std(ddof=1) / np.sqrt(c.size)) if c.size > 1 else None
            cell["ci95"] = half
    return out


def write_summary(out_dir: Path, cfg: ExperimentConfig, records: list[RunRecord], wall_s: float,
                  curves: dict[str, np.ndarray] | None = None, extra: dict | None = None) -> Path:
    """Write summary.json (and curves.npz) into out_dir; returns the summary path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "schema": SUMMARY_SCHEMA,
        "engine": "local",
        "config": asdict(cfg),
        "wall_seconds": round(wall_s, 3),
        "runs": [asdict(r) for r in records],
        "table": summarize(records),
        **(extra or {}),
    }
    path = out_dir / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    if curves:
        np.savez_compressed(out_dir / "curves.npz", stride=CURVE_STRIDE,
                            **{f"{g}": c for g, c in curves.items()},
                            **{f"{g}__runs": np.array([f"{r.algorithm}:{r.trial}" for r in records if r.grid == g])
                               for g in curves})
    return path


def format_table(table: dict[str, dict[str, dict]], algorithms) -> str:
    """Plain-text table: algorithms x grids, mean +- 95% CI of evaluation cost per step."""
    grids = list(table)
    head = f"{'algorithm':<16}" + "".join(f"{g:>20}" for g in grids)
    lines = [head, "-" * len(head)]
    for a in algorithms:
        row = f"{a:<16}"
        for g in grids:
            c = table[g].get(a)
            if c is None or c["mean"] is None:
                row += f"{'-':>20}"
            else:
                ci = f" ± {c['ci95']:.2f}" if c["ci95"] is not None else ""
                row += f"{c['mean']:.2f}{ci}".rjust(20)
        lines.append(row)
    return "\n".join(lines)
