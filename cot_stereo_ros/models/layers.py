"""Layers shared by the backbones: conv blocks, cost volumes, soft-argmin, convex upsampling."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_act(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1,
             slope: float = 0.2) -> nn.Sequential:
    """Conv2d (with bias, no normalisation) + LeakyReLU."""
    pad = dilation * (k // 2)
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation),
                         nn.LeakyReLU(slope, inplace=True))


class ResBlock(nn.Module):
    """Two 3x3 convs with a residual connection (no normalisation: batch-size independent)."""

    def __init__(self, ch: int, dilation: int = 1, slope: float = 0.2) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, 1, dilation, dilation=dilation)
        self.c2 = nn.Conv2d(ch, ch, 3, 1, dilation, dilation=dilation)
        self.act = nn.LeakyReLU(slope, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.c2(self.act(self.c1(x))))


class ResidualBranch(nn.Module):
    """x + conv(act(conv(x))) with the second conv zero-initialised: it starts as the identity, so a
    trained network grown by it computes what it did and training continues from there."""

    def __init__(self, ch: int, dilation: int = 1, slope: float = 0.2) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, 1, dilation, dilation=dilation)
        self.c2 = nn.Conv2d(ch, ch, 3, 1, dilation, dilation=dilation)
        nn.init.zeros_(self.c2.weight)
        nn.init.zeros_(self.c2.bias)
        self.act = nn.LeakyReLU(slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.c2(self.act(self.c1(x)))


def groupwise_correlation(fl: torch.Tensor, fr: torch.Tensor, levels: int, groups: int) -> torch.Tensor:
    """BxCxHxW features -> (B*D)xGxHxW group-wise correlation (GwcNet): channel groups' dot products.

    Group g holds channels g, g + G, g + 2G, ... (interleaved: the features come from a learned
    1x1 projection, so any fixed assignment is as good). All shifts are one product with an
    unfolded (overlapping, copy-free) view of the right features, and the group sums one GEMM
    with a 0/1 channel-to-group matrix: 1.5x faster on CPU than a loop over levels (docs/EXPERIMENTS.md).
    Entry [b * D + d, g, y, x] = <fl_g(x), fr_g(x - d)>, 0 where x < d: one 2D map per (pair,
    disparity) for level-shared 2D convolutions. Computed in NHWC, returned channels_last.
    """
    b, c, h, w = fl.shape
    if c % groups:
        raise ValueError(f"{c} channels do not split into {groups} groups")
    l = fl.permute(0, 2, 3, 1)  # B, H, W, C (a view if fl is channels_last)
    r = F.pad(fr.permute(0, 2, 3, 1), (0, 0, levels - 1, 0))  # zero columns at the left
    if torch.jit.is_tracing():  # ONNX export: Tensor.unfold of a traced size does not export; one level at a time
        vol = torch.stack([(l * r[:, :, levels - 1 - d: levels - 1 - d + w]).reshape(b, h, w, c // groups, groups).sum(3)
                           for d in range(levels)], 1)  # B, D, H, W, G
        return vol.reshape(b * levels, h, w, groups).permute(0, 3, 1, 2)
    # windows[b, y, x, k] = r[x + k] = fr[x - d] with d = levels - 1 - k (a view, no copy)
    windows = r.unfold(2, levels, 1).transpose(-1, -2)  # B, H, W, K, C
    member = (torch.arange(c, device=fl.device).unsqueeze(1) % groups
              == torch.arange(groups, device=fl.device)).to(fl.dtype)  # C x G: channel -> its group
    vol = (l.unsqueeze(3) * windows).reshape(-1, c) @ member  # group sums as one GEMM
    vol = vol.view(b, h, w, levels, groups).flip(3).permute(0, 3, 1, 2, 4).contiguous()  # B, D, H, W, G
    return vol.view(b * levels, h, w, groups).permute(0, 3, 1, 2)


def concat_volume(fl: torch.Tensor, fr: torch.Tensor, levels: int) -> torch.Tensor:
    """BxCxHxW features -> Bx2CxDxHxW concatenation volume (zeros where x < d), as in LEAStereo."""
    w = fl.shape[-1]
    fr_p = F.pad(fr, (levels - 1, 0))
    vols = []
    for d in range(levels):
        mask = (torch.arange(w, device=fl.device) >= d).to(fl.dtype)
        vols.append(torch.cat((fl * mask, fr_p[..., levels - 1 - d: levels - 1 - d + w]), 1))
    return torch.stack(vols, 2)


def soft_argmin(logits: torch.Tensor, dim: int = 1,
                confidence: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Expected disparity index under softmax(logits) along ``dim`` (logits = -cost), keepdim;
    with ``confidence``, also the largest probability (how peaked the distribution is).
    Always float32, also under autocast: bf16 steps are 1 index at 128-256 (see exact())."""
    with exact(logits):
        p = torch.softmax(logits.float(), dim)
        shape = [1] * p.dim()
        shape[dim] = p.shape[dim]
        idx = torch.arange(p.shape[dim], device=p.device, dtype=p.dtype).view(shape)
        d = (p * idx).sum(dim, keepdim=True)
        return (d, p.amax(dim, keepdim=True)) if confidence else d


def exact(x: torch.Tensor) -> torch.autocast:
    """Autocast off on ``x``'s device: for disparity arithmetic, soft-argmin and warps, which
    must stay float32 when the convolutions run in bf16/fp16 (engine ``precision``)."""
    return torch.autocast(x.device.type, enabled=False)
