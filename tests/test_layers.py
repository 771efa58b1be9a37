"""The import structure, read from the code: dependencies point down (model, then common, then
the roles, then tools), no role imports another role, no module imports itself through others,
and only the adapter modules import zenoh or rerun. Every import counts, at the top of a module
or inside a function."""

from __future__ import annotations

import ast
import functools
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# layer of each top-level package: a module may import its own layer's package and any below
LAYER = {"model": 0, "common": 1, "agent": 2, "world": 2, "leader": 2, "monitor": 2, "tools": 3}
ROLES = {"agent", "world", "leader", "monitor"}
# the only modules that may import these outside systems
ADAPTERS = {
    "zenoh": {"platoon.common.zenoh_bus", "platoon.common.router"},
    "rerun": {"platoon.monitor.dashboard", "platoon.monitor.viewer"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYER:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out["platoon." + ".".join(parts)] = path
    return out


@functools.cache
def _parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _imports(module: str, path: Path) -> set[str]:
    """Every module name this file imports (absolute, resolved for relative imports)."""
    tree = _parse(path)
    pkg = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = pkg.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


def _run_modules(path: Path) -> set[str]:
    """Every module the file starts as ``python -m <module>``: a string after a "-m" string in
    a list, a tuple or a call's arguments."""
    out = set()
    for node in ast.walk(_parse(path)):
        if isinstance(node, ast.List | ast.Tuple):
            items = node.elts
        elif isinstance(node, ast.Call):
            items = node.args
        else:
            continue
        for flag, name in zip(items, items[1:], strict=False):
            if isinstance(flag, ast.Constant) and flag.value == "-m":
                if isinstance(name, ast.Constant) and isinstance(name.value, str):
                    out.add(name.value)
    return out


MODULES = _modules()
GRAPH = {m: {i for i in _imports(m, p) if i in MODULES and i != m} for m, p in MODULES.items()}
EXTERNAL = {m: _imports(m, p) for m, p in MODULES.items()}


def _package(module: str) -> str:
    return module.split(".")[1]


def test_the_layers_are_the_packages_pyproject_installs():
    # a folder installed under platoon but missing here would escape every check below
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setuptools["package-dir"] == {f"platoon.{pkg}": pkg for pkg in LAYER}
    assert sorted(setuptools["packages"]) == sorted(setuptools["package-dir"])


def test_the_layout_is_what_the_test_reads():
    # the test reads the real tree: each layer has modules, and the graph has edges
    assert {_package(m) for m in MODULES} == set(LAYER)
    assert sum(len(v) for v in GRAPH.values()) > 100
    assert "platoon.model.tick" in GRAPH["platoon.agent.core"]


def test_no_import_points_up_and_no_role_imports_another():
    wrong = []
    for m, deps in GRAPH.items():
        a = _package(m)
        for d in sorted(deps):
            b = _package(d)
            if LAYER[b] > LAYER[a]:
                wrong.append(f"{m} -> {d} (up: {a} is below {b})")
            elif a in ROLES and b in ROLES and a != b:
                wrong.append(f"{m} -> {d} (one role into another)")
    assert not wrong, "\n".join(wrong)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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


def test_no_import_cycles():
    assert _cycles(GRAPH) == []


def test_the_cycle_finder_sees_a_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(g) == [["a", "b", "c"]]


@pytest.mark.parametrize("system", sorted(ADAPTERS))
def test_only_the_adapters_import_outside_systems(system):
    users = {m for m, names in EXTERNAL.items() if any(n.split(".")[0] == system for n in names)}
    assert users <= ADAPTERS[system], sorted(users - ADAPTERS[system])
    assert users, f"nothing imports {system}: the adapter list is stale"


def test_nothing_imports_or_runs_the_old_top_level_names():
    # the package, the benchmarks and the tests, in their imports and in the ``python -m``
    # commands they start: everything goes through platoon
    paths = dict(MODULES) | {
        f"{path.parent.name}/{path.name}": path
        for folder in ("bench", "tests")
        for path in sorted((ROOT / folder).glob("*.py"))
    }
    names = {m: _imports(m, p) | _run_modules(p) for m, p in paths.items()}
    assert len(paths) > len(MODULES) + 10
    assert "platoon.common.router" in _run_modules(ROOT / "tests" / "test_zenoh_bus.py")
    wrong = sorted(
        f"{m} uses {n}" for m, ns in names.items() for n in ns if n.split(".")[0] in LAYER
    )
    assert not wrong, "\n".join(wrong)
