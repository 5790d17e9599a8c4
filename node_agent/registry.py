"""Agents by name: the four built-in rules, `module:Class`, `path/to/file.py:Class`, the `dvf.agents` entry points."""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.metadata
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvf.config import ALGORITHMS
from dvf.errors import DvfError
from node_agent.protocol import PROTOCOL_METHODS, NodeSpec

ENTRY_POINT_GROUP = "dvf.agents"  # an installed package names its agents here (pyproject [project.entry-points])
BUILTIN_DOCS = {
    "global": "tabular Q-learning on the sum of every distributor's reward (the paper's global reward)",
    "local": "tabular Q-learning on its own reward and its own value (the paper's local rule)",
    "dreward": "tabular Q-learning on the F-weighted rewards of itself and its neighbours (distributed reward)",
    "dvf": "tabular Q-learning on its own reward plus the F-weighted values of itself and its neighbours (DVF)",
}
# Where `dvf agents` looks for agent files besides the entry points: the checkout's examples, when there is one.
EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "agents"


class AgentError(DvfError):
    """An agent name that names nothing loadable, or a class that is not an agent; the message says which."""


@dataclass(frozen=True)
class AgentInfo:
    """One agent `dvf agents` lists: its name as --agent takes it, where it comes from, its docstring's first line."""

    name: str
    kind: str  # built-in | entry point | file
    doc: str


def is_builtin(name: str) -> bool:
    """Whether a name is one of the four built-in rules (which keep their fast paths in a node)."""
    return name in ALGORITHMS


def load_class(name: str) -> type:
    """The agent class a user's name stands for (not a built-in); AgentError naming what is wrong and the fix."""
    if ":" in name:
        where, _, attr = name.rpartition(":")
        module = _module_of_file(where, name) if where.endswith(".py") else _import(where, name)
        cls = getattr(module, attr, None)
        if cls is None:
            raise AgentError(f"agent {name}: {where} has no {attr!r}; name a class it defines (dvf agents lists them)")
    else:
        found = [e for e in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if e.name == name]
        if not found:
            raise AgentError(f"agent {name!r}: no such agent; give global, local, dreward or dvf, module:Class, "
                             f"path/to/file.py:Class, or a name `dvf agents` lists")
        try:
            cls = found[0].load()
        except Exception as e:  # noqa: BLE001 - a broken package's import error, on one line
            raise AgentError(f"agent {name}: its entry point {found[0].value} does not load "
                             f"({type(e).__name__}: {e})") from None
    check_class(cls, name)
    return cls


def _import(module: str, name: str) -> Any:
    try:
        return importlib.import_module(module)
    except Exception as e:  # noqa: BLE001 - any import failure of the user's module is one line
        raise AgentError(f"agent {name}: module {module} does not import ({type(e).__name__}: {e}); "
                         f"is it on PYTHONPATH?") from None


def _module_of_file(path: str, name: str) -> Any:
    """The module of an agent file, loaded once per process under a name made from its absolute path."""
    p = Path(path).expanduser().resolve()
    if not p.is_file():
        raise AgentError(f"agent {name}: no file {path}; give the path of a .py file (from where dvf runs)")
    mod_name = "dvf_agent_" + hashlib.sha256(str(p).encode()).hexdigest()[:12]
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, p)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module  # before running it: a dataclass in it looks its module up
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # noqa: BLE001 - the user's file failing on import is one line
        del sys.modules[mod_name]
        raise AgentError(f"agent {name}: {path} does not load ({type(e).__name__}: {e})") from None
    return module


def check_class(cls: Any, name: str) -> None:
    """AgentError unless cls is a class with every method of the protocol."""
    missing = [m for m in PROTOCOL_METHODS if not callable(getattr(cls, m, None))]
    if not isinstance(cls, type) or missing:
        what = "not a class" if not isinstance(cls, type) else f"no {', '.join(missing)}"
        raise AgentError(f"agent {name}: {what}; an agent is a class with value, act, learn, state_dict and "
                         f"load_state_dict (docs/agents.md)")


def make(name: str, spec: NodeSpec) -> Any:
    """A new agent object for a distributor: a built-in's adapter, or the user's class constructed with its spec."""
    if is_builtin(name):
        from node_agent.builtin import TableAgent

        return TableAgent(spec, name)
    cls = load_class(name)
    try:
        return cls(spec)
    except Exception as e:  # noqa: BLE001 - the user's constructor failing is one line naming it
        raise AgentError(f"agent {name}: constructing it for {spec.name} raised {type(e).__name__}: {e}") from None


def list_agents(dirs: list[Path] | None = None) -> list[AgentInfo]:
    """Every agent to be found: the four, the entry points, and the agent classes in *.py files of `dirs`.

    The files are read, not imported (listing runs nobody's code): a class counts when it defines the
    protocol's methods itself.
    """
    out = [AgentInfo(n, "built-in", BUILTIN_DOCS[n]) for n in ALGORITHMS]
    for e in sorted(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        out.append(AgentInfo(e.name, "entry point", e.value))
    seen: set[Path] = set()
    for d in [EXAMPLES, *(dirs or [])]:
        if not d.is_dir() or d.resolve() in seen:
            continue
        seen.add(d.resolve())
        for f in sorted(d.glob("*.py")):
            shown = _shown_path(f)
            for cls, doc in _agent_classes(f):
                out.append(AgentInfo(f"{shown}:{cls}", "file", doc))
    return out


def _shown_path(f: Path) -> str:
    """A file's path as --agent takes it from the current directory (relative when under it)."""
    try:
        return f.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return str(f.resolve())


def _agent_classes(f: Path) -> list[tuple[str, str]]:
    """(class name, first docstring line) of the classes in a file that define every protocol method."""
    try:
        tree = ast.parse(f.read_text())
    except (SyntaxError, UnicodeDecodeError, OSError):
        return []
    found = []
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            methods = {b.name for b in node.body if isinstance(b, ast.FunctionDef)}
            if set(PROTOCOL_METHODS) <= methods:
                doc = (ast.get_docstring(node) or "").strip().splitlines()
                found.append((node.name, doc[0] if doc else ""))
    return found
