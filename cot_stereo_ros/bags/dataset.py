"""Torch dataset over a pair cache (a recorded drive): the sample-dict contract, no ground truth.

Samples are ``{"left": 3xHxW float [0, 1], "right": 3xHxW float [0, 1], "index": int}``; a drive
has no ``disp``/``valid``/``occ`` (the co-teaching trainer needs none). ``split_indices`` holds out
the END of the drive (a contiguous stretch, so near-identical neighbours of training frames do not
leak into the held-out set).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from cot_stereo_ros.bags.cache import PairCache


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 RGB -> 3xHxW float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)


def split_indices(n: int, val_fraction: float = 0.1, min_val: int = 1) -> tuple[list[int], list[int]]:
    """(train, held-out) indices: the last ``val_fraction`` of the drive is held out.

    With fewer than 2 pairs nothing can be held out (held-out list empty).
    """
    if n < 2 or val_fraction <= 0:
        return list(range(n)), []
    n_val = min(n - 1, max(min_val, int(round(n * val_fraction))))
    return list(range(n - n_val)), list(range(n - n_val, n))


class BagPairDataset(Dataset):
    """Pairs of a :class:`PairCache`, optionally a subset of its indices."""

    def __init__(self, cache: PairCache, indices: Sequence[int] | None = None) -> None:
        self.cache = cache
        self.indices = list(range(len(cache))) if indices is None else list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        j = self.indices[i]
        left, right = self.cache.load(j)
        return {"left": to_tensor(left), "right": to_tensor(right), "index": j}
