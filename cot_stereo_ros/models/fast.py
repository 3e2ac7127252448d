"""FastStereo: a CPU-real-time backbone of our own design (ideas from StereoNet, GwcNet, AnyNet,
CoEx and RAFT-Stereo), built to train from scratch in CPU-hours.

Pipeline (both views share the feature net and run as one batch, NHWC memory layout):

1. Features: a 4x4 stride-4 "patchify" conv to 1/4 (the input normalisation is folded into its
   weights) + one 3x3 conv; a stride-2 conv and two residual blocks to 1/8 (``feature_dilations``:
   dilated residual branches after them, zero-initialised). No normalisation layers: training
   does not depend on the batch size and train == eval behaviour.
2. Group-wise cosine correlation at 1/8 over ``max_disp / 8`` levels (G groups per level).
3. Cost aggregation by 2D convolutions SHARED by all disparity levels (levels folded into the
   batch), guided by left-image context, with a small detour to 1/16. Being equivariant in
   disparity, it cannot learn a per-level prior (a 2D net that sees the levels as channels
   collapsed to the mean disparity in our wiring tests). Its heads start at zero, so at step 0
   the logits are the plain correlation: a usable disparity and gradient from the first step.
4. Soft-argmin regression at 1/8, then (shipped default) a context stage: dilated residual blocks
   (dilations 1-8 at 1/8: a field of view of about 500 px) over the estimate, its confidence
   (peak probability) and the left features add a correction that fills textureless and
   ambiguous regions (flat car bodies, occluded bands) from their surroundings. Its output conv
   starts at zero, so it begins as the identity and weights trained without it load unchanged.
5. Residual matching at 1/4: a local cosine correlation at offsets -R..R (1/4 px) around the
   upsampled estimate, plus left features, through dilated residual blocks; the update is a
   soft-argmin over the offsets (correlation + zero-initialised learned logits) plus a direct
   residual, so it too refines from step 0.
6. RAFT-style convex upsampling from 1/4: each finer pixel is a learned convex combination of its
   3x3 coarse neighbours (sharp object edges; masks from the refinement features). The shipped
   default (``convex_factor: 2``) goes convex to 1/2 and bilinear to full resolution, which costs
   a quarter of a full x4 convex step (about 15 % of the whole network on this CPU).

Design decisions, each measured on the project's 2-core CPU (bench/bench_latency.py) or by the
wiring check (supervised random-shift pairs, test/test_models.py):

- cost aggregation with levels as channels (DispNet-style 2D) trained to a constant (the mean
  disparity) on 1 of 3 seeds; level-shared aggregation never did, and its 1/8 EPE fell 4x;
- the 4x4 patchify stem is ~5x cheaper than two strided 3x3 convs at full/half resolution and
  trained as well in the wiring check;
- NHWC (channels_last) memory: 3-10x faster small-channel convs with oneDNN; 1x1 convs run as
  GEMMs; the group-wise correlation is one product with an unfolded view + one GEMM;
- low precision (engine ``precision`` bf16/fp16, autocast): the convolutions and the group-wise
  volume run in bf16 (the engine call 1.1-1.3x faster with AMX), the estimates, the 1/4 local correlation and the
  upsampling stay float32: held-out D1 11.11 -> 11.13 %; with the local correlation in bf16 too,
  12.91 % and no faster; everything in bf16 (soft-argmin included), 12.89 %;
- 32 channels at 1/8 and 16 in the refinement: 85k parameters without the context stage, 109k
  with it (a 0.5 MB checkpoint); the first version (48/32 channels, convex x4, 178k parameters)
  took 2x the time of SGBM.

``forward(..., all_stages=True)`` returns the 1/8 (after the context stage), 1/4 (matching) and
final estimates at full resolution for multi-scale losses.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..warp import warp_right_to_left
from .base import IMAGENET_MEAN, IMAGENET_STD, StereoModel
from .layers import ResBlock, ResidualBranch, conv_act, exact, groupwise_correlation, soft_argmin
from .registry import register


def _zero(m: nn.Conv2d) -> nn.Conv2d:
    nn.init.zeros_(m.weight)
    if m.bias is not None:
        nn.init.zeros_(m.bias)
    return m


def _unit(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Unit-length feature vectors along ``dim`` (cosine correlation)."""
    return x * torch.rsqrt(x.pow(2).sum(dim, keepdim=True) + 1e-6)


def _pointwise(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """A 1x1 conv as one GEMM over NHWC memory (oneDNN's 1x1 paths are slow on small maps)."""
    w = conv.weight.view(conv.out_channels, conv.in_channels)
    y = F.linear(x.permute(0, 2, 3, 1), w, conv.bias)  # B, H, W, O
    return y.permute(0, 3, 1, 2)  # NCHW view with channels_last strides, no copy


@register("fast")
class FastStereo(StereoModel):
    size_divisor = 16
    normalises_inside = True  # the patchify conv applies mean/std (one full-res pass saved)
    input_memory_format = torch.channels_last  # NHWC from the input on: the stem needs no layout copy

    def __init__(self, max_disp: int = 192, channels: Sequence[int] = (32, 32), groups: int = 8,
                 agg_channels: Sequence[int] = (16, 16), match_channels: int = 16,
                 refine_channels: int = 16, refine_radius: int = 2,
                 refine_dilations: Sequence[int] = (1, 2), convex_factor: int = 2,
                 feature_dilations: Sequence[int] = (),
                 context_channels: int = 16, context_dilations: Sequence[int] = (),
                 volume_context_channels: int = 0, volume_context_dilations: Sequence[int] = (1, 2, 4, 8),
                 mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        channels, agg_channels, refine_dilations = list(channels), list(agg_channels), list(refine_dilations)
        feature_dilations = list(feature_dilations)
        context_dilations, volume_context_dilations = list(context_dilations), list(volume_context_dilations)
        super().__init__(dict(max_disp=max_disp, channels=channels, groups=groups, agg_channels=agg_channels,
                              match_channels=match_channels, refine_channels=refine_channels,
                              refine_radius=refine_radius, refine_dilations=refine_dilations,
                              convex_factor=convex_factor, feature_dilations=feature_dilations,
                              context_channels=context_channels,
                              context_dilations=context_dilations,
                              volume_context_channels=volume_context_channels,
                              volume_context_dilations=volume_context_dilations, mean=list(mean), std=list(std)),
                         max_disp, mean, std)
        if max_disp % 8 or max_disp < 16:
            raise ValueError(f"max_disp must be a multiple of 8 and >= 16, got {max_disp}")
        if len(channels) != 2 or len(agg_channels) != 2:
            raise ValueError("channels needs 2 values (1/4, 1/8), agg_channels 2 (1/8, 1/16)")
        c4, c8 = channels
        a8, a16 = agg_channels
        g = self.groups = int(groups)
        if c8 % g:
            raise ValueError(f"channels[1]={c8} must be divisible by groups={g}")
        rc, self.radius = refine_channels, int(refine_radius)
        k = 2 * self.radius + 1
        self.levels = max_disp // 8  # the trained range: the estimate's normalisation for the later stages
        self.match_levels = self.levels  # the range matched over (wider inside ``disparity_range``)
        # 1. features
        self.patch = nn.Conv2d(3, c4, 4, 4)
        self.f4 = conv_act(c4, c4)
        # (feature_dilations: dilated residual branches after them, for matching features with more
        # context; zero-initialised, so weights trained without them load unchanged)
        self.f8 = nn.Sequential(conv_act(c4, c8, 3, 2), ResBlock(c8), ResBlock(c8),
                                *[ResidualBranch(c8, d) for d in feature_dilations])
        self.match8 = nn.Conv2d(c8, c8, 1)
        self.match4 = nn.Conv2d(c4, match_channels, 1)
        # 2-3. level-shared aggregation: conv(cat(volume, context)) split into a per-level part
        # and a per-image context part added to every level
        self.temp8 = nn.Parameter(torch.tensor(10.0))
        self.agg_vol = nn.Conv2d(g, a8, 3, 1, 1)
        self.agg_ctx = nn.Conv2d(c8, a8, 3, 1, 1)
        self.agg1 = nn.Sequential(conv_act(a8, a16, 3, 2), conv_act(a16, a16))
        self.agg_out = _zero(nn.Conv2d(a8, 1, 1))
        self.agg_out16 = _zero(nn.Conv2d(a16, 1, 1))
        # 4b. context propagation at 1/8 (off when context_dilations is empty): dilated residual
        # blocks over (disparity, confidence, left features) fill textureless and ambiguous
        # regions from their surroundings; zero-initialised output, so it starts as the identity
        self.context = bool(context_dilations)
        if self.context:
            cc = int(context_channels)
            self.ctx_in = nn.Conv2d(c8 + 2, cc, 3, 1, 1)
            self.ctx_blocks = nn.Sequential(*[ResBlock(cc, d) for d in context_dilations])
            self.ctx_out = _zero(nn.Conv2d(cc, 1, 3, 1, 1))
        # 4c. volume-aware context at 1/8 (off when volume_context_channels is 0): like 4b, but it
        # sees the whole matching distribution (softmax over the levels), not only its mean and
        # peak, so it can choose between a near and a far match where both score (thin
        # structures before a background, repeated texture); zero-initialised output, so it too
        # starts as the identity and a network trained without it loads unchanged
        self.volume_context = int(volume_context_channels) > 0
        if self.volume_context:
            vc = int(volume_context_channels)
            self.vctx_in = nn.Conv2d(c8 + 1 + self.levels, vc, 3, 1, 1)
            self.vctx_blocks = nn.Sequential(*[ResBlock(vc, d) for d in volume_context_dilations])
            self.vctx_out = _zero(nn.Conv2d(vc, 1, 3, 1, 1))
        # 5. residual matching at 1/4
        self.temp4 = nn.Parameter(torch.tensor(10.0))
        self.ref_feat = nn.Conv2d(c4, rc, 3, 1, 1)
        self.ref_corr = nn.Conv2d(k + 1, rc, 3, 1, 1)
        self.ref_blocks = nn.Sequential(*[ResBlock(rc, d) for d in refine_dilations])
        self.ref_out = _zero(nn.Conv2d(rc, k + 1, 3, 1, 1))  # k offset logits + a direct residual
        # 6. convex upsampling masks (channel = neighbour * f^2 + sub-pixel), then bilinear if f < 4
        if convex_factor not in (2, 4):
            raise ValueError(f"convex_factor must be 2 or 4, got {convex_factor}")
        self.convex = int(convex_factor)
        self.up_mask = _zero(nn.Conv2d(rc, 9 * self.convex ** 2, 1, bias=False))
        self.act = nn.LeakyReLU(0.2, inplace=True)

    def _features4(self, x: torch.Tensor) -> torch.Tensor:
        """Patchify conv with the (x - mean) / std normalisation folded into its weights."""
        inv = 1.0 / self.std.view(1, 3, 1, 1)
        w = self.patch.weight * inv
        b = self.patch.bias - (self.patch.weight * (self.mean.view(1, 3, 1, 1) * inv)).sum((1, 2, 3))
        x4 = self.act(F.conv2d(x, w, b, stride=4))
        return self.f4(x4.contiguous(memory_format=torch.channels_last))

    def _local_corr(self, fl: torch.Tensor, fr: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
        return torch.cat([(fl * warp_right_to_left(fr, disp + r)).sum(1, keepdim=True)
                          for r in range(-self.radius, self.radius + 1)], 1)

    def _convex_up(self, disp: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """Convex upsampling by ``self.convex`` of ``disp`` (in output px units), then bilinear for
        any remaining x2. NCHW planes (neighbour-major channels) keep the softmax and the
        weighted sum elementwise over contiguous planes."""
        b, _, hh, ww = disp.shape
        f = self.convex
        logits = F.conv2d(h.contiguous(), self.up_mask.weight).view(b, 9, f * f, hh, ww)
        m = torch.softmax(logits, 1)
        p = F.pad(disp, (1, 1, 1, 1), mode="replicate")
        nb = torch.cat([p[:, :, i:i + hh, j:j + ww] for i in range(3) for j in range(3)], 1)  # b, 9, h, w
        up = (m * nb.unsqueeze(2)).sum(1)  # b, f*f, h, w
        up = up.view(b, f, f, hh, ww).permute(0, 3, 1, 4, 2).reshape(b, 1, f * hh, f * ww)
        if f < 4:
            up = F.interpolate(up * (4 // f), scale_factor=4 // f, mode="bilinear", align_corners=False)
        return up

    @contextmanager
    def disparity_range(self, max_disp: int) -> Iterator[None]:
        """Match over ``max_disp`` px (a multiple of 8) inside the block: the aggregation is shared by
        all levels, so more of them need no new weights (the engine's upsampled inference, scale > 1,
        keeps the range of the original image so). The estimate the later stages see stays
        normalised by the trained range. Not with the volume-aware context stage (it has a weight
        per level)."""
        if isinstance(max_disp, bool) or not isinstance(max_disp, int) or max_disp % 8 or max_disp < 16:
            raise ValueError(f"max_disp must be a multiple of 8 and >= 16, got {max_disp!r}")
        if self.volume_context and max_disp != self.max_disp:
            raise ValueError("the volume-aware context stage has a weight per disparity level: its range is fixed "
                             f"at {self.max_disp} px")
        before, self.match_levels = self.match_levels, max_disp // 8
        try:
            yield
        finally:
            self.match_levels = before

    def predict(self, left: torch.Tensor, right: torch.Tensor,
                all_stages: bool = False) -> torch.Tensor | list[torch.Tensor]:
        return self.predict_pair(torch.cat((left, right), 0), all_stages)

    def predict_pair(self, x: torch.Tensor, all_stages: bool = False) -> torch.Tensor | list[torch.Tensor]:
        b, nl = x.shape[0] // 2, self.match_levels
        x4 = self._features4(x)
        x8 = self.f8(x4)
        h8, w8 = x8.shape[-2:]
        m8 = _pointwise(self.match8, x8)
        m8 = _unit(m8.reshape(2 * b, -1, self.groups, h8, w8), 1).view(2 * b, -1, h8, w8)  # cosine per group
        vol = groupwise_correlation(m8[:b], m8[b:], nl, self.groups)  # (B*D) x G x h x w
        ctx = self.agg_ctx(x8[:b])  # B x a8 x h x w, shared by all levels
        a0 = self.agg_vol(vol)
        if torch.jit.is_tracing():  # (ONNX export: the tracer does not follow in-place ops on views)
            a0 = (a0.view(b, nl, -1, h8, w8) + ctx.unsqueeze(1)).view(b * nl, -1, h8, w8)
        else:
            a0.view(b, nl, -1, h8, w8).add_(ctx.unsqueeze(1))
        a0 = self.act(a0)
        a16 = _pointwise(self.agg_out16, self.agg1(a0))
        agg = _pointwise(self.agg_out, a0) + F.interpolate(a16, size=(h8, w8), mode="bilinear", align_corners=False)
        # Under autocast (engine precision bf16/fp16) the convolutions run in low precision; the
        # disparity estimates, the local correlation and the upsampling stay float32 (.float()
        # is a no-op in float32).
        logits = (vol.mean(1, keepdim=True).float() * self.temp8 + agg.float()).reshape(b, nl, h8, w8)
        if self.context:
            d8, conf = soft_argmin(logits, confidence=True)
            c = self.act(self.ctx_in(torch.cat((x8[:b].float(), d8 / self.levels, conf), 1)))
            d8 = d8 + self.ctx_out(self.ctx_blocks(c)).float()
        else:
            d8 = soft_argmin(logits)  # in 1/8 px
        if self.volume_context:
            with exact(logits):
                probs = torch.softmax(logits.float(), 1)
            c = self.act(self.vctx_in(torch.cat((x8[:b].float(), d8 / self.levels, probs), 1)))
            d8 = d8 + self.vctx_out(self.vctx_blocks(c)).float()
        # 1/4: local matching around the upsampled estimate + learned residual
        d4 = F.interpolate(d8, scale_factor=2, mode="bilinear", align_corners=False) * 2
        m4 = _unit(_pointwise(self.match4, x4).float())
        with exact(m4):
            lc = self._local_corr(m4[:b], m4[b:], d4)
        h = self.act(self.ref_feat(x4[:b]) + self.ref_corr(torch.cat((lc, d4 / (2 * self.levels)), 1)))
        h = self.ref_blocks(h)
        r = self.ref_out(h).float()
        k = 2 * self.radius + 1
        d4m = d4 + soft_argmin(lc * self.temp4 + r[:, :k]) - self.radius
        d4 = d4m + r[:, k:]
        with exact(d4):
            out = self._convex_up(d4 * self.convex, h.float())
        if not self.training:  # clamp only at inference: a ReLU here would stop gradients where d < 0
            out = out.clamp_min(0.0)
        if not all_stages:
            return out
        size = out.shape[-2:]
        return [F.interpolate(d8 * 8, size=size, mode="bilinear", align_corners=False),
                F.interpolate(d4m * 4, size=size, mode="bilinear", align_corners=False), out]
