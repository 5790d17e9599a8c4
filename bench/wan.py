"""Grid B over an impaired network: each process on a namespace "host", under delay, loss, reordering, slow links and
partitions, against a clean run and the in-process engine's cost series.

Usage: python bench/wan.py [--quick] [--ticks N] [--only 'NAME;...'] [--gossip-links] [--rto-min-ms MS] [--thin]

Needs root (network namespaces; bench/netlab.py builds them). The plant, the orchestrator and nodes D0-D3 each run
in a host of their own on one bridge; every impairment sits in the switch namespace between them. Per condition it
prints ticks/s, the tick period's p50 and p99 (the plant's, from summary.json), the bytes the switch forwarded per
tick, the node-ticks held, neighbour links that were lost and never came back, and whether the cost series is the
engine's (`same result: yes|no`). Under `--recovery continue` a fault may change the result (that is the mode's
point); under `exact` it must not.

Each node also --connects to the plant's and its lower-numbered neighbours' endpoints, as `dvf up` has it
(dvf.cli.launcher.dials), so that Zenoh dials a link again when it closes; --gossip-links leaves them to Zenoh's
gossip, which never makes a closed link again while both ends keep their other links (docs/distributed.md).
--rto-min-ms and --thin set the hosts' TCP retransmission floor (a route's rto_min) and thin-stream timeouts.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.netlab import Events, NetLab, available, stop_all  # noqa: E402 - after the path is set
from dvf.cli.launcher import dials  # noqa: E402
from plant.grid import load_grid  # noqa: E402

NODES = ("D0", "D1", "D2", "D3")
HOSTS = ("orch", "plant", *NODES)
ORCH_PORT, PLANT_PORT, NODE_PORT = 7447, 7448, 7450  # fixed ports: the lab's hosts have nothing else on them
LEASE_MS = 1000  # dvf's default
START_DEADLINE_S = 120  # from launch to the first tick, also under 25 ms of delay
DVF = [sys.executable, "-m", "dvf"]
GRID = load_grid("B")


@dataclass(frozen=True)
class Condition:
    """One network condition of the benchmark, and how the run is made."""

    name: str
    ticks: int = 0  # 0: the benchmark's --ticks
    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder: float = 0.0
    rate_mbit: float = 0.0
    partition_s: float = 0.0  # node D1's host cut off for this long, a third of the way in
    recovery: str = "continue"
    lease_ms: int = LEASE_MS
    neighbour_links: bool = True  # nodes connect to the plant and their earlier neighbours (dvf.cli.launcher.dials)
    cut_link_s: float = 0.0  # only the D0-D1 link cut for this long, a third of the way in (both keep the others)
    hold_cut_s: float = 0.0  # then kept cut until both have logged neighbour-left, at most this much longer
    rto_min_ms: float | None = None
    thin: bool = False
    quick: bool = False  # in the --quick subset
    notes: list[str] = field(default_factory=list)


# Ticks of a run with a cut, a third of the way in: the run ticks on meanwhile (D1 held), at up to about
# 1,000 ticks/s here, so a 3 s cut must leave some 3,000 ticks after it for the links to come back in.
CUT_TICKS = 9000


def conditions(ticks: int) -> list[Condition]:
    """Every condition of the full benchmark, clean first (ticks scaled down where each tick waits on delay)."""
    cut = max(ticks, CUT_TICKS)
    return [
        Condition("clean", quick=True),
        Condition("delay 0.5 ms +-10 %", delay_ms=0.5, jitter_ms=0.05, quick=True),
        Condition("delay 5 ms +-10 %", ticks=max(200, ticks // 4), delay_ms=5, jitter_ms=0.5, quick=True),
        Condition("delay 25 ms +-10 %", ticks=max(100, ticks // 15), delay_ms=25, jitter_ms=2.5, quick=True),
        Condition("reorder 25 %, 2+-1 ms", ticks=max(200, ticks // 3), delay_ms=2, jitter_ms=1, reorder=0.25,
                  quick=True),
        Condition("loss 1 %", loss=0.01, quick=True),
        Condition("loss 5 %", ticks=max(300, ticks // 4), loss=0.05, quick=True),
        Condition("loss 1 %, rto_min 5 ms", loss=0.01, rto_min_ms=5, quick=True),
        Condition("loss 5 %, lease 500 ms", ticks=max(300, ticks // 4), loss=0.05, lease_ms=500, quick=True),
        Condition("1 Mbit/s links", rate_mbit=1, quick=True),
        Condition("partition D1 3 s < lease 5 s", ticks=cut, partition_s=3, lease_ms=5000),
        Condition("partition D1 3 s < lease 5 s, exact", ticks=cut, partition_s=3, lease_ms=5000, recovery="exact",
                  quick=True),
        Condition("partition D1 3 s > lease 1 s", ticks=cut, partition_s=3, quick=True),
        Condition("link D0-D1 cut 3 s > lease 1 s", ticks=cut, cut_link_s=3, quick=True),
        Condition("partition D1 3 s > lease 1 s, exact", ticks=cut, partition_s=3, recovery="exact", quick=True),
        Condition("delay 5 ms, loss 1 %, D1 cut 3 s, exact", ticks=max(200, ticks // 4), delay_ms=5, jitter_ms=0.5,
                  loss=0.01, partition_s=3, recovery="exact"),
    ]


def engine_sha(ticks: int, _cache: dict = {}) -> str:  # noqa: B006 - a cache across calls, on purpose
    """The in-process engine's cost_series_sha256 of grid B, dvf, seed 0, trial 0 for this many ticks."""
    if ticks not in _cache:
        from dvf.config import ExperimentConfig, ProtocolConfig
        from dvf.engine.local import LocalEngine, RunSpec
        from dvf.results import cost_sha256
        from plant.grid import load_grid

        learn, evals = split(ticks)
        cfg = ExperimentConfig(protocol=ProtocolConfig(learn_steps=learn, eval_steps=evals))
        _cache[ticks] = cost_sha256(LocalEngine(load_grid("B"), cfg, [RunSpec("dvf", 0)]).run()[0])
    return _cache[ticks]


def split(ticks: int) -> tuple[int, int]:
    """Learning and evaluation ticks of a run of `ticks`."""
    return ticks - ticks // 4, ticks // 4


def wait_for(cond, timeout: float, poll: float = 0.1) -> bool:
    """Poll cond() until true (True) or timeout seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True


def severed(evs: list[dict]) -> list[str]:
    """Neighbour pairs where a node logged neighbour-left and never neighbour-joined again while the other lived."""
    left: dict[tuple[str, str], int] = {}
    for k, e in enumerate(evs):
        who = e.get("who", "").removeprefix("node/")
        if e["event"] == "neighbour-left":
            left[(who, e["neighbour"])] = k
        elif e["event"] == "neighbour-joined":
            left.pop((who, e["neighbour"]), None)
    last = {e["id"]: e["event"] for e in evs if e["event"] in ("leave", "join") and e.get("role") == "node"}
    return sorted(f"{a}-{b}@{evs[k]['tick']}" for (a, b), k in left.items() if last.get(b) != "leave")


def zenoh_log_env(out: Path, level: str) -> dict:
    """Environment that makes every dvf process log Zenoh's own messages at `level` (RUST_LOG syntax) to stderr.

    dvf never starts Zenoh's logger, so a sitecustomize module on PYTHONPATH does, before dvf's first session.
    """
    d = out / "zenoh-log"
    d.mkdir(exist_ok=True)
    (d / "sitecustomize.py").write_text("import zenoh\nzenoh.init_log_from_env_or('error')\n")
    return {"PYTHONPATH": f"{d}:{ROOT}", "RUST_LOG": level}


def run_condition(lab: NetLab, c: Condition, ticks: int, out: Path, tag: str, verbose: bool,
                  zenoh_log: str | None = None) -> dict:
    """One run of grid B under condition c; its figures."""
    lab.clear()
    for h in HOSTS:
        lab.tune_tcp(h, c.rto_min_ms, c.thin)
    if c.loss:
        lab.set_loss(c.loss)
    if c.delay_ms or c.reorder:
        lab.delay(c.delay_ms, c.jitter_ms, c.reorder)
    if c.rate_mbit:
        for h in HOSTS:
            lab.set_rate(h, c.rate_mbit)
    learn, evals = split(ticks)
    ck = out / "checkpoints"
    run = ["--grid", "B", "--algorithm", "dvf", "--learn-steps", str(learn), "--eval-steps", str(evals),
           "--run-id", f"wan-{tag}", "--checkpoint-dir", str(ck), "--checkpoint-every", "250",
           "--tick-timeout", "2", "--lease-ms", str(c.lease_ms), "--recovery", c.recovery, "--start-timeout", "90"]
    orch_ep = f"tcp/{lab.addr('orch')}:{ORCH_PORT}"
    env = zenoh_log_env(out, zenoh_log) if zenoh_log else None
    procs = [lab.start("orch", [*DVF, "orchestrator", *run, "--listen", orch_ep, "--out", str(out), "--quiet"],
                       out / "orch.log", env)]
    orch = procs[0]
    procs.append(lab.start("plant", [*DVF, "plant", *run, "--connect", orch_ep, "--listen",
                                     f"tcp/{lab.addr('plant')}:{PLANT_PORT}"], out / "plant.log", env))
    groups = [[d] for d in NODES]
    for k, d in enumerate(NODES):
        argv = [*DVF, "node", "--id", d, *run, "--connect", orch_ep, "--listen", f"tcp/{lab.addr(d)}:{NODE_PORT}"]
        if c.neighbour_links:  # as dvf up does: links a tick needs are ones Zenoh dials again when they close
            for peer in dials(GRID, groups, k):
                argv += ["--connect", f"tcp/{lab.addr(peer)}:{PLANT_PORT if peer == 'plant' else NODE_PORT}"]
        procs.append(lab.start(d, argv, out / f"node-{d}.log", env))
    ev = Events(out / "events.jsonl")
    res: dict = {"name": c.name, "ticks": ticks, "recovery": c.recovery}
    try:
        t_launch = time.monotonic()
        if not wait_for(lambda: ev.poll() and ev.last_tick >= 0 or orch.poll() is not None, START_DEADLINE_S):
            res["error"] = f"no tick within {START_DEADLINE_S} s"
            return res
        res["startup_s"] = round(time.monotonic() - t_launch, 1)
        frames0, bytes0 = lab.forwarded()
        tick0 = ev.last_tick
        if c.partition_s:
            if wait_for(lambda: ev.poll() and ev.last_tick >= ticks // 3 or orch.poll() is not None, 300):
                t_cut = time.monotonic()
                with lab.partitioned("D1"):
                    time.sleep(c.partition_s)  # the fault's duration, deliberately
                res["cut_at"] = ev.last_tick
                res["partition_s"] = round(time.monotonic() - t_cut, 1)
        if c.cut_link_s:
            if wait_for(lambda: ev.poll() and ev.last_tick >= ticks // 3 or orch.poll() is not None, 300):
                t_cut, wall_cut, seen = time.monotonic(), time.time(), len(ev.poll())

                def lost() -> list[dict]:
                    return [e for e in ev.poll()[seen:] if e["event"] == "neighbour-left"
                            and (e.get("who"), e.get("neighbour")) in (("node/D0", "D1"), ("node/D1", "D0"))]

                with lab.cut_between("D0", "D1"):
                    time.sleep(c.cut_link_s)  # the fault's duration, deliberately
                    if c.hold_cut_s:  # how long a side takes to give the other up varies: wait for both to
                        wait_for(lambda: len(lost()) >= 2 or orch.poll() is not None, c.hold_cut_s)
                res["cut_at"] = ev.last_tick
                res["partition_s"] = round(time.monotonic() - t_cut, 1)
                res["left_after_s"] = [round(e["time"] - wall_cut, 2) for e in lost()]
        # Nothing waits forever: a condition gets ten times the time a run at 10 ticks/s would take, at most 15 min.
        deadline = min(900, 60 + ticks / 10 * 10)
        sever_look = None
        t_end = time.monotonic() + deadline
        while orch.poll() is None and time.monotonic() < t_end:
            time.sleep(0.2)
            evs = ev.poll()
            if sever_look is None and any(e["event"] == "neighbour-left" for e in evs):
                sever_look = time.monotonic() + 3  # look at the TCP links a moment after a neighbour went
            if sever_look is not None and time.monotonic() > sever_look and "links" not in res:
                res["links"] = {h: lab.connections(h) for h in NODES}
        if orch.poll() is None:
            res["error"] = f"the run did not finish within {deadline:g} s (last tick {ev.last_tick})"
            return res
        frames1, bytes1 = lab.forwarded()
        res["rc"] = orch.returncode
    finally:
        delay_stats = lab.clear_delay()
        stop_all(procs, grace=15)
    evs = ev.poll()
    res["events"] = {k: sum(1 for e in evs if e["event"] == k) for k in
                     ("neighbour-left", "neighbour-joined", "leave", "join", "rollback", "timeout", "resend")}
    res["severed"] = severed(evs)
    if delay_stats:
        res["delay_link"] = delay_stats
    summary_path = out / "summary.json"
    if res["rc"] != 0 or not summary_path.exists():
        res["error"] = f"orchestrator exit code {res['rc']}: {(out / 'orch.log').read_text()[-300:]}"
        return res
    s = json.loads(summary_path.read_text())
    done = max(1, ticks - 1 - tick0)
    res.update(tps=s["ticks_per_second"], p50_ms=s["tick_us"]["p50"] / 1000, p99_ms=s["tick_us"]["p99"] / 1000,
               held=s["held_ticks"], bytes_per_tick=(bytes1 - bytes0) / done,
               frames_per_tick=(frames1 - frames0) / done,
               sha=s["runs"][0]["cost_series_sha256"], may_differ=s.get("may_differ_from_clean_run", []))
    res["same"] = res["sha"] == engine_sha(ticks)
    if verbose:
        print(f"    {json.dumps({k: v for k, v in res.items() if k not in ('sha',)})}", flush=True)
    return res


def row(r: dict, clean_tps: float | None) -> str:
    """One condition's line."""
    if "error" in r:
        return f"{r['name']:<40} {r['ticks']:>6}  ERROR: {r['error']}"
    rel = f"{r['tps'] / clean_tps:5.0%}" if clean_tps else "    -"
    notes = []
    if r.get("severed"):
        notes.append("severed " + ",".join(r["severed"]))
    ev = r["events"]
    if ev["leave"]:
        notes.append(f"{ev['leave']} leave/{ev['join']} join")
    if ev["rollback"]:
        notes.append(f"{ev['rollback']} rollback")
    if "left_after_s" in r:
        notes.append("neighbour-left " + (", ".join(f"{x:g}" for x in r["left_after_s"]) + " s after the cut"
                                          if r["left_after_s"] else "never, while cut"))
    if r.get("may_differ"):
        notes.append(f"summary: may differ ({len(r['may_differ'])} causes)")
    if "delay_link" in r:
        d = r["delay_link"]
        notes.append(f"link {d['packets'] / max(d['wall_s'], 1e-9):.0f} pkt/s, {d['cpu_s']:.1f} s CPU, "
                     f"{d['reordered']} reordered")
    return (f"{r['name']:<40} {r['ticks']:>6} {r['tps']:>8.1f} {rel} {r['p50_ms']:>7.2f} {r['p99_ms']:>8.2f} "
            f"{r['bytes_per_tick']:>8.0f} {r['held']:>5}  {'; '.join(notes) or '-'}  "
            f"same result: {'yes' if r['same'] else 'no'}")


# The model of a tick (docs/distributed.md#a-model-of-the-tick-rate). Its critical path is the plant's obs to each
# node and each node's req back: two one-way delays, and 8 frames of grid B that a loss can hold up until TCP
# resends (about rto_min, 200 ms, after it; a second loss doubles that). At a rate limit, the plant's port sends
# 4 obs frames and a cost frame a tick, about 1 kB (149 B of msgpack, Zenoh's framing, 66 B of TCP/IP/Ethernet).
CRITICAL_FRAMES = 8
RESEND_MS = 210.0  # the first resend after a lost frame: rto_min 200 ms plus the RTT and the timer's rounding
PLANT_BYTES_PER_TICK = 1000


def model_ms(c: Condition, r: dict, clean_ms: float) -> tuple[str, float] | None:
    """The model's formula and tick period (ms) for condition c, from the clean run's tick; None if it has none."""
    if c.partition_s or c.cut_link_s:
        return None
    if c.delay_ms or c.reorder:
        return f"2 x {c.delay_ms:g} ms + clean", 2 * c.delay_ms + clean_ms
    if c.rate_mbit:
        per_ms = c.rate_mbit * 1e6 / 8 / 1000
        return f"{PLANT_BYTES_PER_TICK} B / {per_ms:.0f} B/ms", max(clean_ms, PLANT_BYTES_PER_TICK / per_ms)
    if c.loss:
        held = 1 - (1 - c.loss) ** CRITICAL_FRAMES
        resend = r["p99_ms"] - r["p50_ms"] if c.rto_min_ms else RESEND_MS * (1 + 2 * c.loss)
        how = "p99 - p50" if c.rto_min_ms else "rto_min + RTT"
        return f"clean + {held:.3f} x {resend:.0f} ms ({how})", clean_ms + held * resend
    return None


def model_table(conds: list[Condition], results: list[dict]) -> list[str]:
    """One markdown row per modelled condition: formula, model tick, measured tick, gap."""
    clean = next((r for r in results if r["name"] == "clean" and "tps" in r), None)
    if clean is None:
        return []
    out = ["| condition | model | model tick | measured tick | gap |", "|---|---|---|---|---|"]
    for c, r in zip(conds, results, strict=True):
        m = model_ms(c, r, 1000 / clean["tps"]) if "tps" in r else None
        if m is not None:
            meas = 1000 / r["tps"]
            out.append(f"| {c.name} | {m[0]} | {m[1]:.1f} ms | {meas:.1f} ms | {100 * (meas - m[1]) / m[1]:+.0f} % |")
    return out


HEADER = (f"{'condition':<40} {'ticks':>6} {'ticks/s':>8} {'rel':>5} {'p50 ms':>7} {'p99 ms':>8} {'B/tick':>8} "
          f"{'held':>5}  notes")


def main() -> None:
    """Run the conditions and print one line each."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a subset that runs in under 10 minutes")
    ap.add_argument("--ticks", type=int, default=0, help="ticks per run (default 3000, --quick 2000)")
    ap.add_argument("--only", default="", help="conditions to run: parts of their names, separated by ';'")
    ap.add_argument("--gossip-links", action="store_true",
                    help="nodes connect to the orchestrator only, learning the plant and neighbours by gossip")
    ap.add_argument("--rto-min-ms", type=float, default=None, help="the hosts' TCP rto_min (default the kernel's)")
    ap.add_argument("--thin", action="store_true", help="net.ipv4.tcp_thin_linear_timeouts=1 in every host")
    ap.add_argument("--lease-ms", type=int, default=None, help="every condition's lease (default: its own)")
    ap.add_argument("--zenoh-log", default=None, help="RUST_LOG filter for Zenoh's own log in each process's log")
    ap.add_argument("--keep", type=Path, default=None, help="keep every run's directory under this one")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args()
    why = available()
    if why:
        raise SystemExit(f"bench/wan.py: {why}")
    ticks = a.ticks or (2000 if a.quick else 3000)
    conds = [c for c in conditions(ticks) if not a.quick or c.quick]
    if a.only:
        wanted = [w.strip() for w in a.only.split(";")]
        conds = [c for c in conds if c.name == "clean" or any(w in c.name for w in wanted)]
    conds = [replace(c, neighbour_links=c.neighbour_links and not a.gossip_links,
                     rto_min_ms=c.rto_min_ms or a.rto_min_ms, thin=c.thin or a.thin,
                     lease_ms=a.lease_ms or c.lease_ms) for c in conds]
    import tempfile

    base = a.keep or Path(tempfile.mkdtemp(prefix="dvf-wan-"))
    t0 = time.monotonic()
    knobs = [f"lease {LEASE_MS} ms unless named", "tick-timeout 2 s", "checkpoint-every 250"]
    if a.gossip_links:
        knobs.append("links to the plant and neighbours by gossip only")
    if a.rto_min_ms:
        knobs.append(f"rto_min {a.rto_min_ms:g} ms")
    if a.thin:
        knobs.append("thin-stream timeouts")
    print(f"grid B, dvf, 6 hosts (orch, plant, D0-D3) on one switch; {', '.join(knobs)}; runs in {base}", flush=True)
    for t in sorted({c.ticks or ticks for c in conds}):
        engine_sha(t)
    print(HEADER, flush=True)
    clean_tps = None
    results = []
    with NetLab(HOSTS, base / "lab", tag="wan") as lab:
        for k, c in enumerate(conds):
            n = c.ticks or ticks
            out = base / f"{k:02d}-{c.name.replace(' ', '_').replace('/', '_').replace('%', 'pc')}"
            shutil.rmtree(out, ignore_errors=True)  # a kept directory of an earlier run: its checkpoints would refuse
            out.mkdir(parents=True)
            r = run_condition(lab, c, n, out, f"{os.getpid()}-{k}", a.verbose, a.zenoh_log)
            results.append(r)
            if c.name == "clean" and "tps" in r:
                clean_tps = r["tps"]
            print(row(r, clean_tps), flush=True)
            if r.get("links"):
                print(f"    TCP links a few s after a neighbour-left: "
                      f"{'; '.join(f'{h}: {sorted(set(v))}' for h, v in r['links'].items())}", flush=True)
    rows = model_table(conds, results)
    if rows:
        print(f"the model of a tick against the measured one (clean tick {1000 / results[0]['tps']:.2f} ms):")
        print("\n".join(rows))
    (base / "results.json").write_text(json.dumps(results, indent=1))
    print(f"{len(conds)} conditions in {time.monotonic() - t0:.0f} s; figures in {base / 'results.json'}")


if __name__ == "__main__":
    main()
