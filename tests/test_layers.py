"""The folders are the layers: every import runs down the list, none runs back up, and there is no import
circle between or inside folders. Read from the source with ``ast`` (imports inside functions included)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("model", "controllers", "sim", "experiments", "rl", "deploy", "app", "cli")
"""Bottom to top. ``app`` (the lab) sits under ``cli``, whose ``serve`` starts it."""


def module_name(path: Path) -> str:
    relative = path.relative_to(ROOT).with_suffix("")
    parts = list(relative.parts)
    if parts[0] == "app":
        parts[0] = "khepera_lab_app"
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources() -> dict[str, Path]:
    files = [*ROOT.joinpath("khepera_lab").rglob("*.py"), *ROOT.joinpath("app").rglob("*.py")]
    return {module_name(p): p for p in files}


def imports_of(path: Path, name: str) -> set[str]:
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    if name.startswith("khepera_lab_app") or name.startswith("app"):
        found = {f.replace("app.", "khepera_lab_app.", 1) if f.startswith("app.") else f for f in found}
    return found


def layer(module: str) -> str | None:
    if module.startswith("khepera_lab_app"):
        return "app"
    parts = module.split(".")
    if parts[0] == "khepera_lab" and len(parts) > 1 and parts[1] in LAYERS:
        return parts[1]
    return None


def graph() -> dict[str, set[str]]:
    modules = sources()
    edges: dict[str, set[str]] = {}
    for name, path in modules.items():
        edges[name] = {target for target in imports_of(path, name) if target in modules and target != name}
    return edges


def test_every_module_lives_in_a_layer() -> None:
    loose = [m for m in sources() if layer(m) is None and m not in ("khepera_lab",)]
    assert loose == [], f"modules outside the layer folders: {loose}"


def test_no_import_runs_back_up() -> None:
    upward = []
    for source, targets in graph().items():
        for target in targets:
            low, high = layer(source), layer(target)
            if low and high and LAYERS.index(high) > LAYERS.index(low):
                upward.append(f"{source} -> {target}")
    assert upward == [], upward


def find_cycle(nodes: set[str], edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, set()) & nodes):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(nodes):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_no_import_circle_between_folders() -> None:
    folder_edges: dict[str, set[str]] = {}
    for source, targets in graph().items():
        for target in targets:
            a, b = layer(source), layer(target)
            if a and b and a != b:
                folder_edges.setdefault(a, set()).add(b)
    assert find_cycle(set(LAYERS), folder_edges) is None


@pytest.mark.parametrize("folder", LAYERS)
def test_no_import_circle_inside_a_folder(folder: str) -> None:
    edges = graph()
    # A package's __init__ re-exporting its own modules is not a circle: leave the __init__ edges out.
    inside = {m for m in edges if layer(m) == folder and not m.endswith(("khepera_lab.controllers",))}
    package = "khepera_lab_app" if folder == "app" else f"khepera_lab.{folder}"
    inside.discard(package)
    assert find_cycle(inside, edges) is None


def test_the_simulation_layer_imports_nothing_heavy() -> None:
    code = (
        "import sys, khepera_lab, khepera_lab.sim, khepera_lab.sim.simulation, khepera_lab.sim.runner, "
        "khepera_lab.controllers, khepera_lab.model.scenario; "
        "heavy = {'gymnasium', 'torch', 'matplotlib', 'ray'} & set(sys.modules); "
        "assert not heavy, heavy"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_the_gymnasium_ids_are_found_through_the_module_prefix() -> None:
    code = (
        "import gymnasium; env = gymnasium.make('khepera_lab.rl:KheperaGoToTarget-v0'); "
        "print(env.spec.max_episode_steps)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.strip()) > 0
