"""Proxy labels: confident classical matches as sparse training targets (Tonioni et al., ICCV 2017).

The confident matches themselves (OpenCV SGBM and its confidence tests, :class:`ProxyConfig`) are
:mod:`cot_stereo_ros.confident`, shared with the engine's ``fuse_sgbm``; their names are
re-exported here.

``proxy_labels(left, right, cfg) -> (disparity, confident)``; ``ProxyLabelDataset`` adds them to
any dataset's samples as ``proxy`` / ``proxy_valid`` (computed once per pair and kept), for the
``coteach.proxy`` loss. The precision of these tests against ground truth on real pairs is in
docs/BENCHMARKS.md ("Proxy labels"). Defaults: ``config/train.yaml``, section ``proxy``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch
from torch.utils.data import Dataset

from cot_stereo_ros.confident import ProxyConfig, ProxyError, Reference, proxy_labels  # noqa: F401 (the API)
from cot_stereo_ros.datasets.torch_datasets import image_array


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
