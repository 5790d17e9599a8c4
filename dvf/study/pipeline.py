"""`dvf study`: every stage of the study of where distributed value functions win and lose (docs/study.md).

Stages, each cached in OUT/cache so that a second call (or one after an interruption) only writes the
report: the ideal-walk floors, Table 1 with costs by episode tick under two evaluation explorations,
the per-node diagnosis of grid C, the ablations, the audit over generated grids, and the audit on the
shipped real feeders and generated 64-distributor trees. The engine's stages run on local worker
processes or on a Dask cluster (--cluster), with the same results.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvf.config import ALGORITHMS, ExperimentConfig, ProtocolConfig, load_experiment
from dvf.engine.cluster import Cluster
from dvf.engine.experiment import default_workers
from dvf.study import audit, diagnose, floor, runs
from plant import oracle
from plant.generate import GridSpec, generate
from plant.grid import PAPER_GRIDS, Grid, load_grid
from plant.spaces import max_step_cost

# name -> (what it changes, overrides; "{pessimistic}" is filled in per grid)
ABLATIONS: dict[str, tuple[str, list[str]]] = {
    "q-pessimistic": ("Q entries start at -(largest cost per tick) / (1 - gamma), below any return",
                      ["learning.q_init={pessimistic}"]),
    "q-first-target": ("an entry's first update sets it to its target (alpha 1 on the first visit)",
                       ["learning.q_first_update=replace"]),
    "alpha-linear": ("alpha falls linearly from alpha0 to alpha0 * alpha_decay", ["learning.alpha_shape=linear"]),
    "alpha-constant": ("alpha stays at alpha0", ["learning.alpha_shape=constant"]),
    "eps-linear": ("epsilon falls linearly from 1 to eps_final after the hold", ["learning.eps_shape=linear"]),
    "episode-terminal": ("the last tick of an episode does not bootstrap (V(x') = 0)",
                         ["learning.episode_end=terminal"]),
    "f-self-0": ("F weighs only the neighbours (a node's own value 0)", ["learning.f_self_weight=0"]),
    "f-self-half": ("F weighs the node itself 1/2, its neighbours the rest", ["learning.f_self_weight=0.5"]),
    "tie-first": ("ties among greedy actions go to the lowest action", ["learning.tie_break=first"]),
}
PAPER_RANKS = {"A": ("global", "dvf", "dreward", "local"), "B": ("dvf", "dreward", "global", "local"),
               "C": ("dvf", "global", "dreward", "local"), "D": ("dvf", "dreward", "global", "local")}
FAMILIES = ("chain", "tree", "mesh")
REAL_FEEDERS = ("case33bw", "sb-lv-rural1")  # shipped in configs/grids (dvf import; docs/large-grids.md)
TREE_SIZE = 64  # distributors of the audit's generated trees (dvf gen --family tree --branching 3)
TREE_CITY_SHARES = (1.0, 0.75, 0.5)  # in turn over the trees' seeds


@dataclass(frozen=True)
class Plan:
    """How big the study is: `full()` is the study of docs/study.md, `quick()` the same pipeline small."""

    protocol: ProtocolConfig
    trials: int
    audit_grids: int  # per family
    audit_trials: int
    feeder_trials: int  # on each real feeder and generated tree
    feeder_trees: int  # generated TREE_SIZE-distributor trees, seeds 0..feeder_trees-1
    eval_epsilons: tuple[float, ...] = (0.05, 0.0)

    @classmethod
    def full(cls) -> Plan:
        """The paper's protocol, 10 trials; 50 generated grids per family, 5 trials each; 10 on the feeders, 6 trees."""
        return cls(load_experiment().protocol, 10, 50, 5, 10, 6)

    @classmethod
    def quick(cls) -> Plan:
        """A few minutes: short runs, 2 trials, 2 generated grids per family, 2 trials on the feeders, 1 tree."""
        return cls(ProtocolConfig(episode_steps=100, learn_steps=1200, eval_steps=600), 2, 2, 2, 2, 1)


def config(plan: Plan, overrides: list[str] | None = None) -> ExperimentConfig:
    """The paper's experiment with the plan's protocol and some overrides."""
    cfg = load_experiment(overrides=overrides)
    return dataclasses.replace(cfg, protocol=plan.protocol)


def _paper_file(name: str) -> str:
    return str(load_grid(name).source)


def ablation_overrides(name: str, grid: Grid, gamma: float) -> list[str]:
    """The overrides of an ablation on a grid."""
    pess = -max_step_cost(grid) / (1.0 - gamma)
    return [o.format(pessimistic=f"{pess:.6g}") for o in ABLATIONS[name][1]]


def stage_floors(plan: Plan, out: Path) -> dict:
    """Oracle and ideal-walk floor per paper grid."""
    path = out / "cache" / "floors.json"
    if path.exists():
        return json.loads(path.read_text())
    res = {}
    for g in PAPER_GRIDS:
        grid = load_grid(g)
        o = oracle.oracle(grid)
        f = floor.ideal_walk(grid, plan.protocol, range(plan.trials), o.best_level)
        res[g] = {"best_cost": o.best_cost, "method": o.method, "all_min_cost": o.all_min_cost,
                  **dataclasses.asdict(f)}
    _write(path, res)
    return res


def stage_table(plan: Plan, out: Path, workers: int, progress: bool = True,
                cluster: Cluster | None = None) -> list[dict]:
    """Table 1's runs, each evaluated under every rate of plan.eval_epsilons."""
    jobs = [j for g in PAPER_GRIDS for j in runs.grid_jobs(_paper_file(g), config(plan), ALGORITHMS, plan.trials,
                                                           plan.eval_epsilons, parts=2)]
    return [r for res in runs.run_jobs(jobs, out / "cache" / "runs", workers, "table", progress, cluster)
            for r in res]


def stage_ablations(plan: Plan, out: Path, workers: int, progress: bool = True,
                    cluster: Cluster | None = None) -> dict[str, list[dict]]:
    """Table 1 under every ablation (evaluation at the default exploration only)."""
    jobs, names = [], []
    gamma = load_experiment().learning.gamma
    for name in ABLATIONS:
        for g in PAPER_GRIDS:
            cfg = config(plan, ablation_overrides(name, load_grid(g), gamma))
            for j in runs.grid_jobs(_paper_file(g), cfg, ALGORITHMS, plan.trials, plan.eval_epsilons[:1], parts=1):
                jobs.append(j)
                names.append(name)
    results = runs.run_jobs(jobs, out / "cache" / "runs", workers, "ablations", progress, cluster)
    by: dict[str, list[dict]] = {n: [] for n in ABLATIONS}
    for n, res in zip(names, results, strict=True):
        by[n] += res
    return by


def stage_diagnosis(plan: Plan, out: Path, floors: dict) -> dict:
    """Grid C's nodes under dvf, as it is and under the intervention (F without the node's own value)."""
    path = out / "cache" / "diagnosis.json"
    if path.exists():
        return json.loads(path.read_text())
    grid = load_grid("C")
    best = floors["C"]["best_level"]
    res = {"best_level": best, "lines": [[grid.bus_names[int(a)], grid.bus_names[int(b)]]
                                         for a, b in zip(grid.line_a, grid.line_b, strict=True)]}
    for label, ov in (("dvf", []), ("dvf, f_self_weight = 0", ABLATIONS["f-self-0"][1])):
        res[label] = diagnose.diagnose(grid, config(plan, ov), "dvf", range(plan.trials), best)
    _write(path, res)
    return res


def audit_specs(plan: Plan) -> list[GridSpec]:
    """The generated grids of the audit: per family, sizes 3-6, city shares 1/2-1, one or two providers."""
    specs = []
    for fam in FAMILIES:
        for k in range(plan.audit_grids):
            n = 3 + k % 4
            specs.append(GridSpec(family=fam, distributors=n, providers=1 + (k % 5 == 4 and n >= 4),
                                  city_share=(0.5, 0.75, 1.0)[(k // 4) % 3], ties=1, seed=k))
    return specs


def stage_audit(plan: Plan, out: Path, workers: int, progress: bool = True,
                cluster: Cluster | None = None) -> list[dict]:
    """Every audit grid's features and the four algorithms' mean evaluation costs on it."""
    gdir = out / "grids"
    gdir.mkdir(parents=True, exist_ok=True)
    grids, feats = [], []
    fpath = out / "cache" / "audit_grids.json"
    known = json.loads(fpath.read_text()) if fpath.exists() else {}
    for spec in audit_specs(plan):
        name = f"{spec.family}{spec.distributors}-s{spec.seed}"
        path = _generated(spec, name, gdir, known,
                          lambda g, b, s=spec: {"family": s.family, **audit.features(g), "all_min_cost": b.all_min,
                                                "best_cost": b.best})
        grids.append(str(path))
        feats.append(known[name])
    _write(fpath, known)
    cfg = config(plan)
    jobs = [j for p in grids for j in runs.grid_jobs(p, cfg, ALGORITHMS, plan.audit_trials, plan.eval_epsilons[:1])]
    results = runs.run_jobs(jobs, out / "cache" / "runs", workers, "audit", progress, cluster)
    eps = f"{plan.eval_epsilons[0]:g}"
    rows = []
    for f, res in zip(feats, results, strict=True):
        costs = {a: float(np.mean([r["eval"][eps]["mean"] for r in res if r["algorithm"] == a])) for a in ALGORITHMS}
        rows.append({"grid": res[0]["grid"], **f, "cost": costs})
    return rows


def _generated(spec: GridSpec, name: str, directory: Path, known: dict[str, dict], features) -> Path:
    """DIR/NAME.toml of a generated grid, written (and its `features(grid, bounds)` put in `known`) unless cached."""
    path = directory / f"{name}.toml"
    if name not in known or not path.exists():
        text, g, b = generate(spec, name)
        path.write_text(text)
        known[name] = features(g, b)
    return path


def tree_specs(plan: Plan) -> list[GridSpec]:
    """The audit's generated trees: TREE_SIZE distributors, up to 3 children each, city shares TREE_CITY_SHARES."""
    return [GridSpec(family="tree", distributors=TREE_SIZE, branching=3, seed=k,
                     city_share=TREE_CITY_SHARES[k % len(TREE_CITY_SHARES)]) for k in range(plan.feeder_trees)]


def feeder_files(plan: Plan, out: Path) -> tuple[list[str], dict[str, dict]]:
    """The real feeders' files and the generated trees' (written into OUT/feeders), and each one's features."""
    fdir = out / "feeders"
    fdir.mkdir(parents=True, exist_ok=True)
    fpath = out / "cache" / "feeder_grids.json"
    known = json.loads(fpath.read_text()) if fpath.exists() else {}
    files = []
    for name in REAL_FEEDERS:
        g = load_grid(name)
        if name not in known:
            known[name] = {"kind": "real", **audit.features(g), "lines": g.n_lines}
        files.append(str(g.source))
    for spec in tree_specs(plan):
        path = _generated(spec, f"tree{spec.distributors}-s{spec.seed}", fdir, known,
                          lambda g, _b, s=spec: {"kind": "generated", **audit.features(g), "lines": g.n_lines,
                                                 "city_share": s.city_share})
        files.append(str(path))
    _write(fpath, known)
    return files, known


def stage_feeders(plan: Plan, out: Path, workers: int, progress: bool = True,
                  cluster: Cluster | None = None) -> list[dict]:
    """The four algorithms on every real feeder and generated tree: per grid its features and every run's cost."""
    files, known = feeder_files(plan, out)
    cfg = config(plan)
    # One job per grid and algorithm: a batch big enough for the engine, and small enough to share the workers.
    jobs = [j for f in files for a in ALGORITHMS
            for j in runs.grid_jobs(f, cfg, (a,), plan.feeder_trials, plan.eval_epsilons[:1])]
    results = runs.run_jobs(jobs, out / "cache" / "runs", workers, "feeders", progress, cluster)
    eps = f"{plan.eval_epsilons[0]:g}"
    by_grid: dict[str, dict] = {}
    for res in results:
        for r in res:
            row = by_grid.setdefault(r["grid"], {"grid": r["grid"], **known[r["grid"]], "trials": {}})
            row["trials"].setdefault(r["algorithm"], {})[r["trial"]] = r["eval"][eps]["mean"]
    return [{**row, "trials": {a: [ts[t] for t in sorted(ts)] for a, ts in row["trials"].items()}}
            for row in by_grid.values()]


def _write(path: Path, doc) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def run_study(out: Path, quick: bool, workers: int | None = None, progress: bool = True,
              cluster: Cluster | None = None) -> Path:
    """Run (or resume) every stage and write OUT/study.md with its figures; returns the report's path.

    progress: a line on stderr as each stage ends and as jobs finish (dvf study --quiet: none).
    cluster: run the engine's stages on a Dask cluster instead of `workers` local processes.
    """
    from dvf.study import report

    plan = Plan.quick() if quick else Plan.full()
    workers = workers or default_workers()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def say(m: str) -> None:
        if progress:
            print(f"study: {m} ({time.perf_counter() - t0:,.0f} s)", file=sys.stderr, flush=True)

    floors = stage_floors(plan, out)
    say("floors done")
    table = stage_table(plan, out, workers, progress, cluster)
    say("Table 1 done")
    diag = stage_diagnosis(plan, out, floors)
    say("diagnosis of C done")
    abl = stage_ablations(plan, out, workers, progress, cluster)
    say("ablations done")
    aud = stage_audit(plan, out, workers, progress, cluster)
    say("audit done")
    feeders = stage_feeders(plan, out, workers, progress, cluster)
    say("feeders done")
    return report.write_report(out, plan, quick, floors, table, diag, abl, aud, time.perf_counter() - t0,
                               feeders)
