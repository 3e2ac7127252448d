"""Where the adaptation recipes' settings come from (one source each, all YAML in config/).

- offline (``train_from_bag``): ``config/train_from_bag.yaml``, its ``train`` section expanded to
  the full ``config/train.yaml`` with that file's overrides;
- online (the node's learner): ``config/online.yaml``, its ``train`` section applied on top of
  the offline recipe's ``train`` section (the online step is the offline step, made cheaper).
"""
from __future__ import annotations

from typing import Any, Mapping

from cot_stereo_ros.config import config_path, load_yaml, merge

OFFLINE_CONFIG = "train_from_bag.yaml"
ONLINE_CONFIG = "online.yaml"


def offline_settings() -> dict[str, Any]:
    """config/train_from_bag.yaml with ``train`` complete, so every trainer key can be overridden
    (``--set train.<key>=...``) and a typo is still an error."""
    cfg = load_yaml(config_path(OFFLINE_CONFIG))
    cfg["train"] = merge(load_yaml(config_path("train.yaml")), cfg.get("train") or {})
    return cfg


def online_settings(overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """config/online.yaml with ``train`` = the offline recipe's ``train`` plus online.yaml's own
    ``train`` overrides, then ``overrides`` (a nested mapping; unknown keys are an error)."""
    cfg = load_yaml(config_path(ONLINE_CONFIG))
    cfg["train"] = merge(offline_settings()["train"], cfg.get("train") or {})
    return merge(cfg, overrides or {})
