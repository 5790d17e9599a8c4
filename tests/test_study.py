"""The study (docs/study.md): the ablation fields, the ideal-walk floor on a hand-solved grid, the audit's
arithmetic, and `dvf study --quick` end to end."""

import dataclasses
import math
import subprocess

import numpy as np
import pytest

from dvf.config import ConfigError, ExperimentConfig, ProtocolConfig, load_experiment
from dvf.engine.local import LocalEngine, RunSpec
from dvf.results import cost_sha256
from dvf.study import audit, floor
from dvf.study.runs import Job, bucket_costs, run_job
from dvf.ticks import Timeline
from node_agent.agent import TabularAgents
from node_agent.weights import average_row, weight_rows
from plant.grid import load_grid
from tests.helpers import CHAIN3, DVF, ROOT, engine_run, read_summary, steps_cfg, write_grid

# cost_series_sha256 of engine runs (6000 learning + 1500 evaluation ticks) measured on the commit before
# the ablation fields existed (1cf63b5): the defaults must keep them bit for bit. Grids C and D (meshed:
# numpy's LAPACK solve, and numpy's SIMD loops) end in other bits on another CPU, as OpenBLAS and numpy
# pick their kernels by the CPU: the second digest is the same commit's series on an AVX2-only AMD EPYC
# (c7edaed, where the first held on the CI machine of its day). Either is the old series; anything else is not.
BEFORE_ABLATIONS = {
    ("A", "global", 0): ("9ba1cc3041e4f185825e6cef3ec60468595e824c3f8c7264b50137a376ff059a",),
    ("B", "dvf", 0): ("9962cb523c5d3d2045da6ab31ff5d7938ef348d8dab40e4f15061f4cc8ba877a",),
    ("C", "dvf", 1): ("78f7d3bca779b1b9718a5b885df4ad4f9660524471bb85bff22282894f557e76",
                      "7f958b86337e4e6d13838397361698e5d2bdd115c4b659a953d20ccb2e2350cd"),
    ("D", "dreward", 1): ("356949fd7081b700e8dd49373d890323887d9b16b1cedfd71f460540f3cefe58",
                          "5ad6a1c0d6cf678658a961020c2e72a636828be4098762a9b5e552023c0a4424"),
    ("B", "local", 1): ("82a0f403888ef5fcb8ddda95af208f481d68b2f63cc9eaf1e15adb073d74fb5c",),
}
ABLATIONS = ["learning.q_init=-50", "learning.q_first_update=replace", "learning.alpha_shape=linear",
             "learning.alpha_shape=constant", "learning.eps_shape=linear", "learning.episode_end=terminal",
             "learning.f_self_weight=0", "learning.tie_break=first"]


def with_protocol(cfg: ExperimentConfig, learn: int, evals: int) -> ExperimentConfig:
    return dataclasses.replace(cfg, protocol=ProtocolConfig(learn_steps=learn, eval_steps=evals))


@pytest.mark.parametrize("key", list(BEFORE_ABLATIONS))
def test_the_default_learning_fields_give_the_cost_series_of_before(key):
    """The learning fields at their defaults give the cost series of the runs from before the ablations existed."""
    grid, alg, trial = key
    cost, _ = engine_run(grid, alg, steps_cfg(6000, 1500), trial)
    assert cost_sha256(cost) in BEFORE_ABLATIONS[key]


@pytest.mark.parametrize("override", ABLATIONS)
def test_every_ablation_changes_the_run(override):
    """Every ablation setting changes the cost series of a run on grid B."""
    alg = "dreward" if "f_self" in override else "dvf"
    cfg = with_protocol(load_experiment(overrides=[override]), 1500, 300)
    base = engine_run("B", alg, steps_cfg(1500, 300))[0]
    assert not np.array_equal(engine_run("B", alg, cfg)[0], base), override


@pytest.mark.parametrize("bad, fix", [("learning.alpha_shape=cubic", "geometric, linear, constant"),
                                      ("learning.tie_break=last", "random, first"),
                                      ("learning.f_self_weight=1.5", "-1 (simple average) or 0..1")])
def test_a_bad_ablation_value_names_the_choices(bad, fix):
    """A bad ablation value is refused in one line naming the choices."""
    with pytest.raises(ConfigError, match="learning") as e:
        load_experiment(overrides=[bad])
    assert fix in str(e.value) and "\n" not in str(e.value)


def test_the_schedule_shapes_start_and_end_where_the_geometric_ones_do():
    """Linear and constant schedules start and end where the geometric ones do; a linear one is halfway at mid-run."""
    p = ProtocolConfig(learn_steps=1000, eval_steps=10)
    for shape in ("linear", "constant"):
        lr = dataclasses.replace(load_experiment().learning, alpha_shape=shape, eps_shape="linear")
        tl = Timeline(p, lr)
        assert tl.alpha(0) == lr.alpha0
        end = lr.alpha0 * (lr.alpha_decay if shape == "linear" else 1.0)
        assert math.isclose(tl.alpha(1000), end)
        assert math.isclose(tl.alpha(500), (lr.alpha0 + end) / 2)
        assert tl.epsilon(499) == 1.0 and math.isclose(tl.epsilon(750), (1 + lr.eps_final) / 2)
        assert tl.epsilon(1000) == lr.eval_epsilon


def test_episode_end_terminal_drops_the_value_term_of_the_last_tick_of_each_episode_only():
    """episode_end = terminal drops the value term at each episode's last tick only; by default all bootstrap."""
    lr = dataclasses.replace(load_experiment().learning, episode_end="terminal")
    tl = Timeline(ProtocolConfig(episode_steps=300, learn_steps=900, eval_steps=0), lr)
    assert [t for t in range(900) if not tl.bootstraps(t)] == [299, 599, 899]
    assert all(Timeline(tl.protocol, load_experiment().learning).bootstraps(t) for t in range(900))


def test_f_self_weight_puts_its_weight_on_the_node_and_shares_the_rest():
    """f_self_weight puts its weight on the node and shares the rest among its neighbours; alone it keeps its own."""
    assert average_row(1, [0, 2], 4).tolist() == [1 / 3, 1 / 3, 1 / 3, 0]
    assert average_row(1, [0, 2], 4, 0.0).tolist() == [0.5, 0.0, 0.5, 0.0]
    assert average_row(1, [0, 2], 4, 0.5).tolist() == [0.25, 0.5, 0.25, 0.0]
    assert average_row(1, [], 4, 0.0).tolist() == [0, 1, 0, 0]  # alone: its own value, whatever the weight
    wr, wv = weight_rows("dvf", 1, [0, 2], 4, 0.0)
    assert wr.tolist() == [0, 1, 0, 0] and wv.tolist() == [0.5, 0, 0.5, 0]


def test_tables_start_at_q_init_and_first_updates_replace_when_asked():
    """Tables start at q_init; with q_first_update = replace an entry's first update takes the target itself."""
    lr = dataclasses.replace(load_experiment().learning, q_init=-7.0, q_first_update="replace")
    tl = Timeline(ProtocolConfig(learn_steps=100, eval_steps=0), lr)
    ag = TabularAgents([2], [3], [0], [0], tl)
    assert (ag.q == -7.0).all()
    s, a = np.array([[1]]), np.array([[2]])
    ag.learn(0, s, a, np.array([[-1.0]]), np.array([[0.0]]))
    assert ag.q[0, 5] == np.float32(-1.0)  # the target itself, not a blend with -7
    ag.learn(1, s, a, np.array([[-3.0]]), np.array([[0.0]]))
    alpha = tl.alpha(1)
    assert ag.q[0, 5] == np.float32((1 - alpha) * np.float64(np.float32(-1.0)) + alpha * -3.0)
    assert set(ag.table_arrays()) == {"q", "updated"} and ag.table_shapes()["updated"] == (1, 6)
    ag.reset_tables()
    assert (ag.q == -7.0).all() and not ag.updated.any()


def test_sparse_tables_read_q_init_as_dense_ones_do():
    """Sparse tables read q_init where no row is written, and give the dense runs' costs and tables."""
    cfg = with_protocol(load_experiment(overrides=["learning.q_init=-20"]), 1500, 300)
    sparse_cfg = dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, table_budget_mib=1e-6))
    dense, e_dense = engine_run("B", "dvf", cfg)
    sparse, e_sparse = engine_run("B", "dvf", sparse_cfg)
    assert e_dense.agents.sparse is None and e_sparse.agents.sparse is not None
    assert np.array_equal(dense, sparse)
    assert np.array_equal(e_sparse.agents.dense_tables(), e_dense.agents.q)


def test_first_update_replace_on_sparse_tables_is_refused_in_one_line():
    """q_first_update = replace on sparse tables is refused in one line: it needs dense tables."""
    cfg = load_experiment(overrides=["learning.q_first_update=replace", "learning.table_budget_mib=0.000001"])
    with pytest.raises(Exception, match="needs dense tables") as e:
        LocalEngine(load_grid("B"), cfg, [RunSpec("dvf", 0)])
    assert "\n" not in str(e.value)


# ---- the ideal-walk floor on a hand-solved grid ---------------------------------------------------------------

def test_the_ideal_walk_floor_matches_a_hand_solved_chain(tmp_path):
    """The ideal walk's floor on a two-distributor chain equals the cost solved by hand, a level a tick to the best."""
    # P (100 V) - D0 - D1 - C (20 ohm): one series loop, V_C = 100 * 20 / (20 + r0 + r1 + r2), r_k = 0.5 * 2**level.
    g = load_grid(str(write_grid(tmp_path, CHAIN3 + "\n[physics]\nn_levels = 3\n")))
    p = ProtocolConfig(episode_steps=4, learn_steps=8, eval_steps=8)
    best = (0, 0, 0)
    f = floor.ideal_walk(g, p, [0, 1], best)
    from plant.sim import PlantSim

    sim = PlantSim(g, p.seed, np.array([0, 1]))
    expect = []
    for trial in (0, 1):
        for t0 in (8, 12):
            lv = sim.reset_levels(t0)[trial].tolist()
            for _ in range(4):
                lv = [max(0, x - 1) for x in lv]  # one level per tick towards level 0
                v_c = 100.0 * 20.0 / (20.0 + sum(0.5 * 2**x for x in lv))
                expect.append(max(0.0, 80.0 - v_c))
    assert math.isclose(f.mean, float(np.mean(expect)), rel_tol=0, abs_tol=1e-12)
    assert f.best_cost == 0.0 and f.best_level == best


def test_cost_buckets_are_per_tick_means_within_the_episode():
    """Cost buckets are means by tick within the episode, taken over every episode."""
    cost = np.arange(40, dtype=float)  # ticks 100..139 of episodes of 20 ticks: k = 0..19 twice
    b = bucket_costs(cost, 100, 20)
    assert b == [np.mean([0, 1, 2, 3, 4, 20, 21, 22, 23, 24]), np.mean([5, 6, 7, 8, 9, 25, 26, 27, 28, 29]),
                 np.mean([*range(10, 20), *range(30, 40)])]


def test_a_study_job_records_the_cost_series_of_the_engine_and_a_greedy_evaluation():
    """A study job records the engine's cost series and its evaluation means, at the run's epsilon and greedy."""
    cfg = steps_cfg(1200, 600)
    job = Job(str(load_grid("B").source), cfg, (RunSpec("dvf", 0), RunSpec("global", 1)), (0.05, 0.0))
    res = run_job(job)
    for rec, (alg, trial) in zip(res, [("dvf", 0), ("global", 1)], strict=True):
        cost, _ = engine_run("B", alg, cfg, trial)
        assert rec["cost_series_sha256"] == cost_sha256(cost)
        assert rec["eval"]["0.05"]["mean"] == pytest.approx(cost[1200:].mean(), abs=1e-12)
        greedy, _ = engine_run("B", alg, with_protocol(load_experiment(overrides=["learning.eval_epsilon=0"]),
                                                          1200, 600), trial)
        assert rec["eval"]["0"]["mean"] == pytest.approx(greedy[1200:].mean(), abs=1e-12)


# ---- the audit's arithmetic ---------------------------------------------------------------------------------

def test_wilson_interval_and_margin():
    """The audit's Wilson interval and relative margin against worked values."""
    p, lo, hi = audit.wilson(8, 10)
    assert p == 0.8 and lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert audit.wilson(0, 5)[1] == 0.0
    assert audit.margin(10.0, 5.0) == 0.5 and audit.margin(5.0, 10.0) == -0.5 and audit.margin(0.0, 0.0) == 0.0


def test_longest_citiless_path_of_grid_c_is_its_corridor():
    """Grid C's longest path through distributors without a city is its three-node corridor."""
    g = load_grid("C")
    assert audit.longest_citiless_path(g) == 3  # D2 - D3 - D4
    f = audit.features(g)
    assert f["citiless_share"] == 3 / 8 and f["providers_per_distributor"] == 3 / 8


# ---- the command ---------------------------------------------------------------------------------------------

@pytest.mark.slow  # the default run's 10 minutes; CI runs it in make test-slow
@pytest.mark.timeout(400)
def test_dvf_study_quick_writes_every_section_and_resumes_from_its_cache(tmp_path):
    """dvf study --quick writes every section, figure and grid; run again, it takes every stage from its cache."""
    out = tmp_path / "study"
    p = subprocess.run([*DVF, "study", "--quick", "--out", str(out), "--workers", "2"], capture_output=True,
                       text=True, timeout=380, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    text = (out / "study.md").read_text()
    for head in ("## 1. Where the cost is", "## 2. Why the distributed value function fails on C",
                 "## 3. Ablations", "## 4. The claim, audited"):
        assert head in text
    assert (out / "img" / "study_buckets.png").stat().st_size > 1000
    assert (out / "img" / "study_audit.png").stat().st_size > 1000
    assert len(list((out / "grids").glob("*.toml"))) == 6
    again = subprocess.run([*DVF, "study", "--quick", "--out", str(out)], capture_output=True, text=True,
                           timeout=120, cwd=ROOT)
    assert again.returncode == 0 and "jobs to run" not in again.stderr  # every stage from the cache
    assert (out / "study.md").read_text().split("\n", 3)[3] == text.split("\n", 3)[3]


@pytest.mark.slow  # the default run is near its 10-minute budget; CI runs the slow tier too
@pytest.mark.distributed
@pytest.mark.timeout(300)
def test_a_distributed_run_with_every_ablation_equals_the_engine(tmp_path):
    """A distributed run with every ablation set gives the engine's exact cost series."""
    sets = ["learning.q_init=-30", "learning.q_first_update=replace", "learning.alpha_shape=linear",
            "learning.eps_shape=linear", "learning.episode_end=terminal", "learning.f_self_weight=0",
            "learning.tie_break=first"]
    args = [a for s in sets for a in ("--set", s)]
    p = subprocess.run([*DVF, "up", "--grid", "B", "--algorithm", "dvf", "--learn-steps", "900", "--eval-steps", "300",
                        "--episode-steps", "100", *args, "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=240, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    cfg = dataclasses.replace(load_experiment(overrides=sets),
                              protocol=ProtocolConfig(episode_steps=100, learn_steps=900, eval_steps=300))
    assert read_summary(tmp_path)["runs"][0]["cost_series_sha256"] == cost_sha256(engine_run("B", "dvf", cfg)[0])


def test_the_diagnosis_steps_the_engine_unchanged_and_counts_within_bounds():
    """The diagnosis steps the engine unchanged, and its counts of updated entries and visited states stay in bounds."""
    from dvf.study.diagnose import diagnose

    cfg = steps_cfg(1500, 600)
    g = load_grid("B")
    (res,) = diagnose(g, cfg, "dvf", [0], (0,) * g.n_lines)
    cost, e = engine_run("B", "dvf", cfg)
    assert res["eval_avg_cost"] == pytest.approx(cost[1500:].mean(), abs=1e-12)
    for i, n in enumerate(res["nodes"]):
        lo, size = e.agents.layout.offset[i], n["states"] * n["actions"]
        # An entry of the learned table differs from 0 only if it was updated (rewards are <= 0, so a
        # target of exactly 0 is the only way an updated entry can stay at 0).
        assert n["entries_updated"] >= int((e.agents.q[0, lo : lo + size] != 0).sum())
        assert 0 < n["states_visited"] <= n["states"] and 0 <= n["eval_greedy_never_updated_share"] <= 1
        assert all(0 <= x <= 1 for x in n["eval_at_best_share"])
