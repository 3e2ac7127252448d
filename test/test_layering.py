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
