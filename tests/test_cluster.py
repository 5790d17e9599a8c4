"""--cluster: sweeps on a Dask cluster give the local pool's cost series bit for bit, finish when a worker is
killed mid-sweep, refuse an unreachable scheduler in one line, and write the same study report."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from dvf.config import ALGORITHMS, ExperimentConfig, ProtocolConfig
from dvf.engine import cluster as dask_cluster
from dvf.engine.experiment import MIN_BATCH, cluster_plan, run_experiment
from dvf.errors import RunError, UsageError
from plant.grid import load_grid
from tests.helpers import DVF, PROCESS_LOGS, ROOT, read_summary, stop_all, wait_port, wait_until

distributed = pytest.importorskip("distributed", reason="the [cluster] extra (Dask) is not installed")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def dask_processes(tmp_path: Path, n_workers: int = 2):
    """A `dask scheduler` and n `dask worker`s (no nanny: a killed worker stays dead), each its own process.

    Yields (address, {worker name: Popen}, a Client of the test's own to watch the scheduler); stops them all.
    """
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    logs = []

    def start(name: str, args: list[str]) -> subprocess.Popen:
        log = tmp_path / f"dask-{name}.log"
        PROCESS_LOGS.append(log)
        with log.open("ab") as f:
            logs.append(log)
            p = subprocess.Popen([sys.executable, "-m", *args], cwd=tmp_path, stdout=f, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    client = None
    try:
        start("scheduler", ["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                            "--no-dashboard"])
        wait_port(f"tcp/127.0.0.1:{port}", timeout=60)
        workers = {f"w{k}": start(f"w{k}", ["distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny",
                                            "--no-dashboard", "--name", f"w{k}", "--local-directory", str(tmp_path)])
                   for k in range(n_workers)}
        client = distributed.Client(address, timeout=30, set_as_default=False)
        client.wait_for_workers(n_workers, timeout=90)
        yield address, workers, client
    finally:
        if client is not None:
            client.close()
        stop_all(procs[1:])  # the workers first, then the scheduler they would try to reach
        stop_all(procs[:1])


def short_cfg(learn: int, evals: int, trials: int) -> ExperimentConfig:
    return ExperimentConfig(protocol=ProtocolConfig(learn_steps=learn, eval_steps=evals, trials=trials))


def local_shas(grid: str, cfg: ExperimentConfig) -> list[str]:
    """The local pool's cost_series_sha256 of every run of the grid, in summary.json's order."""
    records, _, _ = run_experiment(cfg, [grid], ALGORITHMS, cfg.protocol.trials, workers=1, show_progress=False)
    return [r.cost_series_sha256 for r in records]


def protocol_args(cfg: ExperimentConfig) -> list[str]:
    p = cfg.protocol
    return ["--trials", str(p.trials), "--learn-steps", str(p.learn_steps), "--eval-steps", str(p.eval_steps)]


@pytest.mark.timeout(240)
def test_dvf_experiment_on_a_scheduler_and_two_workers_gives_the_local_cost_series(tmp_path):
    """dvf experiment --cluster on a dask scheduler with two dask workers, grids B and D (meshed: the LAPACK
    solve), gives every run's cost series of the local pool, bit for bit, and both workers ran batches."""
    cfg = short_cfg(1500, 500, 3)  # 12 runs a grid: two batches, one for each worker
    with dask_processes(tmp_path) as (address, _, client):
        for grid in ("B", "D"):
            out = tmp_path / grid
            p = subprocess.run([*DVF, "experiment", "--grid", grid, *protocol_args(cfg), "--cluster", address,
                                "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=180, cwd=ROOT)
            assert p.returncode == 0, p.stderr[-2000:]
            assert [r["cost_series_sha256"] for r in read_summary(out)["runs"]] == local_shas(grid, cfg), grid
        ran = client.run(lambda dask_worker: dask_worker.state.executed_count)
        assert len(ran) == 2 and all(n > 0 for n in ran.values()), ran


def _busy_worker(client, workers: dict) -> str | None:
    """The name of a worker that is running one of the sweep's batches, if any."""
    names = {a: w["name"] for a, w in client.scheduler_info(n_workers=-1)["workers"].items()}
    for addr, keys in client.processing().items():
        if any(str(k).startswith("dvf-") for k in keys) and names.get(addr) in workers:
            return names[addr]
    return None


@pytest.mark.timeout(240)
def test_a_worker_killed_mid_sweep_has_its_batch_rerun_elsewhere_with_the_same_results(tmp_path):
    """A worker killed with -9 while it runs a batch: the scheduler gives the batch to the other worker, the
    sweep completes, and every run's cost series is the local pool's."""
    cfg = short_cfg(20000, 5000, 3)  # two batches of 6 runs on grid D, each some seconds long
    with dask_processes(tmp_path) as (address, workers, client):
        log = tmp_path / "sweep.log"
        PROCESS_LOGS.append(log)
        with log.open("wb") as f:
            sweep = subprocess.Popen([*DVF, "experiment", "--grid", "D", *protocol_args(cfg), "--cluster", address,
                                      "--out", str(tmp_path / "out")], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        try:
            assert wait_until(lambda: _busy_worker(client, workers) or sweep.poll() is not None, 120)
            victim = _busy_worker(client, workers)
            assert victim is not None and sweep.poll() is None, "the sweep ended before a batch could be seen running"
            os.kill(workers[victim].pid, signal.SIGKILL)
            assert sweep.wait(timeout=180) == 0, log.read_text()[-2000:]
        finally:
            stop_all([sweep])
        assert workers[victim].wait(timeout=10) == -signal.SIGKILL
        assert len(client.scheduler_info(n_workers=-1)["workers"]) == 1  # the survivor ran the lost batch
    assert [r["cost_series_sha256"] for r in read_summary(tmp_path / "out")["runs"]] == local_shas("D", cfg)


@pytest.mark.parametrize("value, says", [("tcp://127.0.0.1:{port}", "no Dask scheduler answers there"),
                                         ("tcp://127.0.0.1", "tcp://HOST:PORT"), ("local:0", "N >= 1"),
                                         ("cluster.example:8786", "local:N")])
def test_an_unreachable_scheduler_or_a_bad_address_is_one_line_and_exit_2(tmp_path, value, says):
    """An unreachable scheduler, or a --cluster that is no address, is one line naming it and the fix, exit code 2,
    and nothing written."""
    value = value.format(port=free_port())
    out = tmp_path / "out"
    for cmd in (["experiment", "--grid", "B"], ["table"], ["study", "--quick"]):
        p = subprocess.run([*DVF, *cmd, "--cluster", value, "--out", str(out)], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        assert p.returncode == 2, (cmd, p.stderr)
        assert p.stderr.count("\n") == 1 and says in p.stderr and value in p.stderr, (cmd, p.stderr)
        assert "Traceback" not in p.stderr and not out.exists(), cmd


def test_workers_and_cluster_together_are_refused():
    """--workers (the local pool's size) and --cluster together are refused in one line."""
    with pytest.raises(UsageError, match="give one of them"):
        dask_cluster.open_cluster("local:2", workers_given=True)


@pytest.mark.slow  # a minute: CI runs it with the slow tests
@pytest.mark.timeout(300)
def test_dvf_study_quick_on_a_local_cluster_writes_the_local_report(tmp_path):
    """dvf study --quick --cluster local:2 writes the report and the cache that dvf study --quick writes."""
    runs = {}
    for label, extra in (("pool", ["--workers", "2"]), ("cluster", ["--cluster", "local:2"])):
        out = tmp_path / label
        p = subprocess.run([*DVF, "study", "--quick", "--out", str(out), "--quiet", *extra], capture_output=True,
                           text=True, timeout=280, cwd=ROOT)
        assert p.returncode == 0, p.stderr[-2000:]
        cache = {f.relative_to(out).as_posix(): json.loads(f.read_text()) for f in (out / "cache").rglob("*.json")}
        runs[label] = (out / "study.md").read_text().split("\n", 3)[3], cache  # the lines after the call's time
    assert runs["cluster"] == runs["pool"]
    assert "## 5. The claim on real feeders and large trees" in runs["cluster"][0]


def test_batches_keep_the_engine_vectorised_and_within_a_workers_memory():
    """A cluster's batches are never smaller than MIN_BATCH runs where a grid has that many, cover every run once in
    the local order, and hold no more dense tables than half a worker's memory limit."""
    b, c = load_grid("B"), load_grid("C")
    cfg = ExperimentConfig()
    jobs = cluster_plan([b, c], cfg, ALGORITHMS, 10, slots=64)
    assert all(len(specs) >= MIN_BATCH for _, specs in jobs)
    for g in (b, c):
        specs = [s for grid, ss in jobs if grid is g for s in ss]
        assert [(s.algorithm, s.trial) for s in specs] == [(a, t) for a in ALGORITHMS for t in range(10)]
    assert len(cluster_plan([b], cfg, ALGORITHMS, 10, slots=2)) == 2
    per_run = c.table_entries * 4
    jobs = cluster_plan([c], cfg, ALGORITHMS, 10, slots=1, memory_limit=per_run * 8)
    assert max(len(s) for _, s in jobs) == 4 and sum(len(s) for _, s in jobs) == 40


def test_grids_and_configs_travel_as_checked_bytes(tmp_path):
    """A grid and a config travel as their bytes and SHA-256: they open as the same grid and config, and bytes
    that do not match their digest are refused."""
    g = load_grid("C")
    gb = dask_cluster.grid_blob(g)
    opened = dask_cluster.open_grid(gb)
    assert opened.name == g.name and opened.sha256 == g.sha256 and opened.line_ids == g.line_ids
    cfg = ExperimentConfig(protocol=ProtocolConfig(learn_steps=7, eval_steps=3))
    assert dask_cluster.open_config(dask_cluster.config_blob(cfg)) == cfg
    bad = dask_cluster.Blob("grid C", gb.blob.data + b" ", gb.blob.sha256)
    with pytest.raises(RunError, match="corrupt"):
        bad.open()


def test_a_worker_with_other_code_refuses_the_batch():
    """A worker whose dvf differs from the client's (another digest of the modules a batch runs) refuses in one
    line, and the digest covers the engine, the learner and the plant but not the commands."""
    with pytest.raises(RunError, match="runs another dvf") as e:
        dask_cluster._call("0" * 64, print)
    assert "\n" not in str(e.value)
    assert dask_cluster._call(dask_cluster.code_digest(), len, "abc") == 3
    files = dask_cluster.code_files()
    assert {"dvf/engine/local.py", "dvf/study/runs.py", "node_agent/qlearning.py", "plant/physics.py"} <= set(files)
    assert not [f for f in files if f.startswith(("dvf/cli/", "dvf/roles/")) or f.endswith("service.py")
                or f in ("dvf/transport.py", "dvf/session.py")]


def test_dask_loads_only_for_cluster():
    """The commands and the engine import no Dask unless --cluster is given."""
    code = ("import sys, dvf.cli.main, dvf.engine.experiment, dvf.study.pipeline; dvf.cli.main.build_parser(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stdout + p.stderr
