"""A network lab of Linux namespaces: hosts on a bridge in a switch namespace, with loss, partitions, rate and delay.

Every host is a network namespace with one interface, eth0, whose veth peer `p-<host>` is a port of the
bridge br0 in the switch namespace. All impairments act in the switch namespace, on the path between
hosts, never on a host's own interface (where TCP would learn of a drop locally and resend at once):

* loss and partitions: nftables in the bridge family, on the bridge's forward hook (`numgen random`
  drops a share of every forwarded frame; a partition drops every frame from or to one port);
* rate: a token bucket (tbf) on a host's switch-side port, towards the host, and on an ifb device that
  the port's ingress is redirected to, from the host;
* delay, jitter and reordering: the kernel here has no netem, so every forwarded IPv4 packet is handed
  to a userspace verdict loop over NFQUEUE (iptables' target, which br_netfilter applies to bridged
  frames; nft's own `queue` is not built into this kernel) that accepts each one after its delay.
  Packets stay in the kernel; the loop sees only their ids (copy mode "meta"), so the cost is one
  netlink message in and one out per packet (`python -m bench.netlab delay ...` runs it).

The lab has no default route anywhere and no link outside its namespaces; its names carry the
creating process's pid, and everything it made is removed on exit, after an error or a SIGTERM.

Usage as a script (in the switch namespace, started by NetLab.delay): python -m bench.netlab delay ...
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import os
import random
import resource
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IP = shutil.which("ip") or "/usr/sbin/ip"
NFT = shutil.which("nft") or "/usr/sbin/nft"
IPTABLES = shutil.which("iptables") or "/usr/sbin/iptables"
TC = shutil.which("tc") or "/usr/sbin/tc"
TABLE = "netlab"  # the nftables bridge table in the switch namespace
QUEUE = 0  # the NFQUEUE number the delay link serves


class LabError(RuntimeError):
    """A lab that cannot be built or an impairment that cannot be applied; the message names the command."""


def run(argv: Sequence[str], check: bool = True, timeout: float = 20, stdin: str | None = None) -> str:
    """Run a command with a deadline; its stdout, or LabError naming the command and its stderr."""
    try:
        p = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout, input=stdin, cwd=ROOT)
    except subprocess.TimeoutExpired:
        raise LabError(f"{' '.join(argv)}: no answer within {timeout:g} s") from None
    if check and p.returncode != 0:
        raise LabError(f"{' '.join(argv)}: {p.stderr.strip() or p.returncode}")
    return p.stdout


def available() -> str | None:
    """None if this process can build a lab here, else the reason it cannot."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if not Path(IP).exists():
        return "iproute2's `ip` not found"
    probe = f"nlprobe{os.getpid()}"
    try:
        run([IP, "netns", "add", probe])
    except LabError as e:
        return f"cannot create a network namespace here: {e}"
    run([IP, "netns", "del", probe], check=False)
    return None


class NetLab:
    """N host namespaces on one bridge in a switch namespace; start processes in hosts, impair the links."""

    def __init__(self, hosts: Sequence[str], workdir: Path, tag: str = "nl") -> None:
        if len(hosts) > 200:
            raise LabError("at most 200 hosts on one /24")
        self.hosts = list(hosts)
        self.workdir = Path(workdir)
        pid = os.getpid()
        self.prefix = f"{tag}{pid}-"
        self.net = f"10.{214 + pid % 40}.{pid // 40 % 250}"  # a /24 of its own per pid
        self.namespaces: list[str] = []
        self.procs: list[subprocess.Popen] = []
        self.files: list = []
        self.delay_proc: subprocess.Popen | None = None
        self.delay_stats: dict | None = None
        self.rates: set[str] = set()
        self._old_term = None
        self._closed = False

    # ---- names ---------------------------------------------------------------------------------
    def ns(self, host: str) -> str:
        """The namespace of host ("sw" is the switch)."""
        return f"{self.prefix}{host.lower()}"

    @property
    def sw(self) -> str:
        """The switch namespace."""
        return self.ns("sw")

    def addr(self, host: str) -> str:
        """host's IPv4 address."""
        return f"{self.net}.{self.hosts.index(host) + 10}"

    def port(self, host: str) -> str:
        """The bridge port (switch-side veth end) of host."""
        return f"p-{host.lower()}"[:15]

    # ---- life cycle ----------------------------------------------------------------------------
    def __enter__(self) -> NetLab:
        # SIGTERM would end the process without unwinding `with`; make it an exception so that close() runs.
        self._old_term = signal.signal(signal.SIGTERM, _raise_exit)
        try:
            self.build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add_ns(self, name: str) -> None:
        run([IP, "netns", "del", name], check=False)  # a leftover of a killed run with the same pid
        run([IP, "netns", "add", name])
        self.namespaces.append(name)
        run([IP, "-n", name, "link", "set", "lo", "up"])

    def build(self) -> None:
        """Create the switch (bridge br0, the nft table) and every host on it."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        sw = self.sw
        self._add_ns(sw)
        run([IP, "-n", sw, "link", "add", "br0", "type", "bridge"])
        run([IP, "-n", sw, "link", "set", "br0", "up"])
        for host in self.hosts:
            ns, port = self.ns(host), self.port(host)
            self._add_ns(ns)
            run([IP, "-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", port, "netns", sw])
            run([IP, "-n", sw, "link", "set", port, "master", "br0"])
            run([IP, "-n", sw, "link", "set", port, "up"])
            run([IP, "-n", ns, "addr", "add", f"{self.addr(host)}/24", "dev", "eth0"])
            run([IP, "-n", ns, "link", "set", "eth0", "up"])
        # The forward hook counts every frame between hosts (bytes per tick) before any impairment drops it;
        # "part" holds partitions and "loss" the random drops, so that each can be flushed alone.
        self.nft(f"""table bridge {TABLE} {{
  chain part {{ }}
  chain loss {{ }}
  chain fw {{ type filter hook forward priority -10; policy accept; counter; jump part; jump loss; }}
}}""")
        # bridge-nf-call-iptables is on by default in a new namespace; turn it off until a delay needs it, so
        # that no bridged frame takes the IPv4 hooks' detour when nothing is queued.
        self.sysctl(None, "net.bridge.bridge-nf-call-iptables", "0", check=False)

    def close(self) -> None:
        """Stop every process started here and remove every namespace (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        self.clear_delay()
        stop_all(self.procs)
        for f in self.files:
            f.close()
        for name in reversed(self.namespaces):
            run([IP, "netns", "del", name], check=False)
        if self._old_term is not None:
            signal.signal(signal.SIGTERM, self._old_term)

    # ---- commands and processes ------------------------------------------------------------------
    def exec(self, host: str | None, argv: Sequence[str], check: bool = True, timeout: float = 20) -> str:
        """Run argv in host's namespace (None: the switch) and wait for it; its stdout."""
        return run([IP, "netns", "exec", self.ns(host) if host else self.sw, *argv], check=check, timeout=timeout)

    def nft(self, script: str) -> None:
        """Load an nft script in the switch namespace."""
        run([IP, "netns", "exec", self.sw, NFT, "-f", "-"], stdin=script)

    def sysctl(self, host: str | None, key: str, value: str, check: bool = True) -> None:
        """Set a sysctl in host's namespace (None: the switch)."""
        self.exec(host, ["sysctl", "-qw", f"{key}={value}"], check=check)

    def start(self, host: str, argv: Sequence[str], log: Path | str, env: dict | None = None,
              cwd: Path | str = ROOT) -> subprocess.Popen:
        """Start argv in host's namespace in a session of its own, stdout and stderr to log."""
        f = Path(log).open("w")
        self.files.append(f)
        p = subprocess.Popen([IP, "netns", "exec", self.ns(host), *argv], cwd=cwd, stdout=f,
                             stderr=subprocess.STDOUT, start_new_session=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.procs.append(p)
        return p

    def stop(self, procs: Sequence[subprocess.Popen] | None = None, grace: float = 10) -> None:
        """SIGTERM procs (default: all started here), SIGKILL what is left after grace seconds."""
        stop_all(self.procs if procs is None else procs, grace)

    # ---- impairments -----------------------------------------------------------------------------
    def set_loss(self, p: float) -> None:
        """Drop a share p of every frame the switch forwards, independently per frame (0 clears)."""
        script = f"flush chain bridge {TABLE} loss\n"
        if p > 0:
            # numgen draws 0..999999 per frame: a frame is dropped when its draw is below p * 1e6
            script += f"add rule bridge {TABLE} loss numgen random mod 1000000 < {round(p * 1e6)} counter drop\n"
        self.nft(script)

    def partition(self, host: str, on: bool = True) -> None:
        """Cut host off the switch (every frame from or to its port dropped), or heal it (on=False)."""
        port = self.port(host)
        if on:
            self.nft(f'add rule bridge {TABLE} part iifname "{port}" drop\n'
                     f'add rule bridge {TABLE} part oifname "{port}" drop\n')
        else:
            rules = json.loads(self.exec(None, [NFT, "-j", "-a", "list", "chain", "bridge", TABLE, "part"]))
            handles = [r["rule"]["handle"] for r in rules["nftables"] if "rule" in r
                       and f'"{port}"' in json.dumps(r["rule"]["expr"])]
            self.nft("".join(f"delete rule bridge {TABLE} part handle {h}\n" for h in handles))

    @contextlib.contextmanager
    def partitioned(self, host: str) -> Iterator[None]:
        """Host cut off for the duration of the `with` block, healed on the way out whatever happens."""
        self.partition(host)
        try:
            yield
        finally:
            self.partition(host, on=False)

    @contextlib.contextmanager
    def cut_between(self, a: str, b: str) -> Iterator[None]:
        """Every frame between hosts a and b dropped for the `with` block (both keep their other links)."""
        pa, pb = self.port(a), self.port(b)
        self.nft(f'add rule bridge {TABLE} part iifname "{pa}" oifname "{pb}" drop\n'
                 f'add rule bridge {TABLE} part iifname "{pb}" oifname "{pa}" drop\n')
        try:
            yield
        finally:
            rules = json.loads(self.exec(None, [NFT, "-j", "-a", "list", "chain", "bridge", TABLE, "part"]))
            handles = [r["rule"]["handle"] for r in rules["nftables"] if "rule" in r
                       and f'"{pa}"' in (e := json.dumps(r["rule"]["expr"])) and f'"{pb}"' in e]
            self.nft("".join(f"delete rule bridge {TABLE} part handle {h}\n" for h in handles))

    def set_rate(self, host: str, mbit: float, burst_bytes: int = 6000, latency_ms: int = 100) -> None:
        """Limit host's link to mbit Mbit/s each way: tbf on its port towards it, and on an ifb from it."""
        sw, port, ifb = self.sw, self.port(host), f"ifb-{host.lower()}"[:15]
        tbf = ["tbf", "rate", f"{mbit}mbit", "burst", str(burst_bytes), "latency", f"{latency_ms}ms"]
        self.clear_rate(host)
        run([TC, "-n", sw, "qdisc", "add", "dev", port, "root", *tbf])
        # From the host: its frames enter the switch at the port's ingress, where no qdisc can queue, so they
        # are redirected to an ifb device whose egress (with its own tbf) hands them back to the bridge.
        run([IP, "-n", sw, "link", "add", ifb, "type", "ifb"])
        run([IP, "-n", sw, "link", "set", ifb, "up"])
        run([TC, "-n", sw, "qdisc", "add", "dev", ifb, "root", *tbf])
        run([TC, "-n", sw, "qdisc", "add", "dev", port, "handle", "ffff:", "ingress"])
        run([TC, "-n", sw, "filter", "add", "dev", port, "parent", "ffff:", "protocol", "all", "u32", "match",
             "u32", "0", "0", "action", "mirred", "egress", "redirect", "dev", ifb])
        self.rates.add(host)

    def clear_rate(self, host: str) -> None:
        """Remove host's rate limit (if any)."""
        sw, port, ifb = self.sw, self.port(host), f"ifb-{host.lower()}"[:15]
        run([TC, "-n", sw, "qdisc", "del", "dev", port, "root"], check=False)
        run([TC, "-n", sw, "qdisc", "del", "dev", port, "ingress"], check=False)
        run([IP, "-n", sw, "link", "del", ifb], check=False)
        self.rates.discard(host)

    def delay(self, delay_ms: float, jitter_ms: float = 0.0, reorder: float = 0.0, seed: int = 0) -> None:
        """Hold every forwarded IPv4 packet delay_ms +- jitter_ms (uniform) in the userspace link before it goes on.

        reorder is the share of packets sent on at once (no delay), so that they overtake those held; jitter
        reorders too, where packets come closer together than twice the jitter. Each packet is delayed once,
        on its way through the switch: a one-way delay of delay_ms between any two hosts (RTT twice that).
        """
        self.clear_delay()
        stats = self.workdir / f"delay-link-{len(self.files)}.json"
        argv = [sys.executable, "-m", "bench.netlab", "delay", "--delay-ms", str(delay_ms), "--jitter-ms",
                str(jitter_ms), "--reorder", str(reorder), "--seed", str(seed), "--stats", str(stats)]
        f = (self.workdir / "delay-link.log").open("a")
        self.files.append(f)
        self.delay_proc = subprocess.Popen([IP, "netns", "exec", self.sw, *argv], cwd=ROOT, stdout=f,
                                           stderr=subprocess.STDOUT, start_new_session=True)
        self.delay_stats_path = stats
        deadline = time.monotonic() + 15
        while not (Path(f"{stats}.ready").exists()):  # the loop has bound the queue
            if self.delay_proc.poll() is not None or time.monotonic() > deadline:
                self.clear_delay()
                raise LabError(f"the delay link did not start (see {self.workdir / 'delay-link.log'})")
            time.sleep(0.02)
        # Only now send packets to the queue: --queue-bypass would also let them through while nobody listens.
        self.sysctl(None, "net.bridge.bridge-nf-call-iptables", "1")
        self.exec(None, [IPTABLES, "-w", "-A", "FORWARD", "-j", "NFQUEUE", "--queue-num", str(QUEUE),
                         "--queue-bypass"])

    def clear_delay(self) -> dict | None:
        """Stop the delay link (if any); its statistics (packets, CPU seconds, reordered, max queue)."""
        if self.delay_proc is None:
            return None
        # First stop queueing, then stop the loop: it accepts what it still holds on SIGTERM.
        self.exec(None, [IPTABLES, "-w", "-F", "FORWARD"], check=False)
        self.sysctl(None, "net.bridge.bridge-nf-call-iptables", "0", check=False)
        stop_all([self.delay_proc], grace=5)
        self.delay_proc = None
        try:
            self.delay_stats = json.loads(self.delay_stats_path.read_text())
        except (OSError, ValueError):
            self.delay_stats = None
        return self.delay_stats

    def clear(self) -> None:
        """Remove every impairment: loss, partitions, rate limits and the delay link."""
        self.set_loss(0)
        self.nft(f"flush chain bridge {TABLE} part\n")
        for host in list(self.rates):
            self.clear_rate(host)
        self.clear_delay()

    def tune_tcp(self, host: str, rto_min_ms: float | None = None, thin: bool = False) -> None:
        """Set host's TCP knobs for its subnet: the route's rto_min (None: the kernel's 200 ms) and thin streams."""
        # A route metric, not a sysctl: `ip route replace` with the same route and no rto_min resets it.
        route = [f"{self.net}.0/24", "dev", "eth0", "proto", "kernel", "scope", "link", "src", self.addr(host)]
        extra = ["rto_min", f"{rto_min_ms}ms"] if rto_min_ms else []
        run([IP, "-n", self.ns(host), "route", "replace", *route, *extra])
        self.sysctl(host, "net.ipv4.tcp_thin_linear_timeouts", "1" if thin else "0")

    def connections(self, host: str) -> list[str]:
        """The hosts that host has an established TCP connection with (one entry per connection)."""
        names = {self.addr(h): h for h in self.hosts}
        out = self.exec(host, ["ss", "-Htn", "state", "established"], check=False)
        peers = []
        for line in out.splitlines():
            cols = line.split()
            if len(cols) >= 4:
                peers.append(names.get(cols[3].rsplit(":", 1)[0], cols[3]))
        return sorted(peers)

    # ---- measuring -------------------------------------------------------------------------------
    def forwarded(self) -> tuple[int, int]:
        """(frames, bytes) the switch has forwarded between hosts so far, counted before any drop."""
        doc = json.loads(self.exec(None, [NFT, "-j", "list", "chain", "bridge", TABLE, "fw"]))
        for item in doc["nftables"]:
            for expr in item.get("rule", {}).get("expr", []):
                if "counter" in expr:
                    return expr["counter"]["packets"], expr["counter"]["bytes"]
        return 0, 0

    def rtt(self, src: str, dst: str, count: int = 200, interval_s: float = 0.002, size: int = 100) -> dict:
        """UDP round trips from src to an echo on dst: loss and RTT percentiles in us (what the path itself adds)."""
        port = 9 + 7000 + os.getpid() % 1000
        echo = self.start(dst, [sys.executable, "-m", "bench.netlab", "echo", f"{self.addr(dst)}:{port}"],
                          self.workdir / "echo.log")
        try:
            out = self.exec(src, [sys.executable, "-m", "bench.netlab", "ping", f"{self.addr(dst)}:{port}",
                                  str(count), str(interval_s), str(size)], timeout=60 + count * (interval_s + 0.1))
        finally:
            stop_all([echo], grace=2)
        return json.loads(out)

    def dropped(self) -> int:
        """Frames dropped by random loss so far (since the last set_loss)."""
        doc = json.loads(self.exec(None, [NFT, "-j", "list", "chain", "bridge", TABLE, "loss"]))
        return sum(e["counter"]["packets"] for item in doc["nftables"] for e in item.get("rule", {}).get("expr", [])
                   if "counter" in e)


class Events:
    """A run's events.jsonl, read incrementally: only new complete lines are parsed."""

    def __init__(self, path: Path, poll_s: float = 0.05) -> None:
        self.path, self.pos, self.all, self.last_tick, self.poll_s = path, 0, [], -1, poll_s

    def poll(self) -> list[dict]:
        """Every event so far (a line still being written is left for the next poll)."""
        if self.path.exists():
            with self.path.open("rb") as f:
                f.seek(self.pos)
                chunk = f.read()
            end = chunk.rfind(b"\n") + 1
            self.pos += end
            for line in chunk[:end].splitlines():
                if line.strip():
                    e = json.loads(line)
                    self.all.append(e)
                    if e["event"] == "cost":
                        self.last_tick = max(self.last_tick, e["tick"])
        return self.all

    def find(self, pred, after: int = 0) -> dict | None:
        """The first event from index `after` matching pred, among those read so far and new ones."""
        return next((e for e in self.poll()[after:] if pred(e)), None)

    def wait(self, pred, timeout: float, after: int = 0, procs=()) -> dict | None:
        """The first event from index `after` matching pred, polling until timeout or one of procs ends (None)."""
        deadline = time.monotonic() + timeout
        while True:
            e = self.find(pred, after)
            if e is not None or time.monotonic() > deadline:
                return e
            if any(p.poll() is not None for p in procs):
                return self.find(pred, after)
            time.sleep(self.poll_s)


def _raise_exit(signum, frame) -> None:  # noqa: ARG001 - a signal handler's signature
    raise SystemExit(128 + signum)


def stop_all(procs: Sequence[subprocess.Popen], grace: float = 10) -> None:
    """SIGTERM each live process's group, then SIGKILL the groups still there after grace seconds."""
    live = [p for p in procs if p.poll() is None]
    for p in live:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for p in live:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)


# ---- the delay link: an NFQUEUE verdict loop over raw netlink -----------------------------------------
NETLINK_NETFILTER = 12
SOL_NETLINK = 270
NETLINK_NO_ENOBUFS = 5
NLM_F_REQUEST, NLM_F_ACK = 1, 4
NLMSG_ERROR = 2
NFQNL_MSG_PACKET, NFQNL_MSG_VERDICT, NFQNL_MSG_CONFIG, NFQNL_MSG_VERDICT_BATCH = 0, 1, 2, 3
NFQA_CFG_CMD, NFQA_CFG_PARAMS, NFQA_CFG_QUEUE_MAXLEN, NFQA_CFG_MASK, NFQA_CFG_FLAGS = 1, 2, 3, 4, 5
NFQNL_CFG_CMD_BIND = 1
NFQNL_COPY_META = 1
NFQA_CFG_F_GSO = 4  # take GSO packets whole rather than having the kernel segment them first
NFQA_PACKET_HDR, NFQA_VERDICT_HDR = 1, 2
NF_ACCEPT = 1
_HDR = struct.Struct("=IHHII")  # nlmsghdr
_NFGEN = struct.Struct("=BBH")  # nfgenmsg: family, version, res_id (big-endian queue number, packed by hand)
EARLY_NS = 20_000
_VERDICT = struct.Struct("=IHHIIBBHHHII")  # a whole verdict message: nlmsghdr, nfgenmsg, one attribute


def _attr(kind: int, data: bytes) -> bytes:
    n = 4 + len(data)
    return struct.pack("=HH", n, kind) + data + b"\0" * (-n % 4)


def _nfq_msg(kind: int, queue: int, attrs: bytes, seq: int, flags: int = NLM_F_REQUEST) -> bytes:
    body = _NFGEN.pack(socket.AF_UNSPEC, 0, socket.htons(queue)) + attrs
    return _HDR.pack(_HDR.size + len(body), (3 << 8) | kind, flags, seq, 0) + body


class DelayLink:
    """Accept each queued packet after its delay: one recv per packet, the due verdicts of a wake-up in one send."""

    def __init__(self, queue: int, delay_ms: float, jitter_ms: float, reorder: float, seed: int) -> None:
        self.queue, self.delay_ns, self.jitter_ns = queue, int(delay_ms * 1e6), int(jitter_ms * 1e6)
        self.reorder = reorder
        self.rnd = random.Random(seed)
        self.sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
        self.sock.setsockopt(socket.SOL_SOCKET, 33, 16 << 20)  # SO_RCVBUFFORCE: room for bursts
        self.sock.setsockopt(SOL_NETLINK, NETLINK_NO_ENOBUFS, 1)
        self.sock.bind((0, 0))
        self.seq = 0
        self.stats = {"packets": 0, "reordered": 0, "max_held": 0, "late_us_max": 0.0, "late_us_sum": 0.0}
        self._config(_attr(NFQA_CFG_CMD, struct.pack("!BxH", NFQNL_CFG_CMD_BIND, socket.AF_INET)))
        self._config(_attr(NFQA_CFG_PARAMS, struct.pack("!IB", 0, NFQNL_COPY_META)))
        self._config(_attr(NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", 65536)))
        self._config(_attr(NFQA_CFG_MASK, struct.pack("!I", NFQA_CFG_F_GSO))
                     + _attr(NFQA_CFG_FLAGS, struct.pack("!I", NFQA_CFG_F_GSO)))

    def _config(self, attrs: bytes) -> None:
        self.seq += 1
        self.sock.send(_nfq_msg(NFQNL_MSG_CONFIG, self.queue, attrs, self.seq, NLM_F_REQUEST | NLM_F_ACK))
        data = self.sock.recv(65536)
        _, kind, _, _, _ = _HDR.unpack_from(data)
        if kind == NLMSG_ERROR:
            (err,) = struct.unpack_from("=i", data, _HDR.size)
            if err:
                raise OSError(-err, f"nfqueue config: {os.strerror(-err)}")

    def _verdict(self, pid: int) -> bytes:
        # nlmsghdr (16) + nfgenmsg (4) + attribute header (4) + verdict (8, big-endian)
        return _VERDICT.pack(32, (3 << 8) | NFQNL_MSG_VERDICT, NLM_F_REQUEST, 0, 0, socket.AF_UNSPEC, 0,
                             socket.htons(self.queue), 12, NFQA_VERDICT_HDR, socket.htonl(NF_ACCEPT),
                             socket.htonl(pid))

    def serve(self, stop: list[bool]) -> None:
        """Until stop[0]: receive packets, hold each for its delay, accept it when due; then accept the rest."""
        fixed = self.jitter_ns == 0 and self.reorder == 0
        held: deque | list = deque() if fixed else []  # in arrival order when every delay is the same
        sock, st, rnd = self.sock, self.stats, self.rnd
        early = EARLY_NS  # a verdict this close to its due time goes now: select() would oversleep it anyway
        unpack_hdr, buf = _HDR.unpack_from, bytearray(1 << 16)
        top = -1  # the highest packet id accepted so far: a lower one accepted later was reordered
        tiebreak = 0
        while not stop[0]:
            now = time.monotonic_ns()
            out = []
            while held and held[0][0] <= now + early:
                due, _, pid = held.popleft() if fixed else heapq.heappop(held)
                late = max(0, now - due) / 1000
                st["late_us_sum"] += late
                st["late_us_max"] = max(st["late_us_max"], late)
                if pid < top:
                    st["reordered"] += 1
                top = max(top, pid)
                out.append(self._verdict(pid))
            if out:
                sock.send(b"".join(out))
            wait = (held[0][0] - now - early) / 1e9 if held else 0.2
            if not select.select([sock], [], [], max(0.0, wait))[0]:
                continue
            while True:  # every packet queued by now
                try:
                    n = sock.recv_into(buf, 0, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                off = 0
                while off + _HDR.size <= n:
                    length, kind, _, _, _ = unpack_hdr(buf, off)
                    # the first attribute is always NFQA_PACKET_HDR, its packet id (big-endian) at 16 + 4 + 4
                    if kind == (3 << 8) | NFQNL_MSG_PACKET and buf[off + 22] == NFQA_PACKET_HDR:
                        (pid,) = struct.unpack_from("!I", buf, off + 24)
                        arrival = time.monotonic_ns()
                        if fixed:
                            held.append((arrival + self.delay_ns, 0, pid))
                        else:
                            d = 0 if rnd.random() < self.reorder else \
                                self.delay_ns + int(rnd.uniform(-self.jitter_ns, self.jitter_ns))
                            tiebreak += 1
                            heapq.heappush(held, (arrival + d, tiebreak, pid))
                        st["packets"] += 1
                    off += (length + 3) & ~3 if length else n
                st["max_held"] = max(st["max_held"], len(held))
        out = [self._verdict(item[2]) for item in held]  # on the way out, nothing stays queued
        if out:
            sock.send(b"".join(out))


def _delay_main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.netlab delay", description="the NFQUEUE delay link")
    ap.add_argument("--queue", type=int, default=QUEUE)
    ap.add_argument("--delay-ms", type=float, required=True)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stats", type=Path, required=True)
    a = ap.parse_args(argv)
    stop = [False]

    def on_term(signum, frame) -> None:  # noqa: ARG001 - a signal handler's signature
        stop[0] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    with contextlib.suppress(OSError, AttributeError):  # the default 50 us timer slack would add to every delay
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK, 1 ns
    link = DelayLink(a.queue, a.delay_ms, a.jitter_ms, a.reorder, a.seed)
    Path(f"{a.stats}.ready").touch()
    t0 = time.monotonic()
    link.serve(stop)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    st = link.stats
    st["late_us_mean"] = round(st.pop("late_us_sum") / max(1, st["packets"]), 1)
    st["late_us_max"] = round(st["late_us_max"], 1)
    st["cpu_s"] = round(ru.ru_utime + ru.ru_stime, 3)
    st["wall_s"] = round(time.monotonic() - t0, 3)
    a.stats.write_text(json.dumps(st))


def _echo_main(where: str) -> None:
    host, port = where.rsplit(":", 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, int(port)))
    s.settimeout(600)  # ends by itself if nobody asks for ten minutes
    with contextlib.suppress(TimeoutError):
        while True:
            data, peer = s.recvfrom(65536)
            s.sendto(data, peer)


def _ping_main(where: str, count: str, interval: str, size: str) -> None:
    host, port = where.rsplit(":", 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(0.5)  # a reply later than that counts as lost
    deadline = time.monotonic() + 10
    while True:  # until the echo answers (it may still be starting)
        s.sendto(b"hello", (host, int(port)))
        try:
            s.recv(65536)
            break
        except TimeoutError:
            if time.monotonic() > deadline:
                raise SystemExit(f"no echo at {where}") from None
    rtts, pad = [], b"x" * max(0, int(size) - 8)
    for k in range(int(count)):
        t = time.perf_counter()
        s.sendto(struct.pack("!Q", k) + pad, (host, int(port)))
        try:
            while True:  # skip late replies to earlier probes
                data = s.recv(65536)
                if struct.unpack_from("!Q", data)[0] == k:
                    rtts.append((time.perf_counter() - t) * 1e6)
                    break
        except TimeoutError:
            pass
        time.sleep(float(interval))
    rtts.sort()

    def pct(q: float) -> float:
        return round(rtts[min(len(rtts) - 1, int(q * len(rtts)))], 1) if rtts else float("nan")

    print(json.dumps({"sent": int(count), "lost": int(count) - len(rtts), "p50_us": pct(0.5), "p99_us": pct(0.99),
                      "min_us": pct(0)}))


if __name__ == "__main__":
    if sys.argv[1:2] == ["delay"]:
        _delay_main(sys.argv[2:])
    elif sys.argv[1:2] == ["echo"]:
        _echo_main(sys.argv[2])
    elif sys.argv[1:2] == ["ping"]:
        _ping_main(*sys.argv[2:6])
    else:
        raise SystemExit("usage: python -m bench.netlab delay --delay-ms MS [--jitter-ms MS] [--reorder P] "
                         "--stats FILE")
