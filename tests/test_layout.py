"""The layout rule (disc_modules/layout.py, docs/architecture.md): the core imports nothing
from the experiment side, and the package's import graph has no cycle.

Every module is read with :mod:`ast`, not imported: module-level and function-level
``import`` / ``from ... import`` statements count alike (relative ones resolved); only
imports under ``if TYPE_CHECKING:`` are left out, since they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

from disc_modules import layout

ROOT = Path(__file__).resolve().parent.parent / layout.PACKAGE


def package_modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """``{dotted name: (file, is a package __init__)}`` of every module below ``root``."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        modules[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST):
    """Every Import / ImportFrom node, at any depth, except those under ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def imported_modules(source: str, module: str, is_package: bool, known) -> dict[str, int]:
    """``{module of the package: first line}`` that ``source`` (of ``module``) imports.

    ``import a.b.c`` and ``from a.b import c`` name the deepest package module they reach
    (``a.b.c`` if it is a module, else ``a.b``); a name imported from a module is that module.
    """

    def resolve(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        return name or None

    base = module if is_package else module.rpartition(".")[0]
    found: dict[str, int] = {}
    for node in _imports(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            if node.level:
                parts = base.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                origin = ".".join(parts + ([node.module] if node.module else []))
            else:
                origin = node.module
            names = [
                f"{origin}.{a.name}" if f"{origin}.{a.name}" in known else origin
                for a in node.names
            ]
        for name in names:
            if name != layout.PACKAGE and not name.startswith(layout.PACKAGE + "."):
                continue
            target = resolve(name)
            if target is not None and target != module:
                found.setdefault(target, node.lineno)
    return found


def import_graph(root: Path = ROOT) -> dict[str, dict[str, int]]:
    """``{module: {imported module: line}}`` of every module of the package."""
    modules = package_modules(root)
    return {
        name: imported_modules(path.read_text(encoding="utf-8"), name, is_package, modules)
        for name, (path, is_package) in modules.items()
    }


def side_violations(graph: dict[str, dict[str, int]], side_of=layout.side_of) -> list[str]:
    """``"core -> experiment (line)"`` for each core module importing an experiment one."""
    return [
        f"{src} -> {dst} (line {line})"
        for src, targets in sorted(graph.items())
        if side_of(src) == "core"
        for dst, line in sorted(targets.items())
        if side_of(dst) == "experiment"
    ]


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle ``[a, b, ..., a]`` per strongly connected group of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1 or v in graph.get(v, {}):
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_a_cycle_in(graph, group) for group in groups]


def _a_cycle_in(graph: dict[str, dict[str, int]], group: set[str]) -> list[str]:
    """The shortest cycle through the group's first module (breadth-first search)."""
    start = min(group)
    parent: dict[str, str] = {}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph.get(v, {})):
            if w not in group:
                continue
            if w == start:
                path = [v]
                while path[-1] != start:
                    path.append(parent[path[-1]])
                return [start, *reversed(path[:-1]), start] if v != start else [start, start]
            if w not in parent:
                parent[w] = v
                queue.append(w)
    raise AssertionError(f"no cycle in {sorted(group)}")  # pragma: no cover


def _describe(graph, cycle: list[str]) -> str:
    return (
        " -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:], strict=False))
        + f" -> {cycle[-1]}"
    )


# ----------------------------------------------------------------------------- the checker
def test_the_checker_catches_a_violation_and_a_cycle(tmp_path):
    pkg = tmp_path / layout.PACKAGE
    (pkg / "core").mkdir(parents=True)
    (pkg / "lab").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "__init__.py").write_text("from .model import Model\n")
    (pkg / "core" / "model.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        f"    from {layout.PACKAGE}.lab.run import Run  # never runs: not an edge\n"
        "def load():\n"
        f"    from {layout.PACKAGE}.lab import run  # function-level: counts\n"
    )
    (pkg / "lab" / "__init__.py").write_text("")
    (pkg / "lab" / "run.py").write_text(f"from ..core.model import load\nimport {layout.PACKAGE}\n")
    graph = import_graph(pkg)
    core, lab = f"{layout.PACKAGE}.core", f"{layout.PACKAGE}.lab"
    assert graph[f"{core}.model"] == {f"{lab}.run": 5}
    assert graph[f"{lab}.run"] == {f"{core}.model": 1, layout.PACKAGE: 2}

    def side_of(m):
        return "core" if m.startswith(core) else "experiment" if m.startswith(lab) else None

    assert side_violations(graph, side_of) == [f"{core}.model -> {lab}.run (line 5)"]
    assert cycles(graph) == [[f"{core}.model", f"{lab}.run", f"{core}.model"]]
    assert cycles({"a": {"b": 1}, "b": {"c": 2}, "c": {}}) == []
    assert cycles({"a": {"a": 1}}) == [["a", "a"]]


# ------------------------------------------------------------------------------ the package
GRAPH = import_graph()


def test_every_module_is_on_one_side():
    assert not layout.CORE_MODULES & layout.EXPERIMENT_MODULES
    assert not layout.CORE_PACKAGES & layout.EXPERIMENT_PACKAGES
    unplaced = sorted(m for m in GRAPH if layout.side_of(m) is None)
    assert not unplaced, (
        f"add these to CORE_* or EXPERIMENT_* in disc_modules/layout.py: {unplaced}"
    )
    named = layout.CORE_MODULES | layout.EXPERIMENT_MODULES
    named |= layout.CORE_PACKAGES | layout.EXPERIMENT_PACKAGES
    assert not named - set(GRAPH), f"listed but not in the package: {sorted(named - set(GRAPH))}"


def test_the_core_imports_nothing_from_the_experiment_side():
    bad = side_violations(GRAPH)
    assert not bad, "core modules import the experiment side:\n  " + "\n  ".join(bad)


def test_the_package_has_no_import_cycle():
    found = cycles(GRAPH)
    assert not found, "import cycles:\n  " + "\n  ".join(_describe(GRAPH, c) for c in found)


def test_the_lerobot_plugin_needs_only_the_core():
    """The plugin (integrations/lerobot_policy_disc/src) imports core modules only."""
    plugin = ROOT.parent / "integrations" / "lerobot_policy_disc" / "src"
    modules = package_modules()
    used: set[str] = set()
    for path in sorted(plugin.rglob("*.py")):
        used |= set(imported_modules(path.read_text(encoding="utf-8"), "plugin", False, modules))
    assert "disc_modules.policy" in used  # the scan sees the plugin's imports
    outside = sorted(m for m in used if layout.side_of(m) != "core")
    assert not outside, f"the plugin imports the experiment side: {outside}"


def test_the_core_copy_of_the_shared_scene_state_width_matches_the_env():
    from disc_modules.experiments.envs.shared_scene import STATE_DIM
    from disc_modules.presets import SHARED_SCENE_STATE_DIM

    assert SHARED_SCENE_STATE_DIM == STATE_DIM
