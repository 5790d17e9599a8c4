"""Agents in process: the plant of one run and an agent per distributor, driven by the node's own tick code.

`dvf experiment --agent NAME` runs this; `dvf up --agent NAME` runs the same AgentHost calls in node
processes over Zenoh, so both give the same cost series (tests/test_agents.py). Tick t, as there: every
distributor gets its observation of tick t, publishes V(x') and acts (AgentHost.step), then learns
the transition of tick t - 1 from its linked neighbours' messages of tick t; the plant applies the
requests of tick t, solves, and the observations of tick t + 1 follow.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable
from functools import partial

import numpy as np

from dvf.config import ExperimentConfig, agent_for, agents_label
from dvf.results import RunRecord, record
from dvf.ticks import Timeline
from node_agent import registry
from node_agent.host import AgentHost
from node_agent.protocol import NodeSpec
from plant import spaces, topology
from plant.grid import Grid, load_grid
from plant.sim import PlantSim


def node_spec(grid: Grid, i: int, timeline: Timeline, seed: int, trial: int) -> NodeSpec:
    """The NodeSpec of distributor i of a grid in a run."""
    vw = spaces.view_index(grid).select(np.array([i]))
    max_reward = 1.01 * spaces.max_step_cost(grid)
    nb = tuple(grid.distributors[j] for j in grid.neighbours[i])
    return NodeSpec(name=grid.distributors[i], index=i, n_distributors=grid.n_dist, neighbours=nb,
                    neighbour_index={j: grid.node_index(j) for j in nb},
                    lines=tuple(int(grid.line_ids[li]) for li in vw.line), action_mult=tuple(vw.action_mult.tolist()),
                    n_states=int(grid.n_states[i]), n_actions=int(grid.n_actions[i]),
                    v_des_volt=tuple(float(v) for v in vw.city_v_des_volt),
                    other_ends=tuple(grid.bus_names[b] for b in vw.other_bus.tolist()), max_reward=max_reward,
                    max_value=max_reward / (1.0 - timeline.learning.gamma), timeline=timeline, seed=seed, trial=trial)


def make_host(grid: Grid, i: int, agent: str, timeline: Timeline, seed: int, trial: int, tick_timeout_s: float,
              on_fault: str, raises: bool = True) -> AgentHost:
    """The AgentHost of distributor i running `agent` (any name registry.make takes)."""
    spec = node_spec(grid, i, timeline, seed, trial)
    return AgentHost(agent, partial(registry.make, agent, spec), spec, tick_timeout_s, on_fault, raises)


class AgentRun:
    """One run of a grid with an agent per distributor (`agent_of(distributor)` names it), in process."""

    def __init__(self, grid: Grid, cfg: ExperimentConfig, trial: int, agent_of: Callable[[str], str],
                 tick_timeout_s: float = 5.0, on_fault: str = "continue") -> None:
        self.grid, self.cfg, self.trial = grid, cfg, trial
        self.timeline = Timeline(cfg.protocol, cfg.learning)
        seed = cfg.protocol.seed
        self.hosts = [make_host(grid, i, agent_of(name), self.timeline, seed, trial, tick_timeout_s, on_fault)
                      for i, name in enumerate(grid.distributors)]
        self.plant = PlantSim(grid, seed, np.array([trial]), cfg.outages)
        self.readings = spaces.Readings(grid, self.plant.views)
        self.views = self.plant.views
        self.node_views = [np.flatnonzero(self.views.owner == i) for i in range(grid.n_dist)]
        self.global_needed = any(h.needs_global_reward for h in self.hosts)
        self.cost = np.zeros(self.timeline.total)
        self.tick = 0
        self.actions: list[list[int | None]] = []  # per tick, each distributor's action (check-agent compares them)
        self.values: list[list[float | None]] = []
        self.plant.reset(0)
        self._obs = self._observations(0, self.plant.node_states[0], None, None, self.plant.v_bus[0],
                                       self.plant.level[0])

    def _observations(self, tick, s_next, s_act, r, v_bus, level):
        """Tick `tick`'s observation of every distributor, as the plant publishes them."""
        own_v, lines = self.readings(v_bus, level)
        final = self.timeline.is_final(tick)
        return [h.observation(tick, int(s_next[i]), None if s_act is None else int(s_act[i]),
                              None if r is None else float(r[i]), final, own_v[i], lines(i))
                for i, h in enumerate(self.hosts)]

    def _linked(self, tick: int) -> list[set[str]]:
        """Each distributor's neighbours linked by a line in service at `tick` (scheduled outages)."""
        g = self.grid
        if not self.plant.outages:
            return [set(h.spec.neighbours) for h in self.hosts]
        adj = topology.adjacency(g, topology.in_service(g, self.plant.outages, tick))
        return [{g.distributors[j] for j in np.flatnonzero(adj[i])} for i in range(g.n_dist)]

    def observe(self) -> None:
        """The distributors' part of the current tick: value and act, then learn from what the others published."""
        t, obs = self.tick, self._obs
        answers = [h.step(o) for h, o in zip(self.hosts, obs, strict=True)]
        self.actions.append([a for a, _ in answers])
        self.values.append([v for _, v in answers])
        if t == 0:
            return
        g_reward = None
        if self.global_needed and obs[0].reward is not None:
            g_reward = float(spaces.global_reward(np.array([[o.reward for o in obs]]))[0])  # the plant's bits
        linked = self._linked(t - 1)
        for i, (h, o) in enumerate(zip(self.hosts, obs, strict=True)):
            if not h.wants_learn(o):
                continue
            values, rewards = {}, {}
            for j in (h.spec.neighbours if h.needs_neighbours else ()):  # a node process hears none then
                k = h.spec.neighbour_index[j]
                v_j = answers[k][1]
                if j in linked[i] and v_j is not None:  # a neighbour that is out publishes no value
                    values[j] = v_j
                    rewards[j] = obs[k].reward
            h.learn(o, answers[i][1], values, rewards, g_reward)

    def step(self) -> float:
        """One tick: the distributors at its observation, then the plant; returns the tick's cost."""
        self.observe()
        t = self.tick
        req = np.zeros((1, self.views.owner.size), dtype=np.int64)  # an agent that is out holds its lines
        for i, h in enumerate(self.hosts):
            a = self.actions[-1][i]
            if a is not None:
                req[0, self.node_views[i]] = h.spec.requests(a)
        self.plant.apply(req, t)
        p = self.plant
        self.cost[t] = float(p.cost[0])
        s_next, v_bus, level, r = p.node_states[0].copy(), p.v_bus[0], p.level[0], p.rewards[0].copy()
        s_act = None
        if self.timeline.resets_after(t):
            p.reset(t + 1)
            s_act = p.node_states[0]
        self._obs = self._observations(t + 1, s_next, s_act, r, v_bus, level)
        self.tick = t + 1
        return self.cost[t]

    def run(self, progress: Callable[[int], None] | None = None, every: int = 1000) -> np.ndarray:
        """Every remaining tick, then the final observation's value and learn; the cost series (T,)."""
        while self.tick < self.timeline.total:
            self.step()
            if progress is not None and (self.tick % every == 0 or self.tick == self.timeline.total):
                progress(self.tick)
        self.observe()  # the final observation: value and learn, no act
        return self.cost

    def faults(self) -> list[str]:
        """The fault line of each agent that is out, in distributor order."""
        return [h.fault for h in self.hosts if h.fault is not None]


def run_agents(grid: Grid, cfg: ExperimentConfig, trial: int, agent_of: Callable[[str], str], label: str,
               tick_timeout_s: float = 5.0, on_fault: str = "continue",
               progress: Callable[[int], None] | None = None) -> tuple[RunRecord, AgentRun]:
    """One run of agents in process: its record (algorithm = label) and the run (for its faults and timings)."""
    run = AgentRun(grid, cfg, trial, agent_of, tick_timeout_s, on_fault)
    cost = run.run(progress)
    return record(grid.name, label, trial, cfg, cost), run


def _trial(job: tuple[str, ExperimentConfig, int, str, tuple[tuple[str, str], ...], float, str]
           ) -> tuple[RunRecord, list[str], dict[str, list[float]]]:
    """One trial in a worker: its record, its agents' fault lines and their call counts and seconds."""
    grid_file, cfg, trial, algorithm, agents, tick_timeout_s, on_fault = job
    grid = load_grid(grid_file)
    rec, run = run_agents(grid, cfg, trial, partial(agent_for, algorithm, agents), agents_label(algorithm, agents),
                          tick_timeout_s, on_fault)
    return rec, run.faults(), _total_calls(h.calls for h in run.hosts)


def _total_calls(per_part) -> dict[str, list[float]]:
    """Method -> [calls, seconds] summed over several AgentHost.calls (or such totals)."""
    total: dict[str, list[float]] = {}
    for calls in per_part:
        for k, (n, s) in calls.items():
            c = total.setdefault(k, [0, 0.0])
            c[0], c[1] = c[0] + n, c[1] + s
    return total


def run_agent_trials(grid_file: str, cfg: ExperimentConfig, algorithm: str, agents: tuple[tuple[str, str], ...],
                     trials: int, workers: int, tick_timeout_s: float = 5.0, on_fault: str = "continue",
                     progress: Callable[[str], None] | None = None
                     ) -> tuple[list[RunRecord], list[str], dict[str, list[float]], float]:
    """`trials` runs of the agents in process, on `workers` processes: records, fault lines, call timings, wall s."""
    jobs = [(grid_file, cfg, t, algorithm, agents, tick_timeout_s, on_fault) for t in range(trials)]
    t0 = time.perf_counter()
    out = []
    if workers == 1 or trials == 1:
        for j in jobs:
            out.append(_trial(j))
            if progress:
                progress(f"trial {j[2]} done: eval avg cost {out[-1][0].eval_avg_cost}")
    else:
        ctx = mp.get_context("spawn")  # as run_experiment: never fork a process that may hold a session
        with ctx.Pool(min(workers, trials)) as pool:
            for res in pool.imap(_trial, jobs):
                out.append(res)
                if progress:
                    progress(f"trial {res[0].trial} done: eval avg cost {res[0].eval_avg_cost}")
    calls = _total_calls(c for _, _, c in out)
    return [r for r, _, _ in out], [f for _, fs, _ in out for f in fs], calls, time.perf_counter() - t0
