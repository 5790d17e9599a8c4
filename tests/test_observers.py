"""No reader outside a run can slow it: an observer that never reads, or reads slowly, changes nothing.

A third-party Zenoh session that subscribes to a running grid and then stops reading fills its
queue; zenoh then stops reading its links, and every put toward it that may wait (congestion
control "block") waits. Every process of a run knows the run's members by their Zenoh ids
(dvf/transport.py member_zids), and toward anyone else its puts drop rather than wait
(docs/distributed.md#observers). Each case runs grid B with such an observer linked for
OBSERVER_S seconds mid-run and asserts the engine's cost series and no held tick.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.helpers import (
    ROOT,
    endpoint_and_run,
    engine_sha256,
    flag_value,
    pid_of,
    read_summary,
    start_up,
    started,
    steps_cfg,
    stop_group,
)

pytestmark = pytest.mark.distributed

LEARN, EVALS = 4000, 500
OBSERVER_S = 3.0  # s the observer stays linked: several leases (1 s), so a stalled sender would be seen leaving


def _observe(out, mode: str, how: str, topology: str) -> str:
    """Start the observer on the run at `out` once it ticks, and return its output after it vanished."""
    assert started(out, tick=300)
    if topology == "router":
        endpoint, run = flag_value(pid_of(out, "router")["argv"], "--listen"), flag_value(
            pid_of(out, "orchestrator")["argv"], "--run-id")
    else:
        endpoint, run = endpoint_and_run(out)
    obs = subprocess.run([sys.executable, "-m", "tests.observer", endpoint, mode, f"dvf/{run}/**", how,
                          str(OBSERVER_S)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert obs.returncode == 0, obs.stderr
    assert "linked" in obs.stdout, obs.stdout
    return obs.stdout


# Two cases in the default run (a slow peer, a stalled client of the router), the rest in make test-slow.
_SLOW = pytest.mark.slow


@pytest.mark.parametrize(("mode", "how", "topology"), [pytest.param("peer", "never", "mesh", marks=_SLOW),
                                                      pytest.param("client", "never", "mesh", marks=_SLOW),
                                                      ("peer", "slow", "mesh"),
                                                      pytest.param("client", "slow", "mesh", marks=_SLOW),
                                                      ("client", "never", "router")])
def test_an_observer_that_never_reads_or_reads_slowly_leaves_the_result_and_the_ticks_unchanged(
        tmp_path, mode, how, topology):
    """The clean run's cost series and 0 held ticks, with a stalled or slow observer linked for 3 s."""
    up = start_up(tmp_path, "--grid", "B", "--learn-steps", str(LEARN), "--eval-steps", str(EVALS),
                  "--topology", topology)
    try:
        said = _observe(tmp_path, mode, how, topology)
        assert up.wait(timeout=180) == 0
    finally:
        stop_group(up)
    samples = int(said.split("samples ")[1].split()[0])
    assert samples > 0  # it was fed: with `never`, its queue held what it never read
    summary = read_summary(tmp_path)
    assert summary["held_ticks"] == 0
    assert summary["runs"][0]["cost_series_sha256"] == engine_sha256("B", "dvf", steps_cfg(LEARN, EVALS))
