"""The package's shape (docs/architecture.md): imports point only down, with no circle, and no
module reaches another's private names.

Layers of ``osil.stacking``, lowest first: ``world`` (the environment, the scripted
demonstrator, rendering), then the family's ``config`` and ``methods``, then ``data``
(datasets, splits, held-out and relabelled demonstrations), ``learning`` (network, policy,
evaluation, DAgger, training, runs), ``reports`` (tables, plots, workload, the studies) and
``watch`` (a shipped policy on a layout of the user's choice, on top of them all).
A module may import its own layer and the layers below. The shared modules (``osil.config``,
``osil.io``, ``osil.provenance``, ...) import no family; the command line (``osil.cli``), the
top of everything, dispatches to the families.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import osil

ROOT = Path(osil.__file__).parent
STACKING_LAYERS = {"world": 0, "config": 1, "methods": 1, "data": 2, "learning": 3,
                   "reports": 4, "watch": 5}
ENTRY_POINTS = ("osil.cli",)  # above every family: may import any
FAMILIES = ("osil.stacking", "osil.particle")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def resolve(imported: str, modules) -> str:
    """The osil module an import names (``from a.b import c``: ``a.b.c`` if that is a module,
    else ``a.b``)."""
    return imported if imported in modules else imported.rpartition(".")[0]


def imports_of(source: str, modules) -> list[tuple[str, set[str], int]]:
    """``(module, names taken from it, line)`` for every osil import anywhere in ``source``
    (function bodies too)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(a.name, set(), node.lineno) for a in node.names if a.name.startswith("osil")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] == "osil":
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if full in modules:
                    out.append((full, set(), node.lineno))
                else:
                    out.append((node.module, {a.name}, node.lineno))
    return out


def layer(module: str) -> int | None:
    """The stacking layer of ``module`` (None outside ``osil.stacking``'s wings)."""
    parts = module.split(".")
    if parts[:2] != ["osil", "stacking"] or len(parts) < 3:
        return None
    return STACKING_LAYERS.get(parts[2])


def upward_imports(modules: dict[str, str]) -> list[str]:
    """Every import (of ``{module: source}``) that climbs: a stacking wing importing a wing
    above it, or a shared module importing a family."""
    out = []
    for mod, source in modules.items():
        for imported, _, line in imports_of(source, modules):
            target = resolve(imported, modules)
            own, theirs = layer(mod), layer(target)
            if own is not None and theirs is not None and theirs > own:
                out.append(f"{mod}:{line} imports {target} (a layer above)")
            shared = not mod.startswith(FAMILIES) and mod not in ENTRY_POINTS
            if shared and target.startswith(FAMILIES):
                out.append(f"{mod}:{line} imports the family module {target}")
            if mod.startswith("osil.stacking") and target.startswith("osil.particle") \
                    or mod.startswith("osil.particle") and target.startswith("osil.stacking"):
                out.append(f"{mod}:{line} imports the other family's {target}")
    return out


def import_circles(modules: dict[str, str]) -> list[list[str]]:
    """The import circles among ``modules`` (each as the path that closes it)."""
    graph = {m: sorted({resolve(i, modules) for i, _, _ in imports_of(s, modules)} - {m})
             for m, s in modules.items()}
    circles, state = [], {}

    def visit(m, path):
        state[m] = "open"
        for n in graph.get(m, ()):
            if n == "osil" or n not in graph:
                continue
            if state.get(n) == "open":
                circles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [m])
    return circles


def private_uses(modules: dict[str, str]) -> list[str]:
    """Every use of another osil module's private name: ``from m import _x`` or ``alias._x``
    where ``alias`` is an imported osil module."""
    out = []
    for mod, source in modules.items():
        tree = ast.parse(source)
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                    and node.module.startswith("osil"):
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    if full in modules:
                        aliases[a.asname or a.name] = full
                    elif a.name.startswith("_") and not a.name.startswith("__"):
                        out.append(f"{mod}:{node.lineno} imports {node.module}.{a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("osil") and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in aliases and node.attr.startswith("_") \
                    and not node.attr.startswith("__") and aliases[node.value.id] != mod:
                out.append(f"{mod}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    return out


@pytest.fixture(scope="module")
def sources() -> dict[str, str]:
    return {m: p.read_text() for m, p in all_modules().items()}


def test_no_module_imports_a_layer_above_it(sources):
    assert upward_imports(sources) == []


def test_no_import_circle(sources):
    assert import_circles(sources) == []


def test_no_module_uses_another_modules_private_names(sources):
    assert private_uses(sources) == []


def test_every_stacking_module_is_in_a_wing():
    loose = [m for m in all_modules() if m.startswith("osil.stacking.")
             and m.count(".") == 2 and m.split(".")[2] not in STACKING_LAYERS]
    assert loose == []


# The checks themselves catch what they are for (a check that cannot fail proves nothing).

def _with(sources, module, line):
    return {**sources, module: sources[module] + f"\n{line}\n"}


def test_the_checks_catch_an_upward_import_a_circle_and_a_private_name(sources):
    bad = _with(sources, "osil.stacking.world.task",
                "from osil.stacking.learning import network")
    assert any("osil.stacking.learning.network" in e for e in upward_imports(bad))
    bad = _with(sources, "osil.io", "from osil.stacking.world import task")
    assert any("family module" in e for e in upward_imports(bad))
    bad = _with(sources, "osil.stats", "import osil.significance")
    bad = _with(bad, "osil.significance", "import osil.stats")
    assert import_circles(bad)
    bad = _with(sources, "osil.stacking.reports.tables",
                "from osil.stacking.learning import runs\nruns._keyed_fields")
    assert any("runs._keyed_fields" in e for e in private_uses(bad))
    bad = _with(sources, "osil.stacking.reports.tables",
                "from osil.stacking.learning.runs import _keyed_fields")
    assert private_uses(bad)
