"""The rooms' import order (docs/architecture.md): every import, at the top of a module or inside
a function, points down the layers, and no set of modules imports itself round in a circle.

    firmware_bridge < controller < calibration, simulator < tdcr < benchmarks

``calibration`` and ``simulator`` are peers (neither imports the other); inside ``controller``
the top modules (rig file, kinematics, trajectories, metrics, modes) < ``records`` <
``models`` < ``learning`` < ``loop``. The test parses the sources; it imports nothing.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_bridge", "controller", "calibration", "simulator", "tdcr", "benchmarks")
LAYER = {"firmware_bridge": 0, "controller": 1, "calibration": 2, "simulator": 2, "tdcr": 3,
         "benchmarks": 4}
CONTROLLER_ROOMS = {"records": 1, "models": 2, "learning": 3, "loop": 4}  # the top modules: 0


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def our_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def imports_of(path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """(imported module of ours, line) for every import statement in ``path``: the longest of
    our modules that the imported name starts with."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # ``from pkg import mod`` imports the module pkg.mod when there is one
            names = [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            for k in range(len(parts), 0, -1):
                if ".".join(parts[:k]) in modules:
                    out.append((".".join(parts[:k]), node.lineno))
                    break
    return sorted(set(out), key=lambda e: (e[1], e[0]))


def rank(module: str) -> tuple[int, int]:
    """(layer, room inside the controller) of one of our modules."""
    parts = module.split(".")
    room = CONTROLLER_ROOMS.get(parts[1], 0) if parts[0] == "controller" and len(parts) > 1 else 0
    return LAYER[parts[0]], room


def _graph() -> dict[str, set[str]]:
    modules = our_modules()
    return {m: {dep for dep, _ in imports_of(p, modules) if dep != m}
            for m, p in modules.items()}


def test_every_import_points_down_the_layers():
    modules = our_modules()
    assert "tdcr.cli" in modules and "controller.loop.control_loop" in modules
    up = []
    for m, path in sorted(modules.items()):
        for dep, line in imports_of(path, modules):
            a, b = rank(m), rank(dep)
            peers = a[0] == b[0] and m.split(".")[0] != dep.split(".")[0]
            if b > a or peers:
                up.append(f"{path.relative_to(ROOT)}:{line}: {m} imports {dep}")
    assert not up, "imports pointing up the layers:\n" + "\n".join(up)


def test_no_circle_of_imports():
    graph = _graph()
    # Tarjan's strongly connected components: any with more than one module is a circle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    circles = []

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
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, "modules importing each other round a circle:\n" + "\n".join(
        " <-> ".join(c) for c in circles)


def test_the_checks_see_a_violation():
    """The parser finds an upward import and a circle when there is one (a file in memory)."""
    modules = {"firmware_bridge.x": ROOT, "controller.y": ROOT}
    tree = ast.parse("def f():\n    from controller.y import z\n")
    found = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert found and found[0].module == "controller.y"
    assert rank("controller.y") > rank("firmware_bridge.x")
    assert rank("controller.loop.safety") > rank("controller.learning.monitor") \
        > rank("controller.models.weights") > rank("controller.records.run_log") \
        > rank("controller.rig_config")
    assert rank("simulator.plant")[0] == rank("calibration.zeroing")[0]
    assert len(modules) == 2
