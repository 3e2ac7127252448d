"""Confident classical matches: OpenCV SGBM or StereoBM disparities kept only where confidence tests pass.

The one implementation behind the proxy labels of training and adaptation
(:mod:`cot_stereo_ros.proxy`, Tonioni et al., ICCV 2017), the adaptation's held-out check, and the
engine's ``fuse_sgbm`` / ``fuse_bm`` (where the matcher is confident its match replaces the
network's). SGBM's tests, each a field of :class:`ProxyConfig` (defaults: ``config/train.yaml``,
section ``proxy``):

- ``uniqueness``: SGBM's uniqueness ratio (the best cost beats the second best by this percent);
- ``lr_tolerance``: a left-right check against SGBM run on the mirrored pair (0: OpenCV's own
  check only);
- ``speckle_size`` / ``speckle_range``: SGBM's speckle filter (small disconnected blobs dropped);
- ``min_disparity``: matches below this many pixels are dropped (the far field and the sky);
- ``edge_margin`` / ``edge_step``: matches within ``edge_margin`` px of a kept match more than
  ``edge_step`` px farther are dropped: the near side of a depth edge, where block matching
  widens the near surface over the background beside it (foreground fattening; 0: off);
- ``agree_network``: optionally, a match is kept only where a reference network agrees within
  this many pixels (null: off);
- ``planes``: optionally, the kept matches densified by the planes of image segments
  (:func:`cot_stereo_ros.planes.complete_planes`, config/fusion.yaml's ``planes`` settings): in a
  segment whose matches lie on a plane, its other pixels are labelled by the plane too (false:
  off; the engine's fusion has its own plane step and leaves this off).

How often the kept matches are right, per real set: docs/BENCHMARKS.md ("Proxy labels").

Every matcher runs on views padded on the left by its range
(:func:`cot_stereo_ros.baselines.padded_compute`): OpenCV leaves the first ``num_disp`` columns of
an unpadded image without any match, a sixth of a KITTI frame and a quarter of a Middlebury one.

StereoBM (:class:`BMConfig`, :func:`bm_confident`; defaults: ``config/fusion.yaml``, section
``bm``) is the cheap matcher: one run on the grey images with OpenCV's own texture, uniqueness,
left-right and speckle checks, about a third of SGBM's time at 1242x375.

Where SGBM is not confident, :func:`select_by_cost` (:class:`SelectConfig`; defaults:
``config/fusion.yaml``, section ``sgbm_select``) still lets SGBM's unfiltered match replace the
network's disparity where it explains the pair clearly better by the census cost
(:mod:`cot_stereo_ros.census`): a third SGBM run per pair.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from cot_stereo_ros.baselines import bm_matcher, grey, padded_compute, sgbm_matcher
from cot_stereo_ros.config import shipped_settings


class ProxyError(ValueError):
    """Unusable confidence-test settings (SGBM or StereoBM) or images."""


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
    edge_margin: int
    edge_step: float
    agree_network: float | None
    planes: bool
    resolution: float
    grey: bool

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None = None) -> "ProxyConfig":
        """The shipped defaults overridden by ``cfg`` (unknown keys are an error)."""
        out = shipped_settings(cls, "train.yaml", "proxy", cfg, "proxy", ProxyError)
        if out.num_disp < 16 or out.block_size < 1 or out.block_size % 2 == 0:
            raise ProxyError(f"proxy needs num_disp >= 16 and an odd block_size, got {out.num_disp}, {out.block_size}")
        if out.lr_tolerance < 0 or out.uniqueness < 0 or out.min_disparity < 0:
            raise ProxyError("proxy lr_tolerance, uniqueness and min_disparity must be >= 0")
        if not isinstance(out.edge_margin, int) or isinstance(out.edge_margin, bool) or out.edge_margin < 0 \
                or not out.edge_step > 0:
            raise ProxyError(f"proxy needs a whole edge_margin >= 0 px and edge_step > 0 px, got {out.edge_margin!r}, "
                             f"{out.edge_step!r}")
        if out.agree_network is not None and not out.agree_network > 0:
            raise ProxyError(f"proxy agree_network must be a tolerance > 0 px or null, got {out.agree_network!r}")
        if not isinstance(out.planes, bool):
            raise ProxyError(f"proxy planes must be true or false, got {out.planes!r}")
        if isinstance(out.resolution, bool) or not isinstance(out.resolution, (int, float)) \
                or not 0.1 <= out.resolution <= 1.0:
            raise ProxyError(f"proxy resolution must be a number in [0.1, 1], got {out.resolution!r}")
        if not isinstance(out.grey, bool):
            raise ProxyError(f"proxy grey must be true or false, got {out.grey!r}")
        return out

    @property
    def matched_range(self) -> int:
        """SGBM's range on the views it matches (``num_disp`` times ``resolution``, a multiple of 16)."""
        return max(16, int(self.num_disp * self.resolution) // 16 * 16)


@dataclass
class BMConfig:
    """StereoBM's confidence tests (module doc); no defaults here: they are ``config/fusion.yaml``'s ``bm``."""

    num_disp: int
    block_size: int
    uniqueness: int
    texture_threshold: int
    lr_tolerance: int
    speckle_size: int
    speckle_range: int
    min_disparity: float

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None = None) -> "BMConfig":
        """The shipped defaults overridden by ``cfg`` (unknown keys are an error)."""
        out = shipped_settings(cls, "fusion.yaml", "bm", cfg, "StereoBM", ProxyError)
        if out.num_disp < 16 or not 5 <= out.block_size <= 255 or out.block_size % 2 == 0:
            raise ProxyError(f"StereoBM needs num_disp >= 16 and an odd block_size in 5..255, got {out.num_disp}, "
                             f"{out.block_size}")
        if out.uniqueness < 0 or out.texture_threshold < 0 or out.min_disparity < 0 or out.lr_tolerance < -1:
            raise ProxyError("StereoBM uniqueness, texture_threshold and min_disparity must be >= 0, lr_tolerance >= -1")
        return out


@dataclass
class SelectConfig:
    """The census-cost choice where SGBM is not confident (module doc); no defaults here: they are
    ``config/fusion.yaml``'s ``sgbm_select``."""

    enabled: bool
    census_radius: int
    window: int
    ratio: float
    min_gap: float

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None = None) -> "SelectConfig":
        """The shipped defaults overridden by ``cfg`` (unknown keys are an error)."""
        from cot_stereo_ros.census import MAX_RADIUS

        out = shipped_settings(cls, "fusion.yaml", "sgbm_select", cfg, "sgbm_select", ProxyError)
        if not isinstance(out.enabled, bool):
            raise ProxyError(f"sgbm_select enabled must be true or false, got {out.enabled!r}")
        whole = all(isinstance(v, int) and not isinstance(v, bool) for v in (out.census_radius, out.window))
        if not whole or not 1 <= out.census_radius <= MAX_RADIUS or out.window < 1 or out.window % 2 == 0:
            raise ProxyError(f"sgbm_select needs census_radius in 1..{MAX_RADIUS} and an odd window >= 1, got "
                             f"{out.census_radius}, {out.window}")
        if not 0 < out.ratio <= 1 or out.min_gap < 0:
            raise ProxyError(f"sgbm_select needs ratio in (0, 1] and min_gap >= 0, got {out.ratio}, {out.min_gap}")
        return out


def fusion_file(path: str | Path) -> dict[str, Any]:
    """A ``fuse_sgbm_config`` YAML file (the node's parameter, the CLIs' ``--fuse-sgbm-config``) as
    the engine's keyword arguments: ``fusion`` (overrides of the confidence tests, ``ProxyConfig``),
    ``sgbm_select`` (its optional ``sgbm_select`` mapping, ``SelectConfig``) and ``planes`` (its
    optional ``planes`` mapping, :class:`cot_stereo_ros.planes.PlaneConfig`), each checked now (None
    where absent). Raises ValueError (unknown keys, bad values, not a mapping) or OSError."""
    from cot_stereo_ros.config import load_yaml
    from cot_stereo_ros.planes import PlaneConfig

    tests = dict(load_yaml(path))
    select, planes = tests.pop("sgbm_select", None), tests.pop("planes", None)
    ProxyConfig.from_dict(tests)
    SelectConfig.from_dict(select)
    PlaneConfig.from_dict(planes)
    return {"fusion": tests, "sgbm_select": select, "planes": planes}


def select_by_cost(network: np.ndarray, confident: np.ndarray, left: np.ndarray, right: np.ndarray,
                   proxy: ProxyConfig | None = None, cfg: SelectConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SGBM's unfiltered match (no uniqueness or speckle filter; ``proxy``'s range and block;
    negative where SGBM has none) and the mask of the pixels where it should replace the
    ``network``'s disparity: not ``confident``,
    the two differ by more than ``min_gap`` px, and the match's census cost is below ``ratio`` times
    the network's (each map's cost over its own window)."""
    from cot_stereo_ros.census import census_cost, census_transform

    proxy, cfg = proxy or ProxyConfig.from_dict(), cfg or SelectConfig.from_dict()
    left, right = _checked_pair(left, right, "sgbm_select")
    if _too_small(left, proxy.block_size):
        return _none_confident(left)
    match = sgbm_match(left, right, proxy, filtered=False)
    census_l, census_r = census_transform(grey(left), cfg.census_radius), census_transform(grey(right), cfg.census_radius)
    cost_net = census_cost(census_l, census_r, network, cfg.window)
    cost_match = census_cost(census_l, census_r, match, cfg.window)
    take = (~confident & (match >= 0) & (match >= max(proxy.min_disparity, 0.0))
            & ~(np.abs(match - network) <= cfg.min_gap) & (cost_match < cfg.ratio * cost_net))  # NaN: differs
    return match, take


def sgbm_match(left: np.ndarray, right: np.ndarray, cfg: ProxyConfig, filtered: bool = True) -> np.ndarray:
    """SGBM's disparity of ``left`` (float32, in ``left``'s pixels; -1 where it has no match) on the
    views padded by its range (:func:`.baselines.padded_compute`) and resized by ``cfg.resolution``
    (below 1: a quarter of the pixels and half the range at 0.5, each match scaled back and
    spread over the pixels it stands for), on the grey images if ``cfg.grey`` (one channel: about
    half the time). ``filtered``: with ``cfg``'s uniqueness and speckle filters; else without (the
    census-cost choice's candidate)."""
    import cv2

    h, w = left.shape[:2]
    f, nd = cfg.resolution, cfg.matched_range
    small = (max(1, round(w * f)), max(1, round(h * f))) if f < 1.0 else (w, h)
    views = [cv2.resize(im, small, interpolation=cv2.INTER_AREA) for im in (left, right)] if f < 1.0 else [left, right]
    if cfg.grey:
        views = [grey(im) for im in views]
    if _too_small(views[0], cfg.block_size):
        return np.full((h, w), -1.0, np.float32)
    channels = 1 if cfg.grey else 3

    def matcher(width: int) -> Any:
        if filtered:
            return sgbm_matcher(width, channels, nd, cfg.block_size, uniqueness=cfg.uniqueness,
                                speckle_size=cfg.speckle_size, speckle_range=cfg.speckle_range)
        return sgbm_matcher(width, channels, nd, cfg.block_size, uniqueness=0, speckle_size=0, speckle_range=0)

    d = padded_compute(matcher, *views, nd).astype(np.float32) / 16.0
    if f < 1.0:
        d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) * np.float32(w / small[0])
    return np.where(d >= 0, d, np.float32(-1.0)).astype(np.float32, copy=False)


def bm_confident(left: np.ndarray, right: np.ndarray, cfg: BMConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """StereoBM disparity of the left view (float32, pixels; 0 where not confident) and the confident mask."""
    cfg = cfg or BMConfig.from_dict()
    left, right = _checked_pair(left, right, "StereoBM")
    if _too_small(left, cfg.block_size):
        return _none_confident(left)

    def matcher(width: int) -> Any:
        return bm_matcher(width, cfg.num_disp, cfg.block_size, uniqueness=cfg.uniqueness,
                          texture_threshold=cfg.texture_threshold, speckle_size=cfg.speckle_size,
                          speckle_range=cfg.speckle_range, lr_tolerance=cfg.lr_tolerance)

    raw = padded_compute(matcher, grey(left), grey(right), cfg.num_disp)
    d = raw.astype(np.float32) / 16.0
    ok = (raw >= 0) & (d >= max(cfg.min_disparity, 0.0))
    return np.where(ok, d, 0.0).astype(np.float32), ok


def _too_small(img: np.ndarray, block_size: int) -> bool:
    """OpenCV's matchers refuse images no wider than their smallest range (16) or, StereoBM, no
    taller than the block: such images simply have no confident match."""
    h, w = img.shape[:2]
    return w <= 16 or h <= block_size


def _none_confident(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = img.shape[:2]
    return np.zeros((h, w), np.float32), np.zeros((h, w), bool)


def _checked_pair(left: np.ndarray, right: np.ndarray, who: str) -> tuple[np.ndarray, np.ndarray]:
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
        raise ProxyError(f"{who} needs two HxWx3 uint8 images of one size, got {left.shape} {left.dtype} "
                         f"and {right.shape} {right.dtype}")
    return left, right


Reference = Callable[[np.ndarray, np.ndarray], np.ndarray]


def fit_to_width(cfg: ProxyConfig, width: int) -> ProxyConfig:
    """``cfg`` with SGBM's range cut to half an image ``width`` wide (a multiple of 16, at least
    16): on a small image a longer range only costs time."""
    fit = max(16, min(cfg.num_disp, width // 2) // 16 * 16)
    return cfg if fit == cfg.num_disp else replace(cfg, num_disp=fit)


def near_side_of_edges(disp: np.ndarray, ok: np.ndarray, margin: int, step: float) -> np.ndarray:
    """The ``ok`` pixels within ``margin`` px (a square) of an ``ok`` pixel whose disparity is more
    than ``step`` px lower: the near side of a depth edge."""
    import cv2

    farthest = cv2.erode(np.where(ok, disp, np.float32(np.inf)).astype(np.float32),
                         np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
    return ok & (farthest < disp - step)


def proxy_labels(left: np.ndarray, right: np.ndarray, cfg: ProxyConfig | None = None,
                 reference: Reference | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SGBM disparity of the left view (float32, pixels; 0 where not confident) and the confident mask.
    ``reference(left, right) -> disparity`` is the network the ``agree_network`` test compares with."""
    cfg = cfg or ProxyConfig.from_dict()
    left, right = _checked_pair(left, right, "proxy labels")
    if _too_small(left, cfg.block_size):
        return _none_confident(left)
    w = left.shape[1]
    d_l = sgbm_match(left, right, cfg)
    ok = d_l >= 0
    if cfg.lr_tolerance > 0:  # the right view's disparity, by the mirrored problem
        mirrored = np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1])
        d_r = sgbm_match(*mirrored, cfg)[:, ::-1]
        xs = np.arange(w, dtype=np.float32)[None, :]
        xr = np.rint(xs - d_l).astype(np.int64)
        inside = (xr >= 0) & (xr < w)
        dr_at = np.take_along_axis(d_r, np.clip(xr, 0, w - 1), axis=1)
        ok &= inside & (dr_at >= 0) & (np.abs(d_l - dr_at) <= cfg.lr_tolerance)
    ok &= d_l >= max(cfg.min_disparity, 0.0)
    if cfg.edge_margin > 0:
        ok &= ~near_side_of_edges(d_l, ok, cfg.edge_margin, cfg.edge_step)
    if cfg.agree_network is not None:
        if reference is None:
            raise ProxyError("proxy agree_network is set but no reference network was given")
        ref = np.asarray(reference(left, right), np.float32)
        ok &= np.abs(ref - d_l) <= cfg.agree_network
    if cfg.planes:
        from cot_stereo_ros.planes import PlaneConfig, complete_planes

        d_l, put = complete_planes(np.where(ok, d_l, np.nan).astype(np.float32), left, ok, ok,
                                   PlaneConfig.from_dict({"enabled": True}))
        ok = ok | put
    return np.where(ok, d_l, 0.0).astype(np.float32), ok
