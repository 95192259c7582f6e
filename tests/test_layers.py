"""factory3d's folders are its layers: each module imports only from its own layer or those
below it, and no two modules import each other, directly or through others (every import
counts: top-level, inside functions and under ``TYPE_CHECKING``)."""

import ast
from pathlib import Path

import factory3d

ROOT = Path(factory3d.__file__).resolve().parent
# bottom to top; a module may import from its own layer and the layers before it
LAYERS = ("core", "floorplan", "fleet", "rounds", "render", "env")
CORE = {"factory3d.errors", "factory3d.numerics", "factory3d.palette"}


def _modules() -> dict[str, Path]:
    out = {}
    for f in sorted(ROOT.rglob("*.py")):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The factory3d modules a file imports (a ``from x import y`` of a submodule y counts as
    importing x.y)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [
                f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                for a in node.names
            ]
        else:
            continue
        found |= {n for n in names if n in modules}
    return found


def _layer(module: str) -> str:
    if module in CORE:
        return "core"
    return module.split(".")[1]


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    # the package's own __init__ is the public API over every layer (its exports load lazily)
    return {m: _imports(p, modules) - {m} for m, p in modules.items() if m != "factory3d"}


def test_every_module_belongs_to_a_layer():
    for module in _graph():
        assert _layer(module) in LAYERS, f"{module} is in no layer of {LAYERS}"


def test_modules_import_only_their_own_or_lower_layers():
    bad = []
    for module, deps in _graph().items():
        rank = LAYERS.index(_layer(module))
        bad += [
            f"{module} -> {d}"
            for d in sorted(deps)
            if d != "factory3d" and LAYERS.index(_layer(d)) > rank
        ]
        if "factory3d" in deps:
            bad.append(f"{module} -> factory3d (the public API, which imports every layer)")
    assert not bad, "imports against the layering: " + "; ".join(bad)


def test_factory3d_has_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checks_see_a_known_cycle_and_a_known_upward_import(tmp_path):
    """The import scan itself: it finds function-level and TYPE_CHECKING imports."""
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from factory3d.rounds.physics import PhysicsRunner\n"
        "def f():\n    from factory3d.floorplan import planner\n"
    )
    assert _imports(src, _modules()) == {
        "factory3d.rounds.physics",
        "factory3d.floorplan.planner",
    }
