"""The core (everything outside cot_stereo_ros/ros/) never imports rclpy."""
from __future__ import annotations

import pytest

import pkgutil
import subprocess
import sys
from pathlib import Path

import cot_stereo_ros

CLI_USING_ROS = {"cot_stereo_ros.demo"}  # thin CLI over cot_stereo_ros.ros.demo


def _core_modules() -> list[str]:
    root = Path(cot_stereo_ros.__file__).parent
    names = []
    for info in pkgutil.walk_packages([str(root)], prefix="cot_stereo_ros."):
        if info.name.startswith("cot_stereo_ros.ros") or info.name in CLI_USING_ROS:
            continue
        names.append(info.name)
    return names


@pytest.mark.slow
def test_core_modules_import_without_rclpy():
    modules = _core_modules()
    assert {"cot_stereo_ros.engine", "cot_stereo_ros.sync", "cot_stereo_ros.training.trainer"} <= set(modules)
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "bad = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.'))\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr


def _imports_of(path: Path, module: str) -> set[str]:
    """The cot_stereo_ros modules ``path`` imports anywhere in it (lazy imports too)."""
    import ast

    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("cot_stereo_ros")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.startswith("cot_stereo_ros"):
                found.add(name)
                found |= {f"{name}.{a.name}" for a in node.names}
    return found


def test_no_import_cycles_between_modules():
    """Every module's imports (lazy ones included) form a graph without cycles."""
    root = Path(cot_stereo_ros.__file__).parent
    modules = {}
    for path in root.rglob("*.py"):
        rel = path.relative_to(root.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if path.name == "__init__.py" else rel.parts)
        modules[name] = path
    graph = {m: {i for i in _imports_of(p, m) if i in modules and i != m and not m.startswith(i + ".")}
             for m, p in modules.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(" -> ".join(stack[stack.index(n):] + [n]))
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    cycles: list[str] = []
    for m in sorted(graph):
        if m not in state:
            visit(m)
    allowed = {"cot_stereo_ros.models.registry -> cot_stereo_ros.models.fast -> cot_stereo_ros.models.registry",
               "cot_stereo_ros.models.registry -> cot_stereo_ros.models.leastereo -> cot_stereo_ros.models.registry"}
    # the backbone registry imports the backbones for their @register side effect: a plugin pattern
    assert [c for c in cycles if c not in allowed] == []
