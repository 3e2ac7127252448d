"""The one model interface: normalise, pad to ``size_divisor``, predict, crop back exactly.

Every backbone subclasses :class:`StereoModel` and implements only :meth:`predict` on a padded,
normalised pair. Callers (engine, trainer, tests) only ever call ``model(left, right)``.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Any, Iterator, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _pair_padded(left: torch.Tensor, right: torch.Tensor, hp: int, wp: int,
                 memory_format: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
    """[left; right] (2BxCxhpxwp), edge-replicated at the bottom/right only (pixel coordinates,
    hence disparities, unchanged). Eager mode writes both into one buffer (in ``memory_format``):
    one full-res pass."""
    b, c, h, w = left.shape
    if torch.jit.is_tracing() or (hp, wp) == (h, w):
        x = torch.cat((left, right), 0)
        x = F.pad(x, (0, wp - w, 0, hp - h), mode="replicate") if (hp, wp) != (h, w) else x
        return x if torch.jit.is_tracing() else x.contiguous(memory_format=memory_format)
    x = torch.empty((2 * b, c, hp, wp), dtype=left.dtype, device=left.device, memory_format=memory_format)
    x[:b, :, :h, :w] = left
    x[b:, :, :h, :w] = right
    x[:, :, h:, :w] = x[:, :, h - 1:h, :w]
    x[:, :, :, w:] = x[:, :, :, w - 1:w]
    return x


class StereoModel(nn.Module):
    """Base class of every backbone.

    Attributes: ``name`` (registry name), ``config`` (the build kwargs, enough to rebuild it),
    ``max_disp`` (pixels, full resolution), ``size_divisor`` (inputs are padded to a multiple).
    Buffers ``mean`` and ``std`` (1x3x1x1) standardise the [0, 1] RGB input.
    """

    name: str = ""
    size_divisor: int = 1
    normalises_inside: bool = False  # True: predict_pair applies mean/std itself (e.g. folded into a conv)
    input_memory_format: torch.memory_format = torch.contiguous_format  # layout of the padded input batch

    def __init__(self, config: dict[str, Any], max_disp: int,
                 mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        super().__init__()
        if int(max_disp) <= 0:
            raise ValueError(f"max_disp must be positive, got {max_disp}")
        if len(mean) != 3 or len(std) != 3 or min(float(s) for s in std) <= 0:
            raise ValueError(f"mean and std need 3 values (std > 0), got mean={mean} std={std}")
        self.config = dict(config)
        self.max_disp = int(max_disp)
        self.register_buffer("mean", torch.tensor([float(m) for m in mean]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([float(s) for s in std]).view(1, 3, 1, 1))

    def predict(self, left: torch.Tensor, right: torch.Tensor,
                all_stages: bool = False) -> torch.Tensor | list[torch.Tensor]:
        """Disparity (Bx1xHxW, pixels) of a normalised pair whose H, W are multiples of size_divisor.

        With ``all_stages`` a list of every stage's estimate at full (padded) resolution, coarse to
        fine, the last being the normal output (for multi-scale losses). Single-stage networks
        return a one-element list.
        """
        raise NotImplementedError

    @staticmethod
    def check_pair(left: torch.Tensor, right: torch.Tensor) -> None:
        """Raise ValueError unless left/right are matching Bx3xHxW floating tensors."""
        for tag, t in (("left", left), ("right", right)):
            if not isinstance(t, torch.Tensor):
                raise ValueError(f"{tag} must be a torch.Tensor, got {type(t).__name__}")
            if t.dim() != 4 or t.shape[1] != 3:
                raise ValueError(f"{tag} must be Bx3xHxW, got shape {tuple(t.shape)}")
            if not t.is_floating_point():
                raise ValueError(f"{tag} must be a float tensor in [0, 1], got {t.dtype}")
            if t.shape[0] == 0 or t.shape[2] == 0 or t.shape[3] == 0:
                raise ValueError(f"{tag} is empty: shape {tuple(t.shape)}")
        if left.shape != right.shape:
            raise ValueError(f"left and right differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")

    def padded_size(self, height: int, width: int) -> tuple[int, int]:
        """The (H, W) the network actually runs on for an input of (height, width)."""
        k = self.size_divisor
        return -(-height // k) * k, -(-width // k) * k

    def forward(self, left: torch.Tensor, right: torch.Tensor,
                all_stages: bool = False) -> torch.Tensor | list[torch.Tensor]:
        """Bx3xHxW RGB in [0, 1] (any H, W) -> Bx1xHxW disparity in pixels of the left view.

        ``all_stages=True``: the list of every stage's full-resolution estimate, coarse to fine
        (last = the default output), for losses that supervise intermediate stages.
        """
        self.check_pair(left, right)
        b, _, h, w = left.shape
        hp, wp = self.padded_size(h, w)
        x = _pair_padded(left, right, hp, wp, self.input_memory_format)
        if not self.normalises_inside:
            inv_std = 1.0 / self.std.to(x.dtype)
            x = torch.addcmul(-self.mean.to(x.dtype) * inv_std, x, inv_std)  # (x - mean) / std, one pass
        if all_stages:
            return [d[:, :, :h, :w] for d in self.predict_pair(x, all_stages=True)]
        return self.predict_pair(x)[:, :, :h, :w]

    def predict_pair(self, x: torch.Tensor, all_stages: bool = False) -> torch.Tensor | list[torch.Tensor]:
        """``x``: normalised, padded [left; right] batch (2Bx3xHxW). Default: split, call predict."""
        left, right = x.chunk(2, 0)
        return self.predict(left, right, all_stages=all_stages)

    @contextmanager
    def disparity_range(self, max_disp: int) -> Iterator[None]:
        """Match over ``max_disp`` px inside the block. A backbone whose range is built into its
        weights (this default) accepts only its own; level-shared ones (``fast``) widen."""
        if max_disp != self.max_disp:
            raise ValueError(f"the {self.name} backbone matches over its trained range ({self.max_disp} px) only, "
                             f"not {max_disp}")
        yield

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, max_disp={self.max_disp}, size_divisor={self.size_divisor}"
