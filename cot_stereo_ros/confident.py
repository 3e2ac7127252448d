"""Confident classical matches: OpenCV SGBM disparities kept only where confidence tests pass.

The one implementation behind the proxy labels of training and adaptation
(:mod:`cot_stereo_ros.proxy`, Tonioni et al., ICCV 2017) and the engine's ``fuse_sgbm`` (where
SGBM is confident its match replaces the network's). The tests, each a field of
:class:`ProxyConfig` (defaults: ``config/train.yaml``, section ``proxy``):

- ``uniqueness``: SGBM's uniqueness ratio (the best cost beats the second best by this percent);
- ``lr_tolerance``: a left-right check against SGBM run on the mirrored pair (0: OpenCV's own
  check only);
- ``speckle_size`` / ``speckle_range``: SGBM's speckle filter (small disconnected blobs dropped);
- ``min_disparity``: matches below this many pixels are dropped (the far field and the sky);
- ``agree_network``: optionally, a match is kept only where a reference network agrees within
  this many pixels (null: off).

How often the kept matches are right, per real set: docs/BENCHMARKS.md ("Proxy labels").
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, Callable, Mapping

import numpy as np

from cot_stereo_ros.baselines import sgbm_matcher


class ProxyError(ValueError):
    """Unusable proxy-label settings or images."""


@dataclass
class ProxyConfig:
    """The confidence tests (module doc); no defaults here: they are ``config/train.yaml``'s ``proxy``."""

    num_disp: int
    block_size: int
    uniqueness: int
    lr_tolerance: float
    speckle_size: int
    speckle_range: int
    min_disparity: float
    agree_network: float | None

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None = None) -> "ProxyConfig":
        """The shipped defaults overridden by ``cfg`` (unknown keys are an error)."""
        from cot_stereo_ros.config import config_path, load_yaml

        shipped = dict(load_yaml(config_path("train.yaml"))["proxy"])
        cfg = dict(cfg or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ProxyError(f"unknown proxy key(s) {unknown} (known: {sorted(known)})")
        out = cls(**{**shipped, **cfg})
        if out.num_disp < 16 or out.block_size < 1 or out.block_size % 2 == 0:
            raise ProxyError(f"proxy needs num_disp >= 16 and an odd block_size, got {out.num_disp}, {out.block_size}")
        if out.lr_tolerance < 0 or out.uniqueness < 0 or out.min_disparity < 0:
            raise ProxyError("proxy lr_tolerance, uniqueness and min_disparity must be >= 0")
        if out.agree_network is not None and not out.agree_network > 0:
            raise ProxyError(f"proxy agree_network must be a tolerance > 0 px or null, got {out.agree_network!r}")
        return out


Reference = Callable[[np.ndarray, np.ndarray], np.ndarray]


def fit_to_width(cfg: ProxyConfig, width: int) -> ProxyConfig:
    """``cfg`` with SGBM's range cut to half an image ``width`` wide (a multiple of 16, at least
    16): a range near the width leaves the left columns of a small image without any match."""
    fit = max(16, min(cfg.num_disp, width // 2) // 16 * 16)
    return cfg if fit == cfg.num_disp else dataclasses.replace(cfg, num_disp=fit)


def proxy_labels(left: np.ndarray, right: np.ndarray, cfg: ProxyConfig | None = None,
                 reference: Reference | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SGBM disparity of the left view (float32, pixels; 0 where not confident) and the confident mask.
    ``reference(left, right) -> disparity`` is the network the ``agree_network`` test compares with."""
    cfg = cfg or ProxyConfig.from_dict()
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
        raise ProxyError(f"proxy labels need two HxWx3 uint8 images of one size, got {left.shape} {left.dtype} "
                         f"and {right.shape} {right.dtype}")
    h, w = left.shape[:2]
    matcher = sgbm_matcher(w, 3, cfg.num_disp, cfg.block_size, uniqueness=cfg.uniqueness,
                           speckle_size=cfg.speckle_size, speckle_range=cfg.speckle_range)
    raw_l = matcher.compute(left, right)
    d_l = raw_l.astype(np.float32) / 16.0
    ok = raw_l >= 0
    if cfg.lr_tolerance > 0:  # the right view's disparity, by the mirrored problem
        raw_r = matcher.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))[:, ::-1]
        d_r = raw_r.astype(np.float32) / 16.0
        xs = np.arange(w, dtype=np.float32)[None, :]
        xr = np.rint(xs - d_l).astype(np.int64)
        inside = (xr >= 0) & (xr < w)
        dr_at = np.take_along_axis(d_r, np.clip(xr, 0, w - 1), axis=1)
        ok_r = np.take_along_axis(raw_r >= 0, np.clip(xr, 0, w - 1), axis=1)
        ok &= inside & ok_r & (np.abs(d_l - dr_at) <= cfg.lr_tolerance)
    ok &= d_l >= max(cfg.min_disparity, 0.0)
    if cfg.agree_network is not None:
        if reference is None:
            raise ProxyError("proxy agree_network is set but no reference network was given")
        ref = np.asarray(reference(left, right), np.float32)
        ok &= np.abs(ref - d_l) <= cfg.agree_network
    return np.where(ok, d_l, 0.0).astype(np.float32), ok
