"""Pure kernels of a distributor's local spaces: observation items, state index, actions, reward.

Conventions (docs/model.md sections 2-4), all mixed-radix with the first line (lowest line id) most
significant, like ``np.ravel_multi_index``:

* line state = ``item1 * (n2 * 3) + item2 * 3 + item3`` with
  item1: other end's voltage > own voltage (0 no, 1 yes);
  item2 (distributor line): neighbour voltage since the previous tick, 0 rose, 1 fell, 2 same (n2 = 3);
  item2 (city line): city needs more voltage, 0 no, 1 yes (n2 = 2);
  item2 (provider line): none (n2 = 1);
  item3: resistor at 0 min, 1 max, 2 between.
* line request digit = request + 1: 0 halve, 1 same, 2 double.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dvf.kernel import compiled_for, kernel
from plant.grid import Grid, LineKind

ROSE, FELL, SAME = 0, 1, 2
AT_MIN, AT_MAX, BETWEEN = 0, 1, 2


@dataclass(frozen=True, eq=False)
class ViewIndex:
    """Per-view index arrays (a view is one line seen by one distributor), built once per grid."""

    n_nodes: int
    owner: np.ndarray  # (V,) distributor index
    line: np.ndarray  # (V,) line index
    kind: np.ndarray  # (V,) LineKind value = line state count
    own_bus: np.ndarray  # (V,)
    other_bus: np.ndarray  # (V,)
    n_item2: np.ndarray  # (V,) 3, 2 or 1
    city_v_des_volt: np.ndarray  # (V,) V, desired voltage of the city on a city view, else 0
    state_mult: np.ndarray  # (V,) place value of the view's line state in the owner's state
    action_mult: np.ndarray  # (V,) place value of the view's request digit in the owner's action
    n_levels: int
    same_tol_volt: float
    starts: np.ndarray  # (N,) first view of each owner (views sorted by owner, every owner has one)
    is_dd: np.ndarray  # (V,) 1 on distributor-distributor views
    is_city: np.ndarray  # (V,) 1 on distributor-city views

    def select(self, nodes: np.ndarray) -> ViewIndex:
        """The views of some distributors only (ascending), owners renumbered 0..len(nodes)-1."""
        nodes = np.asarray(nodes)
        keep = np.isin(self.owner, nodes)
        owner = np.searchsorted(nodes, self.owner[keep])
        return ViewIndex(
            n_nodes=len(nodes),
            owner=owner,
            **{f: getattr(self, f)[keep] for f in ("line", "kind", "own_bus", "other_bus", "n_item2",
                                                  "city_v_des_volt", "state_mult", "action_mult",
                                                  "is_dd", "is_city")},
            n_levels=self.n_levels,
            same_tol_volt=self.same_tol_volt,
            starts=_starts(owner, len(nodes)),
        )


def view_index(grid: Grid) -> ViewIndex:
    """Per-view index arrays of a grid."""
    vt = grid.view_table
    owner, line, kind, other = (vt[:, k].copy() for k in range(4))
    n_item2 = np.where(kind == LineKind.DISTRIBUTOR, 3, np.where(kind == LineKind.CITY, 2, 1))
    v_des = np.zeros(len(vt))
    is_city = kind == LineKind.CITY
    v_des[is_city] = grid.city_v_des_volt[other[is_city] - grid.n_dist]
    state_mult = np.ones(len(vt), dtype=np.int64)
    action_mult = np.ones(len(vt), dtype=np.int64)
    for i in range(grid.n_dist):
        idx = np.flatnonzero(owner == i)  # ascending line id
        sm = am = 1
        for v in idx[::-1]:
            state_mult[v], action_mult[v] = sm, am
            sm *= int(kind[v])
            am *= 3
    return ViewIndex(
        n_nodes=grid.n_dist, owner=owner, line=line, kind=kind, own_bus=owner.copy(), other_bus=other,
        n_item2=n_item2, city_v_des_volt=v_des, state_mult=state_mult, action_mult=action_mult,
        n_levels=grid.physics.n_levels, same_tol_volt=grid.physics.same_tol_volt,
        starts=_starts(owner, grid.n_dist),
        is_dd=(n_item2 == 3).astype(np.int64), is_city=(n_item2 == 2).astype(np.int64),
    )


def _starts(owner: np.ndarray, n_nodes: int) -> np.ndarray:
    return np.searchsorted(owner, np.arange(n_nodes))


@kernel
def _line_states(v_bus, v_prev, has_prev, level, own_bus, other_bus, line, n_item2, is_dd, is_city,
                 city_v_des_volt, same_tol_volt, n_levels):
    b_sz, n_views = v_bus.shape[0], own_bus.size
    out = np.empty((b_sz, n_views), dtype=np.int64)
    for b in range(b_sz):
        for v in range(n_views):
            v_other = v_bus[b, other_bus[v]]
            item1 = 1 if v_other > v_bus[b, own_bus[v]] else 0
            trend = SAME
            if has_prev:
                dv = v_other - v_prev[b, other_bus[v]]
                trend = ROSE if dv > same_tol_volt else (FELL if dv < -same_tol_volt else SAME)
            needs = 1 if v_other < city_v_des_volt[v] else 0
            item2 = is_dd[v] * trend + is_city[v] * needs
            k = level[b, line[v]]
            item3 = AT_MIN if k == 0 else (AT_MAX if k == n_levels - 1 else BETWEEN)
            out[b, v] = item1 * (n_item2[v] * 3) + item2 * 3 + item3
    return out


def line_states(vw: ViewIndex, v_bus: np.ndarray, v_bus_prev: np.ndarray | None, level: np.ndarray) -> np.ndarray:
    """(B, V) local state of every view from voltages (B, n_bus), previous voltages, levels (B, L).

    ``v_bus_prev=None`` marks the first tick of an episode, where item 2 of a distributor line is "same".
    """
    level = np.ascontiguousarray(level, dtype=np.int64)
    return _line_states(v_bus, v_bus if v_bus_prev is None else v_bus_prev, v_bus_prev is not None, level,
                        vw.own_bus, vw.other_bus, vw.line, vw.n_item2, vw.is_dd, vw.is_city, vw.city_v_des_volt,
                        vw.same_tol_volt, vw.n_levels, compiled=compiled_for(level.shape[0]))


@kernel
def _node_states(line_state, owner, state_mult, n_nodes):
    out = np.zeros((line_state.shape[0], n_nodes), dtype=np.int64)
    for b in range(line_state.shape[0]):
        for v in range(owner.size):
            out[b, owner[v]] += line_state[b, v] * state_mult[v]
    return out


def node_states(vw: ViewIndex, line_state: np.ndarray) -> np.ndarray:
    """(B, N) state index of every distributor from view states (B, V)."""
    return _node_states(line_state, vw.owner, vw.state_mult, vw.n_nodes, compiled=compiled_for(line_state.shape[0]))


@kernel
def _observe(v_bus, v_prev, has_prev, level, own_bus, other_bus, line, n_item2, is_dd, is_city, city_v_des_volt,
             same_tol_volt, n_levels, owner, state_mult, n_nodes, n_dist, city_owner, city_volt_des):
    ls = _line_states(v_bus, v_prev, has_prev, level, own_bus, other_bus, line, n_item2, is_dd, is_city,
                      city_v_des_volt, same_tol_volt, n_levels)
    r = _local_rewards(v_bus, n_dist, city_owner, city_volt_des)
    return ls, _node_states(ls, owner, state_mult, n_nodes), r, _step_cost(r)


def observe(vw: ViewIndex, grid: Grid, v_bus: np.ndarray, v_bus_prev: np.ndarray | None, level: np.ndarray,
            compiled: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What a tick's solve shows: view states (B, V), node states (B, N), rewards (B, N), step costs (B,)."""
    return _observe(v_bus, v_bus if v_bus_prev is None else v_bus_prev, v_bus_prev is not None, level,
                    vw.own_bus, vw.other_bus, vw.line, vw.n_item2, vw.is_dd, vw.is_city, vw.city_v_des_volt,
                    vw.same_tol_volt, vw.n_levels, vw.owner, vw.state_mult, vw.n_nodes, grid.n_dist, grid.city_owner,
                    grid.city_v_des_volt, compiled=compiled_for(level.shape[0], compiled))


def decode_states(vw: ViewIndex, s: np.ndarray) -> np.ndarray:
    """(B, V) view states from node states (B, N): the inverse of ``node_states``."""
    return (s[:, vw.owner] // vw.state_mult) % vw.kind


def split_line_state(vw: ViewIndex, line_state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Items 1, 2 and 3 of view states (B, V)."""
    return line_state // (vw.n_item2 * 3), (line_state // 3) % vw.n_item2, line_state % 3


@kernel
def _requests(a, owner, action_mult):
    out = np.empty((a.shape[0], owner.size), dtype=np.int64)
    for b in range(a.shape[0]):
        for v in range(owner.size):
            out[b, v] = (a[b, owner[v]] // action_mult[v]) % 3 - 1
    return out


def requests(vw: ViewIndex, a: np.ndarray, compiled: bool | None = None) -> np.ndarray:
    """(B, V) per-line requests in {-1, 0, +1} from joint actions (B, N)."""
    a = np.ascontiguousarray(a, dtype=np.int64)
    return _requests(a, vw.owner, vw.action_mult, compiled=compiled_for(a.shape[0], compiled))


def joint_action(vw: ViewIndex, req: np.ndarray) -> np.ndarray:
    """(B, N) joint actions from per-view requests (B, V): the inverse of ``requests``."""
    return np.add.reduceat((req + 1) * vw.action_mult, vw.starts, axis=1)


def shortfall_volt(grid: Grid, v_bus: np.ndarray) -> np.ndarray:
    """(B, C) how far each city is below its desired voltage, V (0 when satisfied)."""
    v_city = v_bus[:, grid.n_dist : grid.n_unknown]
    return np.maximum(0.0, grid.city_v_des_volt - v_city)


@kernel
def _local_rewards(v_bus, n_dist, city_owner, city_v_des_volt):
    out = np.zeros((v_bus.shape[0], n_dist))
    for b in range(v_bus.shape[0]):
        for c in range(city_owner.size):  # fixed order: the same bits for any batch size
            short = city_v_des_volt[c] - v_bus[b, n_dist + c]
            out[b, city_owner[c]] -= short if short > 0.0 else 0.0
    return out


def local_rewards(grid: Grid, v_bus: np.ndarray) -> np.ndarray:
    """(B, N) reward R_i = -sum of the shortfalls of the cities on distributor i (docs/model.md section 4)."""
    return _local_rewards(v_bus, grid.n_dist, grid.city_owner, grid.city_v_des_volt,
                          compiled=compiled_for(v_bus.shape[0]))


def max_step_cost(grid: Grid) -> float:
    """The largest cost a tick can have, V: every city at 0 V (so |R_i| and |R| never exceed it)."""
    return float(np.sum(grid.city_v_des_volt))


@kernel
def _step_cost(r):
    cost = np.zeros(r.shape[0])
    for b in range(r.shape[0]):
        for i in range(r.shape[1]):
            cost[b] -= r[b, i]
    return cost


def step_cost(r: np.ndarray) -> np.ndarray:
    """(B,) step cost -sum_i R_i, summed in ascending node order."""
    return _step_cost(r, compiled=compiled_for(r.shape[0]))


def global_reward(r: np.ndarray) -> np.ndarray:
    """(B,) R = sum_i R_i in ascending node order, bit for bit what a row of all-ones weights sums to.

    Negation is exact, so this is -step_cost; adding 0.0 turns the -0.0 of a cost of 0 into 0.0.
    """
    return -step_cost(r) + 0.0


class Readings:
    """Each distributor's raw measurements, as its `obs` message carries them: the plant's and the engine's one way."""

    def __init__(self, grid: Grid, vw: ViewIndex) -> None:
        self.vw = vw
        self.line_ids = [int(grid.line_ids[li]) for li in vw.line]
        self.bounds = [*vw.starts.tolist(), int(vw.owner.size)]

    def __call__(self, v_bus: np.ndarray, level: np.ndarray) -> tuple[list[float], Callable[[int], tuple]]:
        """(every bus's voltage, lines(i)): lines(i) is distributor i's (line id, other end's voltage, level)s.

        ``v_bus`` and ``level`` are of one run (n_bus,) and (L,); a distributor's own voltage is v[i].
        """
        other_v, levels = v_bus[self.vw.other_bus].tolist(), level[self.vw.line].tolist()
        ids, bounds = self.line_ids, self.bounds

        def lines(i: int) -> tuple:
            lo, hi = bounds[i], bounds[i + 1]
            return tuple(zip(ids[lo:hi], other_v[lo:hi], levels[lo:hi], strict=True))

        return v_bus.tolist(), lines
