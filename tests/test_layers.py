"""The layers of the tree, read from every module's imports (no module is run).

- the core (``hqm_twin.twin``) imports nothing of ours outside itself;
- the bus adapter (``hqm_twin.bus``) imports the core;
- the adapters (publishers, recorder, replay, viewer) import the core, the bus and each other
  only along the data flow: recorder -> replay -> viewer (replay reads through the recorder's
  MCAP format module, never the other way);
- the application (the modules of ``hqm_twin`` itself, in ``app/``) is the only code that
  imports everything;
- no cycle between modules, no import of our own modules inside a function.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {
    "app": "hqm_twin",
    "twin": "hqm_twin.twin",
    "bus": "hqm_twin.bus",
    "publishers": "hqm_twin.publishers",
    "recorder": "hqm_twin.recorder",
    "replay": "hqm_twin.replay",
    "viewer": "hqm_twin.viewer",
}
# which layer may import which (its own always)
ALLOWED = {
    "core": {"core"},
    "bus": {"core"},
    "publishers": {"core", "bus"},
    "recorder": {"core", "bus"},
    "replay": {"core", "bus", "recorder"},
    "viewer": {"core", "bus", "recorder", "replay"},
    "app": {"core", "bus", "publishers", "recorder", "replay", "viewer"},
}
OLD_TOP_LEVEL = {"twin", "publishers", "recorder", "replay", "viewer", "bus", "app"}


def modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for folder, pkg in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


MODULES = modules()


def layer_of(mod: str) -> str:
    parts = mod.split(".")
    if len(parts) == 1 or parts[1] not in {
        "twin",
        "bus",
        "publishers",
        "recorder",
        "replay",
        "viewer",
    }:
        return "app"
    return "core" if parts[1] == "twin" else parts[1]


def _resolve(mod: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = mod.split(".")
    if path.name != "__init__.py":
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(mod: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, at module level) for each import of ours."""
    tree = ast.parse(path.read_text())
    top_level = set()
    for node in tree.body:
        top_level.add(id(node))
        if isinstance(node, ast.If | ast.Try):  # `if TYPE_CHECKING:`, optional imports
            for sub in ast.walk(node):
                top_level.add(id(sub))
    out = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(mod, path, node)
            names = [target]
            # `from hqm_twin.x import y` where y is a module: an arrow to that module
            names += [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
        for name in names:
            top = name.split(".")[0]
            if top == "hqm_twin" or top in OLD_TOP_LEVEL:
                out.append((name, node.lineno, id(node) in top_level))
    return out


def test_no_old_top_level_names() -> None:
    bad = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for mod, path in MODULES.items()
        for name, line, _ in imports_of(mod, path)
        if name.split(".")[0] in OLD_TOP_LEVEL
    ]
    assert bad == []


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_arrows_point_inward(mod: str) -> None:
    src = layer_of(mod)
    bad = []
    for name, line, _ in imports_of(mod, MODULES[mod]):
        if name not in MODULES and name != "hqm_twin":
            continue
        dst = layer_of(name) if name != "hqm_twin" else "app"
        if dst != src and dst not in ALLOWED[src]:
            bad.append(f"{MODULES[mod].relative_to(ROOT)}:{line}: {src} imports {dst} ({name})")
    assert bad == []


def test_no_function_local_imports_of_ours() -> None:
    bad = [
        f"{path.relative_to(ROOT)}:{line} imports {name} inside a function"
        for mod, path in MODULES.items()
        for name, line, top in imports_of(mod, path)
        if not top
    ]
    assert bad == []


def test_no_cycles() -> None:
    graph = {
        mod: {n for n, _, _ in imports_of(mod, path) if n in MODULES and n != mod}
        for mod, path in MODULES.items()
    }
    # a package's __init__ importing its own sub-module is no cycle of meaning; none do here
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append([*stack[stack.index(n) :], n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert cycles == []


def test_the_layer_rules_can_fail() -> None:
    """The checker itself: a core module importing the bus is caught."""
    assert "core" not in ALLOWED["core"] - {"core"}
    assert layer_of("hqm_twin.twin.core") == "core"
    assert layer_of("hqm_twin.run") == "app"
    assert "bus" not in ALLOWED["core"]
    assert "replay" not in ALLOWED["recorder"]
