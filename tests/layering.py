"""The import graph of a package, for the layering tests of factory3d and qmarl: every import
counts (top-level, inside functions and under ``TYPE_CHECKING``)."""

from __future__ import annotations

import ast
from pathlib import Path


def modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package folder ``root``."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = f.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def imports(path: Path, known: dict[str, Path]) -> set[str]:
    """The modules of ``known`` a file imports (a ``from x import y`` of a submodule y counts
    as importing x.y)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [
                f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module
                for a in node.names
            ]
        else:
            continue
        found |= {n for n in names if n in known}
    return found


def graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports; the package's own ``__init__`` (its public
    API over every layer) is left out."""
    known = modules(root)
    return {m: imports(p, known) - {m} for m, p in known.items() if m != root.name}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """An import cycle of ``g`` as a path ``a -> ... -> a``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for d in sorted(g.get(m, ())):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        state[m] = 2
        path.pop()
        return None

    for m in sorted(g):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


def floors(g: dict[str, set[str]]) -> dict[str, int]:
    """Each module's floor: 1 for a module that imports none of the package, else one above
    the highest floor it imports (``g`` must have no cycle)."""
    out: dict[str, int] = {}

    def floor(m: str) -> int:
        if m not in out:
            out[m] = 1 + max((floor(d) for d in g.get(m, ()) if d in g), default=0)
        return out[m]

    for m in g:
        floor(m)
    return out
