"""The package layering (docs/architecture.md): imports point one way only, and the flight
runner loads no simulator. Read from the source itself, so a new import that breaks the rule
fails here, whether it sits at the top of a module or inside a function."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("trainee", "orbit", "scenes", "agent", "sitl", "flight")
ALLOWED = {
    "trainee": set(),
    "orbit": {"trainee"},
    "scenes": {"orbit", "trainee"},
    "agent": {"scenes", "orbit", "trainee"},
    "sitl": {"scenes", "orbit"},
    "flight": {"agent", "orbit", "trainee"},
}
"""What each package may import: everything below it, nothing above. ``flight`` reaches the
simulator (``sitl``) only over MAVLink, video and MQTT, so never by import."""


def imports(path: Path) -> set[str]:
    """The modules of ours that ``path`` imports, anywhere in the file."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return {m for m in found if m.split(".")[0] in PACKAGES}


def module_graph() -> dict[str, set[str]]:
    graph = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            graph[name] = imports(path)
    return graph


def test_imports_point_down_the_layers() -> None:
    wrong = sorted(
        f"{module} imports {target}"
        for module, targets in module_graph().items()
        for target in targets
        if (top := target.split(".")[0]) != module.split(".")[0]
        and top not in ALLOWED[module.split(".")[0]]
    )
    assert wrong == []


def test_no_module_import_circle() -> None:
    graph = module_graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module: str, path: list[str]) -> list[str] | None:
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if target not in graph:
                continue
            if state.get(target) == 1:
                return [*path, module, target]
            if target not in state and (cycle := visit(target, [*path, module])):
                return cycle
        state[module] = 2
        return None

    for module in sorted(graph):
        if module not in state:
            assert visit(module, []) is None


RAY_MODULES = {"agent.cluster", "agent.distributed", "agent.sweep"}
"""The only modules that import Ray (an optional extra), and only ``curiosity train``,
``evaluate`` and ``sweep`` given ``--ray`` load them."""


def test_only_the_cluster_modules_import_ray() -> None:
    users = set()
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
                if isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                if any(n.split(".")[0] == "ray" for n in names):
                    users.add(".".join(path.relative_to(ROOT).with_suffix("").parts))
    assert users and users <= RAY_MODULES


def test_the_command_line_loads_no_ray_until_asked() -> None:
    code = "import sys, curiosity_cli; curiosity_cli.build_parser(); print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("module", ["flight.mission", "flight.cli", "agent.policies"])
def test_the_flight_path_loads_no_simulator(module: str) -> None:
    code = (
        f"import sys, {module}; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & "
        "{'gymnasium', 'pybullet', 'scenes', 'sitl', 'torch', 'ray'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
