"""Results of runs: the record of one run, summary.json (its schema) and the mean and CI table."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dvf.config import ExperimentConfig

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


def record(grid: str, algorithm: str, trial: int, cfg: ExperimentConfig, cost: np.ndarray) -> RunRecord:
    """The summary record of one run from its full cost series."""
    p = cfg.protocol
    learn, ev = cost[: p.learn_steps], cost[p.learn_steps :]
    return RunRecord(grid, algorithm, trial, p.seed, p.learn_steps, p.eval_steps,
                     float(ev.mean()) if ev.size else None, float(learn.mean()) if learn.size else None,
                     cost_sha256(cost))


def summarize(records: list[RunRecord]) -> dict[str, dict[str, dict]]:
    """Mean evaluation cost and 95% Student-t CI per grid and algorithm."""
    out: dict[str, dict[str, dict]] = {}
    for r in records:
        out.setdefault(r.grid, {}).setdefault(r.algorithm, {"costs": []})["costs"].append(r.eval_avg_cost)
    for algs in out.values():
        for cell in algs.values():
            c = [x for x in cell.pop("costs") if x is not None]
            cell["n"] = len(c)
            cell["mean"], cell["ci95"] = mean_ci95(c)
    return out


def mean_ci95(values) -> tuple[float | None, float | None]:
    """Mean and the half-width of its 95 % Student-t confidence interval (None where too few values)."""
    c = np.asarray(values, dtype=np.float64)
    mean = float(c.mean()) if c.size else None
    half = float(_t_975(c.size - 1) * c.std(ddof=1) / np.sqrt(c.size)) if c.size > 1 else None
    return mean, half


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


def _t_975(dof: int) -> float:
    """The 97.5 % quantile of Student's t: the half-width factor of a 95 % confidence interval."""
    from scipy import stats  # on first use: importing scipy.stats would lengthen every role process's start-up

    return float(stats.t.ppf(0.975, dof))


class Departures:
    """What may make a distributed run's result differ from a clean run's: held ticks, severed neighbours, restarts.

    Fed from the run's own events as they come (the orchestrator); `severed()` and `reasons()` go into
    summary.json, so that a run that silently ran on without someone says so.
    """

    def __init__(self) -> None:
        self._open: dict[tuple[str, str], int] = {}  # (node, neighbour) -> tick the node stopped hearing it
        self._spans: list[dict] = []
        self.restarts: list[tuple[str, int]] = []  # (role/id, checkpoint tick) restored while the run went on

    def left(self, node: str, neighbour: str, tick: int) -> None:
        """`node` stopped hearing `neighbour` at `tick` (its liveliness token went)."""
        self._open.setdefault((node, neighbour), tick)

    def joined(self, node: str, neighbour: str, tick: int) -> None:
        """`node` heard `neighbour` again from `tick` on."""
        start = self._open.pop((node, neighbour), None)
        if start is not None:
            self._spans.append({"node": node, "neighbour": neighbour, "from_tick": start, "to_tick": tick})

    def restored(self, who: str, tick: int) -> None:
        """Process `who` came back from its checkpoint of `tick` and rejoined where the run was (continue)."""
        self.restarts.append((who, tick))

    def severed(self, end_tick: int) -> list[dict]:
        """Every span in which a node went on without a neighbour, the open ones ending at `end_tick`."""
        still = [{"node": n, "neighbour": j, "from_tick": t, "to_tick": end_tick} for (n, j), t in self._open.items()]
        return sorted(self._spans + still, key=lambda s: (s["from_tick"], s["node"], s["neighbour"]))

    def reasons(self, held_ticks: int, end_tick: int) -> list[str]:
        """One line per cause that may make this run's cost series differ from a clean run's ([] for none)."""
        out = [f"{held_ticks} held ticks (a node's request missed its tick)"] if held_ticks else []
        for s in self.severed(end_tick):
            out.append(f"{s['node']} went on without neighbour {s['neighbour']} from tick {s['from_tick']} "
                       f"to {s['to_tick']}")
        out += [f"{who} restarted from its checkpoint of tick {t} and rejoined (--recovery continue)"
                for who, t in self.restarts]
        return out
