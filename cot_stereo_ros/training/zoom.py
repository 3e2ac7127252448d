"""Scale augmentation of training samples: one sample resized before its crop, truth scaled with it.

Stereo networks generalise across cameras only if they have seen one scene at many scales
(RAFT-Stereo's and most Scene Flow recipes draw a random zoom per sample). Without it the network
knows one pixel size of texture and one disparity range per scene family, and the realtime profile
runs it on images it never saw at that size (``scale`` 0.7).

``draw_zoom`` picks ``(sx, sy)``: a log-uniform zoom ``s`` in ``zoom`` times a log-uniform
stretch ``a`` (``sx = s a``, ``sy = s / a``: the epipolar lines stay horizontal), raised where
needed so the zoomed image still holds the crop. ``zoom_sample`` applies it to every map of a
sample (the dict contract of ``datasets.torch_datasets``): images with antialiased bilinear
resampling, disparities and masks nearest (no value between a foreground and a background
disparity is invented), disparities multiplied by the realised ``sx``. The right view is
resampled the same way, so ``L(x) = R(x - d)`` becomes ``L'(x') = R'(x' - sx d)`` exactly.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

#: sample keys that are images (bilinear), disparities (nearest, times sx) and masks (nearest)
IMAGE_KEYS = ("left", "right")
DISPARITY_KEYS = ("disp", "proxy")


class ZoomError(ValueError):
    """A zoom setting that cannot be used."""


def check_zoom(zoom: Sequence[float] | None, stretch: float) -> tuple[float, float] | None:
    """``data.zoom`` as ``(low, high)`` (or None: off); a bad range is one ZoomError."""
    if stretch < 0:
        raise ZoomError(f"data.zoom_stretch must be >= 0, got {stretch}")
    if zoom is None:
        return None
    if not (isinstance(zoom, (list, tuple)) and len(zoom) == 2 and 0 < float(zoom[0]) <= float(zoom[1])):
        raise ZoomError(f"data.zoom must be [low, high] with 0 < low <= high, or null; got {zoom!r}")
    return float(zoom[0]), float(zoom[1])


def draw_zoom(rng: np.random.Generator, zoom: tuple[float, float], stretch: float, size: tuple[int, int],
              crop: tuple[int, int] | None) -> tuple[float, float]:
    """``(sx, sy)`` for one sample of ``size = (h, w)``, no smaller than lets ``crop`` fit."""
    s = math.exp(rng.uniform(math.log(zoom[0]), math.log(zoom[1])))
    a = math.exp(rng.uniform(-math.log1p(stretch), math.log1p(stretch)))
    sx, sy = s * a, s / a
    if crop is not None:
        h, w = size
        grow = max(1.0, crop[0] / (h * sy), crop[1] / (w * sx))
        sx, sy = sx * grow, sy * grow
    return sx, sy


def zoom_sample(sample: Mapping[str, torch.Tensor], sx: float, sy: float,
                min_size: tuple[int, int] = (1, 1)) -> dict[str, torch.Tensor]:
    """Every map of ``sample`` resized by ``(sx, sy)``; disparities scaled by the realised x factor.

    The output is at least ``min_size`` (h, w), so rounding never leaves it smaller than a crop.
    """
    h, w = sample["left"].shape[-2:]
    nh, nw = max(int(round(h * sy)), min_size[0]), max(int(round(w * sx)), min_size[1])
    if (nh, nw) == (h, w):
        return dict(sample)
    out: dict[str, torch.Tensor] = {}
    for key, value in sample.items():
        if key in IMAGE_KEYS:
            out[key] = F.interpolate(value[None], size=(nh, nw), mode="bilinear", align_corners=False,
                                     antialias=nh < h or nw < w)[0].clamp_(0.0, 1.0)
        else:
            resized = F.interpolate(value[None].float(), size=(nh, nw), mode="nearest-exact")[0]
            if key in DISPARITY_KEYS:
                out[key] = resized * (nw / w)
            else:
                out[key] = resized.to(value.dtype)
    return out
