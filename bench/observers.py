"""A stalled observer beside a run: held ticks and result of `dvf up` with a reader that never reads, or reads slowly.

Usage: python bench/observers.py [--runs 2] [--how never,slow] [--mode peer,client] [--learn-steps 12000]
                                 [--eval-steps 2000] [--seed 5]

For each case it starts `dvf up --grid B` from the current directory (so it measures the checkout it is run
in: run it from a base commit's worktree to compare), links tests/observer.py to the orchestrator's endpoint
two seconds in for 6 s, and prints the held ticks, the evaluation cost and whether the cost series is the
clean run's (the in-process engine's, which a clean distributed run equals bit for bit).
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
OBSERVER = ROOT / "tests" / "observer.py"
WAIT_S = 120.0  # s a run may take to start or to end


def _wait_for(path: Path, deadline: float) -> None:
    while not path.exists():
        if time.monotonic() > deadline:
            raise SystemExit(f"bench/observers.py: {path} never appeared; see the run's logs beside it")
        time.sleep(0.05)


def one_run(out: Path, mode: str, how: str, run_flags: list[str]) -> dict:
    """One `dvf up` with an observer of `mode` behaving as `how`; its summary."""
    out.mkdir(parents=True)
    with (out.parent / f"{out.name}.log").open("wb") as log:
        up = subprocess.Popen([sys.executable, "-m", "dvf", "up", *run_flags, "--out", str(out), "--quiet"],
                              stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + WAIT_S
        _wait_for(out / "pids.json", deadline)
        argv = next(r["argv"] for r in json.loads((out / "pids.json").read_text()) if r["role"] == "orchestrator")
        endpoint, run = argv[argv.index("--listen") + 1], argv[argv.index("--run-id") + 1]
        time.sleep(2.0)  # the scenario: the observer links two seconds into the run
        subprocess.run([sys.executable, str(OBSERVER), endpoint, mode, f"dvf/{run}/**", how, "6"], cwd=ROOT,
                       capture_output=True, timeout=60)
        up.wait(timeout=WAIT_S)
    finally:
        if up.poll() is None:
            up.kill()
    if not (out / "summary.json").exists():  # the run failed: dvf up's last line says why
        lines = (out.parent / f"{out.name}.log").read_text().strip().splitlines()
        return {"failed": lines[-1] if lines else f"dvf up exited {up.returncode}"}
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    """Print one line per run of each case, and the clean run's figures first."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--how", default="never,slow")
    ap.add_argument("--mode", default="peer,client")
    ap.add_argument("--learn-steps", type=int, default=12000)
    ap.add_argument("--eval-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from dvf.config import ExperimentConfig, ProtocolConfig
    from dvf.engine.local import LocalEngine, RunSpec
    from dvf.results import record
    from plant.grid import load_grid

    run_flags = ["--grid", "B", "--algorithm", "dvf", "--seed", str(args.seed), "--learn-steps",
                 str(args.learn_steps), "--eval-steps", str(args.eval_steps)]
    cfg = ExperimentConfig(protocol=ProtocolConfig(learn_steps=args.learn_steps, eval_steps=args.eval_steps,
                                                   seed=args.seed))
    clean = record("B", "dvf", 0, cfg, LocalEngine(load_grid("B"), cfg, [RunSpec("dvf", 0)]).run()[0])
    print(f"clean run: eval avg cost {clean.eval_avg_cost:.4f}, sha {clean.cost_series_sha256[:16]}")
    with tempfile.TemporaryDirectory(prefix="dvf-observers-") as tmp:
        for mode in args.mode.split(","):
            for how in args.how.split(","):
                for k in range(args.runs):
                    s = one_run(Path(tmp) / f"{mode}-{how}-{k}", mode, how, run_flags)
                    if "failed" in s:
                        print(f"{mode:6} observer, {how:5} reads, run {k}: failed: {s['failed']}", flush=True)
                        continue
                    rec = s["runs"][0]
                    same = "yes" if rec["cost_series_sha256"] == clean.cost_series_sha256 else "no"
                    print(f"{mode:6} observer, {how:5} reads, run {k}: {s['held_ticks']:6d} held ticks, "
                          f"{s['ticks_per_second']:7.1f} ticks/s, eval avg cost {rec['eval_avg_cost']:.4f}, "
                          f"same result: {same}", flush=True)


if __name__ == "__main__":
    main()
