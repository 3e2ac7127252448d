"""Torch datasets yielding the sample-dict contract (docs/ARCHITECTURE.md):

``left``, ``right``: ``3xHxW`` float32 in [0, 1]; where known ``disp`` (``1xHxW`` float32, left
view, pixels), ``valid`` (``1xHxW`` bool: pixels with ground truth) and ``occ`` (``1xHxW`` bool:
true occlusion). Only tensors go in the dict, so the default collate works.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch.utils.data import Dataset


def _image(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float().div_(255.0)


def image_array(t: torch.Tensor) -> np.ndarray:
    """The inverse of a sample's image tensor: 3xHxW float in [0, 1] -> HxWx3 uint8 (rounded)."""
    return (t.detach().permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


def _plane(a: np.ndarray, dtype=None) -> torch.Tensor:
    t = torch.from_numpy(np.ascontiguousarray(a))[None]
    return t if dtype is None else t.to(dtype)


def sample_dict(left: np.ndarray, right: np.ndarray, disp: np.ndarray | None = None,
                valid: np.ndarray | None = None, occ: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """The contract dict from numpy arrays (uint8 HxWx3 images, HxW maps)."""
    out = {"left": _image(left), "right": _image(right)}
    if disp is not None:
        out["disp"] = _plane(disp.astype(np.float32, copy=False))
        out["valid"] = _plane(np.isfinite(disp) & (disp >= 0) if valid is None else valid.astype(bool))
    if occ is not None:
        out["occ"] = _plane(occ.astype(bool))
    return out


def _crop_box(h: int, w: int, size: tuple[int, int] | None, rng: np.random.Generator) -> tuple[int, int, int, int]:
    if size is None:
        return 0, h, 0, w
    ch, cw = int(size[0]), int(size[1])
    if ch > h or cw > w:
        raise ValueError(f"crop size {ch}x{cw} (h x w) is larger than the rendered image {h}x{w}")
    y0 = int(rng.integers(0, h - ch + 1))
    x0 = int(rng.integers(0, w - cw + 1))
    return y0, y0 + ch, x0, x0 + cw


class SyntheticStereoDataset(Dataset):
    """``n`` procedural scenes rendered on the fly: item ``i`` is scene ``seed * 1_000_003 + i``.

    ``cfg``: overrides of ``config/synthetic.yaml`` (e.g. ``{"render_scale": 0.5}`` to render at
    half resolution: the rig scales, disparities with it). ``size=(h, w)``: a random crop (the
    same window on both views, so epipolar lines stay put; deterministic per item), or None for
    the full image. ``domain``: the synthetic domain preset (``default``/``shifted``).
    Samples carry ``disp``, ``valid`` (``metrics.truth_valid``: every surface, not the sky) and ``occ``.
    """

    def __init__(self, n: int, seed: int = 0, cfg: Mapping[str, Any] | None = None,
                 size: tuple[int, int] | None = None, domain: str | None = None) -> None:
        from cot_stereo_ros.synthetic.scenes import make_rig, synthetic_config

        if n < 0:
            raise ValueError(f"dataset size must be >= 0, got {n}")
        self.n, self.seed, self.size, self.domain = int(n), int(seed), size, domain
        self.cfg = dict(cfg or {})
        eff = synthetic_config(self.cfg, domain)  # validates the overrides now, not in a worker
        rig = make_rig(eff)
        if size is not None and (size[0] > rig.height or size[1] > rig.width):
            raise ValueError(f"crop size {size[0]}x{size[1]} (h x w) exceeds the render size {rig.height}x{rig.width}")

    def __len__(self) -> int:
        return self.n

    def describe(self) -> str:
        """Provenance text: how many scenes, which seeds and domain."""
        return (f"{self.n} synthetic scenes (seed {self.seed}, domain {self.domain or 'default'}"
                f"{', ' + str(self.cfg) if self.cfg else ''})")

    def scene_seed(self, i: int) -> int:
        return self.seed * 1_000_003 + int(i)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        from cot_stereo_ros.synthetic.scenes import render_pair

        if not -self.n <= i < self.n:
            raise IndexError(f"index {i} out of range for {self.n} scenes")
        i = i % self.n
        s = render_pair(self.scene_seed(i), self.cfg, self.domain)
        y0, y1, x0, x1 = _crop_box(*s.disp_left.shape, self.size, np.random.default_rng([self.seed, i, 7]))
        c = (slice(y0, y1), slice(x0, x1))
        return sample_dict(s.left[c], s.right[c], s.disp_left[c], s.valid[c], s.occ_left[c])


class FolderStereoDataset(Dataset):
    """Pairs of a dataset folder on disk (KITTI 2012/2015, Middlebury, Scene Flow, our synthetic
    folders: see ``datasets.readers``), with ground truth where the folder has it."""

    def __init__(self, root: str | Path, layout: str | None = None) -> None:
        from cot_stereo_ros.datasets.readers import open_folder

        self.reader = open_folder(root, layout)

    def __len__(self) -> int:
        return len(self.reader)

    def describe(self) -> str:
        """Provenance text: layout, folder, size."""
        return f"{self.reader.layout} folder {self.reader.root} ({len(self)} pairs)"

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        p = self.reader[i]
        return sample_dict(p.left, p.right, p.disp, p.valid, p.occ)


class FolderImageDataset(FolderStereoDataset):
    """The images of a dataset folder without its ground truth (``left``, ``right`` only): real
    pairs used without labels (proxy supervision, adaptation)."""

    def describe(self) -> str:
        return f"{self.reader.layout} folder {self.reader.root} ({len(self)} pairs, images only)"

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return sample_dict(*self.reader.images(i))
