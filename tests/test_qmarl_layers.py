"""qmarl's folders are its layers, bottom to top: core (errors, io, metrics, runtime), quantum
(the simulator), models (codec, networks, schemes), config, run (env pool, episode loop,
evaluation, run directory), learn (trainer, estimators, teacher), serve, reproduce, cli. A
module imports only from its own layer or those below it, never in a circle (every import
counts: top-level, inside functions and under ``TYPE_CHECKING``)."""

from pathlib import Path

from layering import find_cycle, floors, graph

import qmarl

ROOT = Path(qmarl.__file__).resolve().parent
LAYERS = (
    "core",
    "quantum",
    "models",
    "config",
    "run",
    "learn",
    "serve",
    "vda5050",
    "reproduce",
    "cli",
)
CORE = {"qmarl.errors", "qmarl.io", "qmarl.metrics", "qmarl.runtime"}
TOP = {"qmarl.__main__"}  # `python -m qmarl`: the CLI
MAX_FLOORS = 9


def _layer(module: str) -> str:
    if module in CORE:
        return "core"
    if module in TOP:
        return "cli"
    return module.split(".")[1]


def _graph() -> dict[str, set[str]]:
    return graph(ROOT)


def test_every_qmarl_module_belongs_to_a_layer():
    for module in _graph():
        assert _layer(module) in LAYERS, f"{module} is in no layer of {LAYERS}"


def test_qmarl_modules_import_only_their_own_or_lower_layers():
    bad = []
    for module, deps in _graph().items():
        rank = LAYERS.index(_layer(module))
        bad += [
            f"{module} -> {d}" for d in sorted(deps - {"qmarl"}) if LAYERS.index(_layer(d)) > rank
        ]
    assert not bad, "imports against the layering: " + "; ".join(bad)


def test_qmarl_has_no_import_cycle_and_few_floors():
    g = _graph()
    cycle = find_cycle(g)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
    # the floors of the layers' own graph (a layer importing another stands above it)
    between = {_layer(m): set() for m in g}
    for m, deps in g.items():
        between[_layer(m)] |= {_layer(d) for d in deps - {"qmarl"}} - {_layer(m)}
    height = floors(between)
    assert max(height.values()) <= MAX_FLOORS, height


def test_the_floor_count_sees_a_chain():
    assert floors({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"c"}}) == {
        "a": 3,
        "b": 2,
        "c": 1,
        "d": 2,
    }
    assert find_cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]


def test_no_module_of_either_package_is_over_500_lines():
    import factory3d

    long = []
    for root in (ROOT, Path(factory3d.__file__).resolve().parent):
        for path in sorted(root.rglob("*.py")):
            n = len(path.read_text().splitlines())
            if n > 500:
                long.append(f"{path.relative_to(root.parent)}: {n}")
    assert not long, "modules over 500 lines (split them by what they hold): " + "; ".join(long)
