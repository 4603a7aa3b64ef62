"""The layering of the project's packages, read from the source with ``ast``.

- No import cycles among the modules of ``cell/`` and ``drivers/``: every import counts, at
  module top or inside a function (a lazy import hides a cycle, it does not remove it).
- ``drivers/`` is the bottom layer: no module under it imports ``cell``.

An import ``from a.b import c`` is an edge to the module ``a.b.c`` when that is a module of the
project, else to ``a.b``. Importing a submodule also runs its parent packages' ``__init__``;
those edges are not added, so a cycle reported here is one between the modules themselves.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "drivers")


def project_modules() -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file under the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imported_names(module: str, path: Path, mods=()) -> list[tuple[str, int]]:
    """Every dotted name ``module`` imports (absolute, relative ones resolved), with its line.

    ``from a.b import c`` names ``a.b.c`` when that is one of ``mods`` (a submodule), else
    ``a.b`` (c is a name defined in a.b).
    """
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            for a in node.names:
                sub = f"{prefix}.{a.name}"
                names.append((sub if sub in mods else prefix, node.lineno))
    return names


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {imported project module: line of the first such import}."""
    mods = project_modules()
    graph: dict[str, dict[str, int]] = {m: {} for m in mods}
    for m, path in mods.items():
        for name, line in imported_names(m, path, mods):
            if name in mods:
                graph[m].setdefault(name, line)
    return graph


def strongly_connected(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(graph[w])))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    comps.append(sorted(comp))
    return comps


def import_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Components of more than one module, and modules that import themselves."""
    return [c for c in strongly_connected(graph) if len(c) > 1 or c[0] in graph[c[0]]]


def describe(graph: dict[str, dict[str, int]], comp: list[str]) -> str:
    inside = set(comp)
    edges = [f"    {m} -> {t} (line {line})" for m in comp for t, line in graph[m].items()
             if t in inside]
    return "  cycle: " + ", ".join(comp) + "\n" + "\n".join(edges)


def test_cycle_finder_sees_a_cycle_and_a_self_import():
    """The finder itself: a 3-cycle, a self-import and an acyclic chain."""
    g = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"d": 1}, "e": {"a": 1}, "f": {}}
    assert sorted(import_cycles(g)) == [["a", "b", "c"], ["d"]]
    assert import_cycles({"a": {"b": 1}, "b": {}}) == []


def test_relative_imports_resolve_to_project_modules():
    """``from .errors import X`` in drivers/robot/base.py is an edge to drivers.robot.errors."""
    g = import_graph()
    assert "drivers.robot.errors" in g["drivers.robot.base"]
    assert "drivers.robot.config" in g["drivers.robot"]  # a package's own relative import


def test_no_import_cycles():
    g = import_graph()
    cycles = import_cycles(g)
    assert not cycles, "import cycles among cell/ and drivers/:\n" + "\n".join(
        describe(g, c) for c in cycles)


def test_drivers_import_nothing_from_cell():
    """drivers/ is the bottom layer: the cell builds drivers and passes them data."""
    mods = project_modules()
    bad: dict[str, str] = {}
    for m in mods:
        if m.split(".")[0] != "drivers":
            continue
        for name, line in imported_names(m, mods[m]):
            if name == "cell" or name.startswith("cell."):
                bad[f"{mods[m].relative_to(REPO)}:{line}"] = name
    assert not bad, "drivers/ imports cell:\n" + "\n".join(f"  {w} imports {n}" for w, n in bad.items())


def test_errors_moved_to_drivers_are_the_same_classes_with_the_same_codes():
    """cell.errors / cell.perception.errors re-export the classes defined at the bottom layer:
    an ``except CellError`` (or ``PerceptionError``) in the cell still catches driver errors."""
    import cell.errors
    import cell.perception.errors as pe
    import cell.service.errors as se
    import drivers.camera.errors
    import drivers.errors
    import drivers.hands.errors
    from drivers.robot.errors import DriverError

    assert cell.errors.CellError is drivers.errors.CellError
    assert cell.errors.ConfigError is drivers.errors.ConfigError
    assert pe.CameraError is drivers.camera.errors.CameraError
    assert pe.NoHandFound is drivers.hands.errors.NoHandFound
    assert se.PoseNotConfirmed is pe.PoseNotConfirmed
    assert issubclass(DriverError, cell.errors.CellError)
    for cls, code in ((pe.PerceptionError, "perception_error"), (pe.CameraError, "camera_error"),
                      (pe.CameraStreamEnded, "camera_stream_ended"),
                      (pe.InvalidPerceptionInput, "invalid_perception_input"),
                      (pe.HandTrackerUnavailable, "hand_tracker_unavailable"),
                      (pe.NoHandFound, "no_hand_found"), (pe.PoseNotConfirmed, "pose_not_confirmed"),
                      (cell.errors.ConfigError, "config_error")):
        assert issubclass(cls, pe.PerceptionError) or cls is cell.errors.ConfigError
        assert cls.code == code
    assert issubclass(pe.PoseNotConfirmed, pe.LocalisationFailed)
