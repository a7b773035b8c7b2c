"""The import graph of rehabgp: floors that only look down, and no cycle between packages.

Every module under ``src/rehabgp`` is parsed (not imported) and every import it makes is read,
at module level and inside functions alike, including ``importlib.import_module("...")`` with a
literal name. Each top-level module or package of rehabgp (a *unit*) has a place in
:data:`FLOORS` (docs/architecture.md explains them): a unit may import itself and the units
placed strictly below it, never one of its own tier or above. A new package fails
:func:`test_every_unit_has_a_floor` until it is given a place.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

import rehabgp

ROOT = pathlib.Path(rehabgp.__file__).parent
FACE = "rehabgp"  #: the unit of the package's own ``__init__`` (its public face)

#: bottom first: (floor, tiers), each tier a list of units of one rank; within a floor the
#: tiers are ordered too (``robot`` below ``core``, ``gp`` below ``control``, ...)
FLOORS = [
    ("0 base utilities", [
        ["_errors", "_validation", "_version", "_io", "_deprecation", "_defaults", "_progress"],
        ["_outputs", "_parallel", "plotting", "signals"],
    ]),
    ("1 loop core", [["robot"], ["core"]]),
    ("2 components", [["gp", "emg"], ["dynamics", "estimators", "faults"], ["safety", "control"]]),
    ("3 composition root", [["sim"]]),
    ("4 applications", [["recordings"], ["experiments"], ["sweep"], [FACE], ["cli"]]),
]

RANK = {unit: (f, t) for f, (_, tiers) in enumerate(FLOORS)
        for t, units in enumerate(tiers) for unit in units}


def module_files(root: pathlib.Path = ROOT) -> dict[str, pathlib.Path]:
    """Dotted module name -> file, for every ``.py`` file of the package at ``root``."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = (root.name, *path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _import_time_nodes(tree: ast.AST):
    """The nodes that run when the module is imported: everything outside function bodies."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        todo += [c for c in ast.iter_child_nodes(node)
                 if not isinstance(c, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)]


def imports_of(path: pathlib.Path, module: str, known,
               import_time: bool = False) -> list[tuple[str, int]]:
    """``(imported module, line)`` for every import in the file, wherever it stands (only those
    made when the module is imported, outside functions, with ``import_time``).

    ``from a import b`` counts as an import of ``a.b`` when that is a module in ``known``,
    of ``a`` otherwise; relative imports are resolved against ``module``.
    """
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out = []
    for node in (_import_time_nodes(tree) if import_time else ast.walk(tree)):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.append((sub if sub in known else base, node.lineno))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(
                node.func, "id", None)) == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.args[0].value, node.lineno))
    return out


def unit_of(module: str) -> str | None:
    """The unit of a dotted name: ``rehabgp.core.loop`` -> ``core``; None outside rehabgp."""
    parts = module.split(".")
    if parts[0] != FACE:
        return None
    return parts[1] if len(parts) > 1 else FACE


def import_edges(root: pathlib.Path = ROOT,
                 import_time: bool = False) -> list[tuple[str, str, str, int]]:
    """``(module, imported module, file, line)`` of every import between rehabgp's modules."""
    files = module_files(root)
    return [(module, target, str(path.relative_to(root.parent)), line)
            for module, path in files.items()
            for target, line in imports_of(path, module, files, import_time)
            if unit_of(target) is not None]


def _where(unit: str) -> str:
    floor, tier = RANK[unit]
    return f"floor {FLOORS[floor][0]} ({unit}, tier {tier})"


def upward_imports(edges) -> list[str]:
    """One message per import of a unit placed at the importer's rank or above."""
    bad = []
    for module, target, file, line in edges:
        src, dst = unit_of(module), unit_of(target)
        if src != dst and RANK[dst] >= RANK[src]:
            bad.append(f"{file}:{line}: {module} imports {target}: {_where(src)} may only "
                       f"import below it, and {target} is on {_where(dst)}")
    return bad


def unit_cycles(edges, key=unit_of) -> list[list[str]]:
    """The import cycles between units, or between the nodes ``key`` maps modules to (each
    cycle a strongly connected set of more than one)."""
    graph: dict[str, set[str]] = {}
    for module, target, _, _ in edges:
        src, dst = key(module), key(target)
        graph.setdefault(src, set())
        if src != dst:
            graph[src].add(dst)
            graph.setdefault(dst, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _cycle_edges(edges, cycle) -> list[str]:
    return [f"{file}:{line}: {module} imports {target}" for module, target, file, line in edges
            if unit_of(module) in cycle and unit_of(target) in cycle
            and unit_of(module) != unit_of(target)]


EDGES = import_edges()


def test_every_unit_has_a_floor():
    units = {unit_of(module) for module in module_files()}
    assert not units - set(RANK), f"give these a floor in FLOORS: {sorted(units - set(RANK))}"
    assert not set(RANK) - units, f"FLOORS names units that do not exist: " \
                                  f"{sorted(set(RANK) - units)}"


def test_the_graph_is_read():
    # the parse sees the imports it must judge: a module-level one and one inside a function
    pairs = {(module, target) for module, target, _, _ in EDGES}
    assert ("rehabgp.core.loop", "rehabgp.robot.kernels") in pairs
    assert ("rehabgp.sim.runner", "rehabgp.sim.mujoco_plant") in pairs  # inside a function
    assert len(EDGES) > 300


def test_no_upward_import():
    bad = upward_imports(EDGES)
    assert not bad, "imports that do not look down:\n" + "\n".join(bad)


def test_no_cycle_between_packages():
    cycles = unit_cycles(EDGES)
    assert not cycles, "\n".join(f"cycle {' <-> '.join(c)}:\n  " + "\n  ".join(
        _cycle_edges(EDGES, c)) for c in cycles)


def test_no_cycle_between_modules_at_import_time():
    # a function-level import may close a loop inside a package (estimators.sampling ->
    # estimators.fte, to check a type); at import time no module waits on itself
    cycles = unit_cycles(import_edges(import_time=True), key=lambda m: m)
    assert not cycles, f"modules importing each other at import time: {cycles}"


def test_an_upward_import_inside_a_function_fails(tmp_path):
    pkg = tmp_path / "rehabgp"
    (pkg / "core").mkdir(parents=True)
    (pkg / "sim").mkdir()
    for init in (pkg, pkg / "core", pkg / "sim"):
        (init / "__init__.py").write_text("")
    (pkg / "sim" / "runner.py").write_text("")
    (pkg / "core" / "loop.py").write_text(
        "from . import layout\n\n\ndef f():\n    from ..sim import runner\n    return runner\n")
    (pkg / "core" / "layout.py").write_text("import rehabgp.robot.kernels\n")
    edges = import_edges(pkg)
    bad = upward_imports(edges)
    assert len(bad) == 1, bad
    assert bad[0].startswith("rehabgp/core/loop.py:5: rehabgp.core.loop imports "
                             "rehabgp.sim.runner: floor 1 loop core (core")
    assert ("rehabgp.core.loop", "rehabgp.core.layout") in {e[:2] for e in edges}
    at_import = {e[:2] for e in import_edges(pkg, import_time=True)}
    assert ("rehabgp.core.loop", "rehabgp.sim.runner") not in at_import
    assert ("rehabgp.core.loop", "rehabgp.core.layout") in at_import


@pytest.mark.parametrize("src, dst, allowed", [
    ("control", "gp", True), ("gp", "control", False),  # below / above, in one floor
    ("gp", "emg", False),  # one tier: siblings stay independent
    ("core", "core", True), ("cli", FACE, True), (FACE, "cli", False), ("sim", "_io", True),
])
def test_the_rank_rule(src, dst, allowed):
    target = FACE if dst == FACE else f"rehabgp.{dst}.y"
    source = FACE if src == FACE else f"rehabgp.{src}.x"
    assert not upward_imports([(source, target, "f.py", 1)]) == allowed


def test_a_cycle_between_packages_fails():
    edges = [("rehabgp.gp.a", "rehabgp.control.b", "gp/a.py", 3),
             ("rehabgp.control.b", "rehabgp.gp.c", "control/b.py", 7),
             ("rehabgp.gp.c", "rehabgp.gp.a", "gp/c.py", 1)]
    assert unit_cycles(edges) == [["control", "gp"]]
    assert _cycle_edges(edges, ["control", "gp"]) == [
        "gp/a.py:3: rehabgp.gp.a imports rehabgp.control.b",
        "control/b.py:7: rehabgp.control.b imports rehabgp.gp.c"]
    assert unit_cycles(edges[:1] + edges[2:]) == []
    assert unit_cycles(edges, key=lambda m: m) == [["rehabgp.control.b", "rehabgp.gp.a",
                                                    "rehabgp.gp.c"]]
