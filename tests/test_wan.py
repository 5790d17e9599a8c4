"""Grid B on separate namespace hosts over a bad network: 5 ms delay, 1 % loss and a 3 s partition, exact recovery.

Every process runs in a network namespace of its own (bench/netlab.py), and the impairments sit in the switch
namespace between the hosts: a userspace link holds every packet 5 ms (+-0.5 ms), nftables drops 1 % of the frames,
and node D1's host is cut off for 3 s a third of the way in. With `--recovery exact` the run must still give the
in-process engine's cost series bit for bit.

With the default lease of 1 s the cut closes D1's links: Zenoh drops what was queued on them, and the
orchestrator, seeing the same instance back, has every process replay from a common snapshot. A second test cuts
only the link between D0 and D1, which both keep their other links: each node connects to its earlier neighbours
itself (dvf.cli.launcher.dials), so Zenoh dials that link again, and the two hear each other again.
"""

from __future__ import annotations

import json

import pytest

from bench.netlab import NetLab, available
from bench.wan import CUT_TICKS, HOSTS, Condition, run_condition
from tests.helpers import engine_sha256, steps_cfg

pytestmark = [pytest.mark.slow, pytest.mark.distributed]

TICKS = 800  # about 30 ticks/s under these conditions: 30 s of ticks, plus start-up, the cut and its recovery


@pytest.fixture
def lab(tmp_path):
    why = available()
    if why:
        pytest.skip(why)
    with NetLab(HOSTS, tmp_path / "lab", tag="tw") as lb:
        yield lb


@pytest.mark.timeout(240)
def test_delay_loss_and_a_partition_give_the_engines_result(lab, tmp_path):
    """5 ms one-way delay, 1 % loss and one 3 s partition of D1's host: exact recovery keeps the result."""
    cond = Condition("delay 5 ms, loss 1 %, D1 cut 3 s, exact", delay_ms=5, jitter_ms=0.5, loss=0.01,
                     partition_s=3, recovery="exact")
    out = tmp_path / "run"
    out.mkdir()
    r = run_condition(lab, cond, TICKS, out, f"tw-{id(lab)}", verbose=False)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(out.glob("*.log")))
    assert "error" not in r, f"{r['error']}\n{logs}"
    assert r.get("partition_s", 0) >= 3, f"the partition did not happen: {r}"
    learn = TICKS - TICKS // 4
    assert r["sha"] == engine_sha256("B", "dvf", steps_cfg(learn, TICKS - learn)), f"{r}\n{logs}"
    print(f"\n{cond.name}: {r['tps']} ticks/s, tick p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, "
          f"{r['bytes_per_tick']:.0f} B/tick, events {r['events']}")


@pytest.mark.timeout(180)
def test_two_live_neighbours_whose_link_is_cut_hear_each_other_again(lab, tmp_path):
    """The D0-D1 link alone cut past the 1 s lease, 3 s and then until both have logged neighbour-left (within 20 s):
    both then log neighbour-joined, and the summary names the span, which ends before the run does."""
    ticks = CUT_TICKS  # the run ticks on during the cut: ticks enough after it for the link to come back in
    out = tmp_path / "run"
    out.mkdir()
    cond = Condition("link D0-D1 cut 3 s, held until both left", cut_link_s=3, hold_cut_s=20)
    r = run_condition(lab, cond, ticks, out, f"tl-{id(lab)}", verbose=False)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(out.glob("*.log")))
    assert "error" not in r, f"{r['error']}\n{logs}"
    # The cut outlasted the lease: each lost the other while it lasted (left_after_s: s from the cut to each).
    assert len(r["left_after_s"]) == 2, f"{ {k: v for k, v in r.items() if k != 'links'} }\n{logs}"
    assert r["severed"] == [], f"neighbours that never heard each other again: {r['severed']}\n{logs}"
    spans = json.loads((out / "summary.json").read_text())["severed"]
    pairs = {(s["node"], s["neighbour"]) for s in spans}
    assert {("D0", "D1"), ("D1", "D0")} <= pairs, spans
    assert all(s["to_tick"] < ticks for s in spans), spans
