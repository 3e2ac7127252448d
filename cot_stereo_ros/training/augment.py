"""Stereo-consistent augmentation T_img / T_disp / T_occ (paper Sec. 2.1, after Liu et al. 2020).

Rectified stereo must stay rectified, so only transforms that keep epipolar lines horizontal and
shared by both views are used:

- **spatial**: one crop window (same vertical offset) and one scale ``(sx, sy)`` for both views,
  resampled back to the input size (zoom in or out: log-uniform, so the mean factor is ~1; with
  zoom-in only, the self-taught target ``sx * D`` amplifies any disparity bias of the teacher
  step after step, which we measured to drive predictions out of range); a horizontal shift ``t`` of
  the right view relative to the
  left; a horizontal flip only together with a left/right swap (``L' = flip(R)``,
  ``R' = flip(L)``, target ``flip(D_R)``, mask ``flip(M_R)``). The disparity target becomes
  ``d' = sx * d(T^-1 p') + t``. Never a rotation, relative vertical shift or relative zoom.
- **occlusion**: random noise patches pasted into the right image; the teacher's target and mask
  stay those of the original pair, so the newly occluded pixels are supervised from context.
- **appearance**: brightness, contrast, saturation, gamma and blur with one parameter set for both
  views, plus Gaussian noise and a small per-view gain (exposure mismatch). Targets unchanged.

Parameters are sampled once per batch (``sample``, per-sample values, from a caller-supplied
``torch.Generator`` for reproducibility) and then applied identically by
``transform_images`` (T_img), ``transform_disparity`` (T_disp) and ``transform_mask`` (T_occ).
All work on batched tensors on any device; the output has the input's size.

Derivation of the target: with ``L~(x') = L(ox + x'/sx)`` and ``R~(u) = R(ox + (u + t)/sx)``,
``L(x) = R(x - d(x))`` gives ``L~(x') = R~(x' - (sx * d + t))``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import torch
import torch.nn.functional as F


class AugmentError(ValueError):
    """An augmentation setting that cannot be used."""


@dataclass
class AugmentConfig:
    """Ranges of the random transforms (defaults are the shipped ones in config/train.yaml)."""

    spatial: bool = True
    scale: tuple[float, float] = (0.8, 1.25)  # shared zoom factor s, log-uniform (< 1: zoom out, border invalid)
    aspect: float = 0.05  # sx = s * a, sy = s / a with a in [1 / (1 + aspect), 1 + aspect]
    shift: float = 4.0  # right-view horizontal shift t in [-shift, shift] px (target + t)
    flip: float = 0.5  # probability of a horizontal flip with left/right swap
    occlusion: bool = True
    patches: int = 3  # up to this many noise patches in the right image
    patch_prob: float = 0.5  # each patch appears with this probability
    patch_size: tuple[float, float] = (0.05, 0.2)  # patch side as a fraction of H and W
    appearance: bool = True
    brightness: float = 0.1  # additive, in [-b, b]
    contrast: float = 0.2  # factor in [1 - c, 1 + c] around 0.5
    saturation: float = 0.2  # factor in [1 - s, 1 + s]
    gamma: tuple[float, float] = (0.8, 1.25)  # log-uniform
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)  # px, 5-tap Gaussian
    noise: float = 0.02  # Gaussian noise std drawn in [0, noise], independent per view
    gain: float = 0.05  # per-view gain in [1 - g, 1 + g]
    max_disp: float | None = None  # targets outside [0, max_disp) are marked invalid (as are zoomed-out borders)

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None) -> "AugmentConfig":
        """Build from a config mapping; unknown keys and bad ranges are one clear AugmentError."""
        cfg = dict(cfg or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise AugmentError(f"unknown augment key(s) {unknown} (known: {sorted(known)})")
        for key in ("scale", "gamma", "blur_sigma", "patch_size"):
            if key in cfg:
                v = cfg[key]
                if not (isinstance(v, (list, tuple)) and len(v) == 2 and float(v[0]) <= float(v[1])):
                    raise AugmentError(f"augment.{key} must be [low, high] with low <= high, got {v!r}")
                cfg[key] = (float(v[0]), float(v[1]))
        out = cls(**cfg)
        if out.scale[0] <= 0.0:
            raise AugmentError(f"augment.scale must be positive, got {out.scale}")
        from cot_stereo_ros.config import check_ranges

        check_ranges(out, "augment", AugmentError, ("flip", "patch_prob", "blur_prob"),
                     ("aspect", "shift", "brightness", "contrast", "saturation", "noise", "gain"))
        return out


@dataclass
class AugmentParams:
    """One batch's sampled transform (all per-sample tensors of length B, or B x ... maps)."""

    flip: torch.Tensor  # B bool
    sx: torch.Tensor
    sy: torch.Tensor
    ox: torch.Tensor  # source window offset, px
    oy: torch.Tensor
    shift: torch.Tensor  # right-view shift t, px
    patch_mask: torch.Tensor | None  # Bx1xHxW bool, in the output frame
    patch_noise: torch.Tensor | None  # Bx3xHxW
    appearance: dict[str, torch.Tensor] | None


def _uniform(g: torch.Generator, n: int, lo: float, hi: float, device) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, device=device)


def sample(cfg: AugmentConfig, shape: tuple[int, int, int], generator: torch.Generator, device=None) -> AugmentParams:
    """Draw one set of per-sample parameters for a batch of shape ``(B, H, W)``."""
    b, h, w = shape
    g, dev = generator, device if device is not None else generator.device
    u = lambda lo, hi: _uniform(g, b, lo, hi, dev)  # noqa: E731
    if cfg.spatial:
        s = torch.exp(u(math.log(cfg.scale[0]), math.log(cfg.scale[1])))
        a = torch.exp(u(-math.log1p(cfg.aspect), math.log1p(cfg.aspect)))
        sx, sy = s * a, s / a
        # zoom in: the window lies inside the image; zoom out: the image lies inside the window
        ox = torch.rand(b, generator=g, device=dev) * (w - 1) * (1.0 - 1.0 / sx)
        oy = torch.rand(b, generator=g, device=dev) * (h - 1) * (1.0 - 1.0 / sy)
        shift = u(-cfg.shift, cfg.shift)
        flip = torch.rand(b, generator=g, device=dev) < cfg.flip
    else:
        sx = sy = torch.ones(b, device=dev)
        ox = oy = shift = torch.zeros(b, device=dev)
        flip = torch.zeros(b, dtype=torch.bool, device=dev)
    patch_mask = patch_noise = None
    if cfg.occlusion and cfg.patches > 0:
        p = cfg.patches
        on = torch.rand(b, p, generator=g, device=dev) < cfg.patch_prob
        ph = (cfg.patch_size[0] + (cfg.patch_size[1] - cfg.patch_size[0]) * torch.rand(b, p, generator=g, device=dev)) * h
        pw = (cfg.patch_size[0] + (cfg.patch_size[1] - cfg.patch_size[0]) * torch.rand(b, p, generator=g, device=dev)) * w
        y0 = torch.rand(b, p, generator=g, device=dev) * (h - ph)
        x0 = torch.rand(b, p, generator=g, device=dev) * (w - pw)
        ys = torch.arange(h, device=dev).view(1, 1, h, 1).float()
        xs = torch.arange(w, device=dev).view(1, 1, 1, w).float()
        inside = (
            (ys >= y0[..., None, None]) & (ys < (y0 + ph)[..., None, None])
            & (xs >= x0[..., None, None]) & (xs < (x0 + pw)[..., None, None])
            & on[..., None, None]
        )  # B x P x H x W
        patch_mask = inside.any(1, keepdim=True)
        patch_noise = torch.rand(b, 3, h, w, generator=g, device=dev)
    appearance = None
    if cfg.appearance:
        appearance = {
            "brightness": u(-cfg.brightness, cfg.brightness),
            "contrast": u(1 - cfg.contrast, 1 + cfg.contrast),
            "saturation": u(1 - cfg.saturation, 1 + cfg.saturation),
            "gamma": torch.exp(u(math.log(cfg.gamma[0]), math.log(cfg.gamma[1]))),
            "sigma": torch.where(torch.rand(b, generator=g, device=dev) < cfg.blur_prob, u(*cfg.blur_sigma),
                                 torch.zeros(b, device=dev)),
            "gain_left": u(1 - cfg.gain, 1 + cfg.gain),
            "gain_right": u(1 - cfg.gain, 1 + cfg.gain),
            "noise_left": u(0, cfg.noise).view(b, 1, 1, 1) * torch.randn(b, 3, h, w, generator=g, device=dev),
            "noise_right": u(0, cfg.noise).view(b, 1, 1, 1) * torch.randn(b, 3, h, w, generator=g, device=dev),
        }
    return AugmentParams(flip, sx, sy, ox, oy, shift, patch_mask, patch_noise, appearance)


def _flip_swap(p: AugmentParams, left_view: torch.Tensor, right_view: torch.Tensor) -> torch.Tensor:
    """The new left-view tensor: ``flip(right_view)`` where flipped, else ``left_view``."""
    f = p.flip.view(-1, 1, 1, 1)
    return torch.where(f, right_view.flip(-1), left_view)


def _source(p: AugmentParams, b: int, h: int, w: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Source coordinates ``(ox + x'/sx, oy + y'/sy)`` of every output pixel of the left view."""
    xs = torch.arange(w, device=device, dtype=dtype).view(1, 1, w)
    ys = torch.arange(h, device=device, dtype=dtype).view(1, h, 1)
    x_src = p.ox.view(b, 1, 1).to(dtype) + xs / p.sx.view(b, 1, 1).to(dtype)
    y_src = p.oy.view(b, 1, 1).to(dtype) + ys / p.sy.view(b, 1, 1).to(dtype)
    return x_src.expand(b, h, w), y_src.expand(b, h, w)


def _resample(p: AugmentParams, x: torch.Tensor, shift: bool) -> torch.Tensor:
    """Sample ``x`` at ``(ox + (x' + t)/sx, oy + y'/sy)`` (``t = 0`` unless ``shift``), bilinear, border."""
    b, _, h, w = x.shape
    xs = torch.arange(w, device=x.device, dtype=x.dtype).view(1, 1, w)
    ys = torch.arange(h, device=x.device, dtype=x.dtype).view(1, h, 1)
    t = p.shift.view(b, 1, 1).to(x.dtype) if shift else 0.0
    x_src = p.ox.view(b, 1, 1).to(x.dtype) + (xs + t) / p.sx.view(b, 1, 1).to(x.dtype)
    y_src = p.oy.view(b, 1, 1).to(x.dtype) + ys / p.sy.view(b, 1, 1).to(x.dtype)
    x_src, y_src = x_src.expand(b, h, w), y_src.expand(b, h, w)
    grid = torch.stack((2 * x_src / max(w - 1, 1) - 1, 2 * y_src / max(h - 1, 1) - 1), dim=-1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=True)


def _blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Per-sample separable 5-tap Gaussian blur; ``sigma == 0`` leaves the sample unchanged."""
    b, c, h, w = x.shape
    taps = torch.arange(-2, 3, device=x.device, dtype=x.dtype)
    k = torch.exp(-(taps**2) / (2 * sigma.to(x.dtype).clamp_min(1e-3).view(b, 1) ** 2))
    k = (k / k.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (B*C) x 5
    y = F.pad(x.reshape(1, b * c, h, w), (2, 2, 2, 2), mode="replicate")
    y = F.conv2d(y, k.view(b * c, 1, 1, 5), groups=b * c)
    y = F.conv2d(y, k.view(b * c, 1, 5, 1), groups=b * c)
    return y.view(b, c, h, w)


def _appearance(a: dict[str, torch.Tensor], x: torch.Tensor, view: str) -> torch.Tensor:
    v = lambda k: a[k].view(-1, 1, 1, 1).to(x.dtype)  # noqa: E731
    x = x + v("brightness")
    x = (x - 0.5) * v("contrast") + 0.5
    gray = x.mean(1, keepdim=True)
    x = gray + (x - gray) * v("saturation")
    x = x.clamp(0.0, 1.0) ** v("gamma")
    x = _blur(x, a["sigma"])
    x = x * v(f"gain_{view}") + a[f"noise_{view}"].to(x.dtype)
    return x.clamp(0.0, 1.0)


def transform_images(p: AugmentParams, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """T_img: the augmented pair ``(I~l, I~r)`` (spatial, then occlusion patches, then appearance)."""
    new_left, new_right = _flip_swap(p, left, right), _flip_swap(p, right, left)
    new_left, new_right = _resample(p, new_left, shift=False), _resample(p, new_right, shift=True)
    if p.patch_mask is not None:
        new_right = torch.where(p.patch_mask, p.patch_noise.to(new_right.dtype), new_right)
    if p.appearance is not None:
        new_left, new_right = _appearance(p.appearance, new_left, "left"), _appearance(p.appearance, new_right, "right")
    return new_left, new_right


def transform_disparity(
    p: AugmentParams, d_left: torch.Tensor, d_right: torch.Tensor, max_disp: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """T_disp: the target ``D~ = sx * D(T^-1 p') + t`` in the augmented left view, and its validity.

    ``d_right`` (the right-view disparity) is needed for flipped samples. Pixels whose target
    falls outside ``[0, max_disp)`` are invalid (a network cannot predict them), and so are the
    border pixels of a zoomed-out sample, whose source lies outside the original image.
    """
    d = _resample(p, _flip_swap(p, d_left, d_right), shift=False)
    d = d * p.sx.view(-1, 1, 1, 1).to(d.dtype) + p.shift.view(-1, 1, 1, 1).to(d.dtype)
    b, _, h, w = d.shape
    x_src, y_src = _source(p, b, h, w, d.dtype, d.device)
    inside = (x_src >= 0) & (x_src <= w - 1) & (y_src >= 0) & (y_src <= h - 1)  # zoom-out borders
    valid = (d >= 0) & inside[:, None]
    if max_disp is not None:
        valid = valid & (d < max_disp)
    return d, valid


def transform_mask(p: AugmentParams, m_left: torch.Tensor, m_right: torch.Tensor) -> torch.Tensor:
    """T_occ: a left-view map (e.g. visibility 1 - O) moved into the augmented left view."""
    return _resample(p, _flip_swap(p, m_left, m_right).to(torch.float32), shift=False)
