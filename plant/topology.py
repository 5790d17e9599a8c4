"""Scheduled line outages (the paper's open direction): which lines are in service at a tick."""

from __future__ import annotations

import numpy as np

from dvf.config import LineOutage
from plant.grid import Grid, GridError, components


def for_grid(grid: Grid, outages) -> tuple[LineOutage, ...]:
    """The outages of one grid, checked: known line, sane ticks, and nobody left without a provider."""
    mine = tuple(o for o in outages if o.grid == grid.name)
    for o in mine:
        if o.line not in grid.line_ids:
            raise GridError(f"outage of line {o.line} on grid {grid.name}: no such line; "
                            f"choose one of {', '.join(map(str, grid.line_ids))}")
        if not 0 <= o.start_tick < o.end_tick:
            raise GridError(f"outage of line {o.line} on grid {grid.name}: need 0 <= start_tick < end_tick")
    for t in sorted({o.start_tick for o in mine}):
        _check_fed(grid, in_service(grid, mine, t), t)
    return mine


def in_service(grid: Grid, outages, tick: int) -> np.ndarray:
    """(L,) 1.0 for lines in service at `tick`, 0.0 for open ones."""
    mask = np.ones(grid.n_lines)
    for o in outages:
        if o.start_tick <= tick < o.end_tick:
            mask[grid.line_ids.index(o.line)] = 0.0
    return mask


def changes(outages) -> list[int]:
    """Ticks at which the set of lines in service changes."""
    return sorted({o.start_tick for o in outages} | {o.end_tick for o in outages})


def adjacency(grid: Grid, mask: np.ndarray) -> np.ndarray:
    """(N, N) distributor adjacency over the lines in service."""
    adj = np.zeros((grid.n_dist, grid.n_dist), dtype=bool)
    for li in np.flatnonzero(mask > 0):
        a, b = int(grid.line_a[li]), int(grid.line_b[li])
        if b < grid.n_dist:
            adj[a, b] = adj[b, a] = True
    return adj


def _check_fed(grid: Grid, mask: np.ndarray, tick: int) -> None:
    n_bus = grid.n_unknown + grid.n_prov
    live = np.flatnonzero(mask > 0)
    comp = components(n_bus, zip(grid.line_a[live], grid.line_b[live], strict=True))
    fed = {comp[grid.n_unknown + p] for p in range(grid.n_prov)}
    cut = [d for i, d in enumerate(grid.distributors) if comp[i] not in fed]
    if cut:
        raise GridError(f"outages on grid {grid.name} at tick {tick} leave {', '.join(cut)} without a provider; "
                        f"choose lines whose loss keeps every distributor fed")
