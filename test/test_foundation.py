"""Configuration, atomic writes and the epipolar warp: the small shared pieces."""
from __future__ import annotations

import pytest
import torch

from cot_stereo_ros.config import ConfigError, config_path, load_yaml, merge, parse_overrides
from cot_stereo_ros.fileio import atomic_write
from cot_stereo_ros.warp import warp_right_to_left


def test_shipped_config_found_and_overrides_merge(tmp_path):
    assert config_path("disparity_node.yaml").is_file()
    base = {"a": {"b": 1, "c": 2}, "d": "x"}
    assert merge(base, parse_overrides(["a.b=5", "d=[1, 2]"])) == {"a": {"b": 5, "c": 2}, "d": [1, 2]}
    with pytest.raises(ConfigError, match="unknown config key 'e'"):
        merge(base, {"e": 1})
    with pytest.raises(ConfigError, match="key.sub=value"):
        parse_overrides(["nonsense"])
    # YAML 1.1 reads 1e-4 (no dot) as a string; an override means the number
    assert parse_overrides(["lr=1e-4", "x=-2E3", "name=e5", "v=1.5"]) == {"lr": 1e-4, "x": -2000.0, "name": "e5", "v": 1.5}
    bad = tmp_path / "bad.yaml"
    bad.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_yaml(bad)


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    with atomic_write(target) as f:
        f.write(b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write(b"half")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_warp_recovers_left_from_shifted_right():
    torch.manual_seed(0)
    left = torch.rand(1, 3, 8, 32)
    right = torch.zeros_like(left)
    right[..., :-4] = left[..., 4:]  # right(x) = left(x + 4): disparity 4 everywhere
    warped = warp_right_to_left(right, torch.full((1, 1, 8, 32), 4.0))
    assert torch.allclose(warped[..., 4:], left[..., 4:], atol=1e-5)
    half = warp_right_to_left(right, torch.full((1, 1, 8, 32), 4.5))
    assert torch.allclose(half[..., 5:-1], 0.5 * (left[..., 4:-2] + left[..., 5:-1]), atol=1e-5)


def test_atomic_write_gives_the_umask_mode(tmp_path):
    import os

    from cot_stereo_ros.fileio import current_umask

    before = os.umask(0o022)
    try:
        assert current_umask() == 0o022
        with atomic_write(tmp_path / "shared.pt") as f:
            f.write(b"x")
        os.umask(0o077)
        with atomic_write(tmp_path / "private.pt") as f:
            f.write(b"x")
    finally:
        os.umask(before)
    assert (tmp_path / "shared.pt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "private.pt").stat().st_mode & 0o777 == 0o600


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path):
    import os
    import subprocess
    import sys

    from cot_stereo_ros.fileio import OLD_TEMP_AGE_S, remove_stale_temporaries

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".state.pt.{dead_pid}.abc123xy.tmp"
    live = tmp_path / f".state.pt.{os.getppid()}.abc123xy.tmp"  # a live process may still be writing it
    old = tmp_path / ".network_a.pt.k2j4h5g6.tmp"  # the naming before the pid, an hour old
    young = tmp_path / ".metrics.csv.q1w2e3r4.tmp"
    keep = tmp_path / "notes.tmp"
    for p in (stale, live, old, young, keep):
        p.write_bytes(b"partial")
    os.utime(old, (0, os.path.getmtime(old) - OLD_TEMP_AGE_S - 10))
    assert sorted(remove_stale_temporaries(tmp_path)) == sorted([stale, old])
    assert live.exists() and young.exists() and keep.exists()


def test_trainer_start_clears_a_killed_writers_temporary(tmp_path):
    """A kill -9 during a checkpoint write leaves .state.pt.PID.XXXX.tmp: the next run in that folder removes it."""
    import signal
    import subprocess
    import sys
    import time

    code = ("import sys, time; from cot_stereo_ros.fileio import atomic_write\n"
            "with atomic_write(sys.argv[1]) as f:\n"
            "    f.write(b'half'); f.flush(); print('writing', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "state.pt")], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert len(list(tmp_path.glob(".state.pt.*.tmp"))) == 1
    from cot_stereo_ros.fileio import remove_stale_temporaries

    time.sleep(0.05)
    remove_stale_temporaries(tmp_path)  # what trainer.train and train_from_bag do on start
    assert not list(tmp_path.glob("*.tmp")) and not (tmp_path / "state.pt").exists()


def test_error_lines_are_capped_and_printable():
    from cot_stereo_ros.cli_common import MAX_ERROR_CHARS, one_line

    exc = ValueError("metadata.yaml: bad YAML: " + "\x00\x07garbage\x1b[31m" * 2000)
    line = one_line(exc)
    assert len(line) <= MAX_ERROR_CHARS and line.isprintable() and line.startswith("metadata.yaml: bad YAML")
    assert one_line(ValueError("short\nsecond line")) == "short"


def test_constructor_defaults_agree_with_the_shipped_yaml():
    """One source for each default: the dataclasses' defaults are config/train.yaml's (the proxy and
    camera settings have no constructor defaults at all)."""
    import dataclasses

    from cot_stereo_ros.config import config_path, load_yaml
    from cot_stereo_ros.proxy import ProxyConfig
    from cot_stereo_ros.training.augment import AugmentConfig
    from cot_stereo_ros.training.camera import CameraConfig
    from cot_stereo_ros.training.coteach import CoTeachConfig

    shipped = load_yaml(config_path("train.yaml"))
    for cls, section in ((CoTeachConfig, "coteach"), (AugmentConfig, "augment")):
        yaml_cfg = shipped[section]
        for f in dataclasses.fields(cls):
            default = f.default
            value = yaml_cfg[f.name]
            value = tuple(value) if isinstance(value, list) and isinstance(default, tuple) else value
            assert default == value, f"{section}.{f.name}: constructor {default!r} but config/train.yaml {value!r}"
        assert set(yaml_cfg) == {f.name for f in dataclasses.fields(cls)}, section
    for cls, section in ((ProxyConfig, "proxy"), (CameraConfig, "camera")):
        assert all(f.default is dataclasses.MISSING for f in dataclasses.fields(cls))
        assert set(shipped[section]) == {f.name for f in dataclasses.fields(cls)}, section


def test_a_cli_run_as_a_module_prints_its_own_log_lines(tmp_path):
    """``python -m cot_stereo_ros.X``: the module's logger is ``__main__``; run_cli prints it too."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "cot_stereo_ros.synthetic.scenes", str(tmp_path / "s"), "--pairs", "1",
                           "--scale", "0.05"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-1000:]
    assert f"wrote 1 pair(s) to {tmp_path / 's'}" in done.stdout
