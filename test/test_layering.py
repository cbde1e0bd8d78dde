"""The package's imports go one way: no import cycle, nothing imported from a higher floor.

Every import counts, at module level or inside a function (a lazy import is still a dependency).
A package's ``__init__`` is a module of its own; importing ``a.b.c`` depends on the file ``a/b/c.py``
(or ``a/b/c/__init__.py``), not on the parents Python runs first.

Floors, bottom up (a module may import its own floor or lower):

0. ``torchrl_ctfde/__init__.py`` (it imports nothing, so anything may read ``__version__``),
   ``validation``, ``stopping`` and ``ray_runtime`` (Ray start/connect helpers used by config,
   evaluation and training; it imports nothing of the package);
1. ``envs``, ``transforms``;
2. ``modules``, ``planners``, ``config``;
3. ``objectives``, ``policy_spec``, ``evaluation``;
4. ``training``, ``deploy``.

``benchmarks/`` and ``examples/`` sit above them all, outside the package.
"""
from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, List, Mapping, Set, Tuple

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_ctfde"

FLOORS = {
    "torchrl_ctfde": 0,
    "torchrl_ctfde.validation": 0,
    "torchrl_ctfde.stopping": 0,
    "torchrl_ctfde.ray_runtime": 0,
    "torchrl_ctfde.envs": 1,
    "torchrl_ctfde.transforms": 1,
    "torchrl_ctfde.modules": 2,
    "torchrl_ctfde.planners": 2,
    "torchrl_ctfde.config": 2,
    "torchrl_ctfde.objectives": 3,
    "torchrl_ctfde.policy_spec": 3,
    "torchrl_ctfde.evaluation": 3,
    "torchrl_ctfde.training": 4,
    "torchrl_ctfde.deploy": 4,
}

Graph = Dict[str, Dict[str, List[int]]]


def import_graph(package: Path) -> Graph:
    """``{module: {imported module of the package: [line numbers]}}`` of every ``.py`` under ``package``."""
    root = package.parent
    files = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        is_init = parts[-1] == "__init__"
        files[".".join(parts[:-1] if is_init else parts)] = (path, is_init)

    def resolve(name: str):
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: Graph = {}
    for module, (path, is_init) in files.items():
        here = module if is_init else module.rpartition(".")[0]
        edges = graph.setdefault(module, {})
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [resolve(alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                # ``from pkg import sub`` imports the module pkg.sub when there is one
                targets = [resolve(f"{base}.{alias.name}" if f"{base}.{alias.name}" in files else base)
                           for alias in node.names]
            else:
                continue
            for target in set(targets) - {None, module}:
                edges.setdefault(target, []).append(node.lineno)
    return graph


def find_cycles(graph: Mapping[str, Mapping[str, List[int]]]) -> List[List[str]]:
    """One loop ``[a, b, ..., a]`` per strongly connected group of modules that import each other."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    groups: List[Set[str]] = []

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
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    loops = []
    for group in groups:
        start = min(group)
        parent = {start: None}
        queue = [start]
        for v in queue:  # breadth first: the shortest way back to start inside the group
            if start in graph.get(v, {}):
                break
            for w in sorted(graph.get(v, {})):
                if w in group and w not in parent:
                    parent[w] = v
                    queue.append(w)
        path = [v]
        while parent[path[-1]] is not None:
            path.append(parent[path[-1]])
        loops.append(path[::-1] + [start])
    return loops


def floor_of(module: str, floors: Mapping[str, int]):
    """The floor of the longest prefix of ``module`` named in ``floors`` (``None``: unplaced)."""
    name = module
    while name not in floors and "." in name:
        name = name.rpartition(".")[0]
    return floors.get(name)


def upward_imports(graph: Graph, floors: Mapping[str, int]) -> List[Tuple[str, int, str]]:
    """``(importer, line, imported)`` for each import of a module on a higher floor than the importer's.

    Unplaced modules are left to :func:`floor_of`'s test.
    """
    found = []
    for module, edges in sorted(graph.items()):
        for target, lines in sorted(edges.items()):
            low, high = floor_of(module, floors), floor_of(target, floors)
            if low is not None and high is not None and high > low:
                found.extend((module, line, target) for line in lines)
    return found


# ----------------------------------------------------------------------------- the package
def test_every_module_has_a_floor():
    unplaced = [m for m in import_graph(PACKAGE) if floor_of(m, FLOORS) is None]
    assert not unplaced, f"place these modules on a floor in FLOORS: {unplaced}"


def test_no_import_cycle():
    loops = find_cycles(import_graph(PACKAGE))
    assert not loops, "import cycles:\n" + "\n".join(" -> ".join(loop) for loop in loops)


def test_no_import_against_the_floor_order():
    found = upward_imports(import_graph(PACKAGE), FLOORS)
    lines = [f"{m} (floor {floor_of(m, FLOORS)}) line {n} imports {t} (floor {floor_of(t, FLOORS)})"
             for m, n, t in found]
    assert not found, "imports against the floor order:\n" + "\n".join(lines)


# ----------------------------------------------------------------------------- the checker
def _write_package(tmp_path: Path, files: Mapping[str, str]) -> Path:
    for rel, text in files.items():
        path = tmp_path / "toy" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path / "toy"


def test_checker_finds_a_cycle_through_a_lazy_relative_import(tmp_path):
    package = _write_package(tmp_path, {
        "__init__.py": "",
        "low/__init__.py": "from .base import Base\n",
        "low/base.py": "def make():\n    from ..high import runner\n    return runner\n",
        "high/__init__.py": "",
        "high/runner.py": "from toy.low import Base\n",
        "free.py": "import toy.low.base\n",
    })
    graph = import_graph(package)
    assert graph["toy.low.base"] == {"toy.high.runner": [2]}
    assert find_cycles(graph) == [["toy.high.runner", "toy.low", "toy.low.base", "toy.high.runner"]]
    assert upward_imports(graph, {"toy": 0, "toy.low": 0, "toy.high": 1}) == [("toy.low.base", 2, "toy.high.runner")]


def test_checker_passes_an_acyclic_package(tmp_path):
    package = _write_package(tmp_path, {
        "__init__.py": "",
        "a.py": "from . import b\n",
        "b.py": "import math\nfrom toy import c\n",
        "c.py": "",
    })
    graph = import_graph(package)
    assert graph["toy.a"] == {"toy.b": [1]} and graph["toy.b"] == {"toy.c": [2]}
    assert find_cycles(graph) == [] and upward_imports(graph, {"toy": 0}) == []


@pytest.mark.parametrize("module, floor", [("torchrl_ctfde", 0), ("torchrl_ctfde.envs.episodes", 1),
                                           ("torchrl_ctfde.policy_spec", 3), ("torchrl_ctfde.deploy.aot", 4)])
def test_floor_of(module, floor):
    assert floor_of(module, FLOORS) == floor
