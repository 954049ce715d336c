"""The house: every import of every module, read with ast, against the layering of docs/architecture.md.

    core -> model -> world -> problems -> planning -> figures -> batch -> cli       (plan.py: core only)
    hw: core, model, plan only

An arrow may only point down this list (a layer imports itself and the layers before it). These
tests fail on a reintroduced upward import, an import cycle, or a function-level import that is
not an optional heavy dependency with a comment saying why (test_the_checker_sees_... proves the
checks can fail).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("planner", "hw")

LAYERS = {
    "planner.core": {"planner.core"},
    "planner.plan": {"planner.core"},
    "planner.model": {"planner.core", "planner.plan", "planner.model"},
    "planner.world": {"planner.core", "planner.model", "planner.world"},
    "planner.problems": {"planner.core", "planner.model", "planner.problems"},
    "planner.planning": {"planner.core", "planner.plan", "planner.model", "planner.world", "planner.problems",
                         "planner.planning"},
    "planner.figures": {"planner.core", "planner.plan", "planner.model", "planner.world", "planner.problems",
                        "planner.planning", "planner.figures"},
    "planner.batch": {"planner.core", "planner.plan", "planner.model", "planner.world", "planner.problems",
                      "planner.planning", "planner.figures", "planner.batch"},
    "planner.cli": {"planner.core", "planner.plan", "planner.model", "planner.world", "planner.problems",
                    "planner.planning", "planner.figures", "planner.batch", "planner.cli", "hw"},
    "planner": {"planner.core"},
    "hw": {"planner.core", "planner.model", "planner.plan", "hw"},
}
"""Layer -> the layers its modules may import."""

LAZY_ALLOWED = ("matplotlib", "planner.figures", "distributed", "dask", "ompl", "hw.emulator", "serial",
                "planner.world.mesh.vtk_io", "planner.world.mesh.label_map")
"""What may be imported inside a function, because it is heavy or optional and used on one path
only: plotting (only when figures are drawn), Dask (only with --scheduler), OMPL (the RRT-Connect
seed provider's queries, planner.planning.seeds.rrt_connect), the
emulator's threads and pty (only with --port sim), pyserial (only where a real port is opened,
hardware code imports pyserial where it is used), the VTK and label-map readers (VTK,
nibabel, pynrrd, scikit-image: only for those files)."""


@dataclass(frozen=True)
class Import:
    module: str
    """The importing module (dotted)."""
    target: str
    """The project module imported (dotted)."""
    line: int
    in_function: bool
    commented: bool
    """A comment on the import's line, or on a line of the block of imports it stands in, or on the
    line above that block (the why of a function-level import)."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, str]:
    """Dotted name -> source of every module in the project's packages."""
    return {module_name(f): f.read_text() for pkg in PACKAGES for f in sorted((ROOT / pkg).rglob("*.py"))}


def layer_of(module: str) -> str:
    """'planner.world' for planner.world.phantom, 'hw' for hw.bus, the package for anything else."""
    parts = module.split(".")
    if parts[0] != "planner" or len(parts) == 1:
        return parts[0]
    return f"planner.{parts[1]}"


def imports_of(module: str, source: str, known: set[str]) -> list[Import]:
    """Every import of a project module in ``source``, resolved to the module it names."""
    lines = source.splitlines()
    out = []

    def visit(node, in_function: bool):
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                for target in _targets(module, child, known):
                    out.append(Import(module, target, child.lineno, in_function, _commented(lines, child.lineno)))
            visit(child, inside)

    visit(ast.parse(source), False)
    return out


def _commented(lines: list[str], lineno: int) -> bool:
    """Whether the import at ``lineno`` (1-based), its block of consecutive imports, or the line
    just above the block carries a comment."""
    first = lineno
    while first > 1 and lines[first - 2].strip().startswith(("import ", "from ")):
        first -= 1
    block = lines[max(first - 2, 0):lineno]
    return any("#" in line for line in block)


def _targets(module: str, node, known: set[str]) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        pkg = module.split(".")[: -node.level]
        base = ".".join(pkg + ([node.module] if node.module else []))
    subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known]
    return subs or [base]


def _all_imports() -> list[Import]:
    mods = project_modules()
    return [imp for name, src in mods.items() for imp in imports_of(name, src, set(mods))]


def layer_violations(imports: list[Import]) -> list[str]:
    out = []
    for imp in imports:
        top = imp.target.split(".")[0]
        if top not in PACKAGES:
            continue
        allowed = LAYERS[layer_of(imp.module)]
        if layer_of(imp.target) not in allowed and imp.target not in allowed:
            out.append(f"{imp.module}:{imp.line} imports {imp.target} ({layer_of(imp.module)} may import "
                       f"{', '.join(sorted(allowed))})")
    return out


def cycles(imports: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one project module (Tarjan)."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        if imp.target.split(".")[0] in PACKAGES and imp.target != imp.module:
            graph.setdefault(imp.module, set()).add(imp.target)
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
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
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return comps


def lazy_violations(imports: list[Import]) -> list[str]:
    return [f"{imp.module}:{imp.line} imports {imp.target} inside a function"
            + ("" if imp.target.startswith(LAZY_ALLOWED) else " (not an optional heavy dependency)")
            + ("" if imp.commented else " without a comment saying why")
            for imp in imports if imp.in_function and not (imp.target.startswith(LAZY_ALLOWED) and imp.commented)]


# ---- the house as it is -------------------------------------------------------------------------


def test_every_import_points_down_the_layers():
    assert layer_violations(_all_imports()) == []


@pytest.mark.parametrize("layer, forbidden", [
    ("planner.model", ("planner.world", "planner.problems", "planner.planning", "planner.batch")),
    ("planner.problems", ("planner.world",)),
    ("hw", ("planner.world", "planner.problems", "planner.planning")),
])
def test_the_never_arrows_of_the_issue(layer, forbidden):
    bad = [f"{i.module}:{i.line} -> {i.target}" for i in _all_imports()
           if layer_of(i.module) == layer and i.target.startswith(forbidden)]
    assert bad == []


def test_seed_providers_sit_in_planning_and_only_planning_and_above_use_them():
    """planner.planning.seeds is planning's: it may use problems, world, model and core (OMPL only
    lazily); the problems it seeds never import it."""
    imports = _all_imports()
    seeds = [i for i in imports if i.module.startswith("planner.planning.seeds")]
    assert seeds and all(layer_of(i.module) == "planner.planning" for i in seeds)
    users = {layer_of(i.module) for i in imports if i.target.startswith("planner.planning.seeds")}
    assert users <= {"planner.planning", "planner.figures", "planner.batch", "planner.cli"}, users


def test_nothing_imports_the_cli_and_plan_py_imports_only_core():
    imports = _all_imports()
    assert [i for i in imports if i.target.startswith("planner.cli") and not i.module.startswith("planner.cli")] == []
    plan_targets = {i.target for i in imports if i.module == "planner.plan" and i.target.split(".")[0] in PACKAGES}
    assert all(t.startswith("planner.core") for t in plan_targets), plan_targets


def test_no_import_cycle():
    assert cycles(_all_imports()) == []


def test_function_level_imports_are_only_optional_heavy_dependencies_with_a_reason():
    assert lazy_violations(_all_imports()) == []


def test_no_parameter_or_local_shadows_a_package():
    bad = []
    for name, src in project_modules().items():
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.arg) and node.arg in PACKAGES:
                bad.append(f"{name}:{node.lineno} parameter {node.arg}")
            if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store) and node.id in PACKAGES:
                bad.append(f"{name}:{node.lineno} local {node.id}")
    assert bad == []


# ---- the checks can fail ------------------------------------------------------------------------


def test_the_checker_sees_an_upward_import_a_cycle_and_a_silent_lazy_import():
    known = set(project_modules())
    fake = {
        "planner.model.fake": "from planner.world.phantom import load_phantom\n",
        "planner.world.a": "import planner.world.b\n",
        "planner.world.b": "from planner.world import a\n\ndef f():\n    import numpy\n    from planner.world import c\n",
    }
    known |= set(fake) | {"planner.world.c"}
    imports = [imp for name, src in fake.items() for imp in imports_of(name, src, known)]
    assert layer_violations(imports) == ["planner.model.fake:1 imports planner.world.phantom (planner.model may "
                                         "import planner.core, planner.model, planner.plan)"]
    assert cycles(imports) == [["planner.world.a", "planner.world.b"]]
    assert lazy_violations(imports) == [
        "planner.world.b:4 imports numpy inside a function (not an optional heavy dependency) without a comment "
        "saying why",
        "planner.world.b:5 imports planner.world.c inside a function (not an optional heavy dependency) without a "
        "comment saying why"]


# ---- the rooms of planner/world -----------------------------------------------------------------

WORLD_ROOMS = {
    "geometry": set(),
    "mesh": {"geometry"},
    "airway": {"geometry"},
    "clearance": {"geometry"},
    "generator": {"geometry", "mesh", "airway"},
}
"""Room of planner/world -> the other rooms it may import. The data flow of a phantom load is
mesh (read, units, repair, entry) -> airway (skeleton to named tree) -> clearance (FCL, SDF,
certification), composed by ``planner.world.phantom``; the three are siblings that meet only in
``geometry`` (what both a mesh stage and the tree need: the ``Wall``, voxels, skeleton, caps), so
each can be read, tested and replaced alone and none sees the others' types. The generator writes
phantom files: it draws a tree named by the airway room's tables and writes the mesh room's
sidecar, and never needs clearance. No room imports the composing top-level modules (``phantom``,
``targets``)."""


def world_room_of(module: str) -> str | None:
    """'mesh' for planner.world.mesh.entry, '' for planner.world.phantom, None outside planner.world."""
    parts = module.split(".")
    if parts[:2] != ["planner", "world"]:
        return None
    return parts[2] if len(parts) > 3 and parts[2] in WORLD_ROOMS else ""


def world_room_violations(imports: list[Import]) -> list[str]:
    out = []
    for imp in imports:
        room, target = world_room_of(imp.module), world_room_of(imp.target)
        if not room or target is None or target == room or imp.target == "planner.world":
            continue
        if target not in WORLD_ROOMS[room]:
            out.append(f"{imp.module}:{imp.line} imports {imp.target} (world/{room} may import "
                       f"{', '.join(sorted(WORLD_ROOMS[room])) or 'no other room'})")
    return out


def test_every_world_room_imports_only_the_rooms_below_it():
    """mesh, airway and clearance meet only in geometry; the generator never needs clearance (see
    WORLD_ROOMS for why)."""
    assert world_room_violations(_all_imports()) == []


def test_the_world_room_checker_sees_an_upward_import():
    known = set(project_modules())
    fake = {
        "planner.world.mesh.fake": "from planner.world.airway.tree import AirwayTree\n",
        "planner.world.clearance.fake": "from planner.world.phantom import load_phantom\n",
        "planner.world.geometry.fake": "import planner.world.mesh.units\n",
        "planner.world.generator.fake": "from planner.world.airway.name_tables import CHILD_NAMES\n",
    }
    imports = [imp for name, src in fake.items() for imp in imports_of(name, src, known | set(fake))]
    assert world_room_violations(imports) == [
        "planner.world.mesh.fake:1 imports planner.world.airway.tree (world/mesh may import geometry)",
        "planner.world.clearance.fake:1 imports planner.world.phantom (world/clearance may import geometry)",
        "planner.world.geometry.fake:1 imports planner.world.mesh.units (world/geometry may import no other room)",
    ]


# ---- hw in rooms ------------------------------------------------------------------------------
# The rooms of hw/ follow the data: the wire (bus: packets, transport, servo facts) carries what
# the rig's parts (rig) say; a run (run) drives the rig's parts over the bus; calibration drives
# the same parts with the same bring-up as a run to fit the rig. The emulator stands in for the
# hardware below the bus: it speaks the wire and knows what it emulates (the servo facts, the espin
# board's table in rig.hv) but never a rig file, a plan or a run. A run starts it only for
# --port sim (imported lazily there), so nothing of a run depends on it. errors is shared by all.

HW_ROOMS = {
    "hw": set(),
    "hw.errors": set(),
    "hw.firmware": set(),
    "hw.bus": {"hw.errors"},
    "hw.rig": {"hw.errors", "hw.bus"},
    "hw.emulator": {"hw.errors", "hw.bus", "hw.rig.hv"},
    "hw.run": {"hw.errors", "hw.bus", "hw.rig", "hw.emulator"},
    "hw.calibration": {"hw.errors", "hw.bus", "hw.rig", "hw.run"},
}
"""hw room -> the hw rooms (or single modules) its modules may import."""

HW_LAZY_ONLY = {"hw.run": {"hw.emulator"}}
"""Rooms a room may import only inside a function (the --port sim path)."""


def hw_room_of(module: str) -> str:
    """'hw.run' for hw.run.executor, 'hw.errors' for hw.errors, 'hw' for the package itself."""
    parts = module.split(".")
    return ".".join(parts[:2])


def hw_room_violations(imports: list[Import]) -> list[str]:
    out = []
    for imp in imports:
        if not (imp.module.startswith("hw.") and imp.target.startswith("hw.")):
            continue
        src, dst = hw_room_of(imp.module), hw_room_of(imp.target)
        if src == dst:
            continue
        allowed = HW_ROOMS[src]
        if dst not in allowed and not any(imp.target == a or imp.target.startswith(a + ".") for a in allowed):
            out.append(f"{imp.module}:{imp.line} imports {imp.target} ({src} may import {', '.join(sorted(allowed))})")
        elif dst in HW_LAZY_ONLY.get(src, ()) and not imp.in_function:
            out.append(f"{imp.module}:{imp.line} imports {imp.target} at module level ({src} starts it only lazily)")
    return out


def test_hw_rooms_import_only_down_the_data_flow():
    assert hw_room_violations(_all_imports()) == []


def test_every_hw_module_is_in_a_room():
    rooms = {hw_room_of(m) for m in project_modules() if m == "hw" or m.startswith("hw.")}
    assert rooms <= set(HW_ROOMS), rooms - set(HW_ROOMS)


@pytest.mark.parametrize("room, forbidden", [
    ("hw.bus", ("hw.rig", "hw.run", "hw.emulator", "hw.calibration")),
    ("hw.rig", ("hw.run", "hw.emulator", "hw.calibration")),
    ("hw.emulator", ("hw.run", "hw.calibration", "hw.rig.rig", "hw.rig.stage", "hw.rig.axes", "hw.rig.jet_switch")),
    ("hw.run", ("hw.calibration",)),
])
def test_the_never_arrows_of_hw(room, forbidden):
    bad = [f"{i.module}:{i.line} -> {i.target}" for i in _all_imports()
           if hw_room_of(i.module) == room and i.target.startswith(forbidden)]
    assert bad == []


def test_the_hw_room_checker_sees_an_upward_import_and_an_eager_emulator():
    known = set(project_modules())
    fake = {
        "hw.bus.fake": "from hw.run.executor import Executor\n",
        "hw.emulator.fake": "from hw.run.setpoints import Setpoints\nfrom hw.rig.hv import HvConfig\n",
        "hw.run.fake": "from hw.emulator.emulator import Emulator\n\ndef f():\n    from hw.emulator import sim\n",
    }
    known |= set(fake)
    imports = [imp for name, src in fake.items() for imp in imports_of(name, src, known)]
    assert hw_room_violations(imports) == [
        "hw.bus.fake:1 imports hw.run.executor (hw.bus may import hw.errors)",
        "hw.emulator.fake:1 imports hw.run.setpoints (hw.emulator may import hw.bus, hw.errors, hw.rig.hv)",
        "hw.run.fake:1 imports hw.emulator.emulator at module level (hw.run starts it only lazily)"]
