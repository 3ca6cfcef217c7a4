"""The package's rooms import one way: config/schema → sim → data → models → policy → training →
evaluation/export → pipeline → the CLIs, with `runtime` standing apart (it imports no other room), and no room
reaches into another's private (`_name`) names. Checked statically on the source (every import statement,
function-level ones too), so a violation is named with its file and line before anything runs."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

PACKAGE = "unitac_jax"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE
# Rank of each room: a room may import its own and lower-ranked rooms only. Equal ranks do not import each
# other. The foundation modules are importable from everywhere.
RANKS = {
    "_xla": 0,
    "config": 0,
    "schema": 0,
    "cli": 0,
    "sim": 1,
    "data": 2,
    "models": 3,
    "policy": 4,
    "training": 5,
    "evaluation": 6,
    "export": 6,
    "pipeline": 7,
    "train": 8,
    "synth": 8,
    "study": 8,  # the CLIs
}
APART = {"runtime"}  # imports nothing of the other rooms (and no room but the CLIs imports it)
FOUNDATION = {"_xla", "config", "schema", "cli"}  # cli: every entry point's one-line errors, standard library only
# The runtime's optional bridges to the training side: `unitac_jax.runtime` does not import them, and they load
# the rooms named here only when used (the dataset's own MCAP writer for session logs, the MJX scene for the
# simulated robot), so the runtime on the robot holds jax and numpy only.
RUNTIME_BRIDGES = {"unitac_jax.runtime.mcap_log": {"data"}, "unitac_jax.runtime.sim_robot": {"data", "sim"}}
# (importer, private name) pairs still allowed.
PRIVATE_EXCEPTIONS: set[tuple[str, str]] = set()


def _room(module: str) -> str | None:
    """The room of a dotted module name inside the package (None outside it, "" for the package itself)."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    return parts[1] if len(parts) > 1 else ""


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, importer: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def import_edges():
    """[(importer module, its room, imported module, imported room, line, names)] of every import of the
    package's own modules, and {(file, alias): imported module} for the attribute check."""
    edges, aliases = [], {}
    for path in sorted(ROOT.rglob("*.py")):
        importer = _module_name(path)
        room = _room(importer)
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if _room(a.name) is not None:
                        edges.append((importer, room, a.name, _room(a.name), node.lineno, ()))
                        if a.asname:
                            aliases[(path, a.asname)] = a.name
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(node, importer, path.name == "__init__.py")
                if _room(target) is None:
                    continue
                for a in node.names:  # `from unitac_jax.data import synth`: the edge goes to the submodule
                    sub = f"{target}.{a.name}"
                    mod = sub if _is_module(sub) else target
                    edges.append((importer, room, mod, _room(mod), node.lineno, () if mod == sub else (a.name,)))
                    if mod == sub:
                        aliases[(path, a.asname or a.name)] = sub
        for node in ast.walk(tree):  # `alias._private` on a module of another room
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and (path, node.value.id) in aliases
            ):
                mod = aliases[(path, node.value.id)]
                edges.append((importer, room, mod, _room(mod), node.lineno, (node.attr,)))
    return edges


EDGES = import_edges()


def room_graph() -> dict[str, set[str]]:
    """{room: the other rooms it imports}."""
    graph: dict[str, set[str]] = {}
    for _, room, _, target, _, _ in EDGES:
        if room and target and target != room:
            graph.setdefault(room, set()).add(target)
    return graph


def test_the_check_sees_the_package():
    graph = room_graph()
    assert {"sim", "data", "models", "policy", "training", "evaluation", "export", "pipeline"} <= set(graph)
    assert "policy" in graph["evaluation"] and "training" in graph["pipeline"]
    unknown = {r for r in graph if r not in RANKS and r not in APART}
    assert not unknown, f"rooms without a place in the order (add them to RANKS): {sorted(unknown)}"


def _violations(edges) -> list[str]:
    out = []
    for importer, room, module, target, line, _ in edges:
        if not room or not target or room == target or target in FOUNDATION:
            continue
        if room in APART or target in APART:
            if target in APART and room in ("train", "synth") or target in RUNTIME_BRIDGES.get(importer, ()):
                continue
            out.append(f"{importer}:{line} imports {module} ({room} and {target}: runtime stands apart)")
        elif RANKS[target] >= RANKS[room]:
            out.append(f"{importer}:{line} imports {module} ({room} may not import {target})")
    return out


def _private_crossings(edges) -> list[str]:
    return [
        f"{importer}:{line} uses {module}.{name}"
        for importer, room, module, target, line, names in edges
        for name in names
        if name.startswith("_")
        and not name.startswith("__")
        and room != target
        and target not in ("", "_xla")
        and (importer, f"{module}.{name}") not in PRIVATE_EXCEPTIONS
    ]


def test_rooms_import_only_downward():
    assert _violations(EDGES) == []


@pytest.mark.parametrize(
    "room,forbidden",
    [
        ("training", {"evaluation", "export", "pipeline"}),
        ("evaluation", {"training", "pipeline"}),
        ("export", {"training", "pipeline"}),
    ],
)
def test_the_named_rooms_keep_out_of_each_other(room, forbidden):
    assert not room_graph().get(room, set()) & forbidden


def test_only_the_clis_import_the_pipeline():
    importers = {room for room, targets in room_graph().items() if "pipeline" in targets}
    assert importers <= {"train", "synth", "study"}


def test_no_private_names_cross_rooms():
    assert _private_crossings(EDGES) == []


def test_a_violation_is_caught():
    """The rules bite: an upward import and a private name reached across rooms are both reported."""
    upward = ("unitac_jax.data.x", "data", "unitac_jax.training.steps", "training", 1, ())
    private = ("unitac_jax.evaluation.y", "evaluation", "unitac_jax.data.synth", "data", 2, ("_hidden",))
    assert _violations([upward]) == [
        "unitac_jax.data.x:1 imports unitac_jax.training.steps (data may not import training)"
    ]
    assert _private_crossings([private]) == ["unitac_jax.evaluation.y:2 uses unitac_jax.data.synth._hidden"]
    assert _violations([private]) == [] and _private_crossings([upward]) == []
