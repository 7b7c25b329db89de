"""``python -m panoptes.tools.imports``: the import graph between the rooms of panoptes and panoptes_hw.

A room is a sub-package (``data``, ``policy``, ...) or a top-level module (``config``, ``catalogue``);
the hardware package's rooms are named with their package (``panoptes_hw.cameras``).
The source is parsed, not imported, so the command runs without torch or MuJoCo and sees imports inside
functions too (marked *lazy*: they still bind the rooms together, they only defer the cost).

``LAYERS`` is the intended order of the house, bottom first; an import from a room into a room of a
higher layer is *upward* and is flagged, as is every cycle between rooms (and between the sub-packages
and modules one level into a room, such as ``sim.tasks`` and ``sim.experts``). Rooms in one layer may import
each other as long as no cycle forms. ``HW_ROOMS`` places each room of ``panoptes_hw`` in one of those
layers: it imports the panoptes types it needs and nothing of ours above them. panoptes itself never
imports ``panoptes_hw``. Exit status 1 when something is flagged (``--no-fail``: always 0).
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "panoptes"
HW_PACKAGE = "panoptes_hw"  # hardware_drivers/: drivers that import panoptes, never imported by it
PACKAGES = (PACKAGE, HW_PACKAGE)

# Bottom first. A room not listed here is reported as unplaced (add it where it belongs).
LAYERS: tuple[tuple[str, ...], ...] = (
    (
        "__version__",
        "errors",
        "signals",
        "threads",
        "progress",
        "processes",
        "procfs",
        "cpu",
        "interfaces",
        "keys",
        "locks",
        "guard",  # run_guarded: what a failed command shows, for the CLI and the lab's entry points alike
    ),
    ("registry", "catalogue", "config", "tools"),
    ("robot", "observations"),
    ("data",),
    ("encoders", "pose"),  # not a key: room names
    ("policy",),
    ("runtime",),
    ("viz",),
    ("training",),
    ("serve",),  # the policy server (training: checkpoints) and its client, which sim.evaluate uses
    ("sim",),
    ("interop", "report", "gym"),
    # The lab wing: the pipelines (demo, ablations, their shared stages and the matrix engines) and the
    # measurements (bench, the video tools). Nothing of the library imports it. It sits below the CLI,
    # not above: ``panoptes bench`` dispatches into it, and it imports nothing of the CLI (its entry
    # points take run_guarded from guard), so lab -> cli would be flagged upward and cli -> lab is not.
    ("lab",),
    ("cli",),
)

# Each room of panoptes_hw -> the panoptes room whose layer it sits in (it may import that layer and
# the ones below it, of either package, as long as no cycle forms).
HW_ROOMS: dict[str, str] = {
    "deps": "errors",  # which extra to install
    "clock": "errors",
    "interrupts": "signals",
    "cameras": "registry",  # capture processes, shared memory, the camera-source registry
    "dynamixel": "robot",  # the robot's joint names and limits
    "emulator": "robot",
    "config": "robot",
    "robot": "robot",
    "episodes": "data",  # recorded episodes are panoptes shards
    "teleop": "data",
    "terminal": "data",
    "rollout": "runtime",  # a policy rollout on the real robot
    "twin": "sim",  # the simulated task behind the hardware interfaces
    "bench": "lab",  # measurements of the bus and the cameras
    "cli": "cli",  # `panoptes hw ...`, sharing the serve command's arguments
}


@dataclass(frozen=True)
class Edge:
    source: str  # module, e.g. panoptes.data.features
    target: str  # module imported
    lazy: bool  # inside a function or a class body, not at module level

    @property
    def rooms(self) -> tuple[str, str]:
        return room_of(self.source), room_of(self.target)


def unit_of(module: str) -> str:
    """A room's sub-package or module one level down (``sim.tasks``, ``data.features``): the grain of the
    second cycle check, which catches pairs such as tasks <-> experts inside one room."""
    parts = module.split(".")
    unit = ".".join(parts[1:3]) or module
    return f"{HW_PACKAGE}.{unit}" if parts[0] == HW_PACKAGE and len(parts) > 1 else unit


def room_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] == HW_PACKAGE:
        return f"{HW_PACKAGE}.{parts[1]}" if len(parts) > 1 else HW_PACKAGE
    return parts[1] if len(parts) > 1 else parts[0]


def ours(module: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in PACKAGES)


def module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def resolve_relative(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(path: Path, root: Path) -> list[Edge]:
    module = module_name(path, root)
    tree = ast.parse(path.read_text(), filename=str(path))
    edges: list[Edge] = []

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Lambda)
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = resolve_relative(module, path.name == "__init__.py", child) if child.level else child.module
                # ``from panoptes import catalogue`` imports the room ``catalogue``, not the package
                targets = [f"{base}.{a.name}" for a in child.names] if base in PACKAGES else [base or ""]
            elif is_dynamic_import(child):  # importlib.import_module("panoptes..."): a lazy import all the same
                targets = [child.args[0].value]
                inner = True
            for target in targets:
                if ours(target):
                    edges.append(Edge(module, target, lazy))
            visit(child, inner)

    visit(tree, False)
    return edges


def is_dynamic_import(node: ast.AST) -> bool:
    if not isinstance(node, ast.Call) or not node.args or not isinstance(node.args[0], ast.Constant):
        return False
    f = node.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
    return name == "import_module" and isinstance(node.args[0].value, str)


def collect(root: Path) -> list[Edge]:
    return [e for path in sorted(root.rglob("*.py")) for e in imports_of(path, root)]


def layer_index() -> dict[str, int]:
    index = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}
    return index | {f"{HW_PACKAGE}.{room}": index[beside] for room, beside in HW_ROOMS.items()}


def default_roots() -> list[Path]:
    """The panoptes package and, where it is found (a checkout, or installed), panoptes_hw."""
    roots = [Path(__file__).resolve().parents[1]]
    spec = importlib.util.find_spec(HW_PACKAGE)  # finds the package without importing it
    if spec is not None and spec.origin:
        roots.append(Path(spec.origin).parent)
    return roots


def room_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one room (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def analyse(*roots: Path) -> dict:
    """The report over the packages at ``roots`` (each a package folder: panoptes, panoptes_hw)."""
    every = [e for root in roots for e in collect(root)]
    edges = [e for e in every if e.rooms[0] != e.rooms[1] and e.rooms[0] not in PACKAGES]
    layers = layer_index()
    graph: dict[str, set[str]] = defaultdict(set)
    counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])  # (module-level, lazy)
    upward: list[Edge] = []
    for e in edges:
        a, b = e.rooms
        graph[a].add(b)
        counts[(a, b)][int(e.lazy)] += 1
        if a in layers and b in layers and layers[b] > layers[a]:
            upward.append(e)
    rooms = sorted({r for e in edges for r in e.rooms})
    units: dict[str, set[str]] = defaultdict(set)
    for e in every:
        a, b = unit_of(e.source), unit_of(e.target)
        if a != b and not b.startswith(a + ".") and not a.startswith(b + "."):
            units[a].add(b)
    return {
        "edges": {f"{a} -> {b}": {"module_level": c[0], "lazy": c[1]} for (a, b), c in sorted(counts.items())},
        "upward": [f"{e.source} -> {e.target}{' (lazy)' if e.lazy else ''}" for e in upward],
        "core_imports_hw": [  # the library never imports the drivers
            f"{e.source} -> {e.target}{' (lazy)' if e.lazy else ''}"
            for e in every
            if room_of(e.source).split(".")[0] != HW_PACKAGE and e.target.split(".")[0] == HW_PACKAGE
        ],
        "cycles": room_cycles(graph),
        "module_cycles": room_cycles(units),
        "unplaced": [r for r in rooms if r not in layers],
        "layers": [list(rooms) for rooms in LAYERS],
        "hw_rooms": {f"{HW_PACKAGE}.{room}": beside for room, beside in HW_ROOMS.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m panoptes.tools.imports", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--root",
        type=Path,
        action="append",
        help="a package folder to analyse (repeat it; default: panoptes and, where found, panoptes_hw)",
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument("--no-fail", action="store_true", help="exit 0 even when something is flagged")
    args = parser.parse_args(argv)
    report = analyse(*(args.root or default_roots()))
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print("layers, bottom first: " + " | ".join(", ".join(r) for r in report["layers"]))
        print(
            "panoptes_hw rooms, each in the layer of: " + ", ".join(f"{r} ({b})" for r, b in report["hw_rooms"].items())
        )
        print("room -> room: module-level imports (+ lazy ones inside functions)")
        for edge, c in report["edges"].items():
            print(f"  {edge}: {c['module_level']}" + (f" (+{c['lazy']} lazy)" if c["lazy"] else ""))
        for key, title in (
            ("upward", "upward imports"),
            ("core_imports_hw", "panoptes imports of panoptes_hw"),
            ("cycles", "cycles between rooms"),
            ("module_cycles", "cycles one level into the rooms (e.g. sim.tasks <-> sim.experts)"),
            ("unplaced", "unplaced rooms"),
        ):
            items = report[key]
            print(f"{title}: {len(items)}")
            for item in items:
                print("  " + (" <-> ".join(item) if isinstance(item, list) else item))
    flagged = any(report[k] for k in ("upward", "core_imports_hw", "cycles", "module_cycles", "unplaced"))
    return 0 if args.no_fail or not flagged else 1


if __name__ == "__main__":
    sys.exit(main())
