"""LEAStereo (Cheng et al., NeurIPS 2020), rebuilt from its published searched architecture.

Structure (see ``/shared/notes/leastereo.md``): a 6-cell 2D feature net to 1/3 resolution, a
concatenation cost volume over ``max_disp / 3`` levels, a 12-cell 3D matching net with two fixed
skip connections, trilinear upsampling of the 1-channel cost to (max_disp, H, W) and soft-argmin.

Parameter count: 1,724,912 parameters are used by the forward pass. The reference code also
builds heads it never runs (``last_6`` of the feature net, ``last_12``/``last_24`` of both nets
and a BatchNorm inside each bias-free ``last_3``); ``build_unused_heads=True`` adds them as
inert modules so the total equals the published 1,809,778 exactly (the reference's "used" figure,
1,727,024, counts the feature net's unused ``last_6`` too; ours is 0.12 % below it).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .base import IMAGENET_MEAN, IMAGENET_STD, StereoModel
from .layers import concat_volume, soft_argmin
from .registry import register

# searched architecture (run/sceneflow/best/architecture fixtures)
FEATURE_LEVELS = (1, 0, 1, 0, 0, 0)
FEATURE_CELL = ((0, 1), (1, 0), (3, 1), (4, 1), (8, 1), (5, 1))  # (edge, op): op 0 skip, 1 conv
MATCHING_LEVELS = (1, 1, 2, 2, 1, 2, 2, 2, 1, 1, 0, 1)
MATCHING_CELL = ((1, 1), (0, 1), (3, 1), (4, 1), (8, 1), (6, 1))
STEPS = 3
BLOCK_MULTIPLIER = 4


def conv_br(dim: int, cin: int, cout: int, k: int, stride: int = 1, bn: bool = True,
            relu: bool = True) -> nn.Sequential:
    """Bias-free conv (2D or 3D) + BatchNorm + ReLU, as the reference's ConvBR."""
    conv = (nn.Conv2d if dim == 2 else nn.Conv3d)(cin, cout, k, stride, k // 2, bias=False)
    nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
    layers: list[nn.Module] = [conv]
    if bn:
        layers.append((nn.BatchNorm2d if dim == 2 else nn.BatchNorm3d)(cout))
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _scaled(size: int, scale: float) -> int:
    # the reference's scale_dimension (keeps odd sizes aligned under align_corners=True)
    return int((size - 1) * scale + 1) if size % 2 == 1 else int(size * scale)


class Cell(nn.Module):
    """A searched cell: 3 nodes, each a sum of ops on earlier states; output concat of 4 states."""

    def __init__(self, dim: int, arch: Sequence[tuple[int, int]], c_prev_prev: int, c_prev: int,
                 c: int, resample: int) -> None:
        super().__init__()
        self.dim, self.resample, self.c = dim, resample, c
        self.arch = [tuple(a) for a in arch]
        self.pre_preprocess = conv_br(dim, c_prev_prev, c, 1)
        self.preprocess = conv_br(dim, c_prev, c, 1)
        # op for edge e (conv or identity); indexed by edge number
        self.ops = nn.ModuleDict({str(e): conv_br(dim, c, c, 3) if op == 1 else nn.Identity()
                                  for e, op in self.arch})
        self.c_prev_prev = c_prev_prev

    def _resize(self, x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
        mode = "bilinear" if self.dim == 2 else "trilinear"
        return F.interpolate(x, size=list(size), mode=mode, align_corners=True)

    def forward(self, s0: torch.Tensor, s1: torch.Tensor) -> torch.Tensor:
        if self.resample:
            scale = 2.0 if self.resample > 0 else 0.5
            s1 = self._resize(s1, [_scaled(s, scale) for s in s1.shape[2:]])
        if s0.shape[2:] != s1.shape[2:]:
            s0 = self._resize(s0, s1.shape[2:])
        s0 = self.pre_preprocess(s0) if s0.shape[1] != self.c else s0
        s1 = self.preprocess(s1)
        states = [s0, s1]
        offset = 0
        edges = dict(self.arch)
        for _ in range(STEPS):
            terms = [self.ops[str(offset + j)](h) for j, h in enumerate(states) if offset + j in edges]
            offset += len(states)
            states.append(sum(terms[1:], terms[0]))
        return torch.cat(states[-BLOCK_MULTIPLIER:], 1)


def _cells(dim: int, levels: Sequence[int], arch, fm: int, stem_c: int) -> nn.ModuleList:
    cells = nn.ModuleList()
    out_c = lambda lvl: BLOCK_MULTIPLIER * fm * 2 ** lvl  # noqa: E731
    for i, lvl in enumerate(levels):
        prev = levels[i - 1] if i >= 1 else 0
        c_pp = stem_c if i < 2 else out_c(levels[i - 2])
        c_p = stem_c if i == 0 else out_c(prev)
        # Cell.resample: +1 upsample x2 (to a finer level), -1 downsample x0.5, 0 keep
        cells.append(Cell(dim, arch, c_pp, c_p, fm * 2 ** lvl, prev - lvl))
    return cells


@register("leastereo")
class LEAStereo(StereoModel):
    size_divisor = 24

    def __init__(self, max_disp: int = 192, filter_multiplier: int = 8,
                 build_unused_heads: bool = False,
                 mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        super().__init__(dict(max_disp=max_disp, filter_multiplier=filter_multiplier,
                              build_unused_heads=bool(build_unused_heads), mean=list(mean), std=list(std)),
                         max_disp, mean, std)
        if max_disp % 12:
            raise ValueError(f"LEAStereo max_disp must be a multiple of 12 (1/3 volume halved twice), got {max_disp}")
        fm = int(filter_multiplier)
        c0 = fm * BLOCK_MULTIPLIER  # 32
        self.levels = max_disp // 3
        # feature net
        self.stem0 = conv_br(2, 3, c0 // 2, 3)
        self.stem1 = conv_br(2, c0 // 2, c0, 3, stride=3)
        self.stem2 = conv_br(2, c0, c0, 3)
        self.feature_cells = _cells(2, FEATURE_LEVELS, FEATURE_CELL, fm, c0)
        self.feature_last = conv_br(2, c0, c0, 1, bn=False, relu=False)
        # matching net
        self.mstem0 = conv_br(3, 2 * c0, c0, 3)
        self.mstem1 = conv_br(3, c0, c0, 3)
        self.matching_cells = _cells(3, MATCHING_LEVELS, MATCHING_CELL, fm, c0)
        self.skip1 = conv_br(3, 4 * c0, 2 * c0, 3)
        self.skip2 = conv_br(3, 4 * c0, 2 * c0, 3)
        self.matching_last6 = conv_br(3, 2 * c0, c0, 1)
        self.matching_last3 = conv_br(3, c0, 1, 3, bn=False, relu=False)
        if build_unused_heads:  # built by the reference, never run (kept for the parameter count)
            self.unused = nn.ModuleDict({
                "feature_last3_bn": nn.BatchNorm2d(c0), "matching_last3_bn": nn.BatchNorm3d(1),
                "feature_last6": conv_br(2, 2 * c0, c0, 1), "feature_last12": conv_br(2, 4 * c0, 2 * c0, 1),
                "feature_last24": conv_br(2, 8 * c0, 4 * c0, 1), "matching_last12": conv_br(3, 4 * c0, 2 * c0, 1),
                "matching_last24": conv_br(3, 8 * c0, 4 * c0, 1)})

    def features(self, x: torch.Tensor) -> torch.Tensor:
        s1 = self.stem1(self.stem0(x))
        s0, s1 = s1, self.stem2(s1)
        for cell in self.feature_cells:
            s0, s1 = s1, cell(s0, s1)
        return self.feature_last(s1)

    def matching(self, cost: torch.Tensor) -> torch.Tensor:
        c = self.matching_cells
        st0 = self.mstem0(cost)
        st1 = self.mstem1(st0)
        out = [c[0](st0, st1)]
        out.append(c[1](st1, out[0]))
        for i in (2, 3, 4):
            out.append(c[i](out[i - 2], out[i - 1]))
        out.append(c[5](out[3], self.skip1(torch.cat((out[1], out[4]), 1))))
        for i in (6, 7, 8):
            out.append(c[i](out[i - 2], out[i - 1]))
        out.append(c[9](out[7], self.skip2(torch.cat((out[4], out[8]), 1))))
        out.append(c[10](out[8], out[9]))
        out.append(c[11](out[9], out[10]))
        last = F.interpolate(self.matching_last6(out[11]), size=list(cost.shape[2:]),
                             mode="trilinear", align_corners=True)
        return self.matching_last3(last)

    def predict(self, left: torch.Tensor, right: torch.Tensor,
                all_stages: bool = False) -> torch.Tensor | list[torch.Tensor]:
        b, _, h, w = left.shape
        f = self.features(torch.cat((left, right), 0))
        cost = self.matching(concat_volume(f[:b], f[b:], self.levels))  # B x 1 x D/3 x H/3 x W/3
        cost = F.interpolate(cost, size=[self.max_disp, h, w], mode="trilinear", align_corners=False)
        out = soft_argmin(-cost[:, 0])
        return [out] if all_stages else out
