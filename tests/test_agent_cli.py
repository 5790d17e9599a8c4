"""`dvf agents` lists the built-ins and the example agents; `dvf check-agent` passes the examples and a
built-in, and fails a bad agent with exit code 1 and one FAIL line naming what it did, never a traceback.

The bad agents are written to tmp_path; each differs from a good agent in one way: it raises in act(),
answers an action out of range, answers a NaN value, keeps an object in its state_dict, draws from
Python's random module, keeps state outside its state_dict, sleeps past the tick timeout, or acts on
hash() (the same in a process, another in a process of another PYTHONHASHSEED). The runs
are short (--ticks), so the whole file takes seconds.
"""

from __future__ import annotations

import json
import textwrap

import pytest

from dvf.cli.main import main
from tests.helpers import ROOT

TICKS = "300"
SARSA = "examples/agents/sarsa.py:Sarsa"
VOLTAGE = "examples/agents/voltage_support.py:VoltageSupport"

# A good agent: it holds every line and values every state 0; each bad agent below changes one method.
GOOD = '''
import random
import time

import numpy as np


class Agent:
    """A test agent."""

    def __init__(self, spec):
        self.spec = spec
        self.n = 0

    def value(self, obs):
        return 0.0

    def act(self, obs, draws):
        self.n += 1
        return self.spec.action_of((0,) * len(self.spec.lines))

    def learn(self, obs, heard):
        pass

    def state_dict(self):
        return {"n": self.n}

    def load_state_dict(self, state):
        self.n = int(state.get("n", 0))
'''

BAD = {
    "raises": ("        return self.spec.action_of((0,) * len(self.spec.lines))",
               "        raise RuntimeError('boom')"),
    "out_of_range": ("        return self.spec.action_of((0,) * len(self.spec.lines))",
                     "        return self.spec.n_actions"),
    "nan_value": ("        return 0.0", "        return float('nan')"),
    "unserialisable": ('        return {"n": self.n}', '        return {"n": self.n, "lock": object()}'),
    "random": ("        return self.spec.action_of((0,) * len(self.spec.lines))",
               "        return random.randrange(self.spec.n_actions)"),
    "hidden_state": ('        return {"n": self.n}', "        return {}"),
    "slow": ("    def act(self, obs, draws):\n", "    def act(self, obs, draws):\n        time.sleep(0.05)\n"),
    # the same in every run of a process, another in a process of another PYTHONHASHSEED (as a node is)
    "hash_order": ("        return self.spec.action_of((0,) * len(self.spec.lines))",
                   "        return hash(f'{self.spec.name}{self.n}') % self.spec.n_actions"),
}


def agent_file(tmp_path, kind: str | None = None) -> str:
    """The good agent, or the bad one of `kind`, as a file; its --agent name."""
    src = GOOD
    if kind is not None:
        old, new = BAD[kind]
        assert old in src
        src = src.replace(old, new)
        if kind == "hidden_state":  # acts on a count it does not save: a reload changes what it does next
            src = src.replace("        return self.spec.action_of((0,) * len(self.spec.lines))",
                              "        return self.n % self.spec.n_actions")
    path = tmp_path / f"{kind or 'good'}.py"
    path.write_text(textwrap.dedent(src))
    return f"{path}:Agent"


def dvf(capsys, *argv: str) -> tuple[int, list[str], str]:
    """`dvf ARGV` in this process: exit code, the lines of stdout, stderr."""
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out.splitlines(), out.err


def fail_lines(lines: list[str]) -> list[str]:
    return [line for line in lines if line.startswith("FAIL")]


@pytest.fixture(autouse=True)
def _from_the_checkout(monkeypatch):
    monkeypatch.chdir(ROOT)  # the example names are relative to the checkout's root


def test_agents_lists_the_builtins_and_the_examples(capsys):
    """`dvf agents` has a line for each of the four built-ins and each example, name first, then its kind."""
    code, lines, _ = dvf(capsys, "agents")
    assert code == 0
    rows = {line.split()[0]: line.split()[1] for line in lines}
    for name in ("global", "local", "dreward", "dvf"):
        assert rows[name] == "built-in"
    assert rows[SARSA] == "file" and rows[VOLTAGE] == "file"
    kind_at = {line.index(line.split()[1], len(line.split()[0])) for line in lines}
    assert len(kind_at) == 1, "the kind column is aligned"


def test_agents_reads_another_dir_and_refuses_a_missing_one(tmp_path, capsys):
    """--dir adds the agent classes of its files (read, not run); a --dir that is not there is one error line."""
    agent_file(tmp_path)
    code, lines, _ = dvf(capsys, "agents", "--dir", str(tmp_path), "--json")
    assert code == 0
    (doc,) = [json.loads(line) for line in lines]
    assert {"name": f"{tmp_path / 'good.py'}:Agent", "kind": "file", "doc": "A test agent."} in doc
    code, lines, err = dvf(capsys, "agents", "--dir", str(tmp_path / "nope"))
    assert code == 2 and "no such directory" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", [SARSA, VOLTAGE, "dvf"])
def test_check_agent_passes_the_examples_and_a_builtin(name, capsys):
    """Every check is ok for both examples and the built-in dvf rule, with the µs per call of each method."""
    code, lines, err = dvf(capsys, "check-agent", name, "--ticks", "600")
    assert code == 0, "\n".join(lines) + err
    assert [line.split()[1] for line in lines if line.startswith("ok")] == ["loads", "answers", "deterministic",
                                                                            "state", "round", "processes"]
    assert not fail_lines(lines)
    assert any("µs/call" in line and "value" in line and "act" in line and "learn" in line for line in lines)
    assert lines[-1] == f"{name}: all 6 checks pass"


def test_check_agent_json(capsys):
    """--json prints one document: each check's name, verdict and reason, and each method's calls and mean time."""
    code, lines, _ = dvf(capsys, "check-agent", VOLTAGE, "--ticks", TICKS, "--json")
    (doc,) = [json.loads(line) for line in lines]
    assert code == 0 and doc["ok"] is True and doc["ticks"] == int(TICKS)
    assert [c["name"] for c in doc["checks"]] == ["loads", "answers", "deterministic", "state", "round trip",
                                                     "processes"]
    assert doc["calls"]["act"]["calls"] == 4 * int(TICKS)  # grid B's four distributors, no act at the final tick


@pytest.mark.parametrize(("kind", "check", "says"), [
    ("raises", "answers", "raised RuntimeError: boom in act() at tick 0"),
    ("out_of_range", "answers", "answered act() = 27, not an action in range(27)"),
    ("nan_value", "answers", "answered value() = nan, not a finite number"),
    ("unserialisable", "state", "is neither a numpy array nor a plain JSON value"),
    ("random", "deterministic", "in one run and"),
    ("hidden_state", "round trip", "after the reload"),
    ("slow", "answers", "in act(), more than the tick timeout of 0.01 s at tick 0"),
    ("hash_order", "processes", "a run in another process (PYTHONHASHSEED="),
])
def test_check_agent_fails_a_bad_agent_with_one_line(tmp_path, capsys, kind, check, says):
    """Each bad agent exits 1 with a FAIL line for the check it breaks, saying what it did, and no traceback."""
    name = agent_file(tmp_path, kind)
    code, lines, err = dvf(capsys, "check-agent", name, "--ticks", TICKS, "--tick-timeout", "0.01")
    assert code == 1
    assert "Traceback" not in err and "Traceback" not in "\n".join(lines)
    mine = [line for line in fail_lines(lines) if line.split(None, 1)[1].startswith(check)]
    assert len(mine) == 1 and says in mine[0], "\n".join(lines)
    assert lines[-1].startswith(f"{name}: ") and "FAIL" in lines[-1]


def test_a_good_agent_file_passes(tmp_path, capsys):
    """The good agent the bad ones are made from passes every check: each bad one fails for its one change."""
    code, lines, _ = dvf(capsys, "check-agent", agent_file(tmp_path), "--ticks", TICKS)
    assert code == 0, "\n".join(lines)


def test_an_unknown_agent_is_one_line(tmp_path, capsys):
    """A name that names nothing, or a file without the class, is one FAIL line saying so, exit 1."""
    for name, says in (("no_such_agent", "no such agent"), (f"{tmp_path}/none.py:Agent", "no file"),
                       (f"{agent_file(tmp_path)[:-len('Agent')]}Nope", "has no 'Nope'")):
        code, lines, err = dvf(capsys, "check-agent", name, "--ticks", TICKS)
        assert code == 1 and not err
        assert len(fail_lines(lines)) == 1 and "loads" in fail_lines(lines)[0] and says in fail_lines(lines)[0]
        assert "Traceback" not in "\n".join(lines)


def test_bad_flags_are_one_error_line(capsys):
    """--ticks too small and an unknown grid are usage errors: exit 2 and one line on stderr."""
    for argv, says in ((["--ticks", "3"], "--ticks 3"), (["--grid", "nope"], "nope")):
        code, _, err = dvf(capsys, "check-agent", "dvf", *argv)
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1
