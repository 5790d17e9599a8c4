"""What every process of a distributed run shares: its session, inbox, routes, membership, log and skeleton."""

from __future__ import annotations

import ctypes
import functools
import heapq
import os
import queue
import resource
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import zenoh

from dvf import wire
from dvf.checkpoint import RoleCheckpoint
from dvf.config import RunConfig
from dvf.errors import RunError
from dvf.health import Heartbeat
from dvf.membership import Change, Membership
from dvf.signals import Stop, defers_signals, install_signal_handlers
from dvf.transport import TransportConfig, has_links, open_session, sending_inline

HELLO_EVERY_S = 0.5  # s between repeated hello / ready logs while a process waits to start
# s an older live instance of this very process may take to vanish before this one refuses to run:
# a restart after kill -9 can see its predecessor's token until the peers notice the closed link.
DUPLICATE_GRACE_S = 5.0
CLOSE_TIMEOUT_S = 5.0  # s the session's close may take on the way out
# After its bye a process stays until the orchestrator's stop no longer names it (it has the bye): a
# put just before the session closes can be lost (seen once in 64 processes ending at once). Bounded.
BYE_HEARD_TIMEOUT_S = 5.0  # s a process waits for that at most
BYE_AGAIN_S = 0.5  # s between a process's byes while the stops still name it (and between those stops)

Handler = Callable[[wire.Msg, str], None]  # (message, key it came on)
# A role's work as steps: each yield says "handle my inbox for at most this many seconds, then resume me".
Steps = Generator[float, None, Any]


class Item(NamedTuple):
    """One sample pulled from the inbox: its subscription tag, key, payload, delete flag and owner.

    The owner is the service that subscribed (several share one inbox in a group, serve_group).
    A named tuple, not a dataclass: zenoh's threads build one per sample while holding the GIL.
    """

    tag: str
    key: str
    payload: bytes
    delete: bool
    owner: int = 0
    msg: wire.Msg | None = None  # already decoded: a message between the services of a group (Hub)


SHARED = -1  # an item's owner when it is a sample of a group's shared subscription (its tag is the key)


# A thread that Python did not start (zenoh's, through PyO3) gets a new Python thread state each time it
# takes the GIL and loses it again on release: for every sample, a 16 KiB frame stack mapped and
# unmapped, and each unmap a TLB shootdown on the other cores. Kept for the thread's life instead (one
# PyGILState_Ensure never released), grid B on 2 cores ran at 1.22x the ticks/s on 0.77 of the CPU (README
# "Running distributed"). A threading.local lives as long as the thread state, so it tells which have.
_KEPT = threading.local()


def _keep_thread_state() -> None:
    """Make the calling thread's Python thread state last as long as the thread (once per thread)."""
    if getattr(_KEPT, "kept", False):
        return
    _KEPT.kept = True
    if sys.implementation.name == "cpython":
        ctypes.pythonapi.PyGILState_Ensure()


@defers_signals
def _on_sample(q: queue.SimpleQueue[Item], then: Callable[[], None] | None, tag: str, owner: int,
               s: zenoh.Sample) -> None:
    """A subscription's zenoh callback: enqueue the sample's bytes, then call then() (Service._arrived)."""
    _keep_thread_state()
    q.put(Item(tag, str(s.key_expr), s.payload.to_bytes(), False, owner))
    if then is not None:
        then()


@defers_signals
def _on_token(q: queue.SimpleQueue[Item], then: Callable[[], None] | None, tag: str, owner: int,
              s: zenoh.Sample) -> None:
    """A liveliness subscription's zenoh callback: enqueue a join, or a leave as a delete; then then()."""
    _keep_thread_state()
    q.put(Item(tag, str(s.key_expr), b"", s.kind == zenoh.SampleKind.DELETE, owner))
    if then is not None:
        then()


class Hub:
    """The subscriptions of a group's services on their one session (serve_group).

    One zenoh subscriber per key, however many services route it, so a sample crosses into Python
    and is decoded once (Group.run hands it to each). It hears remote publishers only: what a
    service of the group puts on a key that another routes goes to that one in-process, already
    decoded (Service.put), as zenoh would have delivered it, and still goes out on the wire.
    """

    def __init__(self, session: zenoh.Session, inbox: queue.SimpleQueue[Item]) -> None:
        self.session, self.inbox = session, inbox
        self.targets: dict[str, list[tuple[int, str]]] = {}  # key -> (owner, tag) of each service routing it
        # key -> (kind, sender, node -> owner) of a batch: a message whose entries go to the services of their nodes
        self.batches: dict[str, tuple[type[wire.Msg], str, dict[str, int]]] = {}
        self._local: dict[str, list[tuple[int, str]]] = {}  # put key -> the targets whose keys it matches
        self._entities: list = []

    def subscribe(self, key: str, tag: str, owner: int) -> None:
        """Deliver samples on `key` to service `owner` under `tag` (declaring the key's subscriber once)."""
        targets = self.targets.get(key)
        if targets is None:
            targets = self.targets[key] = []
            self._declare(key)
        targets.append((owner, tag))
        self._local.clear()

    def _declare(self, key: str) -> None:
        """The one subscriber of a key: its samples enqueued under the key as tag, for Group._fan_out."""
        cb = functools.partial(_on_sample, self.inbox, None, key, SHARED)
        self._entities.append(self.session.declare_subscriber(
            key, zenoh.handlers.Callback(cb, indirect=False), allowed_origin=zenoh.Locality.REMOTE))

    def subscribe_batch(self, key: str, kind: type[wire.Msg], sender: str, owners: dict[str, int]) -> None:
        """Hand each entry of the `kind` messages from `sender` on `key` to the service `owners` names for its node.

        `kind` has entries() -> [(node, message)]; `owners` may grow after this (the group's nodes start in turn).
        """
        if key not in self.batches:
            self.batches[key] = (kind, sender, owners)
            self._declare(key)

    def deliver_local(self, key: str, msg: wire.Msg) -> None:
        """Hand a message a service of the group put on `key` to every service that routes a matching key."""
        targets = self._local.get(key)
        if targets is None:
            put = zenoh.KeyExpr(key)
            targets = self._local[key] = [t for k, ts in self.targets.items() if zenoh.KeyExpr(k).intersects(put)
                                          for t in ts]
        for owner, tag in targets:
            self.inbox.put(Item(tag, key, b"", False, owner, msg))

    def close(self) -> None:
        """Undeclare the subscribers (before the session closes)."""
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001,S110 - best effort on the way out
                pass
        self._entities.clear()


class Service:
    """A process's Zenoh edge: subscriptions feed one queue, read by the main thread (or, inline, by both).

    Callbacks enqueue bytes; only with steps driven inline (the plant, a lone node: Inline) does zenoh's thread
    also decode and handle them. Use as a context manager: leaving it undeclares everything and
    closes the session, which a zenoh process needs in order to exit at all.
    """

    def __init__(self, tc: TransportConfig, run: str, role: str, ident: str, session: zenoh.Session | None = None,
                 inbox: queue.SimpleQueue[Item] | None = None, owner: int = 0, hub: Hub | None = None) -> None:
        self.keys = wire.Keys(run)
        self.role, self.ident = role, ident
        # Start time first, so that of two instances of one process the older sorts first.
        self.instance = f"{time.time_ns():016x}{uuid.uuid4().hex[:8]}"
        self.tc = tc
        self.session: zenoh.Session | None = None
        self._shared = session  # a session the services of a group share; serve_group closes it
        self._q: queue.SimpleQueue[Item] = queue.SimpleQueue() if inbox is None else inbox
        self.owner = owner  # this service's mark on the items of a shared inbox
        self.hub = hub  # a group's shared subscriptions, or None for a process of its own
        self._entities: list = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.bad: Counter[str] = Counter()  # dropped messages by reason
        self.heartbeat = Heartbeat(tc.health_file)
        self.members = Membership(self.keys)
        self._routes: dict[str, tuple[type[wire.Msg], str | None, Handler]] = {}
        self._on_member: Callable[[Change], None] | None = None
        self._inline: Inline | None = None  # steps that the thread an item arrives on resumes (drive)

    def __enter__(self) -> Service:
        self.session = self._shared if self._shared is not None else open_session(self.tc)
        return self

    def __exit__(self, *exc) -> None:
        entities, session = list(reversed(self._entities)), self.session
        self._entities.clear()
        self._pubs.clear()
        self.session = None

        def close() -> None:
            for e in entities:
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001,S110 - best effort on the way out
                    pass
            if session is not None and self._shared is None:
                session.close()

        close_within(close, f"{self.role} {self.ident}")

    # ---- receiving ---------------------------------------------------------------------------
    def subscribe(self, key: str, tag: str) -> None:
        """Deliver samples on `key` to the inbox under `tag`."""
        if self.hub is not None:
            self.hub.subscribe(key, tag, self.owner)
            return
        cb = functools.partial(_on_sample, self._q, self._arrived, tag, self.owner)
        # indirect=False: run on zenoh's own thread (no extra Python thread and wake-up per sample). The
        # callback enqueues; with steps driven inline it then handles the item there too (Inline).
        self._entities.append(self.session.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False)))

    def watch_liveliness(self, key: str, tag: str = "alive") -> None:
        """Deliver liveliness joins (and leaves, as deletes) under `key`, present ones first."""
        cb = functools.partial(_on_token, self._q, self._poke, tag, self.owner)
        self._entities.append(self.session.liveliness().declare_subscriber(
            key, zenoh.handlers.Callback(cb, indirect=False), history=True))

    def beat(self) -> None:
        """Touch the health file when due (a router is healthy while up; anyone else needs a link)."""
        if self.heartbeat.due():
            self.heartbeat.beat(self.tc.mode == "router" or has_links(self.session))

    def _arrived(self) -> None:
        """After zenoh's thread has enqueued a sample: with steps driven inline, handle it there and then."""
        inline = self._inline
        if inline is not None:
            inline.drain()

    def _poke(self) -> None:
        """After zenoh's thread has enqueued a liveliness change: with steps driven inline, wake the main thread.

        Not handled in zenoh's callback for the token: a reaction there (a put to the peer that just
        joined) could come before zenoh has handled the rest of what that link brought, the peer's
        subscriptions among them. The main thread handles it a thread hop later, as without inline.
        """
        inline = self._inline
        if inline is not None:
            inline.woken.set()

    def get(self, timeout: float) -> Item | None:
        """Next inbox item, or None after `timeout` seconds."""
        self.beat()
        try:
            return self._q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None

    def decode(self, item: Item, kind: type[wire.Msg] | None = None) -> wire.Msg | None:
        """The message of an item, or None (counted in `bad`) if it breaks the contract."""
        if item.msg is not None:
            if kind is None or type(item.msg) is kind:
                return item.msg
            self.bad["wrong-kind"] += 1
            return None
        try:
            return wire.decode(item.payload, self.keys.run, kind)
        except wire.WireError as e:
            self.bad[e.reason] += 1
            return None

    def accept(self, item: Item, kind: type[wire.Msg], sender: str | None = None) -> wire.Msg | None:
        """The message of an item if it follows the contract and comes from `sender`, else None (counted).

        `sender` "@key" means the last segment of the item's key: nobody may publish on another's key.
        """
        m = self.decode(item, kind)
        if m is None:
            return None
        want = item.key.rsplit("/", 1)[-1] if sender == "@key" else sender
        if want is not None and m.sender != want:
            self.bad["spoof"] += 1
            return None
        return m

    def older_twins(self) -> list[str]:
        """Live instances of this very process (same role and id) that started before this one."""
        live = self.members.live.get(f"{self.role}/{self.ident}", set())
        return sorted(i for i in live if i < self.instance)

    def route(self, key: str, kind: type[wire.Msg], sender: str | None, handler: Handler) -> None:
        """Subscribe to `key` and send its messages of `kind` from `sender` to handler(msg, key).

        `sender` "@key" means the key's last segment; a message that breaks the contract is counted in
        `bad` and dropped.
        """
        known = self._routes.get(kind.KIND)
        if known is not None and known[2] != handler:
            raise ValueError(f"two handlers for {kind.KIND} messages")
        self._routes[kind.KIND] = (kind, sender, handler)
        self.subscribe(key, kind.KIND)

    def watch_members(self, on_change: Callable[[Change], None] | None = None) -> None:
        """Follow the run's liveliness tokens in `members`; on_change(change) sees each join and leave."""
        self._on_member = on_change
        self.watch_liveliness(self.keys.alive_all)

    def route_kind(self, tag: str) -> type[wire.Msg]:
        """The message kind routed under `tag`."""
        return self._routes[tag][0]

    def dispatch(self, item: Item) -> None:
        """Hand one inbox item to its route, or to the membership."""
        if item.tag == "alive":
            change = self.members.update(item.key, item.delete)
            if change is not None and self._on_member is not None:
                self._on_member(change)
            return
        kind, sender, handler = self._routes[item.tag]
        m = self.accept(item, kind, sender)
        if m is not None:
            handler(m, item.key)

    def pump(self, timeout: float) -> bool:
        """Dispatch the next inbox item, waiting at most `timeout` seconds; whether there was one."""
        item = self.get(timeout)
        if item is None:
            return False
        self.dispatch(item)
        return True

    # ---- sending -----------------------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        """A declared publisher; BLOCK congestion control, since a dropped tick message stalls a run.

        Not `express`: letting zenoh's tx thread write costs the caller 8 instead of 37 us a put
        (bench/pingpong.py and bench/ticks.py measured no loss in round trip or tick rate).
        """
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 priority=zenoh.Priority.REAL_TIME)
            self._pubs[key] = pub
            self._entities.append(pub)
        return pub

    def put(self, key: str, msg: wire.Msg) -> None:
        """Publish a message on a key (and, in a group, hand it to the services of the group that route it)."""
        self.publisher(key).put(wire.encode(msg))
        if self.hub is not None:
            self.hub.deliver_local(key, msg)

    def log(self, tick: int, event: str, **data) -> None:
        """Publish an event on this process's log key (the orchestrator records it)."""
        self.put(self.keys.log(self.role, self.ident),
                 wire.Log(self.keys.run, tick, self.ident, event=event, data=data))

    def announce(self) -> None:
        """Declare this instance's liveliness token (after every subscription is declared)."""
        key = self.keys.alive(self.role, self.ident, self.instance)
        self._entities.append(self.session.liveliness().declare_token(key))


class Hold(Exception):  # noqa: N818 - a command, not an error
    """Raised out of the inbox when the orchestrator holds the run for exact recovery `epoch`."""

    def __init__(self, epoch: int) -> None:
        super().__init__(epoch)
        self.epoch = epoch


class Role:
    """The skeleton of a process of a run: start, then ticks, then stop; its checkpoint saved however it ends.

    A subclass sets ROLE, routes its messages in start() and returns whether the run got going;
    ticks() runs until the end or a stop; stop() says bye and returns the exit code. With exact
    recovery, a hold from the orchestrator interrupts either: the role reports its snapshots, rolls
    back to the one it is told (rollback_to) and goes on with ticks() at the go.
    """

    ROLE: ClassVar[str] = ""
    INLINE: ClassVar[bool] = False  # whether run() drives the steps inline (in zenoh's thread); see drive

    def __init__(self, svc: Service, rc: RunConfig, ident: str, checkpoint_name: str) -> None:
        self.svc, self.rc, self.keys, self.ident = svc, rc, svc.keys, ident
        self.stopped = False  # set by a `stop` from the orchestrator (or by the role itself)
        self.ckpt = RoleCheckpoint(rc.checkpoint_dir, checkpoint_name, self.ROLE, ident, rc.digest)
        self._twin_since: float | None = None
        self.exact = rc.recovery == "exact"
        self.epoch = 0  # the exact recovery this process last took part in
        self._rollback: tuple[int, int] | None = None  # (epoch, tick) the orchestrator rolls back to
        self._go = 0  # the epoch whose go came
        self._started: tuple[float, float] | None = None  # (CPU s, s since launch) when start() succeeded
        self.who = f"{self.ROLE}/{ident}"
        self._stops = 0  # stops heard from the orchestrator
        self._bye_owed = True  # whether the last stop named this process (its bye not yet heard)
        self.exit_code: int | None = None  # stop()'s, once the bye is said
        self._init_s = process_age_s()  # imports and the session open: s from launch to here

    def usage(self) -> dict[str, float | None]:
        """What a bye reports of this process's cost: CPU, start-up seconds and peak RSS.

        CPU in all and before the first tick (start_cpu_s); seconds from launch to the session open
        (init_s) and to the first tick (startup_s).
        """
        return {"cpu_s": cpu_seconds(), "main_thread_cpu_s": thread_cpu_seconds(),
                "start_cpu_s": None if self._started is None else self._started[0],
                "init_s": round(self._init_s, 3),
                "startup_s": None if self._started is None else round(self._started[1], 3),
                "rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}

    @classmethod
    def runs_inline(cls) -> bool:
        """Whether run() drives this role inline (see drive): if it asks to, unless $DVF_INLINE=0 or $DVF_PROFILE.

        cProfile ($DVF_PROFILE) sees the main thread only.
        """
        return cls.INLINE and not os.environ.get("DVF_PROFILE") and os.environ.get("DVF_INLINE", "1") == "1"

    def run(self) -> int:
        """start(), ticks(), stop(); returns stop()'s exit code (0 if the run never got going)."""
        return drive(self.steps(), self.svc, inline=self.runs_inline())

    def steps(self) -> Steps:
        """run() as steps, which serve_group interleaves with other roles' (start and ticks may be steps too)."""
        try:
            try:
                if not (yield from as_steps(self.start())):
                    return 0
                self._started = (cpu_seconds(), process_age_s())
            except Hold as h:
                yield from self._recover(h.epoch)
            while True:
                try:
                    yield from as_steps(self.ticks())
                    break
                except Hold as h:
                    yield from self._recover(h.epoch)
            self.exit_code = self.stop()
            yield from as_steps(self.after_stop())
            return self.exit_code
        finally:
            self.save_checkpoint()  # also on SIGTERM/SIGINT: nothing learned is lost

    def after_stop(self) -> None | Steps:
        """After the bye: wait for a stop that no longer names this process; one that still does gets the bye again.

        Only while the orchestrator is alive, and BYE_HEARD_TIMEOUT_S at most (the orchestrator's own
        after_stop sends the stop that lets the others go).
        """
        deadline, seen, last_bye = time.monotonic() + BYE_HEARD_TIMEOUT_S, self._stops, time.monotonic()
        while time.monotonic() < deadline and self.svc.members.alive("orchestrator/orchestrator"):
            if self._stops > seen:
                seen = self._stops
                if not self._bye_owed:
                    return
                if time.monotonic() - last_bye >= BYE_AGAIN_S:
                    self.stop()
                    last_bye = time.monotonic()
            yield 0.05

    # ---- exact recovery ----------------------------------------------------------------------------------
    def on_control(self, m: wire.Control) -> bool:
        """Take a hold, rollback or go of exact recovery (the others are the role's); whether it was one.

        A stop is noted (whether it still names this process as owing its bye) and left to the role.
        """
        if m.cmd == "stop":
            self._stops += 1
            self._bye_owed = self.who in m.expected
            return False
        if m.cmd not in ("hold", "rollback", "go"):
            return False
        if not self.exact:
            self.svc.bad["not-exact"] += 1
        elif m.cmd == "hold" and m.tick > self.epoch:
            raise Hold(m.tick)
        elif m.cmd == "rollback" and m.tick == self.epoch:
            self._rollback = (m.tick, m.until)
        elif m.cmd == "go" and m.tick == self.epoch:
            self._go = m.tick
        return True

    def _recover(self, epoch: int) -> Steps:
        """Take part in recoveries from `epoch` on (a newer hold starts over) until a go or a stop."""
        while True:
            try:
                yield from self._recover_once(epoch)
                return
            except Hold as h:
                epoch = h.epoch

    def _recover_once(self, epoch: int) -> Steps:
        """Report the snapshots held, roll back to the tick the orchestrator names, wait for its go."""
        self.epoch, self._rollback = epoch, None
        deadline, last = time.monotonic() + self.rc.give_up_s, 0.0
        while not self.stopped and self._rollback is None:
            if time.monotonic() - last > HELLO_EVERY_S:  # repeated: the orchestrator may have missed it
                self.svc.log(epoch, "holding", epoch=epoch, snapshots=self.ckpt.snapshots())
                last = time.monotonic()
            self._recovery_deadline(deadline, epoch, "rollback")
            yield 0.05
        if self.stopped:
            return
        tick = self._rollback[1]
        self.rollback_to(tick)
        last = 0.0
        while not self.stopped and self._go < epoch:
            # Rolled back and every peer's token seen (so its subscriptions, declared first, are known here).
            if time.monotonic() - last > HELLO_EVERY_S and self.svc.members.all_alive(self.peers()):
                self.svc.log(tick, "rolled-back", epoch=epoch)
                last = time.monotonic()
            self._recovery_deadline(deadline, epoch, "go")
            yield 0.05

    def _recovery_deadline(self, deadline: float, epoch: int, what: str) -> None:
        if time.monotonic() > deadline:
            raise RunError(f"{self.ROLE} {self.ident}: no {what} from the orchestrator for {self.rc.give_up_s:g} s "
                           f"in recovery {epoch}; is it alive? restart it with its argv from pids.json")

    def rollback_to(self, tick: int) -> None:
        """Put this process back at snapshot `tick` (0: the start of the run)."""
        raise NotImplementedError

    def peers(self) -> list[str]:
        """The processes ("role/id") this one sends to or hears from directly."""
        return []

    def start(self) -> bool | Steps:
        """Subscribe, announce, meet the peers; whether the run got going (False: stopped first)."""
        raise NotImplementedError

    def ticks(self) -> None | Steps:
        """Run the ticks until the end of the run or a stop."""
        raise NotImplementedError

    def stop(self) -> int:
        """Say bye; returns the exit code."""
        raise NotImplementedError

    def save_checkpoint(self) -> None:
        """Write what a restart needs (no-op for a role that keeps nothing, or without a checkpoint directory)."""

    def wait(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        """Handle messages until ready() holds, the role is stopped or `timeout_s` pass; returns ready()."""
        return drive(self.wait_steps(ready, timeout_s), self.svc)

    def wait_steps(self, ready: Callable[[], bool], timeout_s: float, stoppable: bool = True) -> Steps:
        """wait() as steps (a role in a group never blocks its thread); `stoppable` False: a stop does not end it."""
        if ready():  # most waits of a tick find what they wait for already there
            return True
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if (self.stopped and stoppable) or left <= 0:
                return False
            yield min(left, 0.5)
            if ready():
                return True

    def duplicate(self) -> bool:
        """Whether an older instance of this process is live (this one must not take part yet).

        RunError once one has stayed for DUPLICATE_GRACE_S: two instances would mix into one run.
        """
        twins = self.svc.older_twins()
        if not twins:
            self._twin_since = None
            return False
        now = time.monotonic()
        self._twin_since = self._twin_since or now
        if now - self._twin_since > DUPLICATE_GRACE_S:
            raise RunError(f"{self.ROLE} {self.ident} already runs in run {self.keys.run} (instance {twins[0]}); "
                           f"stop that process first, or start this one with another --run-id")
        return True

    def hello(self, tick: int, event: str) -> None:
        """Log `event` (hello or ready) with the run's digest and this instance, for the orchestrator's check."""
        self.svc.log(tick, event, digest=self.rc.digest, instance=self.svc.instance)


def serve(make: Callable[[Service], Role], tc: TransportConfig, rc: RunConfig, role: str, ident: str,
          profile_name: str, stopped_code: int = 0, inline: bool = False) -> int:
    """Run one role process: signals, session, role; SIGTERM or Ctrl-C ends it cleanly with `stopped_code`.

    A stop that comes after the role has said bye (while it saves or closes) keeps the role's exit code.
    `inline`: the role runs inline (Role.runs_inline), so zenoh sends from its receiving thread too.
    """
    install_signal_handlers()
    if inline:
        tc = sending_inline(tc)
    the_role: Role | None = None
    try:
        with Service(tc, rc.run_id, role, ident) as svc:
            the_role = make(svc)
            return run_profiled(the_role.run, profile_name)
    except Stop:
        return stopped_code if the_role is None or the_role.exit_code is None else the_role.exit_code


def close_within(close: Callable[[], None], who: str) -> None:
    """close() in a daemon thread, given CLOSE_TIMEOUT_S to finish; a line on stderr if it does not.

    A process that has done its work must end even if zenoh's close blocks (a run's orchestrator once
    sat in it for minutes after its summary was written).
    """
    closer = threading.Thread(target=close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(CLOSE_TIMEOUT_S)
    if closer.is_alive():
        print(f"dvf {who}: the zenoh session did not close within {CLOSE_TIMEOUT_S:g} s; ending without it",
              file=sys.stderr, flush=True)


def as_steps(result: Any) -> Steps:
    """A role method's result as steps: its own if it has them (a generator), else none."""
    if isinstance(result, Generator):
        return (yield from result)
    return result


def drive(steps: Steps, svc: Service, inline: bool = False) -> Any:
    """Run steps: each yield handles one inbox item (or waits that long) before resuming.

    An error raised by a handler (a Hold, or Stop from a signal) goes into the steps where they wait,
    as if raised there, so their `finally` and `except` see it. `inline`: handle each item and resume
    the steps in the thread the item arrives on (zenoh's), this thread resuming them only when a wait
    runs out or a signal comes (Inline); otherwise all in this thread.
    """
    if inline:
        return Inline(steps, svc).run()
    try:
        timeout = next(steps)
        while True:
            try:
                svc.pump(timeout)
            except BaseException as e:  # noqa: BLE001 - handed to the steps, which may take it
                timeout = steps.throw(e)
            else:
                timeout = steps.send(None)
    except StopIteration as e:
        return e.value


class Inline:
    """Steps resumed by zenoh's receiving thread as each item arrives, by the main thread when a wait runs out.

    A message then costs no wake-up of the main thread nor a hand-over of the GIL: the thread that
    received it handles it. One lock keeps the steps to one thread at a time; an item that arrives
    while another thread holds it is queued and handled by that thread before it lets go.
    """

    def __init__(self, steps: Steps, svc: Service) -> None:
        self.steps, self.svc = steps, svc
        self.lock = threading.Lock()
        self.woken = threading.Event()  # the steps ended, or want resuming sooner than the main thread knew
        self.due = 0.0  # monotonic time at which the steps' current wait runs out
        self.ended = False
        self.result: Any = None
        self.error: BaseException | None = None

    def run(self) -> Any:
        """The steps to their end (their result, or what they raised); the main thread's part."""
        with self.lock:
            self._resume(None)
        self.svc._inline = self
        try:
            while not self.ended:
                try:
                    self.drain()  # what came before, or while this thread held the lock
                    self.svc.beat()
                    self.woken.wait(min(max(0.0, self.due - time.monotonic()), 0.5))
                    self.woken.clear()
                    with self.lock:
                        if not self.ended and time.monotonic() >= self.due:
                            self._resume(None)
                except BaseException as e:  # noqa: BLE001 - Stop from a signal: into the steps, as drive does
                    with self.lock:
                        if self.ended:
                            raise
                        self._resume(e)
        finally:
            self.svc._inline = None
        if self.error is not None:
            raise self.error
        return self.result

    def drain(self) -> None:
        """Handle every queued item, each resuming the steps; left to another thread that holds the lock."""
        q = self.svc._q
        while not self.ended and not q.empty():
            if not self.lock.acquire(blocking=False):
                return  # that thread looks at the queue again after it lets go
            try:
                while not self.ended:
                    try:
                        item = q.get_nowait()
                    except queue.Empty:
                        break
                    try:
                        self.svc.dispatch(item)
                    except BaseException as e:  # noqa: BLE001 - handed to the steps, as drive does
                        self._resume(e)
                    else:
                        self._resume(None)
            finally:
                self.lock.release()

    def _resume(self, error: BaseException | None) -> None:
        """Resume the steps (throwing `error` into them); note their next wait, or their end. Lock held."""
        try:
            timeout = self.steps.send(None) if error is None else self.steps.throw(error)
        except StopIteration as e:
            self.result, self.ended = e.value, True
        except BaseException as e:  # noqa: BLE001 - raised in the main thread by run()
            self.error, self.ended = e, True
        else:
            due = time.monotonic() + timeout
            if due < self.due:
                self.woken.set()
            self.due = due
            return
        self.woken.set()


def serve_group(make: Callable[[Service, str], Role], tc: TransportConfig, rc: RunConfig, role: str,
                idents: list[str], profile_name: str, stopped_code: int = 0,
                idle: Callable[[], None] | None = None) -> int:
    """Run several roles in one process and one thread, on one shared session (`dvf node --id D1,D2`).

    Each role has its own service (routes, token, log, counters) as if alone in its process, so the
    wire sees the same messages; the services share one inbox and one subscriber per key (Hub), and
    each item resumes only the roles whose services routed it. The first error, SIGTERM or Ctrl-C
    stops them all; each saves its checkpoint on the way out. `idle()` runs whenever the inbox is
    empty, before the group waits for it (to send what its roles batched).
    """
    install_signal_handlers()
    try:
        session = open_session(tc)
    except Stop:
        return stopped_code
    inbox: queue.SimpleQueue[Item] = queue.SimpleQueue()
    hub = Hub(session, inbox)
    services = [Service(tc, rc.run_id, role, ident, session=session, inbox=inbox, owner=k, hub=hub)
                for k, ident in enumerate(idents)]
    code: int | None = None
    try:
        try:
            for svc in services:
                svc.__enter__()
            group = Group(inbox, services, [make(svc, ident) for svc, ident in zip(services, idents, strict=True)],
                          hub, idle)
            code = run_profiled(group.run, profile_name)
        finally:
            for svc in services:
                svc.__exit__(None, None, None)
            hub.close()
            close_within(session.close, f"{role} {idents[0]}-{idents[-1]}")
        return code
    except Stop:  # during the run, or while the session closes after it (the run's code stands)
        return stopped_code if code is None else code


class Group:
    """Roles whose steps take turns in one thread, resumed by their own inbox items or their timeouts."""

    def __init__(self, inbox: queue.SimpleQueue[Item], services: list[Service], roles: list[Role],
                 hub: Hub | None = None, idle: Callable[[], None] | None = None) -> None:
        self.inbox, self.services, self.roles, self.hub, self.idle = inbox, services, roles, hub, idle
        self.steps: dict[int, Steps] = {}
        self.due: dict[int, float] = {}  # role -> monotonic time its current wait ends
        self._heap: list[tuple[float, int]] = []  # (time, role) of every wait; stale where due differs
        self.results: dict[int, Any] = {}  # role -> exit code, or the exception it ended with

    def run(self) -> int:
        """Every role to its end; the first error (re-raised) or Stop ends the others too."""
        for k, r in enumerate(self.roles):
            self.steps[k] = r.steps()
            self._advance(k, None)
        try:
            while True:
                self._expire()
                if not self.steps:
                    break
                self.services[0].beat()
                if self.idle is not None and self.inbox.empty():
                    self.idle()
                item = self._get(self._next_due() - time.monotonic())
                if item is None:
                    continue
                if item.owner == SHARED:
                    self._fan_out(item)
                elif item.owner in self.steps:
                    self._dispatch(item)
        except Stop as e:
            self._end_all(e)
        errors = [e for e in self.results.values() if isinstance(e, BaseException) and not isinstance(e, Stop)]
        if errors:
            raise errors[0]
        stopped = any(isinstance(e, Stop) for e in self.results.values())
        return 0 if stopped else max((c for c in self.results.values() if isinstance(c, int)), default=0)

    def _dispatch(self, item: Item) -> None:
        """Hand an item to its owner's service, then resume that role (with what the handler raised, if it did)."""
        try:
            self.services[item.owner].dispatch(item)
        except BaseException as e:  # noqa: BLE001 - handed to that role's steps
            self._advance(item.owner, e)
        else:
            self._advance(item.owner, None)

    def _fan_out(self, item: Item) -> None:
        """A sample of a shared subscription, decoded once, to each role whose service routes its key."""
        batch = self.hub.batches.get(item.tag)
        if batch is not None:
            self._fan_out_entries(item, *batch)
            return
        decoded: dict[type[wire.Msg], wire.Msg | wire.WireError] = {}
        for owner, tag in self.hub.targets.get(item.tag, ()):
            if owner not in self.steps:
                continue
            svc = self.services[owner]
            kind = svc.route_kind(tag)
            if kind not in decoded:
                try:
                    decoded[kind] = wire.decode(item.payload, svc.keys.run, kind)
                except wire.WireError as e:
                    decoded[kind] = e
            m = decoded[kind]
            if isinstance(m, wire.WireError):
                svc.bad[m.reason] += 1  # as if each had its own copy, as it would in a process of its own
            else:
                self._dispatch(Item(tag, item.key, b"", False, owner, m))

    def _fan_out_entries(self, item: Item, kind: type[wire.Msg], sender: str, owners: dict[str, int]) -> None:
        """A batch (Hub.subscribe_batch), decoded once: each entry to its node's role, as if it had come alone.

        A batch that breaks the contract is counted by every role it is for.
        """
        live = [k for k in owners.values() if k in self.steps]
        if not live:
            return
        svc = self.services[live[0]]
        try:
            m = wire.decode(item.payload, svc.keys.run, kind)
            reason = None if m.sender == sender else "spoof"
        except wire.WireError as e:
            reason = e.reason
        if reason is not None:
            for k in live:
                self.services[k].bad[reason] += 1
            return
        for node, entry in m.entries():
            k = owners.get(node)
            if k is None:
                svc.bad["unknown-node"] += 1
            elif k in self.steps:
                self._dispatch(Item(entry.KIND, item.key, b"", False, k, entry))

    def _expire(self) -> None:
        """Resume every role whose wait has run out."""
        now = time.monotonic()
        while self._heap and self._heap[0][0] <= now:
            t, k = heapq.heappop(self._heap)
            if self.due.get(k) == t:
                self._advance(k, None)

    def _next_due(self) -> float:
        """When the next wait runs out."""
        while self._heap and self.due.get(self._heap[0][1]) != self._heap[0][0]:
            heapq.heappop(self._heap)
        return self._heap[0][0] if self._heap else time.monotonic()

    def _get(self, timeout: float) -> Item | None:
        try:
            return self.inbox.get(timeout=min(max(0.0, timeout), 0.5))
        except queue.Empty:
            return None

    def _advance(self, k: int, error: BaseException | None) -> None:
        """Resume role k (throwing `error` into it); note when it ends, and end the others if it failed."""
        if k not in self.steps:
            return  # ended while others were being resumed
        try:
            timeout = self.steps[k].send(None) if error is None else self.steps[k].throw(error)
        except StopIteration as e:
            self._done(k, e.value)
        except BaseException as e:  # noqa: BLE001 - a role's error ends the group; run() re-raises it
            self._done(k, e)
            self._end_all(e if isinstance(e, Stop) else Stop(f"{self.roles[k].ident} failed"))
        else:
            self.due[k] = due = time.monotonic() + timeout
            heapq.heappush(self._heap, (due, k))

    def _done(self, k: int, result: Any) -> None:
        self.results[k] = result
        self.steps.pop(k, None)
        self.due.pop(k, None)

    def _end_all(self, stop: Stop) -> None:
        """Stop every role still running (each saves its checkpoint)."""
        for k in list(self.steps):
            try:
                self.steps[k].throw(stop)
            except StopIteration as e:
                self._done(k, e.value)
            except BaseException as e:  # noqa: BLE001
                self._done(k, e)
            else:  # it ignored the stop: close it (its finally runs)
                self.steps[k].close()
                self._done(k, stop)


def run_profiled(fn, name: str):
    """fn(), under cProfile when $DVF_PROFILE names a directory (stats land in DIR/<name>.prof)."""
    out = os.environ.get("DVF_PROFILE")
    if not out:
        return fn()
    import cProfile

    prof = cProfile.Profile()
    try:
        return prof.runcall(fn)
    finally:
        Path(out).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(Path(out) / f"{name}.prof"))


def cpu_seconds() -> float:
    """User + system CPU seconds of this process so far (all threads, zenoh's included)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return round(ru.ru_utime + ru.ru_stime, 3)


def process_age_s() -> float:
    """Seconds since this process was launched (from /proc; 0.0 where there is none)."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0.0
    return max(0.0, uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"))


def thread_cpu_seconds() -> float:
    """CPU seconds of the calling thread only (the main loop, without zenoh's threads)."""
    return round(time.thread_time(), 3)


def wait_until(cond, timeout: float, poll: float = 0.005) -> bool:
    """Poll `cond()` until true or `timeout` seconds pass; returns the last value."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True
