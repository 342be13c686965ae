"""The library's layers import downwards only, with no import circle, and no module outgrows one sitting."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "poclab"
# Lower numbers sit lower; a module may import its own layer or any lower one.
LAYERS = {"errors": 0, "atomic": 0, "mapped_cache": 0, "geometry": 1, "data": 2, "models": 3, "train": 4,
          "complete": 4, "evaluate": 4, "bench": 4, "experiments": 5, "widgets": 6, "cli": 6, "grading": 6,
          "__main__": 7, "__init__": 7}


def modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


def imports(path: Path) -> set[str]:
    """The poclab modules ``path`` imports anywhere (inside functions too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names if alias.name.startswith("poclab")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("poclab"):
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS[parts[1]] if len(parts) > 1 else 0  # ``poclab`` itself holds the version and the error types


def test_imports_go_downwards_only():
    known = modules()
    upward = []
    for name, path in known.items():
        for target in imports(path):
            if target in known and layer(target) > layer(name) and known[name].name != "__init__.py":
                upward.append(f"{name} -> {target}")
    assert upward == []


def test_no_import_circle_between_modules():
    known = modules()
    graph = defaultdict(set)
    for name, path in known.items():
        if path.name == "__init__.py":
            continue  # package front doors re-export; a circle through them is no circle of the code
        graph[name] = {t for t in imports(path) if t in known and known[t].name != "__init__.py"}
    state: dict[str, int] = {}
    circle: list[str] = []

    def visit(node: str, trail: list[str]) -> bool:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circle.extend(trail[trail.index(nxt):] + [node, nxt] if nxt in trail else [node, nxt])
                return True
            if state.get(nxt) is None and visit(nxt, [*trail, node]):
                return True
        state[node] = 2
        return False

    assert not any(visit(n, []) for n in sorted(graph) if state.get(n) is None), " -> ".join(circle)


def test_no_module_over_400_lines_and_no_folder_over_12_modules():
    long = [str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py") if len(p.read_text().splitlines()) > 400]
    assert long == []
    crowded = [str(d.relative_to(PACKAGE)) for d in PACKAGE.rglob("*") if d.is_dir()
               and len([p for p in d.glob("*.py") if p.name not in ("__init__.py", "__main__.py")]) > 12]
    assert crowded == []
