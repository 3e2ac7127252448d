"""Camera realism for supervised training: what real stereo cameras do to a pair that a renderer does not.

Applied to a batch of pairs after cropping, before the network (``camera`` section of
``config/train.yaml``; supervised mode), with per-sample parameters from the step's generator:

- **grey** (both views, probability ``grey_prob``): luminance in all three channels, as ETH3D's
  and many robot cameras' mono images reach the network;
- **vertical misalignment** (probability ``misalign_prob``): the right view shifted vertically by
  up to ``misalign_px`` (sub-pixel, bilinear): real rectification is never perfect;
- **exposure**: per-view gain and gamma (auto-exposure of two cameras never agrees);
- **vignetting**: per view, ``1 - k r^2`` with ``k`` up to ``vignetting``;
- **defocus**: per-view Gaussian blur up to ``blur_sigma`` px (probability ``blur_prob``);
- **sensor noise**: per view, shot noise (std ``shot * sqrt(I)``) plus read noise (``read``);
- **JPEG** (probability ``jpeg_prob``): both views compressed at one quality in ``jpeg_quality``
  (compressed image transport, recorded bags).

Disparity, validity and occlusion are untouched: every effect is photometric except the
misalignment, which a network must learn to tolerate (its truth is the unshifted one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from cot_stereo_ros.datasets.torch_datasets import image_array

from .augment import _blur


class CameraError(ValueError):
    """A camera-realism setting that cannot be used."""


@dataclass
class CameraConfig:
    """Ranges of the effects (module doc); no defaults here: they are ``config/train.yaml``'s ``camera``."""

    enabled: bool
    grey_prob: float
    misalign_prob: float
    misalign_px: float
    gain: float
    gamma: float
    vignetting: float
    blur_prob: float
    blur_sigma: float
    shot: float
    read: float
    jpeg_prob: float
    jpeg_quality: tuple[int, int]

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None = None) -> "CameraConfig":
        from cot_stereo_ros.config import check_ranges, config_path, load_yaml

        merged = {**dict(load_yaml(config_path("train.yaml"))["camera"]), **dict(cfg or {})}
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(merged) - known)
        if unknown:
            raise CameraError(f"unknown camera key(s) {unknown} (known: {sorted(known)})")
        q = merged.get("jpeg_quality")
        if not (isinstance(q, (list, tuple)) and len(q) == 2 and 1 <= int(q[0]) <= int(q[1]) <= 100):
            raise CameraError(f"camera.jpeg_quality must be [low, high] within 1..100, got {q!r}")
        merged["jpeg_quality"] = (int(q[0]), int(q[1]))
        out = cls(**merged)
        check_ranges(out, "camera", CameraError, ("grey_prob", "misalign_prob", "blur_prob", "jpeg_prob"),
                     ("misalign_px", "gain", "gamma", "vignetting", "blur_sigma", "shot", "read"))
        return out


def _u(g: torch.Generator, b: int, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(b, generator=g)


def _shift_rows(x: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """Sample each image at ``y + dy`` (bilinear, border): a vertical sub-pixel shift per sample."""
    b, _, h, w = x.shape
    ys = torch.arange(h, dtype=x.dtype).view(1, h, 1) + dy.view(b, 1, 1).to(x.dtype)
    xs = torch.arange(w, dtype=x.dtype).view(1, 1, w)
    grid = torch.stack((2 * xs.expand(b, h, w) / max(w - 1, 1) - 1, 2 * ys.expand(b, h, w) / max(h - 1, 1) - 1), -1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=True)


def _vignette(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    b, _, h, w = x.shape
    yy = (torch.arange(h, dtype=x.dtype) - (h - 1) / 2).view(1, 1, h, 1) / (h / 2)
    xx = (torch.arange(w, dtype=x.dtype) - (w - 1) / 2).view(1, 1, 1, w) / (w / 2)
    r2 = (xx**2 + yy**2) / 2.0  # 1 at the corners
    return x * (1.0 - k.view(b, 1, 1, 1).to(x.dtype) * r2)


def _jpeg(x: torch.Tensor, quality: int) -> torch.Tensor:
    """One image 3xHxW in [0, 1] through a JPEG encode/decode at ``quality``."""
    img = image_array(x)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    out = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else img
    return torch.from_numpy(out).permute(2, 0, 1).to(x.dtype) / 255.0


def apply_camera(cfg: CameraConfig, left: torch.Tensor, right: torch.Tensor,
                 generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """The pair as real cameras would have delivered it (module doc); Bx3xHxW in [0, 1], CPU or GPU."""
    if not cfg.enabled:
        return left, right
    device = left.device
    left, right = left.detach().float().cpu(), right.detach().float().cpu()
    b = left.shape[0]
    g = generator
    grey = torch.rand(b, generator=g) < cfg.grey_prob
    misalign = (torch.rand(b, generator=g) < cfg.misalign_prob) * _u(g, b, -cfg.misalign_px, cfg.misalign_px)
    jpeg = torch.rand(b, generator=g) < cfg.jpeg_prob
    quality = torch.randint(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1, (b,), generator=g)
    out = []
    for view, x in (("left", left), ("right", right)):
        if view == "right":
            x = _shift_rows(x, misalign)
        gain = torch.exp(_u(g, b, -math.log1p(cfg.gain), math.log1p(cfg.gain))).view(b, 1, 1, 1)
        gamma = torch.exp(_u(g, b, -math.log1p(cfg.gamma), math.log1p(cfg.gamma))).view(b, 1, 1, 1)
        x = (x * gain).clamp(0, 1) ** gamma
        x = _vignette(x, _u(g, b, 0.0, cfg.vignetting))
        sigma = torch.where(torch.rand(b, generator=g) < cfg.blur_prob, _u(g, b, 0.0, cfg.blur_sigma), torch.zeros(b))
        x = _blur(x, sigma)
        shot, read = _u(g, b, 0.0, cfg.shot).view(b, 1, 1, 1), _u(g, b, 0.0, cfg.read).view(b, 1, 1, 1)
        noise = torch.randn(x.shape, generator=g) * (shot * x.clamp_min(0).sqrt() + read)
        x = (x + noise).clamp(0, 1)
        out.append(x)
    left, right = out
    y = (0.299 * left[:, 0] + 0.587 * left[:, 1] + 0.114 * left[:, 2])[:, None].expand_as(left)
    yr = (0.299 * right[:, 0] + 0.587 * right[:, 1] + 0.114 * right[:, 2])[:, None].expand_as(right)
    gm = grey.view(b, 1, 1, 1)
    left, right = torch.where(gm, y, left), torch.where(gm, yr, right)
    for i in range(b):
        if jpeg[i]:
            left[i], right[i] = _jpeg(left[i], int(quality[i])), _jpeg(right[i], int(quality[i]))
    return left.to(device), right.to(device)


def camera_copy(cfg: CameraConfig, left: np.ndarray, right: np.ndarray,
                generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """:func:`apply_camera` on one pair of HxWx3 uint8 images (a rendered scene as a camera
    would deliver it), uint8 in and out."""
    lt, rt = (torch.from_numpy(x).permute(2, 0, 1)[None].float() / 255.0 for x in (left, right))
    lt, rt = apply_camera(cfg, lt, rt, generator)
    return image_array(lt[0]), image_array(rt[0])
