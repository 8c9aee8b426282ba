"""The library's import structure: no cycles, no guarded imports, no ROS, every module importable alone.

The graph counts every ``import`` of a metastable module anywhere in a module, also inside
functions: a cycle through a deferred import is still a cycle of the architecture, only hidden.
Old module paths (``metastable._compat.MOVED_MODULES``) resolve to the modules they alias.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from metastable._compat import MOVED_MODULES

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "src" / "metastable"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE_DIR.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE_DIR.rglob("*.py"))}


def _resolve(name: str) -> str | None:
    """The module of the library that ``import name`` (or ``from name import ...``) loads."""
    name = MOVED_MODULES.get(name, name)
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> set[str]:
    """Library modules ``module`` imports (package parents of a submodule are not edges)."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # ``from pkg import sub`` imports the submodule pkg.sub when there is one
            targets = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in MODULES or
                       f"{prefix}.{a.name}" in MOVED_MODULES else prefix for a in node.names]
        else:
            continue
        for t in targets:
            if t == "metastable" or t.startswith("metastable."):
                r = _resolve(t)
                if r and r != module and not module.startswith(r + "."):
                    found.add(r)
    return found


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                c = visit(m)
                if c:
                    return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            c = visit(n)
            if c:
                return c
    return None


def test_the_import_graph_has_no_cycle():
    graph = {m: _imports(m, p) for m, p in MODULES.items()}
    cycle = _find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_check_finds_a_cycle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_is_guarded_by_except_importerror():
    offenders = []
    for m, p in MODULES.items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ExceptHandler) and node.type is not None:
                names = [n.id for n in ast.walk(node.type) if isinstance(n, ast.Name)]
                if "ImportError" in names or "ModuleNotFoundError" in names:
                    offenders.append(f"{m}:{node.lineno}")
    assert not offenders, f"imports guarded by except ImportError: {offenders}"


def test_the_library_knows_nothing_of_ros():
    ros = ("rclpy", "std_msgs", "geometry_msgs", "sensor_msgs", "tf2_msgs", "metastable_msgs",
           "visualization_msgs", "metastable_launch", "metastable_node_common")
    offenders = []
    for m, p in MODULES.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            offenders += [f"{m} imports {n}" for n in names if n.split(".")[0] in ros]
    # the replay command hands over to the node stack when it is installed (metastable.cli.recordings)
    assert offenders == ["metastable.cli.recordings imports metastable_launch.replay"], offenders


def test_old_module_paths_are_the_same_modules():
    import importlib

    for old, new in MOVED_MODULES.items():
        assert importlib.import_module(old) is importlib.import_module(new), old
        assert importlib.import_module(new).__spec__.name == new


@pytest.mark.slow
def test_every_module_imports_alone():
    """Each module in a fresh interpreter: an import-order dependency or a cycle fails here."""
    env = dict(os.environ, PYTHONWARNINGS="error::ImportWarning")

    def run(name):
        p = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True,
                           timeout=300, env=env)
        return name, p.returncode, p.stderr[-2000:]

    names = [m for m in MODULES if not m.endswith("__main__")] + sorted(MOVED_MODULES)
    with ThreadPoolExecutor(max_workers=2) as pool:
        failures = [(n, err) for n, rc, err in pool.map(run, names) if rc != 0]
    assert not failures, failures
