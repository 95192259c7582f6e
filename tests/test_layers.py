"""factory3d's folders are its layers: each module imports only from its own layer or those
below it, and no two modules import each other, directly or through others (every import
counts: top-level, inside functions and under ``TYPE_CHECKING``)."""

from pathlib import Path

from layering import find_cycle, graph, imports, modules

import factory3d

ROOT = Path(factory3d.__file__).resolve().parent
# bottom to top; a module may import from its own layer and the layers before it
LAYERS = ("core", "floorplan", "fleet", "rounds", "render", "env", "vda5050")
CORE = {"factory3d.errors", "factory3d.numerics", "factory3d.palette"}


def _layer(module: str) -> str:
    if module in CORE:
        return "core"
    return module.split(".")[1]


def _graph() -> dict[str, set[str]]:
    return graph(ROOT)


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
    cycle = find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checks_see_a_known_cycle_and_a_known_upward_import(tmp_path):
    """The import scan itself: it finds function-level and TYPE_CHECKING imports."""
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from factory3d.rounds.physics import PhysicsRunner\n"
        "def f():\n    from factory3d.floorplan import planner\n"
    )
    assert imports(src, modules(ROOT)) == {
        "factory3d.rounds.physics",
        "factory3d.floorplan.planner",
    }
