"""Every config that more than one role uses, as frozen dataclasses loaded from TOML with typed overrides."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tomllib
import typing
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol, TypeVar

from dvf.errors import DvfError

T = TypeVar("T")


class ConfigError(DvfError, ValueError):
    """A config file or override that cannot be used; the message names the field and the fix."""


def _coerce(where: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        if dataclasses.is_dataclass(item):
            return tuple(from_dict(item, v, f"{where}[{k}]") for k, v in enumerate(value))
        return tuple(_coerce(where, v, item) for v in value)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, str) and tp in (int, float, bool):
        try:
            return {"true": True, "false": False}[value.lower()] if tp is bool else tp(value)
        except (ValueError, KeyError):
            raise ConfigError(f"{where}: {value!r} is not a {tp.__name__}") from None
    if not isinstance(value, tp) or (tp is not bool and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {type(value).__name__} {value!r}")
    return value


def from_dict(cls: type[T], doc: dict, where: str) -> T:
    """Build a (nested) frozen dataclass from a dict, checking names and types."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(doc) - names
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
    kw = {}
    for k, v in doc.items():
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            kw[k] = from_dict(tp, v, f"{where}.{k}")
        else:
            kw[k] = _coerce(f"{where}.{k}", v, tp)
    return cls(**kw)


def parse_overrides(items: list[str] | None) -> dict:
    """`a.b=v` strings into a nested dict of strings (types are checked by from_dict)."""
    out: dict = {}
    for it in items or []:
        if "=" not in it:
            raise ConfigError(f"override {it!r}: write it as section.field=value")
        path, val = it.split("=", 1)
        node = out
        keys = path.strip().split(".")
        if not all(keys):
            raise ConfigError(f"override {it!r}: name a field as section.field=value, e.g. learning.gamma=0.9")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {it!r}: {k!r} is set to a value elsewhere, so it cannot have fields")
        if isinstance(node.get(keys[-1]), dict):
            raise ConfigError(f"override {it!r}: {keys[-1]!r} is a section; set one of its fields")
        node[keys[-1]] = val.strip()
    return out


def merge(base: dict, over: dict) -> dict:
    """Recursive dict merge, `over` wins."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load(cls: type[T], path: str | Path | None, overrides: list[str] | None = None) -> T:
    """Load a config dataclass from a TOML file (or defaults) plus overrides."""
    doc: dict = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            doc = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such config file") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}); save it as UTF-8 TOML") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: a directory, not a config file") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return from_dict(cls, merge(doc, parse_overrides(overrides)), where)


# ---- the configs every role shares ---------------------------------------------------------------

CONFIG_DIR = Path(os.environ.get("DVF_CONFIG_DIR", Path(__file__).resolve().parents[1] / "configs"))
PAPER = CONFIG_DIR / "experiments" / "paper.toml"
ALGORITHMS = ("global", "local", "dreward", "dvf")  # the four weightings of docs/model.md section 5
AGENT_FAULT_MODES = ("continue", "stop")  # what a run does when an agent raises or answers out of range


def agents_label(algorithm: str, agents: tuple[tuple[str, str], ...]) -> str:
    """What a record calls a run's rule: the algorithm, or its agents (`NAME`, `dvf+D3=NAME`)."""
    if not agents:
        return algorithm
    named = dict(agents)
    base = named.pop("*", algorithm)
    return "+".join([base, *(f"{d}={a}" for d, a in sorted(named.items()))])


def agent_for(algorithm: str, agents: tuple[tuple[str, str], ...], distributor: str) -> str:
    """The agent a distributor runs: its own --agent D=NAME, else --agent NAME, else the algorithm."""
    named = dict(agents)
    return named.get(distributor, named.get("*", algorithm))


@dataclass(frozen=True)
class ProtocolConfig:
    """How long a run is and how it is seeded (docs/model.md section 7)."""

    episode_steps: int = 300  # ticks between resistor resets [paper]
    learn_steps: int = 60000  # learning ticks [paper]
    eval_steps: int = 60000  # evaluation ticks, no learning [paper, Fig. 3]
    trials: int = 10  # independent trials per grid and algorithm [paper]
    seed: int = 0  # root of every counter-based random draw

    @property
    def total_steps(self) -> int:
        """Ticks of a whole run."""
        return self.learn_steps + self.eval_steps


@dataclass(frozen=True)
class LearningConfig:
    """Learning-rule constants; the schedules (dvf/ticks.py) are stated over the learning phase, so they scale."""

    gamma: float = 0.95  # discount per tick [paper]
    alpha0: float = 0.1  # learning rate at tick 0 [paper]
    alpha_decay: float = 0.1  # alpha falls by this factor over the learning phase [choice]
    eps_hold_frac: float = 0.5  # fraction of learning with epsilon = 1 [paper: 30000 of 60000]
    eps_final: float = 0.05  # epsilon at the end of learning [choice]
    eval_epsilon: float = 0.05  # exploration during evaluation [paper]
    # MiB of float32 entries one distributor's dense Q table may take; a bigger one (or tables of a batch
    # that would not fit in memory) makes the tables sparse: rows stored once visited, same results [choice]
    table_budget_mib: float = 64.0
    # The same for a distributed node's own table (dvf node, dvf up): a dense table's memory grows by a
    # 4 KiB page for each state first visited (a row is 4 bytes per action), a sparse one by its row, so a
    # node process keeps all but small tables sparse; the same results either way [choice]
    node_table_budget_mib: float = 1.0
    # Ablations of what the paper leaves open (docs/study.md); the defaults are the reading of docs/model.md.
    q_init: float = 0.0  # value of every Q entry before its first update, in reward units (V) [choice]
    q_first_update: str = "average"  # average: like any update; replace: Q[s, a] <- its first target [choice]
    alpha_shape: str = "geometric"  # geometric | linear | constant: alpha0 towards alpha0 * alpha_decay [choice]
    eps_shape: str = "geometric"  # geometric | linear: epsilon from 1 towards eps_final after the hold [choice]
    episode_end: str = "bootstrap"  # bootstrap: the last tick of an episode bootstraps from x'; terminal: V = 0
    f_self_weight: float = -1.0  # weight of a node itself in F; -1: the simple average 1 / (1 + deg) [paper]
    tie_break: str = "random"  # random: a uniform draw among tied greedy actions; first: the lowest [choice]


# The string fields of LearningConfig and their values (the first is the default).
LEARNING_CHOICES = {
    "q_first_update": ("average", "replace"),
    "alpha_shape": ("geometric", "linear", "constant"),
    "eps_shape": ("geometric", "linear"),
    "episode_end": ("bootstrap", "terminal"),
    "tie_break": ("random", "first"),
}


@dataclass(frozen=True)
class LineOutage:
    """Line `line` (its id in the grid file) of grid `grid` is open for ticks start_tick <= t < end_tick."""

    grid: str  # name of the grid the outage belongs to (line ids are per grid)
    line: int  # line id
    start_tick: int  # first tick without the line
    end_tick: int  # first tick with the line restored


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole experiment: protocol, learning rule, and which grids and algorithms."""

    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    grids: tuple[str, ...] = ("A", "B", "C", "D")
    algorithms: tuple[str, ...] = ALGORITHMS
    outages: tuple[LineOutage, ...] = ()  # scheduled line outages ([[outages]] grid, line, start_tick, end_tick)

    def __post_init__(self) -> None:
        p = self.protocol
        if p.learn_steps < 0 or p.eval_steps < 0 or p.total_steps < 1:
            raise ConfigError("protocol: learn_steps and eval_steps must be >= 0, not both 0")
        if p.episode_steps < 1 or p.trials < 1 or p.seed < 0:
            raise ConfigError("protocol: episode_steps and trials must be >= 1, seed >= 0")
        bad = [a for a in self.algorithms if a not in ALGORITHMS]
        if bad or not self.algorithms:
            raise ConfigError(f"algorithms: unknown {bad}; choose from {', '.join(ALGORITHMS)}")
        lr = self.learning
        if not (0 < lr.gamma < 1 and 0 < lr.alpha0 <= 1 and 0 < lr.alpha_decay <= 1
                and 0 <= lr.eps_hold_frac <= 1 and 0 < lr.eps_final <= 1 and 0 <= lr.eval_epsilon <= 1):
            raise ConfigError("learning: need 0<gamma<1, 0<alpha0<=1, 0<alpha_decay<=1, "
                              "0<=eps_hold_frac<=1, 0<eps_final<=1, 0<=eval_epsilon<=1")
        for name, choices in LEARNING_CHOICES.items():
            if getattr(lr, name) not in choices:
                raise ConfigError(f"learning.{name} is {getattr(lr, name)!r}; use one of {', '.join(choices)}")
        if not (lr.f_self_weight == -1.0 or 0.0 <= lr.f_self_weight <= 1.0):
            raise ConfigError(f"learning.f_self_weight is {lr.f_self_weight}; use -1 (simple average) or 0..1")

    def outages_of(self, grid: str) -> tuple[LineOutage, ...]:
        """The outages scheduled on the grid named `grid`."""
        return tuple(o for o in self.outages if o.grid == grid)


def load_experiment(path: str | Path | None = PAPER, overrides: list[str] | None = None) -> ExperimentConfig:
    """Experiment config from a TOML file (default: the paper's protocol) with overrides."""
    return load(ExperimentConfig, path, overrides)


def check_algorithm(name: str) -> str:
    """The algorithm name, or ConfigError naming the choices."""
    if name not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; choose from {', '.join(ALGORITHMS)}")
    return name


class GridIdentity(Protocol):
    """What a run needs to know of its grid: its name, where it was read from and the file's hash."""

    name: str
    source: str
    sha256: str


def start_timeout_s(n_distributors: int) -> float:
    """The default start timeout of a grid: 60 s plus 0.5 s per process (a node each, the plant, the orchestrator).

    Generous: even a large grid's processes are all ready well within it on a small machine
    (docs/performance.md).
    """
    return 60.0 + 0.5 * (n_distributors + 2)


@dataclass(frozen=True)
class RunConfig:
    """One distributed run: every process of it is started with the same values."""

    grid: str  # the grid's name (its `name` field): keys, summaries, outages
    grid_file: str  # where the grid is read from (a path; only ever used to read it)
    grid_sha256: str  # SHA-256 of the grid file's bytes: every process must read the same grid
    algorithm: str  # global | local | dreward | dvf
    trial: int  # trial index (selects the random streams)
    experiment: ExperimentConfig
    run_id: str  # key prefix dvf/<run_id>/...
    tick_timeout_s: float = 5.0  # s a tick waits for a missing message before treating its sender as holding
    start_timeout_s: float = 60.0  # s the orchestrator waits for every process to be ready
    checkpoint_dir: str | None = None  # where processes keep their checkpoints (None: no checkpoints)
    checkpoint_every: int = 0  # ticks between checkpoints (0: only when the process stops); the CLI's default is 1000
    # continue: a restarted process rejoins where the run is (ticks ran on without it);
    # exact: every process rolls back to the last snapshot all of them hold and replays (docs/faults.md)
    recovery: str = "continue"
    # Distributors whose agent is not `algorithm`: (distributor or "*" for all, agent name) pairs (--agent).
    agents: tuple[tuple[str, str], ...] = ()
    # continue: a faulty agent's distributor holds its lines from the fault on; stop: the run stops there
    on_agent_fault: str = "continue"

    def __post_init__(self) -> None:
        if self.recovery not in ("continue", "exact"):
            raise ConfigError(f"recovery is {self.recovery!r}; use continue or exact")
        if self.on_agent_fault not in AGENT_FAULT_MODES:
            raise ConfigError(f"on_agent_fault is {self.on_agent_fault!r}; use continue or stop")

    def agent_of(self, distributor: str) -> str:
        """The agent a distributor runs: its own --agent D=NAME, else --agent NAME, else the algorithm."""
        return agent_for(self.algorithm, self.agents, distributor)

    @cached_property
    def label(self) -> str:
        """What the run's record calls its rule: the algorithm, or the agents (agents_label)."""
        return agents_label(self.algorithm, self.agents)

    @cached_property
    def broadcasts_global_reward(self) -> bool:
        """Whether the plant publishes the global reward: for a global-reward rule, or any user agent."""
        return any(a == "global" or a not in ALGORITHMS for a in (self.algorithm, *(n for _, n in self.agents)))

    @cached_property  # asked on every wait of a tick
    def stall_s(self) -> float:
        """S without a completed tick after which the orchestrator stops waiting for the plant to go on.

        A cut link can freeze zenoh's receive threads for up to 10 s (its socket linger): well past that.
        """
        return max(30.0, 3 * self.tick_timeout_s)

    @cached_property
    def give_up_s(self) -> float:
        """S any process waits for a peer with no progress before it gives the run up (stall plus start timeout)."""
        return self.stall_s + self.start_timeout_s

    @classmethod
    def of(cls, grid: GridIdentity, algorithm: str, trial: int, experiment: ExperimentConfig,
           run_id: str | None = None, **options: Any) -> RunConfig:
        """The run config of a loaded grid; the run id defaults to GRID-ALGORITHM-sSEED-tTRIAL."""
        rule = rule_name(algorithm, options.get("agents") or ())
        run_id = run_id or default_run_id(grid.name, rule, experiment.protocol.seed, trial)
        return cls(grid.name, str(grid.source), grid.sha256, check_algorithm(algorithm), trial, experiment, run_id,
                   **options)

    @cached_property
    def digest(self) -> str:
        """Hash of everything that must agree between the processes of a run (the grid file's bytes included)."""
        doc = {
            "grid": self.grid_sha256,
            "algorithm": self.algorithm,
            "trial": self.trial,
            "protocol": dataclasses.asdict(self.experiment.protocol),
            "learning": dataclasses.asdict(self.experiment.learning),
            "outages": [dataclasses.asdict(o) for o in self.experiment.outages_of(self.grid)],
            "run": self.run_id,
            "recovery": self.recovery,
        }
        if self.agents:  # absent otherwise: a run of the four keeps the digest (and checkpoints) it had
            doc["agents"] = [list(a) for a in self.agents]
            doc["on_agent_fault"] = self.on_agent_fault
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def rule_name(algorithm: str, agents: tuple[tuple[str, str], ...] = ()) -> str:
    """The learning rule's part of a run id: the algorithm, or for a run with agents a hash of their pairs."""
    # An agent's name may hold '/' or ':' (a file), which a key cannot: a run with agents names them by hash.
    return algorithm if not agents else "agents-" + hashlib.sha256(json.dumps(agents).encode()).hexdigest()[:8]


def default_run_id(grid: str, algorithm: str, seed: int, trial: int) -> str:
    """The run id processes agree on when none is given: grid-algorithm-seed-trial."""
    return f"{grid}-{algorithm}-s{seed}-t{trial}"
