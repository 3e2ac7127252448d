"""Proxy labels: confident classical matches as sparse training targets (Tonioni et al., ICCV 2017).

OpenCV SGBM on the user's own frames, kept only where confidence tests pass:

- ``uniqueness``: SGBM's uniqueness ratio (the best cost beats the second best by this percent);
- ``lr_tolerance``: a left-right check against SGBM run on the mirrored pair (the right view's
  disparity by flipping and swapping the images), in pixels;
- ``speckle_size`` / ``speckle_range``: SGBM's speckle filter (small disconnected blobs dropped);
- ``min_disparity``: matches below this many pixels are dropped (the far field and the sky,
  where a pixel of error is a large depth error and SGBM's zero-disparity ties are common);
- ``agree_network``: optionally, a match is kept only where a reference network (the starting
  weights) agrees within this many pixels (null: off). Two independent matchers rarely make the
  same mistake, so this removes most gross errors, at the price of labelling none of the pixels
  where the network is wrong by more than the tolerance.

``proxy_labels(left, right, cfg) -> (disparity, confident)``; ``ProxyLabelDataset`` adds them to
any dataset's samples as ``proxy`` / ``proxy_valid`` (computed once per pair and kept), for the
``coteach.proxy`` loss. The precision of these tests against ground truth on real pairs is in
docs/BENCHMARKS.md ("Proxy labels"). Defaults: ``config/train.yaml``, section ``proxy``.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch.utils.data import Dataset

from cot_stereo_ros.baselines import sgbm_matcher
from cot_stereo_ros.datasets.torch_datasets import image_array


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


class ProxyLabelDataset(Dataset):
    """``base``'s samples plus ``proxy`` (1xHxW float32) and ``proxy_valid`` (1xHxW bool), computed
    from the sample's own images on first use and kept in memory (a training set is a few hundred
    pairs at most; each label costs two SGBM runs). ``as_truth``: store them as ``disp`` / ``valid``
    instead, the targets of a supervised run (``train.py``'s ``dataset.proxy_sources``)."""

    def __init__(self, base: Dataset, cfg: ProxyConfig | Mapping[str, Any] | None = None,
                 reference: Reference | None = None, as_truth: bool = False) -> None:
        self.base, self.as_truth = base, as_truth
        self.cfg = cfg if isinstance(cfg, ProxyConfig) else ProxyConfig.from_dict(cfg)
        if self.cfg.agree_network is not None and reference is None:
            raise ProxyError("proxy agree_network is set but no reference network was given")
        self.reference = reference
        self._labels: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self.base)

    def describe(self) -> str:
        inner = getattr(self.base, "describe", None)
        return f"{inner() if callable(inner) else type(self.base).__name__} + SGBM proxy labels"

    def precompute(self, progress: bool = False) -> dict[str, float]:
        """Label every pair now (so training steps, and the timing of a few, do not pay for it);
        returns {"pairs", "labelled_fraction", "seconds"}."""
        import time

        t0 = time.monotonic()
        items = range(len(self))
        if progress:
            from tqdm import tqdm

            items = tqdm(items, desc="proxy labels", unit="pair")
        kept = total = 0
        for i in items:
            valid = self._label(i)[1]
            kept += int(valid.sum())
            total += valid.numel()
        return {"pairs": len(self), "labelled_fraction": kept / max(total, 1), "seconds": time.monotonic() - t0}

    def _label(self, i: int, sample: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if i not in self._labels:
            sample = self.base[i] if sample is None else sample
            d, ok = proxy_labels(image_array(sample["left"]), image_array(sample["right"]), self.cfg, self.reference)
            self._labels[i] = (torch.from_numpy(d)[None], torch.from_numpy(ok)[None])
        return self._labels[i]

    def __getitem__(self, i: int) -> dict:
        sample = dict(self.base[i])
        label = self._label(i, sample)
        if self.as_truth:  # sparse targets of a supervised run (real pairs beside synthetic ones)
            sample["disp"], sample["valid"] = label
        else:
            sample["proxy"], sample["proxy_valid"] = label
        return sample


def labelled(dataset: Dataset, cfg: ProxyConfig | Mapping[str, Any] | None,
             start: torch.nn.Module | str | Path | None = None) -> ProxyLabelDataset:
    """``dataset`` with proxy labels; the ``agree_network`` test, when on, compares with ``start``
    (the starting network, or its checkpoint path, loaded only then)."""
    pcfg = cfg if isinstance(cfg, ProxyConfig) else ProxyConfig.from_dict(cfg)
    reference = None
    if pcfg.agree_network is not None:
        if start is None:
            raise ProxyError("proxy.agree_network needs starting weights to compare with (not --init scratch)")
        if not isinstance(start, torch.nn.Module):
            from cot_stereo_ros.models import load_checkpoint

            start = load_checkpoint(start)[0]
        reference = network_reference(start)
    return ProxyLabelDataset(dataset, pcfg, reference)


def network_reference(model: torch.nn.Module) -> Reference:
    """``reference`` for the ``agree_network`` test: a frozen copy of ``model`` through the engine."""
    import copy

    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(copy.deepcopy(model).cpu().eval(), occlusion="none")
    return lambda left, right: engine.infer(left, right).disparity
