"""The one source of configuration: YAML defaults shipped in ``config/``, plus overrides.

The shipped files are found in the source tree (a checkout or an editable install), in
``<prefix>/share/cot_stereo_ros/config`` (pip or colcon install) or through the ament index.
"""
from __future__ import annotations

import copy
import re
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

PACKAGE = "cot_stereo_ros"


class ConfigError(ValueError):
    """A configuration file or override that cannot be used."""


def _config_dirs() -> list[Path]:
    dirs = [Path(__file__).resolve().parents[1] / "config", Path(sys.prefix) / "share" / PACKAGE / "config"]
    try:  # a colcon/apt install registers its share directory in the ament index
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory(PACKAGE)) / "config")
    except Exception:  # ament_index_python absent or package not registered: not an error here
        pass
    return dirs


def config_path(name: str) -> Path:
    """Path of a shipped config file, by name (e.g. "train.yaml")."""
    for d in _config_dirs():
        p = d / name
        if p.is_file():
            return p
    raise ConfigError(f"shipped config {name!r} not found in {', '.join(map(str, _config_dirs()))}")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; a missing, unreadable or non-mapping file is one clear ConfigError."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read config: {exc}".splitlines()[0]) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: config must be a mapping, got {type(data).__name__}")
    return data


def merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge ``override`` into a copy of ``base``; unknown keys are an error (typo guard)."""
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if key not in out:
            raise ConfigError(f"unknown config key {key!r} (known: {', '.join(sorted(out))})")
        if isinstance(out[key], dict) and isinstance(value, Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


_EXPONENT = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)[eE][+-]?\d+$")


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Turn ``["a.b=3", "c=[1, 2]"]`` (CLI ``--set`` flags) into a nested dict; values are YAML."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = parse_value(raw)
    return out


def parse_value(raw: str) -> Any:
    """A command-line value as YAML reads it (``0.6`` a float, ``fp32`` a string, ``[1, 2]`` a list),
    and ``1e-4`` a float too (YAML 1.1 reads an exponent without a dot as a string)."""
    value = yaml.safe_load(raw)
    if isinstance(value, str) and _EXPONENT.match(value.strip()):
        value = float(value)
    return value


def load_config(name: str, user_file: str | Path | None = None, overrides: Iterable[str] = ()) -> dict[str, Any]:
    """Shipped defaults ``config/<name>``, then a user YAML file, then ``key=value`` overrides."""
    cfg = load_yaml(config_path(name))
    if user_file is not None:
        cfg = merge(cfg, load_yaml(user_file))
    return merge(cfg, parse_overrides(overrides))


def check_ranges(obj: Any, section: str, error: type[ValueError], probabilities: Iterable[str] = (),
                 non_negative: Iterable[str] = ()) -> None:
    """Raise ``error`` naming ``section.key`` when a probability is outside [0, 1] or a
    non-negative setting is below 0 (the settings dataclasses of augment and camera)."""
    for key in probabilities:
        if not 0.0 <= getattr(obj, key) <= 1.0:
            raise error(f"{section}.{key} is a probability, got {getattr(obj, key)}")
    for key in non_negative:
        if getattr(obj, key) < 0:
            raise error(f"{section}.{key} must be >= 0, got {getattr(obj, key)}")


def shipped_settings(cls: type, file: str, section: str, cfg: Mapping[str, Any] | None, what: str,
                     error: type[ValueError] = ConfigError) -> Any:
    """The settings dataclass ``cls`` from the shipped ``config/<file>`` section with ``cfg`` on top;
    ``error`` names ``what`` for a non-mapping ``cfg`` or unknown keys."""
    from dataclasses import fields

    shipped = dict(load_yaml(config_path(file))[section])
    if cfg is not None and not isinstance(cfg, Mapping):
        raise error(f"{what} settings must be a mapping of keys to values, got {type(cfg).__name__}")
    cfg = dict(cfg or {})
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise error(f"unknown {what} key(s) {unknown} (known: {sorted(known)})")
    return cls(**{**shipped, **cfg})
