"""`dvf up`: start the orchestrator, the plant and one process per distributor on this machine."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from apps import flags
from dvf.errors import UsageError
from dvf.transport import free_tcp_endpoint
from plant.grid import load_grid

STOP_GRACE_S = 10.0


def process_table(grid: str, common: list[str], out_dir: Path, endpoint: str) -> list[dict]:
    """[{role, id, argv}] of every process of a local run; any can be restarted by hand from argv."""
    g = load_grid(grid)
    py = [sys.executable, "-m"]
    peer = ["--connect", endpoint, "--listen", "tcp/127.0.0.1:0"]
    rows = [{"role": "orchestrator", "id": "orchestrator",
             "argv": [*py, "orchestrator", *common, "--listen", endpoint, "--out", str(out_dir)]},
            {"role": "plant", "id": "plant", "argv": [*py, "plant", *common, *peer]}]
    rows += [{"role": "node", "id": d, "argv": [*py, "node_agent", "--id", d, *common, *peer]} for d in g.distributors]
    return rows


def up(grid: str, common: list[str], out_dir: Path, endpoint: str | None = None) -> int:
    """Run every process of one run until the orchestrator ends; returns its exit code."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "events.jsonl").unlink(missing_ok=True)
    return _launch(process_table(grid, common, out_dir, endpoint or free_tcp_endpoint()), out_dir)


def resume(out_dir: Path) -> int:
    """Start a stopped run again from DIR/pids.json; every process restores from its checkpoint."""
    try:
        rows = json.loads((out_dir / "pids.json").read_text())
        assert isinstance(rows, list) and all({"role", "id", "argv"} <= set(r) for r in rows)
    except (OSError, ValueError, AssertionError):
        raise UsageError(f"{out_dir / 'pids.json'}: missing or not a pids.json written by dvf up; "
                         f"give the --out directory of an earlier run") from None
    return _launch([{k: r[k] for k in ("role", "id", "argv")} for r in rows], out_dir)


def _launch(rows: list[dict], out_dir: Path) -> int:
    logs = out_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen] = []
    files = []
    try:
        for row in rows:
            if row["role"] == "orchestrator":
                p = subprocess.Popen(row["argv"], env=env, stdout=sys.stdout, stderr=sys.stderr)
            else:
                f = (logs / f"{row['role']}-{row['id']}.log").open("a")
                files.append(f)
                p = subprocess.Popen(row["argv"], env=env, stdout=f, stderr=subprocess.STDOUT)
            row["pid"] = p.pid
            procs.append(p)
        (out_dir / "pids.json").write_text(json.dumps(rows, indent=1))
        rc = procs[0].wait()
        if rc < 0 and procs[1].poll() is None:
            # The orchestrator was killed, not finished: the run goes on without it until someone
            # starts it again (its argv is in pids.json); the plant ends when the run does.
            print(f"dvf up: the orchestrator was killed (signal {-rc}); the run goes on: restart it with "
                  f"the argv in {out_dir / 'pids.json'}", file=sys.stderr)
            rc = procs[1].wait()
        _stop(procs[1:], grace=STOP_GRACE_S)
        return rc
    except KeyboardInterrupt:
        _stop(procs, grace=STOP_GRACE_S)
        return 130
    finally:
        for f in files:
            f.close()


def _stop(procs: list[subprocess.Popen], grace: float) -> None:
    """Let processes end by themselves, then SIGTERM (clean close), then SIGKILL."""
    deadline = time.monotonic() + grace
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        for p in procs:
            if p.poll() is None and sig is not None:
                p.send_signal(sig)
        while time.monotonic() < deadline and any(p.poll() is None for p in procs):
            time.sleep(0.05)
        if all(p.poll() is not None for p in procs):
            return
        deadline = time.monotonic() + 3.0


def cmd_up(args: argparse.Namespace) -> int:
    """Every process of one distributed run on this machine, as Zenoh peers on loopback."""
    if args.resume is not None:
        code = resume(Path(args.resume))
        args.out = args.resume
    elif args.grid is None:
        raise UsageError("give --grid for a new run, or --resume DIR to continue a stopped one")
    else:
        code = _up_new(args)
    if code == 0:
        summary = json.loads((Path(args.out) / "summary.json").read_text())
        run = summary["runs"][0]
        print(f"{run['grid']}/{run['algorithm']} trial {run['trial']}: eval avg cost {run['eval_avg_cost']}, "
              f"{summary.get('ticks_per_second')} ticks/s, cost_series_sha256 {run['cost_series_sha256'][:16]}...")
    return code


def _up_new(args: argparse.Namespace) -> int:
    rc = flags.run_config(args)
    args.run_id = rc.run_id
    if args.checkpoint_dir is None:
        # A fresh run: checkpoints of an earlier run in the same directory must not leak into it.
        ckpt = Path(args.out) / "checkpoints"
        shutil.rmtree(ckpt, ignore_errors=True)
        args.checkpoint_dir = str(ckpt)
    return up(rc.grid_file, flags.common_argv(args), Path(args.out))


def register(sub: argparse._SubParsersAction) -> None:
    """Add `dvf up`."""
    p = sub.add_parser("up", help="a whole distributed run on this machine (one process per distributor)")
    flags.add_run(p, grid_required=False)
    p.add_argument("--out", default="runs/up", help="output directory (default runs/up)")
    p.add_argument("--resume", metavar="DIR", help="continue the stopped run in DIR (its pids.json and checkpoints)")
    p.set_defaults(func=cmd_up)
