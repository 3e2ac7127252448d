"""Build a backbone by name; shipped defaults come from ``config/models.yaml``."""
from __future__ import annotations

import inspect
from typing import Any, Callable

from ..config import ConfigError, config_path, load_yaml
from .base import StereoModel

_REGISTRY: dict[str, type[StereoModel]] = {}


def register(name: str) -> Callable[[type[StereoModel]], type[StereoModel]]:
    """Class decorator: make a StereoModel subclass buildable as ``build_model(name)``."""
    def deco(cls: type[StereoModel]) -> type[StereoModel]:
        cls.name = name
        _REGISTRY[name] = cls
        return cls
    return deco


def _load_all() -> None:
    from . import fast, leastereo  # noqa: F401  (registration side effects)


def available_backbones() -> list[str]:
    """Names accepted by :func:`build_model`."""
    _load_all()
    return sorted(_REGISTRY)


def shipped_defaults(name: str) -> dict[str, Any]:
    """The ``config/models.yaml`` section of backbone ``name`` ({} when absent)."""
    try:
        section = load_yaml(config_path("models.yaml")).get(name) or {}
    except ConfigError:
        return {}
    if not isinstance(section, dict):
        raise ConfigError(f"config/models.yaml: section {name!r} must be a mapping")
    return section


def build_model(name: str, shipped: bool = True, **config: Any) -> StereoModel:
    """Build backbone ``name``: shipped defaults, overridden by ``config`` kwargs.

    ``shipped=False`` skips config/models.yaml, so keys absent from ``config`` take the
    constructor's defaults: how a checkpoint is rebuilt (its config is complete for the code that
    wrote it, and an option added later defaults, in the constructor, to the old behaviour).
    Unknown names and unknown config keys raise ValueError listing what is accepted.
    """
    _load_all()
    if name not in _REGISTRY:
        raise ValueError(f"unknown backbone {name!r} (known: {', '.join(sorted(_REGISTRY))})")
    cls = _REGISTRY[name]
    cfg = {**(shipped_defaults(name) if shipped else {}), **config}
    params = inspect.signature(cls.__init__).parameters
    accepted = [p for p in params if p != "self"]
    unknown = sorted(set(cfg) - set(accepted))
    if unknown:
        raise ValueError(f"backbone {name!r}: unknown config key(s) {', '.join(unknown)} "
                         f"(accepted: {', '.join(accepted)})")
    try:
        return cls(**cfg)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"backbone {name!r}: bad config {cfg}: {exc}") from None
