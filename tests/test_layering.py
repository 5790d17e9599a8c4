"""Who may import what: zenoh only at the edge, kernels on numpy and the standard library."""

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dvf", "plant", "node_agent", "orchestrator")
ZENOH_ALLOWED = {"dvf/transport.py", "dvf/service.py", "dvf/router.py", "plant/service.py", "node_agent/service.py",
                 "orchestrator/service.py"}
KERNELS = {"dvf/rng.py": set(), "plant/physics.py": {"plant.grid"}, "plant/spaces.py": {"plant.grid"},
           "node_agent/qlearning.py": set(), "node_agent/weights.py": set()}


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_only_service_modules_import_zenoh():
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            rel = f.relative_to(ROOT).as_posix()
            if any(m.split(".")[0] == "zenoh" for m in imports(f)):
                assert rel in ZENOH_ALLOWED, f"{rel} imports zenoh"


def test_kernels_import_numpy_and_the_standard_library_only():
    stdlib = set(sys.stdlib_module_names)
    for rel, allowed in KERNELS.items():
        for m in imports(ROOT / rel):
            top = m.split(".")[0]
            assert top in stdlib or top in ("numpy", "scipy", "__future__") or m in allowed, f"{rel} imports {m}"


def test_every_module_has_a_docstring():
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            assert ast.get_docstring(ast.parse(f.read_text())), f"{f} has no module docstring"
