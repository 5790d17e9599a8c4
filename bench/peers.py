"""A grid's tick pattern as a HELICS federation (and a mosaik world), beside the Zenoh floor and a real dvf up.

Usage: python bench/peers.py --grid B [--ticks 3000] [--pairs 3] [--cores zmq,zmq_ss,tcp,tcp_ss,inproc]
                             [--timing global,distributed+restrictive,...] [--mosaik] [--no-floor] [--no-up]

The HELICS federation does no computation: a broker and one Python federate per role (the plant,
the orchestrator, each distributor), with value publications and subscriptions for the observation
(plant -> node), the request (node -> plant), the neighbour value (node -> its grid neighbours) and
the tick's cost (plant -> orchestrator), and one time request per tick in every federate. Every
federate is uninterruptible (a grant is the time it asked for, never an earlier one that a value
would cause). Each payload carries its tick, and every federate checks that it got the one the
pattern says. The plant and the orchestrator step on whole ticks and the nodes half a tick later
(time_offset 0.5): the plant's tick t publishes the observations (and the cost of t - 1), each
node's t + 1/2 reads its observation and publishes its request and neighbour value, and the plant's
t + 1 reads the requests, so a tick is one grant per federate. A node's t + 3/2 brings its
neighbours' values of tick t with the observation of t + 1, which is where a dvf node needs them.
(Whole ticks for all would need wait_for_current_time_update on every node, which HELICS refuses on
more than one federate: "Multiple federates declaring wait_for_current_time flag will result in
deadlock".)

--timing names how the federation keeps time, a comma-separated list run in turn: "distributed"
(HELICS's default: each federate's core negotiates its grants with the cores it depends on) or
"global" (the broker's global time coordinator grants every federate's time itself), each with
optional "+"-joined flags: "restrictive" (restrictive_time_policy on every federate and the
broker) and "single" (single_thread_federate: the federate and its core share one thread). The
default, global, is the fastest found here. Core "inproc" runs the whole federation as threads of
this process on one in-process core: a bound on what HELICS's coordination costs without any link.

--mosaik adds the same pattern as a mosaik 3 world: a simulator process per role (time-based, a step
a tick), this process as mosaik's scheduler; the requests and neighbour values on time-shifted
edges, as the federation has them.

Beside them run bench/floor.py's Zenoh floor (the same pattern over dvf's sessions) and a `dvf up
--learn-steps TICKS --eval-steps 0`; all of them --pairs times, alternating, then the medians. A
tick's figures are the plant's: ticks/s over the ticks, and p50/p99 of the intervals between its
ticks. CPU per tick is every process's user+sys CPU over the ticks (HELICS's broker and mosaik's
scheduler included), divided by the ticks; dvf up's counts its orchestrator's whole run, start-up
included. The last line is dvf up's ticks/s over that of the fastest HELICS federation that is not
in-process.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAYLOAD = b"x" * 96  # about the size of an encoded observation, as bench/floor.py's
DEADLINE_S = 300.0  # the longest one federation (or floor, or dvf up) may take before it is given up
CORES = ("zmq", "zmq_ss", "tcp", "tcp_ss", "inproc")
TIMINGS = ("distributed", "global")  # the broker's --timing
FLAGS = ("restrictive", "single")


class Failed(Exception):
    """A contender that did not finish its run: reported in its round, left out of the medians."""


def _free_port(span: int = 1) -> int:
    """A TCP port on loopback that is free, with the `span - 1` after it free too (a zmq broker takes a pair)."""
    for _ in range(200):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        if p + span >= 65535:
            continue
        ok = True
        for q in range(p + 1, p + span):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", q))
                except OSError:
                    ok = False
                    break
        if ok:
            return p
    raise SystemExit("no free port range found on 127.0.0.1")


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of process `pid`, all its threads, from /proc (for processes that are not this one)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _tick(payload: bytes) -> int:
    return int.from_bytes(payload[:4], "little", signed=True)


def _body(t: int) -> bytes:
    return t.to_bytes(4, "little", signed=True) + PAYLOAD


def _figures(stamps, cpu_s: float, ticks: int) -> dict:
    """ticks/s, p50/p99 of the intervals between the plant's ticks (stamps: ticks + 1 of them), CPU per tick."""
    dt = np.diff(stamps) * 1e3
    return {"ticks_per_s": ticks / (stamps[-1] - stamps[0]), "p50_ms": float(np.median(dt)),
            "p99_ms": float(np.percentile(dt, 99)), "cpu_ms": cpu_s / ticks * 1e3}


# ---- HELICS ----------------------------------------------------------------------------------------------------


def _timing(spec: str) -> tuple[str, set[str]]:
    """`global+single` -> ("global", {"single"}), checked."""
    base, *flags = spec.split("+")
    if base not in TIMINGS or not set(flags) <= set(FLAGS):
        raise SystemExit(f"unknown timing {spec!r}: one of {', '.join(TIMINGS)}, with +{', +'.join(FLAGS)}")
    return base, set(flags)


def _broker_init(n_feds: int, timing: str) -> str:
    base, flags = _timing(timing)
    return (f"--federates={n_feds} --loglevel=error --timing={base}"
            + (" --restrictive_time_policy" if "restrictive" in flags else ""))


def federate(role: str, name: str, core: str, init: str, grid: str, ticks: int, timing: str,
             broker_pid: int = 0, core_name: str = "") -> dict:
    """One federate's whole life: register, enter execution, `ticks` ticks of the pattern, finalize; its figures.

    The plant's figures are the tick's; every federate's "cpu_s" is its process's CPU over its ticks.
    """
    import helics as h

    from plant.grid import load_grid

    g = load_grid(grid)
    flags = _timing(timing)[1]
    half = 0.0 if role == "plant" else 0.5  # the nodes' and orchestrator's phase in a tick
    fi = h.helicsCreateFederateInfo()
    h.helicsFederateInfoSetCoreTypeFromString(fi, core)
    if core_name:  # a core already made in this process, which the federate joins
        h.helicsFederateInfoSetCoreName(fi, core_name)
    else:
        h.helicsFederateInfoSetCoreInitString(fi, init)
    h.helicsFederateInfoSetIntegerProperty(fi, h.HELICS_PROPERTY_INT_LOG_LEVEL, h.HELICS_LOG_LEVEL_ERROR)
    # A grant is exactly the time asked for: without this a value published half a tick earlier
    # would grant its receiver an extra, useless step in between.
    h.helicsFederateInfoSetFlagOption(fi, h.HELICS_FLAG_UNINTERRUPTIBLE, True)
    h.helicsFederateInfoSetTimeProperty(fi, h.HELICS_PROPERTY_TIME_PERIOD, 1.0)
    h.helicsFederateInfoSetTimeProperty(fi, h.HELICS_PROPERTY_TIME_OFFSET, half)
    if "restrictive" in flags:
        h.helicsFederateInfoSetFlagOption(fi, h.HELICS_FLAG_RESTRICTIVE_TIME_POLICY, True)
    if "single" in flags:
        h.helicsFederateInfoSetFlagOption(fi, h.HELICS_FLAG_SINGLE_THREAD_FEDERATE, True)
    fed = h.helicsCreateValueFederate(name, fi)
    h.helicsFederateInfoFree(fi)
    raw = h.HELICS_DATA_TYPE_RAW
    stamps: list[float] = []
    cpu0: list[tuple[float, float]] = []  # this process's and the broker's CPU at the first grant
    if role == "plant":
        obs = [h.helicsFederateRegisterGlobalPublication(fed, f"obs/{d}", raw, "") for d in g.distributors]
        cost = h.helicsFederateRegisterGlobalPublication(fed, "cost", raw, "")
        reqs = [h.helicsFederateRegisterSubscription(fed, f"req/{d}", "") for d in g.distributors]
        first = 0.0

        def step(t: int) -> float | None:  # its tick t: the requests of t - 1 in, the observations of t out
            if t:
                for s in reqs:
                    if (got := _tick(h.helicsInputGetBytes(s))) != t - 1:
                        raise RuntimeError(f"the plant at tick {t} has a request of tick {got}")
                h.helicsPublicationPublishBytes(cost, _body(t - 1))  # tick t - 1's, now its requests are in
            stamps.append(time.perf_counter())
            if t == ticks:
                return None
            body = _body(t)
            for p in obs:
                h.helicsPublicationPublishBytes(p, body)
            return t + 1.0
    elif role == "node":
        i = g.node_index(name)
        req = h.helicsFederateRegisterGlobalPublication(fed, f"req/{name}", raw, "")
        nb = h.helicsFederateRegisterGlobalPublication(fed, f"nb/{name}", raw, "")
        ob = h.helicsFederateRegisterSubscription(fed, f"obs/{name}", "")
        nbs = [h.helicsFederateRegisterSubscription(fed, f"nb/{g.distributors[j]}", "") for j in g.neighbours[i]]
        first = 0.5

        def step(t: int) -> float | None:  # at t + 1/2: the observation of t in, its request and value out
            if (got := _tick(h.helicsInputGetBytes(ob))) != t:
                raise RuntimeError(f"{name} at tick {t} has the observation of tick {got}")
            if t and any(_tick(h.helicsInputGetBytes(s)) < t - 1 for s in nbs):
                raise RuntimeError(f"{name} at tick {t} lacks a neighbour value of tick {t - 1}")
            body = _body(t)
            h.helicsPublicationPublishBytes(req, body)
            h.helicsPublicationPublishBytes(nb, body)
            return t + 1.5 if t + 1 < ticks else None
    else:
        costs = h.helicsFederateRegisterSubscription(fed, "cost", "")
        first = 1.5

        def step(t: int) -> float | None:  # at t + 1/2: the cost of t - 1 in
            if (got := _tick(h.helicsInputGetBytes(costs))) != t - 1:
                raise RuntimeError(f"the orchestrator at tick {t} has the cost of tick {got}")
            return t + 1.5 if t < ticks else None

    def next_time(granted: float) -> float | None:
        """The time to ask for after a grant of `granted` (0 on entering execution), or None when done."""
        if not cpu0:
            cpu0.append((_cpu_s(), _proc_cpu_s(broker_pid) if broker_pid else 0.0))
        return first if granted < first else step(round(granted - half))

    h.helicsFederateEnterExecutingMode(fed)
    try:
        t = next_time(0.0)
        while t is not None:
            t = next_time(h.helicsFederateRequestTime(fed, t))
        out = {"cpu_s": _cpu_s() - cpu0[0][0],
               "broker_cpu_s": (_proc_cpu_s(broker_pid) - cpu0[0][1]) if broker_pid else 0.0}
    finally:
        h.helicsFederateDisconnect(fed)
        h.helicsFederateFree(fed)
    return {**out, "stamps": stamps} if role == "plant" else out


def _federates(grid: str) -> list[tuple[str, str]]:
    from plant.grid import load_grid

    return [("plant", "plant"), ("orchestrator", "orchestrator"), *(("node", d) for d in load_grid(grid).distributors)]


def helics_run(core: str, grid: str, ticks: int, timing: str) -> dict:
    """One federation of the pattern on core type `core`: a broker process and a process per federate."""
    if core == "inproc":
        return _helics_inproc(grid, ticks, timing)
    feds = _federates(grid)
    port = _free_port(2)
    procs: list[subprocess.Popen] = []
    log = tempfile.TemporaryFile("w+")  # every process's stderr: a failure's last line is its reason
    try:
        broker = subprocess.Popen([sys.executable, __file__, "--broker", core, "--init",
                                   f"{_broker_init(len(feds), timing)} --port={port} --local_interface=127.0.0.1"],
                                  stdout=subprocess.PIPE, stderr=log, text=True)
        procs.append(broker)
        # The broker says when it listens: a federate that came first would wait out its connection timeout.
        if broker.stdout.readline().strip() != "up":
            raise Failed(f"the {core} broker did not start")
        for role, name in feds:
            init = f"--federates=1 --broker_address=127.0.0.1 --brokerport={port} --loglevel=error"
            if core in ("zmq", "tcp"):  # each core listens too: on a port picked free, not one the broker guesses
                init += f" --localport={_free_port(2)} --local_interface=127.0.0.1"
            procs.append(subprocess.Popen([sys.executable, __file__, "--federate", role, "--name", name, "--core", core,
                                           "--init", init, "--grid", grid, "--ticks", str(ticks), "--timing", timing,
                                           "--broker-pid", str(broker.pid if role == "plant" else 0)],
                                          stdout=subprocess.PIPE, stderr=log, text=True))
        deadline = time.monotonic() + DEADLINE_S
        res = {}
        for (_, name), p in zip(feds, procs[1:], strict=True):
            try:
                outs, _ = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise Failed(f"not done in {DEADLINE_S:.0f} s") from None
            if p.returncode != 0:
                log.seek(0)
                raise Failed(f"federate {name} failed (exit {p.returncode}): {log.read().strip()[-300:]}")
            res[name] = json.loads(outs.strip().splitlines()[-1])
        broker.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        log.close()
    cpu = sum(r["cpu_s"] + r["broker_cpu_s"] for r in res.values())  # the plant's counts the broker
    return _figures(res["plant"]["stamps"], cpu, ticks)


def _helics_inproc(grid: str, ticks: int, timing: str) -> dict:
    """The federation as threads of this process on one in-process core and broker: no links at all."""
    import helics as h

    feds = _federates(grid)
    tag = f"peers{os.getpid()}x{time.monotonic_ns()}"
    broker = h.helicsCreateBroker("inproc", f"b{tag}", _broker_init(len(feds), timing))
    core = h.helicsCreateCore("inproc", f"c{tag}", f"--federates={len(feds)} --broker=b{tag} --loglevel=error")
    res: dict[str, dict] = {}
    errors: list[BaseException] = []

    def run(role: str, name: str) -> None:
        try:
            res[name] = federate(role, name, "inproc", "", grid, ticks, timing, core_name=f"c{tag}")
        except BaseException as e:  # reported by the caller, which alone may stop the run
            errors.append(e)

    # Daemons: a federation that hangs past the deadline must not keep this process from exiting.
    threads = [threading.Thread(target=run, args=f, daemon=True) for f in feds]
    for th in threads:
        th.start()
    deadline = time.monotonic() + DEADLINE_S
    for th in threads:
        th.join(max(0.0, deadline - time.monotonic()))
    if any(th.is_alive() for th in threads) or errors:
        raise Failed(str(errors[0]) if errors else f"not done in {DEADLINE_S:.0f} s")
    h.helicsCoreFree(core)
    h.helicsBrokerWaitForDisconnect(broker, 10_000)
    h.helicsBrokerFree(broker)
    # Every federate's "cpu_s" is this one process's (all its threads, the broker's and core's too) over
    # its own ticks: the plant's, from its first grant to its last, is the whole federation's.
    return _figures(res["plant"]["stamps"], res["plant"]["cpu_s"], ticks)


def broker_main(core: str, init: str) -> None:
    """A broker of core type `core` in this process, until every federate has left (or the deadline)."""
    import helics as h

    b = h.helicsCreateBroker(core, "", init)
    print("up", flush=True)
    h.helicsBrokerWaitForDisconnect(b, int(DEADLINE_S * 1000))
    h.helicsBrokerFree(b)
    h.helicsCloseLibrary()


# ---- mosaik ----------------------------------------------------------------------------------------------------


def _text(t: int) -> str:
    """mosaik's values travel as JSON: the tick and PAYLOAD's length of padding, as text."""
    return f"{t:d} ".ljust(len(PAYLOAD), "x")


def _mosaik_sim(role: str):
    """A mosaik 3 simulator of one role: each step reads its inputs (checking their ticks) and sets its outputs.

    Its `expect` (a parameter of the simulator) is how many requests (the plant) or neighbour values (a node)
    each step brings.
    """
    import mosaik_api_v3

    class Role(mosaik_api_v3.Simulator):
        def __init__(self) -> None:
            super().__init__({"type": "time-based", "models": {"Role": {
                "public": True, "params": [], "attrs": ["obs", "req", "nb", "nb_in", "cost"]}}})
            self.t = -1
            self.expect = 0

        def init(self, sid, time_resolution=1.0, expect=0):  # mosaik's signatures, here and below
            self.expect = expect
            return self.meta

        def create(self, num, model, **params):
            return [{"eid": role, "type": model}]

        def step(self, time, inputs, max_advance):
            self.t = time
            got = inputs.get(role, {})

            def ticks(attr: str) -> list[int]:
                return [int(v.split()[0]) for v in got.get(attr, {}).values()]

            if role == "plant":
                if time and ticks("req") != [time - 1] * self.expect:
                    raise RuntimeError(f"the plant at tick {time} has the requests of ticks {ticks('req')}")
            elif role == "orchestrator":
                if time and ticks("cost") != [time - 1]:
                    raise RuntimeError(f"the orchestrator at tick {time} has the costs of ticks {ticks('cost')}")
            else:
                if ticks("obs") != [time]:
                    raise RuntimeError(f"{role} at tick {time} has the observations of ticks {ticks('obs')}")
                if time and ticks("nb_in") != [time - 1] * self.expect:
                    raise RuntimeError(f"{role} at tick {time} lacks a neighbour value of tick {time - 1}")
            return time + 1

        def get_data(self, outputs):
            data = {}
            for eid, attrs in outputs.items():
                # The plant's cost at tick t is tick t - 1's, whose requests it has just read.
                data[eid] = {a: _text(self.t - 1 if a == "cost" else self.t) for a in attrs}
            return data

    return Role()


def mosaik_run(grid: str, ticks: int) -> dict:
    """The pattern as a mosaik world: a simulator process per role, this process as the scheduler."""
    import mosaik
    import mosaik.scheduler

    from plant.grid import load_grid

    g = load_grid(grid)
    roles = ["plant", "orchestrator", *g.distributors]
    world = mosaik.World({r: {"cmd": f"{sys.executable} {__file__} --mosaik-sim {r} --addr %(addr)s"} for r in roles},
                         debug=False, configure_logging=False, skip_greetings=True)
    stamps: list[float] = []
    orig = mosaik.scheduler.step  # the plant's steps are the ticks: their start times, stamped

    async def timed_step(world_, sim, *a, **k):
        if sim.sid == "plant-0":
            stamps.append(time.perf_counter())
        return await orig(world_, sim, *a, **k)

    try:
        expect = {"plant": g.n_dist, **{d: len(g.neighbours[i]) for i, d in enumerate(g.distributors)}}
        ent = {r: world.start(r, expect=expect.get(r, 0)).Role() for r in roles}
        nodes = [ent[d] for d in g.distributors]
        world.connect(ent["plant"], ent["orchestrator"], "cost")
        for i, n in enumerate(nodes):
            world.connect(ent["plant"], n, "obs")
            # Requests and neighbour values reach their receivers a tick later, as the federation's:
            # a cycle in mosaik needs a time-shifted edge, and a node needs its neighbours' values of the tick before.
            world.connect(n, ent["plant"], "req", time_shifted=True, initial_data={"req": _text(-1)})
            for j in g.neighbours[i]:
                world.connect(n, nodes[j], ("nb", "nb_in"), time_shifted=True, initial_data={"nb": _text(-1)})
        kids = _children()
        mosaik.scheduler.step = timed_step
        cpu0 = _cpu_s() + sum(_proc_cpu_s(p) for p in kids)
        try:
            world.run(until=ticks + 1, print_progress=False, shutdown=False)
        except Exception as e:  # a simulator's failed check, or a lost one: mosaik's own error
            raise Failed(f"{type(e).__name__}: {e}") from None
        cpu1 = _cpu_s() + sum(_proc_cpu_s(p) for p in kids)
    finally:
        mosaik.scheduler.step = orig
        world.shutdown()
    if len(stamps) != ticks + 1:
        raise Failed(f"the plant stepped {len(stamps)} times, not {ticks + 1} (a simulator's check failed or it died)")
    return _figures(stamps, cpu1 - cpu0, ticks)


def mosaik_sim_main(role: str, addr: str) -> None:
    import asyncio

    import mosaik_api_v3

    host, port = addr.rsplit(":", 1)
    asyncio.run(mosaik_api_v3.run_as_client(_mosaik_sim(role), host, int(port)))


def _children() -> list[int]:
    me = str(os.getpid())
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "stat").read_text().rsplit(")", 1)[1].split()[1] == me:
                    kids.append(int(d.name))
            except OSError:
                continue
    return kids


# ---- the Zenoh floor and dvf up ----------------------------------------------------------------------------------


def floor_run(grid: str, ticks: int) -> dict:
    """bench/floor.py's floor of the grid, a process per distributor with dvf up's links, in a process of its own."""
    from plant.grid import load_grid

    code = ("import json, sys; sys.path[:0] = [sys.argv[1], sys.argv[1] + '/bench']; import floor; "
            "from dvf.cli.launcher import DEFAULT_LINKS; "
            "print(json.dumps(floor.plant(sys.argv[2], int(sys.argv[3]), 1, DEFAULT_LINKS)))")
    try:
        p = subprocess.run([sys.executable, "-c", code, str(ROOT), grid, str(ticks)], cwd=ROOT, capture_output=True,
                           text=True, timeout=DEADLINE_S)
    except subprocess.TimeoutExpired:
        raise Failed(f"not done in {DEADLINE_S:.0f} s") from None
    if p.returncode != 0:
        raise Failed(p.stderr.strip()[-500:])
    f = json.loads(p.stdout.strip().splitlines()[-1])
    cpu_us = f["plant_cpu_us"] + f["node_cpu_us"] * load_grid(grid).n_dist  # node_cpu_us is per distributor
    return {"ticks_per_s": f["ticks_per_second"], "p50_ms": f["p50_us"] / 1e3, "p99_ms": f["p99_us"] / 1e3,
            "cpu_ms": cpu_us / 1e3}


def up_run(grid: str, ticks: int) -> dict:
    """A real `dvf up` of `ticks` learning ticks; its summary's rate, tail and CPU over the ticks."""
    with tempfile.TemporaryDirectory(prefix="peers-up-") as d:
        try:
            p = subprocess.run([sys.executable, "-m", "dvf", "up", "--grid", grid, "--learn-steps", str(ticks),
                                "--eval-steps", "0", "--out", d, "--quiet"], cwd=ROOT, capture_output=True, text=True,
                               timeout=DEADLINE_S)
        except subprocess.TimeoutExpired:
            raise Failed(f"not done in {DEADLINE_S:.0f} s") from None
        if p.returncode != 0:
            raise Failed(p.stderr.strip()[-500:])
        s = json.loads((Path(d) / "summary.json").read_text())
    # The plant's and nodes' CPU with start-up left out, plus the orchestrator's whole run (it reports no
    # tick-only figure): its start-up counted against dvf, so the figure is an upper bound.
    cpu = sum(s["tick_cpu_seconds"].values()) + s["cpu_seconds"]["orchestrator"]
    return {"ticks_per_s": s["ticks_per_second"], "p50_ms": s["tick_us"]["p50"] / 1e3,
            "p99_ms": s["tick_us"]["p99"] / 1e3, "cpu_ms": cpu / ticks * 1e3}


# ---- the comparison ---------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", default="B")
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--pairs", type=int, default=3, help="rounds of every contender, alternating; medians printed")
    ap.add_argument("--cores", default=",".join(CORES), help=f"HELICS core types, of {', '.join(CORES)}")
    ap.add_argument("--timing", default="global",
                    help=f"HELICS timings, comma-separated: {' or '.join(TIMINGS)}, each with optional "
                    f"+{', +'.join(FLAGS)} (default global)")
    ap.add_argument("--mosaik", action="store_true", help="add the pattern as a mosaik 3 world")
    ap.add_argument("--no-floor", action="store_true", help="leave out the Zenoh floor")
    ap.add_argument("--no-up", action="store_true", help="leave out dvf up")
    ap.add_argument("--broker", help=argparse.SUPPRESS)
    ap.add_argument("--federate", help=argparse.SUPPRESS)
    ap.add_argument("--mosaik-sim", help=argparse.SUPPRESS)
    ap.add_argument("--addr", help=argparse.SUPPRESS)
    ap.add_argument("--name", help=argparse.SUPPRESS)
    ap.add_argument("--core", help=argparse.SUPPRESS)
    ap.add_argument("--init", help=argparse.SUPPRESS)
    ap.add_argument("--broker-pid", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.broker:
        broker_main(a.broker, a.init)
        return
    if a.federate:
        print(json.dumps(federate(a.federate, a.name, a.core, a.init, a.grid, a.ticks, a.timing, a.broker_pid)))
        return
    if a.mosaik_sim:
        mosaik_sim_main(a.mosaik_sim, a.addr)
        return
    grid = str(Path(a.grid).resolve()) if Path(a.grid).is_file() else a.grid
    runs: dict[str, object] = {}
    for timing in a.timing.split(","):
        _timing(timing)
        for core in a.cores.split(","):
            if core not in CORES:
                raise SystemExit(f"unknown core {core!r}: one of {', '.join(CORES)}")
            runs[f"helics {core} {timing}"] = lambda c=core, t=timing: helics_run(c, grid, a.ticks, t)
    if a.mosaik:
        runs["mosaik 3"] = lambda: mosaik_run(grid, a.ticks)
    if not a.no_floor:
        runs["zenoh floor"] = lambda: floor_run(grid, a.ticks)
    if not a.no_up:
        runs["dvf up"] = lambda: up_run(grid, a.ticks)
    got: dict[str, list[dict]] = {k: [] for k in runs}
    for i in range(a.pairs):
        for what, run in runs.items():  # every contender once a round: the machine's drift hits all alike
            try:
                r = run()
            except Failed as e:
                print(f"grid {a.grid}, round {i + 1}: {what}: failed: {e}", flush=True)
                continue
            got[what].append(r)
            print(f"grid {a.grid}, round {i + 1}: {what}: {r['ticks_per_s']:.0f} ticks/s, tick p50 {r['p50_ms']:.3f} "
                  f"ms, p99 {r['p99_ms']:.3f} ms, CPU {r['cpu_ms']:.3f} ms/tick", flush=True)
    print(f"\ngrid {a.grid}, {a.ticks} ticks, medians of {a.pairs} rounds:")
    print(f"{'':32s} {'ticks/s':>8s} {'p50 ms':>8s} {'p99 ms':>8s} {'CPU ms/tick':>12s}")
    med = {what: {k: float(np.median([r[k] for r in rs])) for k in ("ticks_per_s", "p50_ms", "p99_ms", "cpu_ms")}
           for what, rs in got.items() if rs}
    for what, m in med.items():
        lo, hi = min(r["ticks_per_s"] for r in got[what]), max(r["ticks_per_s"] for r in got[what])
        print(f"{what:32s} {m['ticks_per_s']:8.0f} {m['p50_ms']:8.3f} {m['p99_ms']:8.3f} {m['cpu_ms']:12.3f}"
              f"   ({lo:.0f}-{hi:.0f} ticks/s, {len(got[what])} runs)")
    distributed = {w: m["ticks_per_s"] for w, m in med.items() if w.startswith("helics") and " inproc " not in w}
    if "dvf up" in med and distributed:
        best = max(distributed, key=distributed.get)
        print(f"fastest distributed HELICS federation: {best}")
        print(f"ratio dvf-up/helics: {med['dvf up']['ticks_per_s'] / distributed[best]:.2f}")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
