"""The only builder of Zenoh configs and sessions: modes, endpoints, scouting, lease, clear errors."""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import socket
import time
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

from dvf.errors import DvfError


class TransportError(DvfError, RuntimeError):
    """A session that cannot be opened or cannot reach its peers; the message names the fix."""


# Zenoh's runtimes, in its $ZENOH_RUNTIME syntax (RON): receiving, accepting, connecting and the
# session's own tasks on one worker thread, sending on its own. Zenoh's default is five runtimes of six
# threads, and a message that arrives wakes two of them (the socket's reactor, then the receiving
# task); with one worker a message wakes one thread, so a run takes less CPU and ticks faster
# (docs/performance.md).
ONE_WORKER = "(rx: (worker_threads: 1), acc: (handover: rx), net: (handover: rx), app: (handover: rx))"
# The same with sending on that one thread too: for a process run inline (the plant, a lone node), whose
# messages are handled on zenoh's receiving thread (dvf.steps.Inline), so that what it puts is sent
# by the thread already awake, with no wake-up of another (docs/architecture.md).
ONE_THREAD = ONE_WORKER.replace("(rx: (worker_threads: 1), ", "(rx: (worker_threads: 1), tx: (handover: rx), ")


@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the Zenoh network."""

    mode: str = "peer"  # peer | client | router
    listen: tuple[str, ...] = ()  # endpoints to listen on, e.g. tcp/127.0.0.1:7447
    connect: tuple[str, ...] = ()  # endpoints to connect to
    lease_ms: int = 1000  # ms; how soon others notice this process frozen or cut off
    connect_timeout_s: float = 10.0  # s; how long to wait for a connect endpoint to answer
    config_file: str | None = None  # a zenoh JSON5 config applied first (TLS, ACL, credentials)
    health_file: str | None = None  # a file touched every second while connected (container health checks)
    # Zenoh's threads ($ZENOH_RUNTIME syntax), set in this process's environment before its first session
    # unless $ZENOH_RUNTIME is set already (which then decides); None keeps zenoh's own default.
    zenoh_runtime: str | None = ONE_WORKER
    # The Zenoh id this session takes (32 hex digits; None: a random one) and the ids of the run's members
    # (member_zids): puts toward any other session (an observer) drop when its link backs up rather than
    # wait, so that no reader outside the run can slow it (docs/distributed.md#observers).
    zid: str | None = None
    members: tuple[str, ...] = ()


# Microseconds a put toward a backed-up observer waits for room before it is dropped (zenoh's default is
# 1000): only non-members' puts are droppable, and a stalled reader must cost a run's sender nothing.
OBSERVER_WAIT_BEFORE_DROP_US = 0
MEMBER_ROLES = ("orchestrator", "plant", "router")  # with one "node" id per distributor


def member_zid(run_id: str, role: str, ident: str) -> str:
    """The Zenoh id of process `role/ident` of run `run_id`: the same on every host, so every member knows it.

    A node group's process takes the id of its first distributor. Zenoh refuses a second session with an
    id it is linked to already, so a process started twice is kept off the run by the network itself.
    """
    digest = hashlib.sha256(f"dvf-member\0{run_id}\0{role}\0{ident}".encode()).hexdigest()[:32]
    return digest if digest[0] != "0" else "1" + digest[1:]  # zenoh refuses an id with a leading 0


def member_zids(run_id: str, distributors: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The Zenoh ids of every process run `run_id` may have: orchestrator, plant, router, one per distributor."""
    return tuple(member_zid(run_id, r, r) for r in MEMBER_ROLES) + tuple(
        member_zid(run_id, "node", d) for d in distributors)


def observer_qos(members: tuple[str, ...]) -> list[dict]:
    """Zenoh's qos/network rules: every put and delete sent drops under back-pressure, but toward members."""
    puts = {"messages": ["put", "delete"], "flows": ["egress"]}
    return [{"id": "dvf-observers-drop", **puts, "overwrite": {"congestion_control": "drop"}},
            {"id": "dvf-members-block", "zids": list(members), **puts, "overwrite": {"congestion_control": "block"}}]


# Receiving workers of a process with a network link (TCP, TLS): zenoh closes a dead TCP link with SO_LINGER
# 10 s, a close() that blocks the worker it runs on until the peer acknowledges or 10 s pass, and a link's
# sending and receiving tasks may each run one. On one worker that stalls every other link of the process,
# and its peers see it leave; with 2 a cut still stalled a grid, with 4 it mostly ticked on (docs/faults.md#a-cut-link).
# Unix-domain sockets close at once, so a local run keeps one worker.
NETWORK_RX_WORKERS = 4


def runtime_of(tc: TransportConfig) -> str | None:
    """The $ZENOH_RUNTIME of tc: ours with NETWORK_RX_WORKERS when a link may cross a network, else as given."""
    ours = tc.zenoh_runtime in (ONE_WORKER, ONE_THREAD)
    local = all(unix_socket_path(ep) is not None for ep in tc.listen + tc.connect) and not tc.config_file
    if not ours or local or tc.zenoh_runtime is None:
        return tc.zenoh_runtime
    return tc.zenoh_runtime.replace("(rx: (worker_threads: 1)", f"(rx: (worker_threads: {NETWORK_RX_WORKERS})")


def sending_inline(tc: TransportConfig) -> TransportConfig:
    """`tc` sending on its receiving thread too (ONE_THREAD), for a process run inline; another runtime stays."""
    return replace(tc, zenoh_runtime=ONE_THREAD) if tc.zenoh_runtime == ONE_WORKER else tc


def zenoh_config(tc: TransportConfig) -> zenoh.Config:
    """A zenoh.Config for tc; multicast scouting is always off (explicit endpoints only)."""
    if tc.mode not in ("peer", "client", "router"):
        raise TransportError(f"zenoh mode {tc.mode!r}: use peer, client or router")
    try:
        conf = zenoh.Config.from_file(tc.config_file) if tc.config_file else zenoh.Config()
    except Exception as e:  # noqa: BLE001 - zenoh raises ZError
        raise TransportError(f"zenoh config {tc.config_file}: {e}; fix the file (JSON5)") from None
    conf.insert_json5("mode", json.dumps(tc.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tc.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(tc.listen)))
    if tc.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(tc.connect)))
        if tc.mode == "client":
            # Block until a router answers rather than failing at once (start order does not matter).
            conf.insert_json5("connect/timeout_ms", json.dumps(int(tc.connect_timeout_s * 1000)))
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(tc.lease_ms)))
    if tc.zid:
        conf.insert_json5("id", json.dumps(tc.zid))
    if tc.members:
        # Zenoh applies the rules in order, so the members' rule wins on a member's link; a config file's
        # own rules come after ours and so have the last word.
        own = json.loads(conf.get_json("qos/network") or "[]")
        conf.insert_json5("qos/network", json.dumps(observer_qos(tc.members) + own))
        conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                          json.dumps(OBSERVER_WAIT_BEFORE_DROP_US))
    return conf


UNIX_SOCKET = "unixsock-stream/"  # the locator prefix of a unix-domain socket endpoint


def unix_endpoint(path: Path | str) -> str:
    """The zenoh endpoint of a unix-domain socket at `path`."""
    return f"{UNIX_SOCKET}{path}"


def unix_socket_path(endpoint: str) -> Path | None:
    """The socket file of a unix-domain socket endpoint, or None for any other endpoint."""
    return Path(endpoint.removeprefix(UNIX_SOCKET)) if endpoint.startswith(UNIX_SOCKET) else None


def open_session(tc: TransportConfig) -> zenoh.Session:
    """Open a session; with connect endpoints, wait until one answers or raise TransportError."""
    runtime = runtime_of(tc)
    if runtime:  # read by zenoh when it first starts a runtime, so before the first session
        os.environ.setdefault("ZENOH_RUNTIME", runtime)
    sockets = {ep: path for ep in tc.listen if (path := unix_socket_path(ep)) is not None}
    for path in sockets.values():  # a socket's directory may be gone since pids.json was written (a reboot)
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        session = zenoh.open(zenoh_config(tc))
    except TransportError:
        raise
    except Exception as e:  # noqa: BLE001 - zenoh raises ZError
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        held = [ep for ep, path in sockets.items() if "Unable to acquire lock" in msg and str(path) in msg]
        held += [ep for ep in tc.listen if ep.startswith("tcp/") and "Address already in use" in msg and ep in msg]
        # zenoh locks a socket file for as long as its listener lives (a stale one is taken over); a TCP port
        # stays bound as long as its listener lives
        if held:
            raise TransportError(f"another process listens on {held[0]}: this process runs already (stop it "
                                 f"first), or give this one another --listen") from None
        raise TransportError(f"cannot open a zenoh session ({msg}); check --listen/--connect "
                             f"({', '.join(tc.listen + tc.connect) or 'none'}): a port in use or a "
                             f"router that is not running") from None
    if tc.connect:
        deadline = time.monotonic() + tc.connect_timeout_s
        while not has_links(session):
            if time.monotonic() > deadline:
                session.close()
                listening = [ep for ep in tc.connect if answers(ep)]
                if tc.zid and listening:  # zenoh refuses a second session with an id it is linked to already
                    raise TransportError(f"the peers at {listening[0]} refuse this session's Zenoh id {tc.zid}: "
                                         f"this process of the run runs already; stop it first, or start this "
                                         f"one with another --run-id")
                raise TransportError(f"no zenoh peer answered at {', '.join(tc.connect)} within "
                                     f"{tc.connect_timeout_s:g} s; start that process first or fix --connect")
            time.sleep(0.01)
    return session


def answers(endpoint: str, timeout_s: float = 1.0) -> bool:
    """Whether something accepts a connection at a tcp or unix-socket endpoint (a listener, zenoh or not)."""
    path = unix_socket_path(endpoint)
    if path is not None:
        family, address = socket.AF_UNIX, str(path)
    elif endpoint.startswith("tcp/"):
        host, _, port = endpoint.removeprefix("tcp/").rpartition(":")
        family, address = socket.AF_INET6 if ":" in host else socket.AF_INET, (host.strip("[]"), int(port or 0))
    else:
        return False
    try:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            s.connect(address)
        return True
    except (OSError, ValueError):
        return False


def has_links(session: zenoh.Session) -> bool:
    """Whether a session is linked to any peer or router."""
    return bool(session.info.peers_zid() or session.info.routers_zid())


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A tcp endpoint on a port that is free now, chosen below the kernel's ephemeral range.

    A port the kernel hands out for bind(0) can be taken again by any outgoing connection or
    `:0` listener before our process binds it; ports below the ephemeral range never are.
    """
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    for _ in range(64):
        port = 10000 + secrets.randbelow(max(1, low - 10000))
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return f"tcp/{host}:{port}"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"
