"""Best static resistor setting of a grid: the lower bound on cost per step that learning aims at."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvf import rng
from plant import physics, spaces
from plant.grid import Grid

EXHAUSTIVE_MAX = 2_000_000  # settings; above this, local search with restarts
CHUNK = 40_000  # settings solved per batch


@dataclass(frozen=True)
class OracleResult:
    """What the oracle found; `method` says whether `best_cost` is exact."""

    method: str
    n_settings: int
    best_cost: float
    best_level: tuple[int, ...]
    all_min_cost: float
    random_cost_mean: float
    random_cost_std: float
    n_random: int


def setting_costs(grid: Grid, level: np.ndarray) -> np.ndarray:
    """(B,) step cost (sum of city shortfalls, V) of resistor settings (B, L)."""
    c = physics.circuit(grid)
    out = np.empty(level.shape[0])
    for lo in range(0, level.shape[0], CHUNK):
        v = physics.solve(c, level[lo : lo + CHUNK])
        out[lo : lo + CHUNK] = spaces.shortfall_volt(grid, v).sum(axis=1)
    return out


def _exhaustive(grid: Grid) -> tuple[float, np.ndarray]:
    n_lv, n_l = grid.physics.n_levels, grid.n_lines
    total = n_lv**n_l
    best, best_lv = np.inf, None
    for lo in range(0, total, CHUNK):
        idx = np.arange(lo, min(total, lo + CHUNK))
        lv = np.stack(np.unravel_index(idx, (n_lv,) * n_l), axis=1)
        cost = setting_costs(grid, lv)
        k = int(np.argmin(cost))
        if cost[k] < best:
            best, best_lv = float(cost[k]), lv[k]
    return best, best_lv


def _local_search(grid: Grid, starts: np.ndarray) -> tuple[float, np.ndarray]:
    """Best-improvement descent over single-line changes from every start."""
    n_lv, n_l = grid.physics.n_levels, grid.n_lines
    best, best_lv = np.inf, None
    for lv in starts:
        cur, cur_cost = lv.copy(), float(setting_costs(grid, lv[None])[0])
        while True:
            cand = np.repeat(cur[None], n_l * n_lv, axis=0)
            cand[np.arange(n_l * n_lv), np.repeat(np.arange(n_l), n_lv)] = np.tile(np.arange(n_lv), n_l)
            cost = setting_costs(grid, cand)
            k = int(np.argmin(cost))
            if cost[k] >= cur_cost - 1e-12:
                break
            cur, cur_cost = cand[k], float(cost[k])
        if cur_cost < best:
            best, best_lv = cur_cost, cur
    return best, best_lv


def oracle(grid: Grid, restarts: int = 200, n_random: int = 20_000, seed: int = 0, search: bool = True) -> OracleResult:
    """Exhaustive search where 6**lines <= EXHAUSTIVE_MAX, else local search with restarts (search False: none)."""
    n_lv, n_l = grid.physics.n_levels, grid.n_lines
    n_settings = n_lv**n_l
    u = rng.uniform(seed, 0, rng.Stream.ORACLE, 0, np.arange(n_random + restarts)[:, None], np.arange(n_l))
    draws = np.minimum((u * n_lv).astype(np.int64), n_lv - 1)
    random_cost = setting_costs(grid, draws[:n_random])
    all_min = float(setting_costs(grid, np.zeros((1, n_l), dtype=np.int64))[0])
    if not search:
        method, best, best_lv = "not searched", float("nan"), np.zeros(n_l, dtype=np.int64)
    elif n_settings <= EXHAUSTIVE_MAX:
        method = "exhaustive"
        best, best_lv = _exhaustive(grid)
    else:
        method = f"local search, {restarts + 1} starts"
        starts = np.concatenate([np.zeros((1, n_l), dtype=np.int64), draws[n_random:]])
        best, best_lv = _local_search(grid, starts)
    return OracleResult(method, n_settings, best, tuple(int(x) for x in best_lv), all_min,
                        float(random_cost.mean()), float(random_cost.std()), n_random)
