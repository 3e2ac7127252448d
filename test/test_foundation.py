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
