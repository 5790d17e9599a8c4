"""Sweeps on a Dask cluster (`--cluster`): the only module that imports Dask, and only once a sweep asks for one.

A sweep's unit of work is a task: one batch of runs of one grid. Its grid and config travel inside the
task by value (bytes and their SHA-256, checked on the worker), so a worker needs no file of the client's
and any worker can run any task again; its result (small: records, curves or a study job's numbers) comes
back to the client, which alone writes files. A worker that dies takes its running tasks with it, and the
scheduler gives them to another worker (Dask's `allowed-failures`); the engine's runs are deterministic,
so a retried batch gives the same bits.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import socket
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvf import __version__
from dvf.config import ExperimentConfig, from_dict
from dvf.errors import RunError, UsageError
from plant.grid import Grid, grid_from_dict

# A scheduler that does not answer in this time is reported as unreachable (Dask's own default waits 30 s).
CONNECT_TIMEOUT_S = 10.0
# A scheduler with no worker yet: how long to wait for the first one to join before giving up.
WORKER_WAIT_S = 60.0
# Seconds between a task's progress reports (a message through the scheduler each).
TICKS_EVERY_S = 1.0
INSTALL_HINT = "pip install 'dvf[cluster]'"
CLUSTER_FORMS = "tcp://HOST:PORT (a running `dask scheduler`) or local:N (N worker processes on this machine)"


@dataclass(frozen=True)
class Address:
    """A parsed --cluster: a scheduler's tcp:// address, or local:N."""

    text: str
    local_workers: int = 0  # N of local:N; 0 for a scheduler's address

    @property
    def is_local(self) -> bool:
        """Whether dvf starts the cluster itself (local:N)."""
        return self.local_workers > 0


def parse_address(text: str) -> Address:
    """The --cluster value checked; UsageError (one line) naming the two forms otherwise."""
    if text.startswith("local:"):
        n = text[len("local:"):]
        if not n.isdigit() or int(n) < 1:
            raise UsageError(f"--cluster {text}: local:N needs a worker count N >= 1, e.g. local:2")
        return Address(text, int(n))
    if text.startswith("tcp://"):
        host, _, port = text[len("tcp://"):].rpartition(":")
        if host and port.isdigit() and 0 < int(port) < 65536:
            return Address(text)
        raise UsageError(f"--cluster {text}: a scheduler's address is tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786")
    raise UsageError(f"--cluster {text}: give {CLUSTER_FORMS}")


# ---- what travels to a worker ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Blob:
    """Bytes that travel by value to a worker, with their SHA-256 (checked where they are opened)."""

    what: str  # for the error message: "grid B", "the config"
    data: bytes
    sha256: str

    @classmethod
    def of(cls, what: str, data: bytes) -> Blob:
        """The blob of these bytes."""
        return cls(what, data, hashlib.sha256(data).hexdigest())

    def open(self) -> bytes:
        """The bytes, once their digest is checked."""
        if hashlib.sha256(self.data).hexdigest() != self.sha256:
            raise RunError(f"{self.what} arrived corrupt on a worker (SHA-256 mismatch); rerun the sweep")
        return self.data


@dataclass(frozen=True)
class GridBlob:
    """A grid file's bytes and the path it was read from (its name's default; the worker never reads it)."""

    blob: Blob
    source: str


def grid_blob(grid: Grid) -> GridBlob:
    """The grid's file as it was loaded; RunError if the file has changed since."""
    data = Path(grid.source).read_bytes()
    blob = Blob.of(f"grid {grid.name}", data)
    if grid.sha256 and blob.sha256 != grid.sha256:
        raise RunError(f"{grid.source} changed while the sweep was being planned; rerun it")
    return GridBlob(blob, grid.source)


@functools.lru_cache(maxsize=64)
def open_grid(gb: GridBlob) -> Grid:
    """The Grid of a grid blob (parsed once per worker process for each grid)."""
    data = gb.blob.open()
    return grid_from_dict(tomllib.loads(data.decode("utf-8")), source=gb.source, sha256=gb.blob.sha256)


def config_blob(cfg: ExperimentConfig) -> Blob:
    """An experiment config as JSON bytes; checked to come back as the same config."""
    data = json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()
    if open_config(Blob.of("the config", data)) != cfg:
        raise RunError("the experiment config does not survive JSON (a bug: please report it)")
    return Blob.of("the config", data)


def open_config(blob: Blob) -> ExperimentConfig:
    """The ExperimentConfig of a config blob."""
    return from_dict(ExperimentConfig, json.loads(blob.open()), "config from the client")


# The modules a worker runs a batch with; code_digest covers them and every project module they import.
TASK_MODULES = ("dvf.engine.experiment", "dvf.study.runs")


def _module_file(root: Path, name: str) -> Path | None:
    """The file of a project module (dvf, plant, node_agent), or None for one from elsewhere or no module."""
    parts = name.split(".")
    if parts[0] not in ("dvf", "plant", "node_agent"):
        return None
    for f in (root.joinpath(*parts).with_suffix(".py"), root.joinpath(*parts, "__init__.py")):
        if f.is_file():
            return f
    return None


def _imported(source: str) -> set[str]:
    """Every module name a source imports, at any depth (`from a import b`: a, a.b, and a's parents)."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        for n in names:
            parts = n.split(".")
            out |= {".".join(parts[: k + 1]) for k in range(len(parts))}
    return out


def code_files() -> dict[str, bytes]:
    """The source of every project module a batch runs, by path: TASK_MODULES and what they import.

    Read from the files, so that the client (which has loaded commands too) and a worker take the same set.
    """
    root = Path(__file__).resolve().parents[2]
    todo = [f for f in (_module_file(root, m) for m in _imported("\n".join(f"import {m}" for m in TASK_MODULES)))
            if f is not None]
    seen: dict[Path, bytes] = {}
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen[f] = f.read_bytes()
        todo += [g for g in (_module_file(root, m) for m in _imported(seen[f].decode())) if g is not None]
    return {f.relative_to(root).as_posix(): data for f, data in sorted(seen.items())}


@functools.cache
def code_digest() -> str:
    """SHA-256 over code_files(): the same digest, the same results."""
    h = hashlib.sha256()
    for path, data in code_files().items():
        h.update(path.encode() + b"\0" + data + b"\0")
    return h.hexdigest()


class Ticks:
    """A task's progress, reported from its worker to the client through the scheduler's event log."""

    def __init__(self, topic: str, index: int) -> None:
        self.topic, self.index, self.done, self._last = topic, index, 0, 0.0

    def put(self, n: int) -> None:
        """Add n run-ticks; reports at most once every TICKS_EVERY_S."""
        self.done += n
        now = time.monotonic()
        if now - self._last >= TICKS_EVERY_S:
            self._last = now
            from distributed import get_worker

            get_worker().log_event(self.topic, (self.index, self.done))


def _call(digest: str, fn: Callable, *args: Any) -> Any:
    """On a worker: fn(*args), after checking that the worker runs the client's code."""
    if code_digest() != digest:
        try:
            from distributed import get_worker

            where = f"worker {get_worker().address}"
        except (ImportError, ValueError):  # not on a worker (a test calls it directly)
            where = "a worker"
        raise RunError(f"{where} runs another dvf (its code {code_digest()[:12]}, the client's {digest[:12]}, "
                       f"dvf {__version__}); install the same dvf on every worker")
    return fn(*args)


# ---- the client ---------------------------------------------------------------------------------------


class Cluster:
    """A Dask client for one sweep: to a running scheduler, or to a LocalCluster it starts; closed on exit."""

    def __init__(self, address: Address) -> None:
        self.address = address
        self.client: Any = None
        self._local: Any = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> Cluster:
        try:
            import distributed
        except ImportError:
            raise UsageError(f"--cluster needs Dask, which is not installed: {INSTALL_HINT}") from None
        self._quiet_dask_logs()
        try:
            if self.address.is_local:
                self._local = self._stack.enter_context(distributed.LocalCluster(
                    n_workers=self.address.local_workers, threads_per_worker=1, processes=True,
                    dashboard_address=None, silence_logs=logging.CRITICAL))
                self.client = self._stack.enter_context(distributed.Client(self._local, set_as_default=False))
            else:
                self.client = self._connect(distributed)
            self._wait_for_workers()
        except BaseException:
            self._stack.close()
            raise
        return self

    def _quiet_dask_logs(self) -> None:
        """Silence Dask's loggers in this process until exit (each has a level of its own from Dask's config)."""
        # A lost worker or scheduler is reported by the sweep in one line; Dask's own account of it (with
        # tracebacks of its reconnection attempts) is for the scheduler's and workers' logs.
        for name in [n for n in logging.root.manager.loggerDict if n.split(".")[0] == "distributed"]:
            log = logging.getLogger(name)
            self._stack.callback(log.setLevel, log.level)
            log.setLevel(logging.CRITICAL + 1)

    def _unreachable(self, why: str) -> RunError:
        return RunError(f"--cluster {self.address.text}: no Dask scheduler answers there ({why}); start one with "
                        "`dask scheduler` on that host, or check the address and port")

    def _connect(self, distributed) -> Any:
        host, _, port = self.address.text[len("tcp://"):].rpartition(":")
        try:  # Dask retries a refused connection until its timeout; nothing listening is known at once
            socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as e:
            raise self._unreachable(e.strerror or f"no answer in {CONNECT_TIMEOUT_S:.0f} s") from None
        try:
            client = distributed.Client(self.address.text, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise self._unreachable(str(e).split("\n")[0] or type(e).__name__) from None
        self._stack.enter_context(client)
        return client

    def _wait_for_workers(self) -> None:
        try:
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            raise RunError(f"--cluster {self.address.text}: the scheduler has had no worker for {WORKER_WAIT_S:.0f} s; "
                           f"start some with `dask worker {self.address.text} --nthreads 1`") from None

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def _workers(self) -> dict:
        return self.client.scheduler_info(n_workers=-1)["workers"]

    @property
    def slots(self) -> int:
        """Tasks the cluster runs at once: its workers' threads."""
        return max(1, sum(w["nthreads"] for w in self._workers().values()))

    @property
    def memory_limit(self) -> int | None:
        """The smallest memory limit of a worker, in bytes (None where no worker has one)."""
        limits = [w.get("memory_limit") or 0 for w in self._workers().values()]
        return min((x for x in limits if x > 0), default=None)

    def describe(self) -> str:
        """'2 Dask worker(s), 2 thread(s), at ADDRESS': what the sweep runs on."""
        w = self._workers()
        return f"{len(w)} Dask worker(s), {self.slots} thread(s), at {self.address.text}"

    def run(self, fn: Callable, arglists: list[tuple], sizes: list[float],
            on_ticks: Callable[[int, int], None] | None = None) -> Iterator[tuple[int, Any]]:
        """Run fn(*args) for every args of `arglists` on the cluster; yields (index, result) as each ends.

        The biggest (by `sizes`) start first, and a task is handed over only when a thread is free for
        it, so the workers finish together. With `on_ticks`, every task gets a Ticks as its last argument,
        and on_ticks(index, run-ticks so far) is called on each report.
        """
        from distributed import as_completed

        topic = f"dvf-ticks-{uuid.uuid4().hex}"
        if on_ticks is not None:
            # Called on the client's event-loop thread: on_ticks must be quick and take its own lock.
            self.client.subscribe_topic(topic, lambda event: on_ticks(*event[1]))
        todo = sorted(range(len(arglists)), key=lambda k: -sizes[k])[::-1]  # pop() takes the biggest
        running: dict = {}
        done = as_completed(loop=self.client.loop)

        def hand_over() -> None:
            # Dask's scheduler would send a worker more than one task at once (worker-saturation > 1), and
            # two big ones on one worker leave the other idle at the end; so the client holds the rest back.
            try:
                free = self.slots - len(running)
            except Exception:
                if self.client.status != "running":
                    raise self._lost() from None
                raise
            while todo and free > 0:
                k = todo.pop()
                extra = (Ticks(topic, k),) if on_ticks is not None else ()
                # pure=False: two tasks with equal arguments are still two tasks (Dask merges equal keys).
                f = self.client.submit(_call, code_digest(), fn, *arglists[k], *extra, pure=False,
                                       key=f"dvf-{fn.__name__}-{k}-{uuid.uuid4().hex[:8]}")
                running[f] = k
                done.add(f)
                free -= 1

        try:
            hand_over()
            for f in done:
                k = running.pop(f)
                res = self._result(f)
                hand_over()
                yield k, res
        finally:
            if on_ticks is not None:
                self.client.unsubscribe_topic(topic)
            self.client.cancel(list(running))

    def _result(self, f) -> Any:
        from distributed import KilledWorker

        try:
            return f.result()
        except KilledWorker as e:
            n = getattr(e, "allowed_failures", None)
            raise RunError(f"a task was running on each of the {n + 1 if n is not None else 'several'} workers "
                           "that died under it, and Dask gave it up; "
                           "if they ran out of memory, give them more (dask worker --memory-limit) or fewer "
                           "threads each (docs/performance.md)") from None
        except Exception as e:
            from concurrent.futures import CancelledError

            if isinstance(e, CancelledError | OSError) and self.client.status != "running":
                raise self._lost() from None
            raise

    def _lost(self) -> RunError:
        return RunError(f"--cluster {self.address.text}: lost the Dask scheduler mid-sweep; rerun the sweep once "
                        "it is back (a study resumes from its cache)")


def open_cluster(text: str | None, workers_given: bool) -> contextlib.AbstractContextManager[Cluster | None]:
    """The Cluster of a --cluster value (None: the local pool); UsageError if --workers is given as well."""
    if text is None:
        return contextlib.nullcontext(None)
    address = parse_address(text)
    if workers_given:
        raise UsageError(f"--workers sizes the local pool and --cluster {text} runs on the cluster's workers: "
                         "give one of them")
    return Cluster(address)
