"""Distributed tick rate: ticks/s and tick period p50/p99 of `dvf up` on grids B and D, beside a Zenoh
ping-pong round trip between two Python processes measured in the same run.

Usage: python bench/ticks.py [--ticks 4000] [--grids B,D] [--algorithm dvf]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=4000)
    ap.add_argument("--grids", default="B,D")
    ap.add_argument("--algorithm", default="dvf")
    a = ap.parse_args()
    from bench.pingpong import run as pingpong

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
        cpu = s["cpu_seconds"]
        n = len(s["nodes"])
        print(f"grid {g} ({n} node processes + plant + orchestrator, {a.algorithm}): {s['ticks_per_second']:.0f} "
              f"ticks/s; tick period p50 {tu['p50']:.0f} us, p99 {tu['p99']:.0f} us = "
              f"{tu['p50'] / rtt['median_us']:.1f}x the round trip; CPU per tick: plant "
              f"{cpu['plant/plant'] / a.ticks * 1e6:.0f} us, node mean "
              f"{sum(v for k, v in cpu.items() if k.startswith('node/')) / n / a.ticks * 1e6:.0f} us, orchestrator "
              f"{cpu['orchestrator'] / a.ticks * 1e6:.0f} us (start-up included)")


if __name__ == "__main__":
    main()
