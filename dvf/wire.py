"""The wire contract of a running grid: key expressions, message schemas and the msgpack codec.

Every process imports this module and nothing else to speak to the others. Keys live under
``dvf/<run>/``; every message is a msgpack map with the header ``v`` (schema version), ``k``
(kind), ``run``, ``tick`` and ``from`` (sender id), then the fields of its kind.
docs/wire.md documents the same for third parties.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, fields
from math import isfinite
from typing import Any, ClassVar, TypeVar

import msgpack

SCHEMA = 1
ROOT = "dvf"


MAX_PAYLOAD_BYTES = 1 << 20  # a message is at most 1 MiB; anything larger is refused before decoding
MAX_LOG_DEPTH = 8  # nesting of a log message's data
MAX_LOG_ITEMS = 1000  # entries of all maps and lists in a log message's data


class WireError(ValueError):
    """A message that does not follow the contract; `reason` names the rule it broke (counted in bad_messages).

    Reasons: garbage, too-big, not-a-map, schema, unknown-kind, wrong-kind, header, other-run,
    missing-field, field-type, bad-value, log-data, not-a-token.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# ---- key expressions ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        if not self.run or any(c in self.run for c in "/*$?#") or self.run != self.run.strip():
            raise WireError("bad-value",
                            f"run id {self.run!r}: use letters, digits, '-' or '_' (no '/', '*', '$', '?', '#')")

    @property
    def base(self) -> str:
        """Prefix of every key of the run."""
        return f"{ROOT}/{self.run}"

    def obs(self, node: str) -> str:
        """Plant -> node: the node's local measurements, state and reward, every tick."""
        return f"{self.base}/obs/{node}"

    def nb(self, node: str) -> str:
        """Node -> its neighbours: V_i(x') and R_i, every tick."""
        return f"{self.base}/nb/{node}"

    def req(self, node: str) -> str:
        """Node -> plant: the node's resistance requests, every tick."""
        return f"{self.base}/req/{node}"

    def obss(self, group: str) -> str:
        """Plant -> node group: the observations of the group's distributors at one tick, in one message."""
        return f"{self.base}/obss/{group}"

    def reqs(self, group: str) -> str:
        """Node group -> plant: the requests of a group's distributors at one tick, in one message."""
        return f"{self.base}/reqs/{group}"

    @property
    def reward(self) -> str:
        """Plant -> all: the global reward broadcast (read by global-reward nodes)."""
        return f"{self.base}/reward"

    @property
    def cost(self) -> str:
        """Plant -> orchestrator: the step cost of every tick."""
        return f"{self.base}/cost"

    @property
    def ctl(self) -> str:
        """Orchestrator -> all: start, tick grants, stop."""
        return f"{self.base}/ctl"

    def log(self, role: str, ident: str) -> str:
        """Any process -> orchestrator: hello, ready, events, bye."""
        return f"{self.base}/log/{role}/{ident}"

    @property
    def log_all(self) -> str:
        """Subscription to every process's log."""
        return f"{self.base}/log/**"

    def alive(self, role: str, ident: str, instance: str) -> str:
        """Liveliness token of one process instance (a restart is a new instance)."""
        return f"{self.base}/alive/{role}/{ident}/{instance}"

    @property
    def alive_all(self) -> str:
        """Liveliness subscription to every process of the run."""
        return f"{self.base}/alive/**"

    def parse_alive(self, key: str) -> tuple[str, str, str]:
        """(role, id, instance) of a liveliness key; WireError if it is not one."""
        parts = str(key).split("/")
        if len(parts) != 6 or parts[:3] != [ROOT, self.run, "alive"]:
            raise WireError("not-a-token", f"not a liveliness key of run {self.run}: {key}")
        return parts[3], parts[4], parts[5]


# ---- messages ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Msg:
    """Header shared by every message."""

    KIND: ClassVar[str] = ""
    run: str
    tick: int
    sender: str


@dataclass(frozen=True)
class Obs(Msg):
    """Plant -> node `i` after applying the actions of tick-1 (tick 0: the first reset).

    ``state`` is x'_i, what V_i is taken of; ``act_state`` is where the node acts from when it
    differs (an episode reset); ``reward`` is R_i of the transition into ``state`` (None at tick 0);
    ``final`` marks the last observation of the run (learn, publish, but do not act).
    ``v_own_volt`` and ``lines`` are the raw measurements: (line id, other end's voltage, level).
    """

    KIND: ClassVar[str] = "obs"
    state: int
    act_state: int | None
    reward: float | None
    final: bool
    v_own_volt: float
    lines: tuple[tuple[int, float, int], ...]


@dataclass(frozen=True)
class Neighbour(Msg):
    """Node `i` -> neighbours at each tick: V_i(x'_i) and R_i of the transition into x'.

    ``value`` is None from a node whose agent is out (it raised or answered out of range): its
    neighbours leave it out of their updates, as a neighbour that did not report.
    """

    KIND: ClassVar[str] = "nb"
    value: float | None
    reward: float | None


@dataclass(frozen=True)
class Request(Msg):
    """Node `i` -> plant: one request per line, -1 halve, 0 same, +1 double (ascending line id)."""

    KIND: ClassVar[str] = "req"
    lines: tuple[int, ...]
    requests: tuple[int, ...]


@dataclass(frozen=True)
class Requests(Msg):
    """Node group -> plant: what each of ``nodes`` would send as its Request of ``tick``, in one message.

    ``lines[k]`` and ``requests[k]`` are node ``nodes[k]``'s. The sender is the group's id (its key's
    last segment); the plant takes each entry as that node's Request, with the same checks.
    """

    KIND: ClassVar[str] = "reqs"
    nodes: tuple[str, ...]
    lines: tuple[tuple[int, ...], ...]
    requests: tuple[tuple[int, ...], ...]

    def entries(self) -> list[Request]:
        """The Requests it carries."""
        return [Request(self.run, self.tick, n, lines=ln, requests=rq)
                for n, ln, rq in zip(self.nodes, self.lines, self.requests, strict=True)]


@dataclass(frozen=True)
class Observations(Msg):
    """Plant -> node group: the Obs of ``tick`` of each of ``nodes``, in one message.

    Entry k is node ``nodes[k]``'s Obs: ``states[k]``, ``act_states[k]``, ``rewards[k]``,
    ``v_own_volt[k]``, ``lines[k]``; ``act_states`` and ``rewards`` are null when they are for every
    node (no episode reset; tick 0), and ``final`` is the tick's.
    """

    KIND: ClassVar[str] = "obss"
    nodes: tuple[str, ...]
    states: tuple[int, ...]
    act_states: tuple[int, ...] | None
    rewards: tuple[float, ...] | None
    final: bool
    v_own_volt: tuple[float, ...]
    lines: tuple[tuple[tuple[int, float, int], ...], ...]

    def entries(self) -> list[tuple[str, Obs]]:
        """(node, its Obs) of every entry."""
        acts, rewards = self.act_states, self.rewards
        return [(n, Obs(self.run, self.tick, self.sender, state=self.states[k],
                        act_state=None if acts is None else acts[k], reward=None if rewards is None else rewards[k],
                        final=self.final, v_own_volt=self.v_own_volt[k], lines=self.lines[k]))
                for k, n in enumerate(self.nodes)]


@dataclass(frozen=True)
class GlobalReward(Msg):
    """Plant -> all: R = sum_i R_i of the transition into the state of ``tick``."""

    KIND: ClassVar[str] = "reward"
    reward: float


@dataclass(frozen=True)
class Cost(Msg):
    """Plant -> orchestrator: step costs of ticks ``tick``, ``tick + 1``, ... (sent in batches).

    ``held`` maps a tick (as a string) to the nodes that missed it and so held their lines.
    """

    KIND: ClassVar[str] = "cost"
    costs: tuple[float, ...]
    held: dict


@dataclass(frozen=True)
class Control(Msg):
    """Orchestrator -> all: ``cmd`` start | grant | stop | resend | hold | rollback | go.

    ``until``: for start, grant and go, the plant may run the ticks below it; for resend, the first tick
    whose cost the orchestrator lacks (the plant sends its costs again from there); for rollback, the
    snapshot tick every process goes back to. hold, rollback and go (exact recovery) carry the
    recovery's epoch in the header's ``tick``.
    """

    KIND: ClassVar[str] = "ctl"
    cmd: str
    until: int
    expected: tuple[str, ...]


@dataclass(frozen=True)
class Log(Msg):
    """Any -> orchestrator: ``event`` hello | ready | bye | any event name, with a free-form ``data`` map."""

    KIND: ClassVar[str] = "log"
    event: str
    data: dict


M = TypeVar("M", bound=Msg)
KINDS: dict[str, type[Msg]] = {c.KIND: c for c in (Obs, Observations, Neighbour, Request, Requests, GlobalReward,
                                                    Cost, Control, Log)}
CONTROL_COMMANDS = ("start", "grant", "stop", "resend", "hold", "rollback", "go")

_HEADER = {"run", "tick", "sender"}
# (name, base type, optional) of each kind's body fields, from the annotations, computed once.
_SPECS: dict[type[Msg], list[tuple[str, str, bool]]] = {
    cls: [(f.name, str(f.type).replace(" | None", ""), "None" in str(f.type)) for f in fields(cls)
          if f.name not in _HEADER]
    for cls in KINDS.values()
}


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


# One plain decoder per field type (a decode is on every message's path): each returns the field's
# value, or _BAD. Exact type tests: msgpack gives plain int, float, bool, str, list and dict, and a
# bool is no int here. Float fields accept ints; lists become tuples.
_BAD = object()
_MISSING = object()


def _int(v: Any) -> Any:
    return v if type(v) is int else _BAD


def _float(v: Any) -> Any:
    return float(v) if (type(v) is float or type(v) is int) and math.isfinite(v) else _BAD


def _of_type(t: type):
    return lambda v: v if type(v) is t else _BAD


def _sequence(v: Any) -> bool:
    return type(v) is list or type(v) is tuple


def _ints(v: Any) -> Any:
    if not _sequence(v):
        return _BAD
    for x in v:
        if type(x) is not int:
            return _BAD
    return tuple(v)


def _floats(v: Any) -> Any:
    if not _sequence(v):
        return _BAD
    out = tuple(_float(x) for x in v)
    return _BAD if _BAD in out else out


def _strs(v: Any) -> Any:
    return tuple(v) if _sequence(v) and all(type(x) is str for x in v) else _BAD


def _lines(v: Any) -> Any:
    if not _sequence(v):
        return _BAD
    out = []
    for x in v:
        if not (_sequence(x) and len(x) == 3 and type(x[0]) is int and type(x[2]) is int):
            return _BAD
        volt = _float(x[1])
        if volt is _BAD:
            return _BAD
        out.append((x[0], volt, x[2]))
    return tuple(out)


def _rows(decode_row):
    """A decoder of a list whose every item `decode_row` decodes (one row per node of a batch)."""
    def rows(v: Any) -> Any:
        if not _sequence(v):
            return _BAD
        out = tuple(decode_row(x) for x in v)
        return _BAD if _BAD in out else out
    return rows


# annotation -> (decoder, what a value must be)
_DECODERS: dict[str, tuple[Any, str]] = {
    "int": (_int, "int"),
    "float": (_float, "a finite number"),
    "bool": (_of_type(bool), "bool"),
    "str": (_of_type(str), "str"),
    "dict": (_of_type(dict), "a map"),
    "tuple[int, ...]": (_ints, "a list of int"),
    "tuple[float, ...]": (_floats, "a list of finite numbers"),
    "tuple[str, ...]": (_strs, "a list of str"),
    "tuple[tuple[int, ...], ...]": (_rows(_ints), "a list of lists of int"),
    "tuple[tuple[int, float, int], ...]": (_lines, "a list of [line, finite volt, level]"),
    "tuple[tuple[tuple[int, float, int], ...], ...]": (_rows(_lines), "a list of lists of [line, finite volt, level]"),
}
# (name, optional, decoder, what it must be) of each kind's body fields.
_FIELDS: dict[type[Msg], tuple[tuple[str, bool, Any, str], ...]] = {
    cls: tuple((name, optional, *_DECODERS[base]) for name, base, optional in spec) for cls, spec in _SPECS.items()
}


def _plain_data(value: Any, depth: int, budget: list[int]) -> bool:
    """Whether a log's data is plain JSON-like data: str keys, bounded nesting and size, finite numbers."""
    budget[0] -= 1
    if budget[0] < 0 or depth > MAX_LOG_DEPTH:
        return False
    if value is None or isinstance(value, bool | str) or _is_int(value):
        return True
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | tuple):
        return all(_plain_data(x, depth + 1, budget) for x in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain_data(v, depth + 1, budget) for k, v in value.items())
    return False  # bytes, msgpack extension types


_REQUEST_VALUES = frozenset((-1, 0, 1))


def _check_body(cls: type[Msg], kw: dict[str, Any]) -> None:
    """The rules of a kind beyond field types."""
    if cls is Control and kw["cmd"] not in CONTROL_COMMANDS:
        raise WireError("bad-value", f"ctl: unknown cmd {kw['cmd']!r}")
    if cls is Request and len(kw["lines"]) != len(kw["requests"]):
        raise WireError("bad-value", "req: 'lines' and 'requests' differ in length")
    if cls is Request and not _REQUEST_VALUES.issuperset(kw["requests"]):  # ints already (no bools)
        raise WireError("bad-value", "req: requests must be -1, 0 or +1")
    if cls is Requests:
        if not len(kw["nodes"]) == len(kw["lines"]) == len(kw["requests"]):
            raise WireError("bad-value", "reqs: 'nodes', 'lines' and 'requests' differ in length")
        if len(set(kw["nodes"])) != len(kw["nodes"]):
            raise WireError("bad-value", "reqs: a node is named twice")
        for ln, rq in zip(kw["lines"], kw["requests"], strict=True):
            _check_body(Request, {"lines": ln, "requests": rq})  # each entry as its node's own req
    if cls is Observations:
        n = len(kw["nodes"])
        if len(set(kw["nodes"])) != n:
            raise WireError("bad-value", "obss: a node is named twice")
        if any(kw[f] is not None and len(kw[f]) != n for f in ("states", "act_states", "rewards", "v_own_volt",
                                                                "lines")):
            raise WireError("bad-value", "obss: the per-node fields differ in length from 'nodes'")
    if cls is Cost and not all(isinstance(k, str) and isinstance(v, list) and all(isinstance(n, str) for n in v)
                               for k, v in kw["held"].items()):
        raise WireError("field-type", "cost: 'held' must map a tick (str) to a list of node ids")
    if cls is Log and not _plain_data(kw["data"], 0, [MAX_LOG_ITEMS]):
        raise WireError("log-data", f"log: data must be plain (str keys, numbers, str, lists, maps), at most "
                                    f"{MAX_LOG_DEPTH} deep and {MAX_LOG_ITEMS} items")


_new, _set = object.__new__, object.__setattr__


def _filled(cls: type[M], fields: dict[str, Any]) -> M:
    """A `cls` message whose attributes are `fields` (run, tick, sender and every body field), without __init__."""
    msg = _new(cls)
    _set(msg, "__dict__", fields)  # a frozen dataclass refuses a plain assignment
    return msg


def make(cls: type[M], run: str, tick: int, sender: str, **body: Any) -> M:
    """cls(run, tick, sender, **body) without the frozen dataclass's __init__, at a third of its cost (tick messages).

    Every body field must be named (encode reads each); nothing is checked, as __init__ checks nothing either.
    """
    body["run"], body["tick"], body["sender"] = run, tick, sender
    return _filled(cls, body)


_NAMES: dict[type[Msg], tuple[str, ...]] = {cls: tuple(name for name, _, _ in spec) for cls, spec in _SPECS.items()}
# The kinds with rules beyond field types (_check_body); the others skip the call.
_CHECKED = frozenset((Control, Request, Requests, Observations, Cost, Log))


_PACKERS = threading.local()  # a Packer per thread, made once: packb makes one a call (twice the cost)


def encode(msg: Msg) -> bytes:
    """Msgpack bytes of a message (plain Python types only: convert numpy values before)."""
    d = msg.__dict__
    doc: dict[str, Any] = {"v": SCHEMA, "k": msg.KIND, "run": d["run"], "tick": d["tick"], "from": d["sender"]}
    for name in _NAMES[type(msg)]:
        doc[name] = d[name]
    try:
        pack = _PACKERS.pack
    except AttributeError:
        pack = _PACKERS.pack = msgpack.Packer(use_bin_type=True).pack
    return pack(doc)


def decode(data: bytes, run: str | None = None, kind: type[Msg] | None = None) -> Msg:
    """The message in `data`; WireError if it is garbage or breaks the contract.

    With `run`, messages of another run are refused; with `kind`, messages of another kind.
    """
    if len(data) > MAX_PAYLOAD_BYTES:
        raise WireError("too-big", f"{len(data)} bytes, more than {MAX_PAYLOAD_BYTES}")
    try:
        doc = msgpack.unpackb(data)  # str as str, and only str or bytes map keys: msgpack 1's defaults
    except Exception as e:  # noqa: BLE001 - msgpack raises many types on garbage (Stop is no Exception)
        raise WireError("garbage", f"not msgpack ({type(e).__name__})") from None
    # A header that follows the contract, tested at once (on every message's path); anything else goes
    # through _header, which names the rule broken. Exact types: msgpack gives plain ones, and a bool is no int.
    g = doc.get if type(doc) is dict else None
    if g is None:
        raise WireError("not-a-map", "not a msgpack map")
    v, k, hdr_run, tick, sender = g("v"), g("k"), g("run"), g("tick"), g("from")
    cls = KINDS.get(k) if type(k) is str else None
    if not (type(v) is int and v == SCHEMA and cls is not None and (kind is None or cls is kind)
            and type(hdr_run) is str and type(sender) is str and type(tick) is int and tick >= 0
            and (run is None or hdr_run == run)):
        _header(doc, run, kind)
    kw: dict[str, Any] = {"run": hdr_run, "tick": tick, "sender": sender}
    fast = _FAST.get(cls)
    if fast is None or not fast(g, kw):
        _body(cls, g, kw)
    return _filled(cls, kw)  # every field is checked and converted above


def _body(cls: type[Msg], g: Callable[[str, Any], Any], kw: dict[str, Any]) -> None:
    """Check and convert each body field of a `cls` message into kw, one by one; WireError names the first fault."""
    for name, optional, dec, what in _FIELDS[cls]:
        value = g(name, _MISSING)
        if value is _MISSING:
            raise WireError("missing-field", f"{cls.KIND}: missing field '{name}'")
        if value is None:
            if not optional:
                raise WireError("field-type", f"{cls.KIND}: field '{name}' is null")
        elif (value := dec(value)) is _BAD:
            raise WireError("field-type", f"{cls.KIND}: field '{name}' must be {what}")
        kw[name] = value
    if cls in _CHECKED:
        _check_body(cls, kw)


# The body of a tick's message (Obs, Neighbour, Request: on every tick's path) in one test of the
# form a sender following the contract gives it: msgpack floats, lists. Each fills kw and returns True
# only where _body would give the very same fields; on anything else (an int for a float, a fault) it
# returns False and _body decides. tests/test_wire.py holds the two to the same answers.
def _obs_fast(g: Callable[[str, Any], Any], kw: dict[str, Any]) -> bool:
    state, act, reward, final = g("state"), g("act_state", _MISSING), g("reward", _MISSING), g("final")
    v_own, lines = g("v_own_volt"), g("lines")
    if not (type(state) is int and (act is None or type(act) is int) and type(final) is bool
            and (reward is None or type(reward) is float and isfinite(reward))
            and type(v_own) is float and isfinite(v_own) and type(lines) is list):
        return False
    rows = []
    for x in lines:
        if not (type(x) is list and len(x) == 3 and type(x[0]) is int and type(x[1]) is float and isfinite(x[1])
                and type(x[2]) is int):
            return False
        rows.append((x[0], x[1], x[2]))
    kw["state"], kw["act_state"], kw["reward"], kw["final"] = state, act, reward, final
    kw["v_own_volt"], kw["lines"] = v_own, tuple(rows)
    return True


def _neighbour_fast(g: Callable[[str, Any], Any], kw: dict[str, Any]) -> bool:
    value, reward = g("value"), g("reward", _MISSING)
    if not (type(value) is float and isfinite(value)
            and (reward is None or type(reward) is float and isfinite(reward))):
        return False
    kw["value"], kw["reward"] = value, reward
    return True


def _request_fast(g: Callable[[str, Any], Any], kw: dict[str, Any]) -> bool:
    lines, requests = g("lines"), g("requests")
    if not (type(lines) is list and type(requests) is list and len(lines) == len(requests)):
        return False
    for x in lines:
        if type(x) is not int:
            return False
    for x in requests:
        if type(x) is not int:  # a bool would pass the value test below
            return False
    if not _REQUEST_VALUES.issuperset(requests):
        return False
    kw["lines"], kw["requests"] = tuple(lines), tuple(requests)
    return True


_FAST: dict[type[Msg], Callable[[Callable[[str, Any], Any], dict[str, Any]], bool]] = {
    Obs: _obs_fast, Neighbour: _neighbour_fast, Request: _request_fast}


def _header(doc: dict, run: str | None, kind: type[Msg] | None) -> None:
    """WireError naming the first rule a message's header breaks (decode's check found one)."""
    v = doc.get("v")
    if not _is_int(v) or v != SCHEMA:  # 1.0 and True equal 1 in Python, but are no schema version
        raise WireError("schema", f"schema {v!r}, expected {SCHEMA}")
    cls = KINDS.get(doc.get("k")) if isinstance(doc.get("k"), str) else None
    if cls is None:
        raise WireError("unknown-kind", f"unknown kind {doc.get('k')!r}")
    if kind is not None and cls is not kind:
        raise WireError("wrong-kind", f"kind {cls.KIND}, expected {kind.KIND}")
    hdr_run, tick, sender = doc.get("run"), doc.get("tick"), doc.get("from")
    if not isinstance(hdr_run, str) or not isinstance(sender, str):
        raise WireError("header", f"{cls.KIND}: header 'run' and 'from' must be str")
    if not _is_int(tick) or tick < 0:
        raise WireError("header", f"{cls.KIND}: header 'tick' must be an int >= 0")
    if run is not None and hdr_run != run:
        raise WireError("other-run", f"{cls.KIND}: for run {hdr_run!r}, not {run!r}")
    raise AssertionError("decode found a header fault that _header does not name")  # unreachable
