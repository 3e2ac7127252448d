"""Occlusion maps from left/right disparities (1 = occluded), always under no-grad.

* :func:`left_right_disparities`: both views' disparities from one network in ONE forward: the
  right-view disparity is ``flip(net(flip(right), flip(left)))``, batched with the left pass
  (:func:`two_view_batch` / :func:`split_two_view`, also used by the engine and the trainer).
* :func:`range_map_occlusion`: the range map of Wang et al. (CVPR 2018): forward-splat every right
  pixel x' to x' + d_R(x') with linear weights; visibility = clamp(sum, 0, 1); O = 1 - visibility.
* :func:`lr_check_occlusion`: left-right consistency check (occluded where the two disparities
  disagree, or where the match falls outside the right image).
* :func:`fuse_left_right`: the disparity the engine's fill starts from: where the check passes,
  a weighted average of the two views' estimates; elsewhere the left one, marked for filling.
* ``union``: occluded where either says so (the larger of the two maps): higher recall for
  training masks, where dropping a visible pixel costs little and keeping an occluded one
  teaches a wrong match.
"""
from __future__ import annotations

import torch

from .choices import OCCLUSION_METHODS as METHODS  # re-exported: occlusion.METHODS
from .warp import warp_right_to_left


def _check(name: str, d: torch.Tensor) -> None:
    if not isinstance(d, torch.Tensor) or d.dim() != 4 or d.shape[1] != 1:
        shape = tuple(d.shape) if isinstance(d, torch.Tensor) else type(d).__name__
        raise ValueError(f"{name} must be a Bx1xHxW disparity tensor, got {shape}")


def two_view_batch(left: torch.Tensor, right: torch.Tensor, *extra: tuple[torch.Tensor, torch.Tensor]
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The network inputs of the two-view pass: ``[left; flip(right); extra lefts]`` against
    ``[right; flip(left); extra rights]`` (the right view's disparity is the mirrored problem's)."""
    lefts, rights = [left, right.flip(-1)], [right, left.flip(-1)]
    for el, er in extra:
        lefts.append(el)
        rights.append(er)
    return torch.cat(lefts, 0), torch.cat(rights, 0)


def split_two_view(disp: torch.Tensor, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The output of :func:`two_view_batch`'s forward -> (d_left, d_right, the extra pairs' part)."""
    return disp[:b], disp[b : 2 * b].flip(-1), disp[2 * b :]


def left_right_disparities(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor,
                           with_grad: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """(d_left, d_right), each Bx1xHxW, from ONE forward of ``model`` on a 2B batch.

    By default under no-grad. ``with_grad=True`` keeps the graph of ``d_left`` (a trainer can
    use it in its loss and the same forward's ``d_right`` for occlusion); ``d_right`` is then
    returned detached.
    """
    with torch.set_grad_enabled(with_grad and torch.is_grad_enabled()):
        d_left, d_right, _ = split_two_view(model(*two_view_batch(left, right)), left.shape[0])
    return d_left, d_right.detach()


@torch.no_grad()
def range_map_occlusion(d_right: torch.Tensor) -> torch.Tensor:
    """Occlusion of the LEFT view from the right-view disparity (Wang et al. 2018 range map)."""
    _check("d_right", d_right)
    d = d_right.detach().float()
    b, _, h, w = d.shape
    xs = torch.arange(w, device=d.device, dtype=d.dtype).view(1, 1, 1, w)
    target = xs + d  # where each right pixel lands in the left view
    x0 = torch.floor(target)
    w1 = target - x0
    w0 = 1.0 - w1
    x0 = x0.long()
    flat = torch.zeros(b, 1, h, w + 2, device=d.device, dtype=d.dtype)  # cols -1 and w: bins for outside
    for xi, wt in ((x0, w0), (x0 + 1, w1)):
        inside = (xi >= 0) & (xi < w)
        idx = torch.where(inside, xi + 1, torch.where(xi < 0, 0, w + 1).to(xi.dtype))
        flat.scatter_add_(3, idx, torch.where(inside, wt, torch.zeros_like(wt)))
    visibility = flat[..., 1:w + 1].clamp(0.0, 1.0)
    return 1.0 - visibility


def _right_at_left(d_left: torch.Tensor, d_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(d_L, d_R sampled at x - d_L(x), inconsistent mask) as float tensors, inputs checked."""
    _check("d_left", d_left)
    _check("d_right", d_right)
    if d_left.shape != d_right.shape:
        raise ValueError(f"d_left and d_right differ in shape: {tuple(d_left.shape)} vs {tuple(d_right.shape)}")
    dl, dr = d_left.detach().float(), d_right.detach().float()
    w = dl.shape[-1]
    dr_at = warp_right_to_left(dr, dl)
    xs = torch.arange(w, device=dl.device, dtype=dl.dtype).view(1, 1, 1, w)
    bad = (dl - dr_at) ** 2 > 0.01 * (dl ** 2 + dr_at ** 2) + 0.5
    return dl, dr_at, bad | (xs - dl < 0)


@torch.no_grad()
def lr_check_occlusion(d_left: torch.Tensor, d_right: torch.Tensor) -> torch.Tensor:
    """Occluded (1) where (d_L - d_R(x - d_L))^2 > 0.01 (d_L^2 + d_R^2) + 0.5 or x - d_L < 0."""
    return _right_at_left(d_left, d_right)[2].float()


@torch.no_grad()
def fuse_left_right(d_left: torch.Tensor, d_right: torch.Tensor,
                    right_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(fused disparity, consistent mask), Bx1xHxW: where the left-right check passes, the two
    views' estimates of the same surface point are averaged, ``(1 - w) d_L + w d_R(x - d_L)``
    (a free two-view ensemble); elsewhere d_L is kept for the caller to fill."""
    if not 0.0 <= float(right_weight) <= 1.0:
        raise ValueError(f"right_weight must be in [0, 1], got {right_weight!r}")
    dl, dr_at, bad = _right_at_left(d_left, d_right)
    fused = torch.where(bad, dl, torch.lerp(dl, dr_at, float(right_weight)))
    return fused, ~bad


def estimate_occlusion(d_left: torch.Tensor, d_right: torch.Tensor, method: str = "range") -> torch.Tensor:
    """Occlusion of the left view by ``method`` ("range" | "lrcheck" | "union"); Bx1xHxW in [0, 1]."""
    if method == "range":
        return range_map_occlusion(d_right)
    if method == "lrcheck":
        return lr_check_occlusion(d_left, d_right)
    if method == "union":
        return torch.maximum(range_map_occlusion(d_right), lr_check_occlusion(d_left, d_right))
    raise ValueError(f"unknown occlusion method {method!r} (known: {', '.join(METHODS)})")
