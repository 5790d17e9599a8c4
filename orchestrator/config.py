"""Experiment config: the protocol of a run (SPEC section 6) and the learning rule."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from dvf import config as cfgio
from node_agent.config import LearningConfig
from node_agent.weights import ALGORITHMS
from plant.grid import CONFIG_DIR
from plant.topology import LineOutage

PAPER = CONFIG_DIR / "experiments" / "paper.toml"


@dataclass(frozen=True)
class ProtocolConfig:
    """How long a run is and how it is seeded."""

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
            raise cfgio.ConfigError("protocol: learn_steps and eval_steps must be >= 0, not both 0")
        if p.episode_steps < 1 or p.trials < 1 or p.seed < 0:
            raise cfgio.ConfigError("protocol: episode_steps and trials must be >= 1, seed >= 0")
        bad = [a for a in self.algorithms if a not in ALGORITHMS]
        if bad or not self.algorithms:
            raise cfgio.ConfigError(f"algorithms: unknown {bad}; choose from {', '.join(ALGORITHMS)}")
        lr = self.learning
        if not (0 < lr.gamma < 1 and 0 < lr.alpha0 <= 1 and 0 < lr.alpha_decay <= 1
                and 0 <= lr.eps_hold_frac <= 1 and 0 < lr.eps_final <= 1 and 0 <= lr.eval_epsilon <= 1):
            raise cfgio.ConfigError("learning: need 0<gamma<1, 0<alpha0<=1, 0<alpha_decay<=1, "
                                    "0<=eps_hold_frac<=1, 0<eps_final<=1, 0<=eval_epsilon<=1")


def load_experiment(path: str | Path | None = PAPER, overrides: list[str] | None = None) -> ExperimentConfig:
    """Experiment config from a TOML file (default: the paper's protocol) with overrides."""
    return cfgio.load(ExperimentConfig, path, overrides)


@dataclass(frozen=True)
class RunConfig:
    """One distributed run: every process of it is started with the same values."""

    grid: str  # grid name or path
    algorithm: str  # global | local | dreward | dvf
    trial: int  # trial index (selects the random streams)
    experiment: ExperimentConfig
    run_id: str  # key prefix dvf/<run_id>/...
    tick_timeout_s: float = 5.0  # s a tick waits for a missing message before treating its sender as holding
    start_timeout_s: float = 60.0  # s the orchestrator waits for every process to be ready
    checkpoint_dir: str | None = None  # where processes keep their checkpoints (None: no checkpoints)
    checkpoint_every: int = 0  # ticks between checkpoints (0: only when the process stops)

    def digest(self) -> str:
        """Hash of everything that must agree between the processes of a run (grid file included)."""
        import hashlib
        import json
        from dataclasses import asdict

        from plant.grid import resolve_grid_path

        doc = {
            "grid": hashlib.sha256(resolve_grid_path(self.grid).read_bytes()).hexdigest(),
            "algorithm": self.algorithm,
            "trial": self.trial,
            "protocol": asdict(self.experiment.protocol),
            "learning": asdict(self.experiment.learning),
            "outages": [asdict(o) for o in self.experiment.outages if o.grid == Path(self.grid).stem],
            "run": self.run_id,
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def default_run_id(grid: str, algorithm: str, seed: int, trial: int) -> str:
    """The run id processes agree on when none is given: grid-algorithm-seed-trial."""
    from pathlib import Path as _P

    return f"{_P(grid).stem}-{algorithm}-s{seed}-t{trial}"
