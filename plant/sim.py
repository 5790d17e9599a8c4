"""The plant's state over a batch of runs: resistor levels and voltages, stepped by the kernels."""

from __future__ import annotations

import numpy as np

from dvf import rng
from plant import physics, spaces, topology
from plant.grid import Grid

# Solves a memoising plant keeps: about 500 B each on grid D, so at most about 33 MiB; a full
# protocol on grid B visits 38906 distinct settings.
MEMO_MAX = 1 << 16


class PlantSim:
    """Resistor levels and last solve of B runs of one grid (a distributed plant is B = 1)."""

    def __init__(self, grid: Grid, seed: int, trials: np.ndarray, outages=(), memo_solve: bool = False,
                 compiled: bool | None = None) -> None:
        self.grid = grid
        # The kernels' form (dvf/kernel.py): None compiles them for any batch but one; the plant
        # process compiles them for its one run too, since its tick is on every tick's critical path.
        self.compiled = compiled
        # A plant of one run revisits the same resistor settings over and over: remember their
        # solves (the same arrays physics.solve returns, so results are unchanged bit for bit).
        self._memo: dict[bytes, np.ndarray] | None = {} if memo_solve else None
        self.outages = topology.for_grid(grid, outages)
        self.in_service: np.ndarray | None = None  # None: every line in service
        self.circuit = physics.circuit(grid)
        self.views = spaces.view_index(grid)
        self.views_on_line = physics.views_on_line(self.views.line, grid.n_lines)
        self.trials = np.asarray(trials, dtype=np.int64)
        self._reset_key = rng.key(seed, self.trials[:, None], rng.Stream.RESET, 0)  # (B, 1)
        self.level = np.zeros((self.trials.size, grid.n_lines), dtype=np.int64)
        self.v_bus = np.zeros((self.trials.size, self.circuit.n_bus))
        self.line_state = np.zeros((self.trials.size, self.views.owner.size), dtype=np.int64)
        self.node_states = np.zeros((self.trials.size, grid.n_dist), dtype=np.int64)  # (B, N) local state index
        self.rewards = np.zeros((self.trials.size, grid.n_dist))  # (B, N) local reward at the current voltages
        self.cost = np.zeros(self.trials.size)  # (B,) the step cost -sum_i R_i at the current voltages

    def reset_levels(self, tick: int) -> np.ndarray:
        """(B, L) the uniformly drawn resistor levels of an episode starting at `tick`."""
        u = rng.uniform_from_key(self._reset_key, tick, np.arange(self.grid.n_lines))
        return np.minimum((u * self.circuit.n_levels).astype(np.int64), self.circuit.n_levels - 1)

    def at_tick(self, tick: int) -> None:
        """Put the scheduled outages of `tick` in force for the next solve."""
        if self.outages:
            mask = topology.in_service(self.grid, self.outages, tick)
            self.in_service = None if mask.all() else mask

    def reset(self, tick: int) -> None:
        """Start an episode at `tick`: draw every resistor, solve; item 2 reads "same"."""
        self.at_tick(tick)
        self.set_levels(self.reset_levels(tick))

    def set_levels(self, level: np.ndarray) -> None:
        """Put the resistors at given levels (B, L) as at an episode start and solve."""
        self.level = np.asarray(level, dtype=np.int64).reshape(self.level.shape).copy()
        self.v_bus = self._solve()
        self._observe(None)

    def restore(self, level: np.ndarray, v_bus: np.ndarray, line_state: np.ndarray) -> None:
        """Back to saved levels, voltages and view states (a checkpoint), without solving again."""
        self.level, self.v_bus, self.line_state = level, v_bus, line_state
        self.node_states = spaces.node_states(self.views, line_state)
        self.rewards = spaces.local_rewards(self.grid, v_bus)
        self.cost = spaces.step_cost(self.rewards)

    def apply(self, req: np.ndarray, tick: int | None = None) -> None:
        """Arbitrate per-view requests (B, V), move the resistors, solve (with the outages of `tick`)."""
        if tick is not None:
            self.at_tick(tick)
        self.level = physics.apply_requests(self.level, req, self.views_on_line, self.circuit.n_levels, self.compiled)
        v_prev, self.v_bus = self.v_bus, self._solve()
        self._observe(v_prev)

    def _observe(self, v_prev: np.ndarray | None) -> None:
        self.line_state, self.node_states, self.rewards, self.cost = spaces.observe(
            self.views, self.grid, self.v_bus, v_prev, self.level, self.compiled)

    def _solve(self) -> np.ndarray:
        if self._memo is None:
            return physics.solve(self.circuit, self.level, self.in_service, self.compiled)
        key = self.level.tobytes() + (b"" if self.in_service is None else self.in_service.tobytes())
        v = self._memo.get(key)
        if v is None:
            if len(self._memo) >= MEMO_MAX:
                self._memo.clear()
            v = self._memo[key] = physics.solve(self.circuit, self.level, self.in_service, self.compiled)
            v.flags.writeable = False  # shared by every tick with these levels
        return v


def warm_kernels(grid: Grid | None = None) -> None:
    """Compile (or load from numba's cache) the kernels a plant process runs on `grid` (default B)."""
    from plant.grid import load_grid

    sim = PlantSim(load_grid("B") if grid is None else grid, 0, np.array([0]), memo_solve=True, compiled=True)
    sim.reset(0)
    sim.apply(np.zeros((1, sim.views.owner.size), dtype=np.int64), 0)
