"""The wire contract of a running grid: key expressions, message schemas and the msgpack codec.

Every process imports this module and nothing else to speak to the others. Keys live under
``dvf/<run>/``; every message is a msgpack map with the header ``v`` (schema version), ``k``
(kind), ``run``, ``tick`` and ``from`` (sender id), then the fields of its kind. README
"Wire contract" documents the same for third parties.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import msgpack

SCHEMA = 1
ROOT = "dvf"


class WireError(ValueError):
    """A message that does not follow the contract (garbage, wrong schema, run, kind or field types)."""


# ---- key expressions ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        if not self.run or any(c in self.run for c in "/*$?#") or self.run != self.run.strip():
            raise WireError(f"run id {self.run!r}: use letters, digits, '-' or '_' (no '/', '*', '$', '?', '#')")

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
            raise WireError(f"not a liveliness key of run {self.run}: {key}")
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
    """Node `i` -> neighbours at each tick: V_i(x'_i) and R_i of the transition into x'."""

    KIND: ClassVar[str] = "nb"
    value: float
    reward: float | None


@dataclass(frozen=True)
class Request(Msg):
    """Node `i` -> plant: one request per line, -1 halve, 0 same, +1 double (ascending line id)."""

    KIND: ClassVar[str] = "req"
    lines: tuple[int, ...]
    requests: tuple[int, ...]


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
    """Orchestrator -> all: ``cmd`` start | grant | stop | resend.

    ``until``: for start and grant, the plant may run the ticks below it; for resend, the first tick
    whose cost the orchestrator lacks (the plant sends its costs again from there).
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


KINDS: dict[str, type[Msg]] = {c.KIND: c for c in (Obs, Neighbour, Request, GlobalReward, Cost, Control, Log)}
CONTROL_COMMANDS = ("start", "grant", "stop", "resend")

_HEADER = {"run", "tick", "sender"}
# (name, base type, optional) of each kind's body fields, from the annotations, computed once.
_SPECS: dict[type[Msg], list[tuple[str, str, bool]]] = {
    cls: [(f.name, str(f.type).replace(" | None", ""), "None" in str(f.type)) for f in fields(cls)
          if f.name not in _HEADER]
    for cls in KINDS.values()
}


def _field_check(cls: type[Msg], name: str, base: str, optional: bool, value: Any) -> Any:
    """The decoded value of one field (float fields accept ints, optional ones None)."""
    if value is None:
        if optional:
            return None
        raise WireError(f"{cls.KIND}: field '{name}' is null")
    if base == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise WireError(f"{cls.KIND}: field '{name}' must be int")
        return value
    if base == "float":
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise WireError(f"{cls.KIND}: field '{name}' must be a finite number")
        return float(value)
    if base == "bool":
        if not isinstance(value, bool):
            raise WireError(f"{cls.KIND}: field '{name}' must be bool")
        return value
    if base == "str":
        if not isinstance(value, str):
            raise WireError(f"{cls.KIND}: field '{name}' must be str")
        return value
    if base == "dict":
        if not isinstance(value, dict):
            raise WireError(f"{cls.KIND}: field '{name}' must be a map")
        return value
    if base.startswith("tuple"):
        if not isinstance(value, list | tuple):
            raise WireError(f"{cls.KIND}: field '{name}' must be a list")
        if "tuple[int, ...]" == base:
            if not all(isinstance(x, int) and not isinstance(x, bool) for x in value):
                raise WireError(f"{cls.KIND}: field '{name}' must be a list of int")
            return tuple(value)
        if "tuple[float, ...]" == base:
            if not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in value):
                raise WireError(f"{cls.KIND}: field '{name}' must be a list of finite numbers")
            return tuple(float(x) for x in value)
        if "tuple[str, ...]" == base:
            if not all(isinstance(x, str) for x in value):
                raise WireError(f"{cls.KIND}: field '{name}' must be a list of str")
            return tuple(value)
        # lines of an observation: (int, float, int) triples
        out = []
        for x in value:
            if (not isinstance(x, list | tuple) or len(x) != 3 or not isinstance(x[0], int)
                    or not isinstance(x[1], int | float) or not isinstance(x[2], int)):
                raise WireError(f"{cls.KIND}: field '{name}' must be a list of [line, volt, level]")
            out.append((int(x[0]), float(x[1]), int(x[2])))
        return tuple(out)
    raise WireError(f"{cls.KIND}: field '{name}' has an unknown type {base}")


def encode(msg: Msg) -> bytes:
    """Msgpack bytes of a message (plain Python types only: convert numpy values before)."""
    doc: dict[str, Any] = {"v": SCHEMA, "k": msg.KIND, "run": msg.run, "tick": msg.tick, "from": msg.sender}
    for name, _base, _opt in _SPECS[type(msg)]:
        doc[name] = getattr(msg, name)
    return msgpack.packb(doc, use_bin_type=True)


def decode(data: bytes, run: str | None = None, kind: type[Msg] | None = None) -> Msg:
    """The message in `data`; WireError if it is garbage or breaks the contract.

    With `run`, messages of another run are refused; with `kind`, messages of another kind.
    """
    try:
        doc = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # noqa: BLE001 - msgpack raises many types on garbage
        raise WireError(f"not msgpack ({type(e).__name__})") from None
    if not isinstance(doc, dict):
        raise WireError("not a msgpack map")
    if doc.get("v") != SCHEMA:
        raise WireError(f"schema {doc.get('v')!r}, expected {SCHEMA}")
    cls = KINDS.get(doc.get("k"))  # type: ignore[arg-type]
    if cls is None:
        raise WireError(f"unknown kind {doc.get('k')!r}")
    if kind is not None and cls is not kind:
        raise WireError(f"kind {cls.KIND}, expected {kind.KIND}")
    hdr_run, tick, sender = doc.get("run"), doc.get("tick"), doc.get("from")
    if not isinstance(hdr_run, str) or not isinstance(sender, str):
        raise WireError(f"{cls.KIND}: header 'run' and 'from' must be str")
    if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
        raise WireError(f"{cls.KIND}: header 'tick' must be an int >= 0")
    if run is not None and hdr_run != run:
        raise WireError(f"{cls.KIND}: for run {hdr_run!r}, not {run!r}")
    kw: dict[str, Any] = {"run": hdr_run, "tick": tick, "sender": sender}
    for name, base, optional in _SPECS[cls]:
        if name not in doc:
            raise WireError(f"{cls.KIND}: missing field '{name}'")
        kw[name] = _field_check(cls, name, base, optional, doc[name])
    if cls is Control and kw["cmd"] not in CONTROL_COMMANDS:
        raise WireError(f"ctl: unknown cmd {kw['cmd']!r}")
    if cls is Request and len(kw["lines"]) != len(kw["requests"]):
        raise WireError("req: 'lines' and 'requests' differ in length")
    if cls is Request and any(r not in (-1, 0, 1) for r in kw["requests"]):
        raise WireError("req: requests must be -1, 0 or +1")
    return cls(**kw)
