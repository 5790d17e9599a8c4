"""The message floor of a tick: a grid's exact message pattern over Zenoh with no computation at all.

Usage: python bench/floor.py [--grid B,D] [--ticks 5000]

One "plant" process puts an observation for every distributor and waits for every request; one
process per distributor answers each observation with a request and a neighbour message and
waits for its neighbours' messages, as `dvf up` does, with the same sessions, publishers and
receive path (dvf.service), but no decoding, learning or physics. Its tick rate is the ceiling
any implementation of the design reaches on this machine with zenoh-python; the real run's rate
is printed beside it, from a `dvf up` of the same length, with each process's CPU per tick (start-up
taken off) and a node's and the plant's own work: that CPU minus the floor's.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAYLOAD = b"x" * 96  # about the size of an encoded observation


def _tick_of(payload: bytes) -> int:
    return int.from_bytes(payload[:4], "little")


def node(endpoint: str, grid: str, name: str, ticks: int) -> None:
    from dvf.service import Service
    from dvf.transport import TransportConfig
    from plant.grid import load_grid

    g = load_grid(grid)
    nbrs = [g.distributors[j] for j in g.neighbours[g.node_index(name)]]
    with Service(TransportConfig(connect=(endpoint,), listen=("tcp/127.0.0.1:0",)), "floor", "node", name) as svc:
        svc.subscribe(f"floor/obs/{name}", "obs")
        for j in nbrs:
            svc.subscribe(f"floor/nb/{j}", "nb")
        req, nb = svc.publisher(f"floor/req/{name}"), svc.publisher(f"floor/nb/{name}")
        svc.watch_liveliness(svc.keys.alive_all)
        svc.announce()
        seen: dict[int, int] = {}  # tick -> neighbour messages of it so far
        early: list = []  # observations that came while waiting for something else
        live: set[str] = set()

        def take(item) -> None:
            if item.tag == "nb":
                k = _tick_of(item.payload)
                seen[k] = seen.get(k, 0) + 1
            elif item.tag == "obs":
                early.append(item)
            elif item.tag == "alive" and not item.delete:
                live.add(item.key.split("/")[4])

        def pump(done) -> bool:
            while not done():
                item = svc.get(30.0)
                if item is None:
                    return False
                take(item)
            return True

        # A neighbour's token follows its subscriptions: once seen, puts to it are not lost.
        if not pump(lambda: live >= set(nbrs)):
            return
        cpu0 = _cpu_s()
        for t in range(ticks):
            if not pump(lambda: bool(early)):
                return
            early.pop()
            body = t.to_bytes(4, "little") + PAYLOAD
            req.put(body)
            nb.put(body)
            if not pump(lambda t=t: seen.get(t, 0) >= len(nbrs)):  # this tick's neighbour terms, as a learner waits
                return
            seen.pop(t, None)
        print(json.dumps({"tick_cpu_s": _cpu_s() - cpu0}), flush=True)  # the ticks' CPU, start-up left out


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def plant(grid: str, ticks: int) -> dict:
    from dvf.service import Service, wait_until
    from dvf.transport import TransportConfig, free_tcp_endpoint
    from plant.grid import load_grid

    g = load_grid(grid)
    ep = free_tcp_endpoint()
    with Service(TransportConfig(listen=(ep,)), "floor", "plant", "plant") as svc:
        svc.subscribe("floor/req/*", "req")
        svc.watch_liveliness(svc.keys.alive_all)
        pubs = [svc.publisher(f"floor/obs/{d}") for d in g.distributors]
        svc.announce()
        kids = [subprocess.Popen([sys.executable, __file__, "--node", ep, "--grid", grid, "--id", d,
                                  "--ticks", str(ticks)], stdout=subprocess.PIPE, text=True) for d in g.distributors]
        alive: set[str] = set()

        def all_live() -> bool:
            item = svc.get(0.05)
            if item is not None and item.tag == "alive" and not item.delete:
                alive.add(item.key.split("/")[4])
            return alive >= set(g.distributors)

        if not wait_until(all_live, 60.0, poll=0):
            raise SystemExit("the node processes did not come up within 60 s")
        time.sleep(0.5)  # let gossip finish linking the nodes to each other before timing
        stamps = np.empty(ticks + 1)
        self0 = resource.getrusage(resource.RUSAGE_SELF)
        stamps[0] = time.perf_counter()
        for t in range(ticks):
            body = t.to_bytes(4, "little") + PAYLOAD
            for p in pubs:
                p.put(body)
            got = 0
            while got < len(pubs):
                item = svc.get(30.0)
                if item is None:
                    raise SystemExit(f"a request of tick {t} never came")
                if item.tag == "req" and _tick_of(item.payload) == t:
                    got += 1
            stamps[t + 1] = time.perf_counter()
        self1 = resource.getrusage(resource.RUSAGE_SELF)
        node_cpu_s = [json.loads(k.communicate(timeout=30)[0].strip().splitlines()[-1])["tick_cpu_s"] for k in kids]
    dt = np.diff(stamps) * 1e6
    plant_cpu = (self1.ru_utime + self1.ru_stime - self0.ru_utime - self0.ru_stime) / ticks * 1e6
    node_cpu = sum(node_cpu_s) / len(node_cpu_s) / ticks * 1e6
    return {"ticks_per_second": ticks / (stamps[-1] - stamps[0]), "p50_us": float(np.median(dt)),
            "p99_us": float(np.percentile(dt, 99)), "plant_cpu_us": plant_cpu, "node_cpu_us": node_cpu}


def real_run(grid: str, ticks: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        learn = ticks * 3 // 4
        p = subprocess.run([sys.executable, "-m", "apps.cli", "up", "--grid", grid, "--learn-steps", str(learn),
                            "--eval-steps", str(ticks - learn), "--out", d], cwd=ROOT, capture_output=True,
                           text=True)
        if p.returncode != 0:
            raise SystemExit(f"dvf up failed: {p.stderr[-500:]}")
        return json.loads((Path(d) / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default="B,D", help="grids, comma-separated")
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--node", help=argparse.SUPPRESS)
    ap.add_argument("--id", help=argparse.SUPPRESS)
    ap.add_argument("--no-real", action="store_true", help="skip the dvf up run")
    a = ap.parse_args()
    if a.node:
        node(a.node, a.grid, a.id, a.ticks)
        return
    for grid in a.grid.split(","):
        f = plant(grid, a.ticks)
        print(f"grid {grid} message floor (no computation): {f['ticks_per_second']:.0f} ticks/s, tick p50 "
              f"{f['p50_us']:.0f} us, p99 {f['p99_us']:.0f} us; CPU per tick: plant {f['plant_cpu_us']:.0f} us, "
              f"node mean {f['node_cpu_us']:.0f} us (start-up left out)")
        if a.no_real:
            continue
        s = real_run(grid, a.ticks)
        cpu = {w: v / a.ticks * 1e6 for w, v in s["tick_cpu_seconds"].items()}
        nodes = [v for w, v in cpu.items() if w.startswith("node/")]
        node_mean = sum(nodes) / len(nodes)
        print(f"grid {grid} dvf up, same length: {s['ticks_per_second']:.0f} ticks/s, tick p50 "
              f"{s['tick_us']['p50']:.0f} us, p99 {s['tick_us']['p99']:.0f} us "
              f"({s['ticks_per_second'] / f['ticks_per_second']:.0%} of the floor, p99/p50 "
              f"{s['tick_us']['p99'] / s['tick_us']['p50']:.1f}); CPU per tick without start-up: plant "
              f"{cpu['plant/plant']:.0f} us (own work {cpu['plant/plant'] - f['plant_cpu_us']:.0f} us), node mean "
              f"{node_mean:.0f} us, max {max(nodes):.0f} us (own work {node_mean - f['node_cpu_us']:.0f} us)")

if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
