"""The package layers hold and the import graph has no cycles (docs/architecture.md).

Every ``import`` in ``gcs``, ``sitl_vehicle`` and ``link`` counts, the ones
inside functions and under ``TYPE_CHECKING`` too: a late import hides a
dependency from the reader, not from the graph.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gcs", "sitl_vehicle", "link")

#: layer -> the layers it may import (itself always allowed).  See docs/architecture.md.
ALLOWED: dict[str, set[str]] = {
    "gcs.config": set(),
    "gcs.__main__": {"gcs.cli"},
    "gcs.protocol": set(),
    "gcs.control": set(),
    "gcs": {"gcs.control"},
    "gcs.report": {"gcs.control", "gcs.protocol", "gcs.config"},
    "gcs.flight": {"gcs.control", "gcs.report", "gcs.protocol", "gcs.config", "link.rtmode"},
    "gcs.sim": {"gcs.control", "gcs.report", "gcs.protocol", "gcs.config", "sitl_vehicle"},
    "gcs.cli": {"gcs", "gcs.control", "gcs.report", "gcs.protocol", "gcs.config", "gcs.flight", "gcs.sim",
                "sitl_vehicle", "link.rtmode"},
    "sitl_vehicle": {"gcs.protocol", "link.rtmode"},
    "link": {"link.rtmode"},
    "link.rtmode": set(),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> str:
    """The layer a module belongs to: the longest key of ALLOWED that prefixes it."""
    best = ""
    for layer in ALLOWED:
        if (module == layer or module.startswith(layer + ".")) and len(layer) > len(best):
            best = layer
    return best


def project_imports() -> dict[str, set[str]]:
    """module -> the project modules it imports (every import statement, at any depth)."""
    modules = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
            for t in targets:
                # the longest project module that the target names
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def package_imports(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """layer -> the other layers its modules import."""
    out: dict[str, set[str]] = {}
    for mod, deps in graph.items():
        src = layer_of(mod)
        for d in deps:
            dst = layer_of(d)
            if dst != src:
                out.setdefault(src, set()).add(dst)
    return out


def test_every_module_has_a_layer():
    graph = project_imports()
    assert graph, "no modules found"
    unplaced = sorted(m for m in graph if not layer_of(m))
    assert not unplaced, f"modules outside every layer: {unplaced}"


def test_no_import_cycles_between_modules():
    found = cycles(project_imports())
    assert not found, f"import cycles: {found}"


def test_no_import_cycles_between_layers():
    found = cycles(package_imports(project_imports()))
    assert not found, f"layer cycles: {found}"


def test_layers_import_only_what_they_may():
    bad = []
    for mod, deps in sorted(project_imports().items()):
        src = layer_of(mod)
        for d in sorted(deps):
            dst = layer_of(d)
            if dst != src and dst not in ALLOWED[src]:
                bad.append(f"{mod} -> {d}")
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_checker_sees_a_forbidden_import():
    """The checker itself: a late import of sitl_vehicle from gcs.flight and a two-module cycle are found."""
    graph = project_imports()
    graph = {k: set(v) for k, v in graph.items()}
    graph["gcs.flight.mission"].add("sitl_vehicle.server")
    graph["gcs.control.trajectory"].add("gcs.control.controller")
    assert any("gcs.control.trajectory" in c for c in cycles(graph))
    src, dst = layer_of("gcs.flight.mission"), layer_of("sitl_vehicle.server")
    assert dst not in ALLOWED[src]


def test_fly_runs_without_the_emulator_installed():
    """``gcs fly`` imports nothing of sitl_vehicle or the simulator: blocked, the flight path still loads."""
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'sitl_vehicle':\n"
        "            raise ImportError('blocked: ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import gcs.flight.mission, gcs.flight.fleet, gcs.cli.flight\n"
        "from gcs.cli import build_parser\n"
        "args = build_parser().parse_args(['fly', '--connect', 'udpout:127.0.0.1:9', '--tau', '0.1'])\n"
        "print('ok', args.command)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "ok fly" in run.stdout
