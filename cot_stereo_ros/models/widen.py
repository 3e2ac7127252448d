"""Function-preserving widening of the fast backbone (Net2WiderNet, Chen et al., ICLR 2016).

A wider network that starts as exactly a trained one: every hidden channel is copied ``factor``
times; a layer that reads copies gets the original input weight split among them in random
positive shares (the same sum, so the same output), which gives the copies different gradients
from the first step. The matching projection (``match8``) feeding the group-wise cosine
correlation is copied whole: its copies fall in the same group and the cosine of ``[v, v]`` is
that of ``v``. What stays as it is: the 1/4 matching channels, the groups, and every output head.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from .base import StereoModel
from .fast import FastStereo
from .registry import build_model


@dataclass
class _Dim:
    """One hidden channel dimension: the layers that write it (output rows) and read it
    (input columns at an offset)."""

    size: int
    producers: list[str]
    consumers: list[tuple[str, int]] = field(default_factory=list)


def _res_chain(prefix: str, n: int, size: int, dims: list[_Dim],
               first: int = 0) -> tuple[list[str], list[tuple[str, int]]]:
    """ResBlocks ``prefix.first .. prefix.first+n-1`` on one carried dimension: their second convs
    write it, their first convs read it; each block's inner dimension is its own (added to ``dims``)."""
    writers, readers = [], []
    for i in range(first, first + n):
        dims.append(_Dim(size, [f"{prefix}.{i}.c1"], [(f"{prefix}.{i}.c2", 0)]))
        writers.append(f"{prefix}.{i}.c2")
        readers.append((f"{prefix}.{i}.c1", 0))
    return writers, readers


def _fast_dims(cfg: dict[str, Any]) -> list[_Dim]:
    c4, c8 = cfg["channels"]
    a8, a16 = cfg["agg_channels"]
    rc, cc, vc = cfg["refine_channels"], cfg["context_channels"], cfg.get("volume_context_channels", 0)
    dims = [_Dim(c4, ["patch"], [("f4.0", 0)])]
    # f8.0 is the strided conv; then two ResBlocks and the residual branches of feature_dilations
    w8, r8 = _res_chain("f8", 2 + len(cfg.get("feature_dilations", [])), c8, dims, first=1)
    x8_readers = r8 + [("match8", 0), ("agg_ctx", 0)]
    if cfg["context_dilations"]:
        x8_readers.append(("ctx_in", 0))
    if vc:
        x8_readers.append(("vctx_in", 0))
    dims += [_Dim(c4, ["f4.0"], [("f8.0.0", 0), ("match4", 0), ("ref_feat", 0)]),
             _Dim(c8, ["f8.0.0"] + w8, x8_readers),
             _Dim(c8, ["match8"]),  # read by the correlation only (copies stay in their group)
             _Dim(a8, ["agg_vol", "agg_ctx"], [("agg1.0.0", 0), ("agg_out", 0)]),
             _Dim(a16, ["agg1.0.0"], [("agg1.1.0", 0)]),
             _Dim(a16, ["agg1.1.0"], [("agg_out16", 0)])]
    if cfg["context_dilations"]:
        w, r = _res_chain("ctx_blocks", len(cfg["context_dilations"]), cc, dims)
        dims.append(_Dim(cc, ["ctx_in"] + w, r + [("ctx_out", 0)]))
    if vc:
        w, r = _res_chain("vctx_blocks", len(cfg["volume_context_dilations"]), vc, dims)
        dims.append(_Dim(vc, ["vctx_in"] + w, r + [("vctx_out", 0)]))
    w, r = _res_chain("ref_blocks", len(cfg["refine_dilations"]), rc, dims)
    dims.append(_Dim(rc, ["ref_feat", "ref_corr"] + w, r + [("ref_out", 0), ("up_mask", 0)]))
    return dims


def _widened_config(cfg: dict[str, Any], factor: int) -> dict[str, Any]:
    out = dict(cfg)
    out["channels"] = [c * factor for c in cfg["channels"]]
    out["agg_channels"] = [c * factor for c in cfg["agg_channels"]]
    for key in ("refine_channels", "context_channels", "volume_context_channels"):
        if key in cfg:
            out[key] = cfg[key] * factor
    return out


def widened(model: StereoModel, factor: int = 2, seed: int = 0) -> StereoModel:
    """A copy of the fast backbone ``model`` with every hidden width times ``factor`` that
    computes the same disparity (up to float rounding). ValueError for other backbones."""
    if not isinstance(model, FastStereo):
        raise ValueError(f"widening is defined for the fast backbone, not {model.__class__.__name__}")
    if int(factor) != factor or factor < 1:
        raise ValueError(f"factor must be a whole number >= 1, got {factor}")
    factor = int(factor)
    cfg = dict(model.config)
    wide = build_model("fast", shipped=False, **_widened_config(cfg, factor))
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    gen = torch.Generator().manual_seed(seed)
    for dim in _fast_dims(cfg):
        src = torch.arange(dim.size * factor) % dim.size  # new channel -> the channel it copies
        for name in dim.producers:
            state[f"{name}.weight"] = state[f"{name}.weight"][src]
            if f"{name}.bias" in state:
                state[f"{name}.bias"] = state[f"{name}.bias"][src]
        for name, offset in dim.consumers:
            share = 0.3 + 0.4 * torch.rand(factor, dim.size, generator=gen)  # random positive split
            share = (share / share.sum(0, keepdim=True)).reshape(-1)  # copy-major, like src
            w = state[f"{name}.weight"]
            cols = w[:, offset:offset + dim.size][:, src] * share.view(1, -1, 1, 1)
            state[f"{name}.weight"] = torch.cat((w[:, :offset], cols, w[:, offset + dim.size:]), 1)
    wide.load_state_dict(state, strict=True)
    return wide.train(model.training)
