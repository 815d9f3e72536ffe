"""The import structure: no cycles between modules, and no layer imports a layer above it.

The layers (docs/architecture.md, "Layers"), lowest first: ``hil.common`` and ``learners`` (which
import nothing of the project); ``hil.config``; ``hil.core``; the backends ``drivers`` and
``sim_backends``; ``hil.telemetry``; ``hil.service``; ``hil.experiments``; the CLI on top. Every
``import`` counts, also those inside functions (a lazy import is still a dependency) and those under
``TYPE_CHECKING``. What a module names as a string (the backend registry's ``"module:attr"``, a
``python -c`` script) is composition at run time and is not an import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "drivers", "sim_backends", "learners")

# room -> the rooms it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "hil.common": set(),
    "learners": set(),
    "hil.config": {"hil.common"},
    "hil.core": {"hil.common", "hil.config", "learners"},
    "drivers": {"hil.common", "hil.config", "hil.core"},
    "sim_backends": {"hil.common", "hil.config", "hil.core", "learners", "drivers"},
    "hil.telemetry": {"hil.common", "hil.config", "hil.core"},
    "hil.service": {"hil.common", "hil.config", "hil.core", "hil.telemetry"},
    "hil.experiments": {
        "hil.common",
        "hil.config",
        "hil.core",
        "learners",
        "drivers",
        "sim_backends",
        "hil.telemetry",
        "hil.service",
    },
}
TOP = "hil (cli)"  # hil/__init__.py, hil/__main__.py and hil/cli/: may import every room


def module_files() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the four packages."""
    modules: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def room_of(module: str) -> str:
    """The layer a module belongs to: the longest key of ALLOWED that prefixes it, else TOP."""
    for room in sorted(ALLOWED, key=len, reverse=True):
        if module == room or module.startswith(room + "."):
            return room
    if module in ("hil", "hil.__main__", "hil.cli") or module.startswith("hil.cli."):
        return TOP
    raise AssertionError(f"{module} is in no layer: add its package to ALLOWED in {__file__}")


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that ``module`` imports (``from a import b`` counts ``a.b`` if a module)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                keep = len(base) - node.level + (1 if is_package else 0)
                prefix = ".".join(base[:keep])
                origin = f"{prefix}.{node.module}" if node.module else prefix
            else:
                origin = node.module or ""
            targets = [origin] + [f"{origin}.{alias.name}" for alias in node.names]
        for target in targets:
            # the longest project module that the target names (a.b.c -> a.b if c is a name)
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != module:
                found.add(target)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for module, targets in sorted(graph.items()):
        room = room_of(module)
        if room == TOP:
            continue
        for target in sorted(targets):
            other = room_of(target)
            if other != room and other not in ALLOWED[room]:
                bad.append(f"{module} ({room}) imports {target} ({other})")
    return bad


def test_there_are_no_import_cycles() -> None:
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_no_layer_imports_a_layer_above_it() -> None:
    bad = layer_violations(import_graph())
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_the_checks_catch_a_cycle_and_a_violation() -> None:
    """The two checks fail on the faults they exist for (else a passing run means nothing)."""
    graph = import_graph()
    assert "hil.core.session" in graph and "hil.cli" in graph  # the graph is the real tree
    graph["hil.core.clock"] = graph["hil.core.clock"] | {"hil.core.session"}  # session imports clock
    assert any("hil.core.clock" in c and "hil.core.session" in c for c in cycles(graph))
    graph["hil.core.rig"] = graph["hil.core.rig"] | {"hil.service.api"}
    assert "hil.core.rig (hil.core) imports hil.service.api (hil.service)" in layer_violations(graph)


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_every_layer_has_modules(room: str) -> None:
    """A room of ALLOWED that holds no module is a stale rule (a package was renamed)."""
    assert any(room_of(m) == room for m in module_files())
