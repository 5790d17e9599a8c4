"""A node's own work per tick: the real Node, in one process, fed a run's messages straight into its inbox.

Usage: python bench/node_tick.py [--grid B] [--node D1] [--ticks 4000] [--repeat 5] [--against DIR]

The node runs its whole tick loop (inbox, decoding, checks, act, puts, learn) as in `dvf up`, on a
Zenoh session of its own with nobody listening: what it receives is put in its inbox beforehand (the
plant's observations and its neighbours' values, encoded as on the wire, in the order a run brings
them), so nothing but the node's own thread is timed. The figure is main-thread CPU per tick, with
start-up taken off (two lengths of run, their difference). What the Zenoh threads cost to bring the
messages is the floor's (bench/floor.py), not counted here. --against DIR times the checkout at DIR
(a git worktree of another commit, say) in the same way, alternating with this one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def node_cpu_s(grid: str, name: str, ticks: int) -> float:
    """Main-thread CPU seconds of one Node's whole run of `ticks` ticks, fed from its inbox."""
    from dvf import wire
    from dvf.config import ExperimentConfig, ProtocolConfig, RunConfig
    from dvf.service import Item, Service, drive
    from dvf.transport import TransportConfig, free_tcp_endpoint
    from node_agent.service import Node
    from plant import spaces
    from plant.grid import load_grid

    g = load_grid(grid)
    learn = ticks * 3 // 4
    rc = RunConfig.of(g, "dvf", 0, ExperimentConfig(protocol=ProtocolConfig(learn_steps=learn,
                                                                            eval_steps=ticks - learn)), "bench")
    i = g.node_index(name)
    nbrs = [g.distributors[j] for j in g.neighbours[i]]
    keys = wire.Keys(rc.run_id)
    rng = np.random.default_rng(0)
    r_max = spaces.max_step_cost(g)
    items: list[Item] = [Item("alive", keys.alive(role, ident, "0"), b"", False)
                         for role, ident in [("orchestrator", "orchestrator"), ("plant", "plant"),
                                             *(("node", j) for j in nbrs)]]
    items.append(Item("ctl", keys.ctl, wire.encode(wire.Control(rc.run_id, 0, "orchestrator", cmd="start",
                                                                until=ticks + 1, expected=())), False))
    n_states = int(g.n_states[i])
    for t in range(ticks + 1):
        reward = None if t == 0 else -float(rng.uniform(0, r_max))
        items.append(Item("obs", keys.obs(name), wire.encode(wire.Obs(
            rc.run_id, t, "plant", state=int(rng.integers(n_states)), act_state=None, reward=reward,
            final=t == ticks, v_own_volt=0.97, lines=tuple((int(li), 0.96, 2) for li in g.line_ids[:2]))), False))
        for j in nbrs:
            items.append(Item("nb", keys.nb(j), wire.encode(wire.Neighbour(
                rc.run_id, t, j, value=-float(rng.uniform(0, 10 * r_max)), reward=reward)), False))
    items.append(Item("ctl", keys.ctl, wire.encode(wire.Control(rc.run_id, 1, "orchestrator", cmd="stop",
                                                                until=0, expected=())), False))
    with Service(TransportConfig(listen=(free_tcp_endpoint(),)), rc.run_id, "node", name) as svc:
        node = Node(svc, rc, name)
        for it in items:
            svc._q.put(it)
        cpu0 = time.thread_time()
        drive(node.steps(), svc)
        spent = time.thread_time() - cpu0
        if node.updates != learn:
            raise SystemExit(f"the node made {node.updates} updates, not {learn}: the feed is wrong")
    return spent


def per_tick_us(grid: str, name: str, ticks: int, checkout: Path) -> float:
    """us of main-thread CPU per tick, start-up taken off: runs of ticks / 4 and of ticks, in fresh processes."""
    out = []
    for n in (ticks // 4, ticks):
        p = subprocess.run([sys.executable, __file__, "--child", "--grid", grid, "--node", name, "--ticks", str(n)],
                           env={**os.environ, "PYTHONPATH": str(checkout)}, cwd=checkout, capture_output=True,
                           text=True, check=False)
        if p.returncode != 0:
            raise SystemExit(f"the node run in {checkout} failed: {p.stderr.strip().splitlines()[-1:]}")
        out.append(json.loads(p.stdout.strip().splitlines()[-1])["cpu_s"])
    return (out[1] - out[0]) / (ticks - ticks // 4) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default="B")
    ap.add_argument("--node", default="D1")
    ap.add_argument("--ticks", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=5, help="measurements of each checkout (alternating)")
    ap.add_argument("--against", help="another checkout to time the same way, alternating with this one")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps({"cpu_s": node_cpu_s(a.grid, a.node, a.ticks)}))
        return
    checkouts = [ROOT] + ([Path(a.against).resolve()] if a.against else [])
    got: dict[Path, list[float]] = {c: [] for c in checkouts}
    for _ in range(a.repeat):
        for c in checkouts:
            got[c].append(per_tick_us(a.grid, a.node, a.ticks, c))
    for c, v in got.items():
        print(f"grid {a.grid}, node {a.node}, {c}: main-thread CPU per tick median {np.median(v):.1f} us "
              f"(min {min(v):.1f}, max {max(v):.1f}, {len(v)} runs)")
    if a.against:
        print(f"ratio {checkouts[1].name} / this checkout: {np.median(got[checkouts[1]]) / np.median(got[ROOT]):.2f}")


if __name__ == "__main__":
    if "--child" not in sys.argv:  # a child imports the checkout on its PYTHONPATH
        sys.path.insert(0, str(ROOT))
    main()
