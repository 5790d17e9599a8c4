"""Distributed tick rate: ticks/s and tick period p50/p99 of `dvf up` on grids B and D, beside a Zenoh
ping-pong round trip between two Python processes measured in the same run; with each process's CPU
per tick (all threads, and the main thread; start-up left out), its start-up and its peak memory.
First, a node's own work per tick in a warm loop with no messaging at all (what its CPU in a run is
compared with).

Usage: python bench/ticks.py [--ticks 4000] [--grids B,D] [--algorithm dvf]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def own_work(grid: str = "B", node: int = 1, ticks: int = 5000) -> dict[str, float]:
    """Microseconds per tick of what a node does with its messages, in one warm loop: the same calls."""
    import numpy as np

    from dvf import wire
    from dvf.config import load_experiment
    from dvf.ticks import Timeline, act_and_value
    from node_agent.agent import TabularAgents
    from node_agent.qlearning import weighted_sum
    from node_agent.weights import weight_rows
    from plant import spaces
    from plant.grid import load_grid

    cfg, g = load_experiment(), load_grid(grid)
    tl = Timeline(cfg.protocol, cfg.learning)
    agents = TabularAgents(g.n_states[[node]], g.n_actions[[node]], [node], [0], tl)
    views = spaces.view_index(g).select(np.array([node]))
    lines = tuple(int(g.line_ids[li]) for li in views.line)
    nbrs = list(g.neighbours[node])
    obs = wire.encode(wire.Obs("r", 1, "plant", state=5, act_state=None, reward=-0.5, final=False, v_own_volt=0.98,
                               lines=tuple((li, 0.97, 2) for li in lines)))
    nb = wire.encode(wire.Neighbour("r", 1, g.distributors[nbrs[0]], value=-3.2, reward=-0.1))
    spent = dict.fromkeys(("decode", "act", "requests", "encode", "learn"), 0.0)
    s_prev = a_prev = None
    for t in range(ticks):
        t0 = time.perf_counter()
        o = wire.decode(obs, "r", wire.Obs)
        got = [wire.decode(nb, "r", wire.Neighbour) for _ in nbrs]
        t1 = time.perf_counter()
        s_next = np.array([[o.state]])
        a, v = act_and_value(agents, t, s_next, None, False)
        t2 = time.perf_counter()
        req = spaces.requests(views, a)[0]
        t3 = time.perf_counter()
        wire.encode(wire.Request("r", t, "D", lines=lines, requests=tuple(int(x) for x in req)))
        wire.encode(wire.Neighbour("r", t, "D", value=float(v[0, 0]), reward=o.reward))
        t4 = time.perf_counter()
        if s_prev is not None:
            wr, wv = weight_rows("dvf", node, nbrs, g.n_dist)
            r_vec, v_vec = np.zeros((1, g.n_dist)), np.zeros((1, g.n_dist))
            r_vec[0, node], v_vec[0, node] = o.reward, float(v[0, 0])
            for j, m in zip(nbrs, got, strict=True):
                r_vec[0, j], v_vec[0, j] = m.reward, m.value
            terms = weighted_sum(wr[None, None], r_vec), weighted_sum(wv[None, None], v_vec)
            agents.learn(t - 1, s_prev, a_prev, *terms)
        t5 = time.perf_counter()
        s_prev, a_prev = s_next, a
        for k, dt in zip(spent, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
            spent[k] += dt
    return {k: v / ticks * 1e6 for k, v in spent.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=4000)
    ap.add_argument("--grids", default="B,D")
    ap.add_argument("--algorithm", default="dvf")
    a = ap.parse_args()
    from bench.pingpong import run as pingpong

    own = own_work()
    print(f"a node's own work per tick in a warm loop (grid B, node D1, no messaging): {sum(own.values()):.0f} us ("
          + ", ".join(f"{k} {v:.1f}" for k, v in own.items()) + ")")
    rtt = pingpong(3000, 100)
    print(f"zenoh ping-pong round trip (2 Python processes, loopback): median {rtt['median_us']:.0f} us, "
          f"p99 {rtt['p99_us']:.0f} us")
    for g in a.grids.split(","):
        with tempfile.TemporaryDirectory() as d:
            learn = a.ticks * 3 // 4
            p = subprocess.run([sys.executable, "-m", "apps.cli", "up", "--grid", g, "--algorithm", a.algorithm,
                                "--learn-steps", str(learn), "--eval-steps", str(a.ticks - learn), "--out", d],
                               cwd=ROOT, capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(f"dvf up failed on grid {g}: {p.stderr[-500:]}")
            s = json.loads((Path(d) / "summary.json").read_text())
        tu = s["tick_us"]
        cpu = {w: v / a.ticks * 1e6 for w, v in s["tick_cpu_seconds"].items()}
        main = {f"node/{k}": d["main_thread_cpu_s"] for k, d in s["nodes"].items()}
        n = len(s["nodes"])
        nodes = sorted(v for w, v in cpu.items() if w.startswith("node/"))
        init = sorted(v for w, v in s["startup_s"].items() if w.startswith("node/"))
        rss = sorted(v for w, v in s["rss_mib"].items() if w.startswith("node/"))
        print(f"grid {g} ({n} node processes + plant + orchestrator, {a.algorithm}): {s['ticks_per_second']:.0f} "
              f"ticks/s; tick period p50 {tu['p50']:.0f} us, p99 {tu['p99']:.0f} us = "
              f"{tu['p50'] / rtt['median_us']:.1f}x the round trip")
        print(f"  CPU per tick without start-up: plant {cpu['plant/plant']:.0f} us, node mean "
              f"{sum(nodes) / n:.0f} us (max {nodes[-1]:.0f}; main thread mean "
              f"{sum(main.values()) / n / a.ticks * 1e6:.0f} us incl. start-up), orchestrator "
              f"{s['cpu_seconds']['orchestrator'] / a.ticks * 1e6:.0f} us incl. start-up")
        print(f"  node start-up (launch to first tick) median {init[n // 2]:.2f} s, max {init[-1]:.2f} s; "
              f"node peak RSS median {rss[n // 2]:.0f} MiB, max {rss[-1]:.0f} MiB; plant "
              f"{s['rss_mib']['plant/plant']:.0f} MiB")

if __name__ == "__main__":
    main()
