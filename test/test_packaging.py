"""The package installs the way ROS 2 users and pip users get it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = "cot_stereo_ros"
BIN = Path(sys.executable).parent


def _copy_source(dst: Path) -> Path:
    src = dst / "src" / PKG
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "install", "log", "*.egg-info", "__pycache__", "runs", "out"))
    return src


def test_colcon_build_installs_executable_resolvable_like_ros2_run(tmp_path):
    _copy_source(tmp_path)
    env = dict(os.environ, PATH=f"{BIN}:{os.environ['PATH']}")
    subprocess.run([str(BIN / "colcon"), "build", "--base-paths", "src"], cwd=tmp_path, env=env,
                   check=True, capture_output=True, text=True, timeout=300)
    install = tmp_path / "install" / PKG
    marker = install / "share" / "ament_index" / "resource_index" / "packages" / PKG
    assert marker.is_file()
    assert (install / "share" / PKG / "package.xml").is_file()
    assert (install / "share" / PKG / "config" / "disparity_node.yaml").is_file()

    # Resolve the way `ros2 run` does: ament index prefix + lib/<pkg>/<exe>, in a fresh interpreter
    # that sees only this install prefix on AMENT_PREFIX_PATH.
    site = next((install / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(install), PYTHONPATH=f"{site}:{os.environ.get('PYTHONPATH', '')}")
    code = ("from ament_index_python.packages import get_package_prefix; import os;"
            f"print(os.path.join(get_package_prefix('{PKG}'), 'lib', '{PKG}', 'disparity_node'))")
    exe = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True,
                         text=True).stdout.strip()
    assert Path(exe) == install / "lib" / PKG / "disparity_node"
    assert os.access(exe, os.X_OK)
    result = subprocess.run([sys.executable, exe, "--help"], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "disparity" in result.stdout
    # The installed copy, not the checkout, was imported.
    where = subprocess.run([sys.executable, "-c", f"import {PKG}; print({PKG}.__file__)"], env=env,
                           cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    assert str(site) in where


@pytest.mark.slow
def test_pip_install_into_fresh_venv_exposes_script(tmp_path):
    """A plain pip install builds the package in isolation and installs the console script.

    --no-deps keeps the test to minutes: the full dependency install is what the README's
    set-up commands (and so this suite's own .venv) already exercise.
    """
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    src = _copy_source(tmp_path / "ws")
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--no-deps", str(src)],
                   check=True, timeout=600, capture_output=True, text=True)
    script = venv / "bin" / "disparity_node"
    assert script.is_file()
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "disparity_node" in result.stdout
    assert (venv / "share" / PKG / "config" / "disparity_node.yaml").is_file()
    assert list(venv.glob(f"lib/python3*/site-packages/{PKG}/weights/default.pt")), "shipped weights not installed"


def test_rclpy_inprocess_publisher_subscriber_exchange_image(ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    node = rclpy.create_node("packaging_probe", context=ros_context)
    received: list[Image] = []
    node.create_subscription(Image, "probe_image", received.append, 10)
    pub = node.create_publisher(Image, "probe_image", 10)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    msg = Image(height=2, width=3, encoding="mono8", step=3, data=bytes(range(6)))
    deadline = time.monotonic() + 10
    while not received and time.monotonic() < deadline:
        pub.publish(msg)
        executor.spin_once(timeout_sec=0.1)
    executor.shutdown()
    node.destroy_node()
    assert received and bytes(received[0].data) == bytes(range(6)) and received[0].width == 3
