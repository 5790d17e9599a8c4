"""The grid as a PettingZoo ParallelEnv over the plant kernels (optional extra: `pip install dvf[pettingzoo]`).

Agents are the distributors. Each step applies every agent's joint request through `PlantSim`
(a batch of one), so the physics, observations and rewards are exactly the engine's.

Ticks and resets line up with `LocalEngine`: the env keeps a tick counter; episode k of a run
starts at tick ``k * episode_steps`` and its resistors are drawn from the counter-based RNG at
``(seed, trial, tick)`` like ``PlantSim.reset(tick)``. ``reset(seed=s)`` (and the first reset)
starts at tick 0; a plain ``reset()`` starts the next episode slot (previous start +
``episode_steps``, also after a reset mid-episode); ``options={"tick": t}`` starts at tick t.
Nothing in the project imports this module, so pettingzoo stays optional.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces as gspaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import parallel_to_aec

from plant import spaces
from plant.grid import Grid, load_grid
from plant.sim import PlantSim

RESET_OPTIONS = ("tick", "trial", "levels")


class GridParallelEnv(ParallelEnv):
    """Distributors of one grid as PettingZoo agents; observation = local state, action = joint request."""

    metadata = {"name": "dvf_grid_v0", "render_modes": ["ansi", "human"], "is_parallelizable": True}

    def __init__(self, grid: str | os.PathLike | Grid = "B", episode_steps: int = 300, seed: int = 0,
                 trial: int = 0, raw_observations: bool = False, render_mode: str | None = None) -> None:
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        if seed < 0 or trial < 0:
            raise ValueError(f"seed and trial must be >= 0, got seed={seed}, trial={trial}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} not supported; use one of "
                             f"{', '.join(self.metadata['render_modes'])} or None")
        self.grid = grid if isinstance(grid, Grid) else load_grid(grid)
        self.episode_steps = int(episode_steps)
        self.rng_seed, self.trial = int(seed), int(trial)
        self.raw_observations = raw_observations
        self.render_mode = render_mode
        self.possible_agents = list(self.grid.distributors)
        self.agents: list[str] = []
        self._sim = PlantSim(self.grid, self.rng_seed, np.array([self.trial]))
        vw = self._sim.views
        # Views of each agent in canonical line order (views are sorted by owner, then line id).
        self._agent_views = [np.flatnonzero(vw.owner == i) for i in range(self.grid.n_dist)]
        phys = self.grid.physics
        # A passive network keeps every voltage within [0, highest provider voltage]; the margin
        # absorbs rounding of the solve at an unloaded node.
        self._v_max = float(self.grid.provider_volt.max()) * (1 + 1e-9)
        self.observation_spaces = {a: self._obs_space(i) for i, a in enumerate(self.possible_agents)}
        self.action_spaces = {a: gspaces.Discrete(int(self.grid.n_actions[i]))
                              for i, a in enumerate(self.possible_agents)}
        n_bus, n_lines = self._sim.circuit.n_bus, self.grid.n_lines
        self.state_space = gspaces.Box(
            low=np.zeros(n_bus + n_lines),
            high=np.concatenate([np.full(n_bus, self._v_max), np.full(n_lines, phys.n_levels - 1.0)]),
            dtype=np.float64,
        )
        self.tick = 0  # tick of the next step, as LocalEngine.tick
        self.episode_start = 0
        self.episode_step = 0
        self._started = False

    def _obs_space(self, i: int) -> gymnasium.Space:
        state = gspaces.Discrete(int(self.grid.n_states[i]))
        if not self.raw_observations:
            return state
        n_l = len(self._agent_views[i])
        return gspaces.Dict({
            "state": state,
            "own_volt": gspaces.Box(0.0, self._v_max, shape=(1,), dtype=np.float64),
            "other_volt": gspaces.Box(0.0, self._v_max, shape=(n_l,), dtype=np.float64),
            "level": gspaces.MultiDiscrete(np.full(n_l, self.grid.physics.n_levels), dtype=np.int64),
        })

    def observation_space(self, agent: str) -> gymnasium.Space:
        """The observation space of an agent (the same object on every call)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.Space:
        """The action space of an agent: its joint request index (the same object on every call)."""
        return self.action_spaces[agent]

    # ---- episodes ----------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, dict]]:
        """Start an episode; options: "tick" (start tick), "trial" (RNG trial), "levels" (fixed levels)."""
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            warnings.warn(f"reset: ignoring unknown option(s) {unknown}; known: {', '.join(RESET_OPTIONS)}",
                          stacklevel=2)
        rebuild = False
        if seed is not None:
            if seed < 0:
                raise ValueError(f"seed must be >= 0, got {seed}")
            self.rng_seed, rebuild = int(seed), True
        if options.get("trial") is not None:
            if options["trial"] < 0:
                raise ValueError(f"trial must be >= 0, got {options['trial']}")
            rebuild = rebuild or int(options["trial"]) != self.trial
            self.trial = int(options["trial"])
        if rebuild:
            # The reset key of PlantSim is fixed at construction from (seed, trial).
            self._sim = PlantSim(self.grid, self.rng_seed, np.array([self.trial]))
        if options.get("tick") is not None:
            start = int(options["tick"])
            if start < 0:
                raise ValueError(f"tick must be >= 0, got {start}")
        elif seed is not None or not self._started:
            start = 0
        else:
            start = self.episode_start + self.episode_steps
        if options.get("levels") is not None:
            levels = np.asarray(options["levels"], dtype=np.int64)
            if levels.shape != (self.grid.n_lines,) or levels.min() < 0 or levels.max() >= self.grid.physics.n_levels:
                raise ValueError(f"levels must be {self.grid.n_lines} ints in 0..{self.grid.physics.n_levels - 1}")
            self._sim.set_levels(levels[None])
        else:
            self._sim.reset(start)
        self.tick = self.episode_start = start
        self.episode_step = 0
        self._started = True
        self.agents = list(self.possible_agents)
        infos = {a: {"tick": start, "episode_step": 0, "seed": self.rng_seed, "trial": self.trial}
                 for a in self.agents}
        if self.render_mode == "human":
            self.render()
        return self._observations(), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply every agent's joint request; returns obs x', local rewards R_i, terminations, truncations, infos."""
        if not self.agents:
            raise RuntimeError("step() called with no live agents; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step: no action for agent(s) {', '.join(missing)}; every distributor acts each tick")
        a = np.empty((1, self.grid.n_dist), dtype=np.int64)
        for i, ag in enumerate(self.possible_agents):
            a[0, i] = int(actions[ag])
            if not 0 <= a[0, i] < self.grid.n_actions[i]:
                raise ValueError(f"step: action {a[0, i]} of {ag} out of range 0..{self.grid.n_actions[i] - 1}")
        self._sim.apply(spaces.requests(self._sim.views, a))
        r = self._sim.rewards
        cost = float(self._sim.cost[0])
        t = self.tick
        self.tick += 1
        self.episode_step += 1
        done = self.episode_step >= self.episode_steps
        obs = self._observations()
        rewards = {ag: float(r[0, i]) for i, ag in enumerate(self.possible_agents)}
        terminations = dict.fromkeys(self.possible_agents, False)
        truncations = dict.fromkeys(self.possible_agents, done)
        infos = {ag: {"tick": t, "episode_step": self.episode_step, "step_cost": cost,
                      "local_cost": -float(r[0, i])}
                 for i, ag in enumerate(self.possible_agents)}
        if done:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _observations(self) -> dict[str, Any]:
        s = self._sim.node_states[0]
        if not self.raw_observations:
            return {ag: np.int64(s[i]) for i, ag in enumerate(self.possible_agents)}
        vw, v, lv = self._sim.views, self._sim.v_bus[0], self._sim.level[0]
        out = {}
        for i, ag in enumerate(self.possible_agents):
            idx = self._agent_views[i]
            out[ag] = {
                "state": np.int64(s[i]),
                "own_volt": v[[i]].copy(),
                "other_volt": v[vw.other_bus[idx]].copy(),
                "level": lv[vw.line[idx]].copy(),
            }
        return out

    # ---- global view -------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """Global view: all bus voltages (distributors, cities, providers; V) then all resistor levels."""
        return np.concatenate([self._sim.v_bus[0], self._sim.level[0].astype(np.float64)])

    @property
    def state_names(self) -> list[str]:
        """Label of each entry of `state()`: "V:<bus>" voltages, then "k:<line id>" resistor levels."""
        return [f"V:{n}" for n in self.grid.bus_names] + [f"k:{lid}" for lid in self.grid.line_ids]

    @property
    def levels(self) -> np.ndarray:
        """(L,) current resistor levels, lines in ascending id order."""
        return self._sim.level[0].copy()

    @property
    def voltages(self) -> np.ndarray:
        """(n_bus,) current bus voltages in V, buses in `Grid.bus_names` order."""
        return self._sim.v_bus[0].copy()

    def render(self) -> str | None:
        """Text view of voltages, levels and city shortfalls; returned ("ansi") or printed ("human")."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='ansi' or 'human'")
            return None
        g, v, lv = self.grid, self._sim.v_bus[0], self._sim.level[0]
        names = g.bus_names
        short = spaces.shortfall_volt(g, self._sim.v_bus)[0]
        lines = [f"grid {g.name}  tick {self.tick}  episode step {self.episode_step}/{self.episode_steps}  "
                 f"cost {self._sim.cost[0]:.3f} V"]
        lines.append("distributors: " + "  ".join(f"{n} {v[i]:.2f} V" for i, n in enumerate(g.distributors)))
        lines.append("cities:       " + "  ".join(
            f"{n} {v[g.n_dist + c]:.2f}/{g.city_v_des_volt[c]:.0f} V" + (f" short {short[c]:.2f}" if short[c] else "")
            for c, n in enumerate(g.cities)))
        r_ohm = g.resistance_ohm(lv)
        lines.append("lines:        " + "  ".join(
            f"{lid}:{names[g.line_a[li]]}-{names[g.line_b[li]]} k{lv[li]} {r_ohm[li]:g}Ω"
            for li, lid in enumerate(g.line_ids)))
        text = "\n".join(lines)
        if self.render_mode == "human":
            print(text)
            return None
        return text

    def close(self) -> None:
        """Nothing to release."""


def parallel_env(grid: str | os.PathLike | Grid = "B", **options: Any) -> GridParallelEnv:
    """A PettingZoo ParallelEnv of a grid; options: episode_steps, seed, trial, raw_observations, render_mode."""
    return GridParallelEnv(grid, **options)


def env(grid: str | os.PathLike | Grid = "B", **options: Any) -> AECEnv:
    """The same environment in PettingZoo's AEC (turn-by-turn) form."""
    return parallel_to_aec(parallel_env(grid, **options))
