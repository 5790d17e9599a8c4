"""Shared fixtures; the shared helpers (grids, paths, processes) are in tests/helpers.py."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import uuid
from pathlib import Path

import pytest

from tests.helpers import PROCESS_LOGS, alive, wait_until, write_grid


@pytest.fixture
def grid_file(tmp_path):
    def make(body: str, name: str = "g") -> Path:
        return write_grid(tmp_path, body, name)

    return make


# ---- a failing test shows what its background processes printed --------------------------------------
TAIL_LINES = 30


@pytest.fixture(autouse=True)
def _fresh_process_logs():
    PROCESS_LOGS.clear()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):  # noqa: ARG001
    """Append the last lines of each background process's output (tests/helpers.py) to a failure's report."""
    report = (yield).get_result()
    if report.failed and report.when in ("call", "teardown"):
        files = [f for p in dict.fromkeys(PROCESS_LOGS) for f in (sorted(p.glob("*.log")) if p.is_dir() else [p])]
        for path in files:
            try:
                lines = path.read_text(errors="replace").splitlines()
            except OSError as e:
                lines = [f"(unreadable: {e})"]
            if not lines:
                continue
            report.sections.append((f"output of {path.name} (last {TAIL_LINES} lines)",
                                    "\n".join(lines[-TAIL_LINES:])))


# ---- no process outlives the session ----------------------------------------------------------------
# Every process a test starts inherits this tag in its environment, however it was started (a new
# session, a grandchild of dvf up); at the end of the session none may still run.
SESSION_TAG = "DVF_TEST_SESSION"


def pytest_configure(config):  # noqa: ARG001
    os.environ.setdefault(SESSION_TAG, uuid.uuid4().hex)


def _ancestors() -> set[int]:
    """This process and its ancestors (an outer pytest running this one carries the same tag)."""
    out, pid = set(), os.getpid()
    while pid > 1 and pid not in out:
        out.add(pid)
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
    return out


def tagged_processes() -> dict[int, str]:
    """{pid: command line} of the live processes that carry this session's tag (Linux /proc)."""
    tag = f"{SESSION_TAG}={os.environ[SESSION_TAG]}".encode()
    mine, found = _ancestors(), {}
    for d in Path("/proc").glob("[0-9]*"):
        pid = int(d.name)
        if pid in mine or not alive(pid):
            continue
        try:
            if tag in (d / "environ").read_bytes().split(b"\0"):
                found[pid] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:160]
        except OSError:
            continue  # gone meanwhile, or not ours to read
    return found


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind():
    """Fail the session if a process a test started still runs 15 s after the last test (then kill it)."""
    yield
    if not sys.platform.startswith("linux") or wait_until(lambda: not tagged_processes(), 15, poll=0.2):
        return
    left = tagged_processes()
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    pytest.fail(f"{len(left)} process(es) left running after the tests: "
                + "; ".join(f"{pid}: {cmd}" for pid, cmd in left.items()), pytrace=False)
