"""The CoT-Stereo losses (paper Eq. 1-3) and the supervised loss used for synthetic pretraining.

All inputs are torch tensors: images ``Bx3xHxW`` in [0, 1], disparities and masks ``Bx1xHxW``.
Every weight / mask argument is stop-gradiented here (``S(.)`` in the paper), so a caller can pass
a tensor that still carries a graph and no gradient ever reaches it.

Out-of-view pixels (``x - d < 0`` or ``x - d > W - 1``): ``warp_right_to_left`` samples zeros there,
so their photometric error says nothing about the disparity. ``photometric_loss`` therefore drops
them by default (``mask_out_of_view=True``): the in-view mask, computed from the detached
disparity, multiplies the visibility weight ``S(1 - O)`` and enters the normaliser ``N`` as well,
so the loss stays a weighted mean over the pixels that are both visible and in view. This is what
the range-map occlusion already says about such pixels (no right pixel lands on them, O = 1); the
explicit mask also covers the left-right check and the "occlusion off" ablation rows. The mask is
eroded by the 3x3 SSIM window, so no pixel's SSIM sees the zeros sampled out of view.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from cot_stereo_ros.warp import warp_right_to_left

_EPS = 1e-6


def ssim(x: torch.Tensor, y: torch.Tensor, c1: float = 0.01**2, c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel, per-channel SSIM over 3x3 windows (mean pooling, reflection padding), Bx C x H x W.

    As in the unsupervised depth literature (Godard et al.): local means, variances and covariance
    by 3x3 average pooling of the reflection-padded images.
    """
    xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(xp, 3, 1), F.avg_pool2d(yp, 3, 1)
    sigma_x = F.avg_pool2d(xp * xp, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(yp * yp, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(xp * yp, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return num / den


def photometric_error(left: torch.Tensor, warped: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel ``alpha * (1 - SSIM) / 2 + (1 - alpha) * |left - warped|``, Bx1xHxW.

    Both terms are averaged over the colour channels, so the error lies in [0, 1] for images in
    [0, 1] (the paper's L1 norm summed over channels would only rescale it by 3).
    """
    dssim = ((1.0 - ssim(left, warped)) / 2.0).clamp(0.0, 1.0).mean(1, keepdim=True)
    l1 = (left - warped).abs().mean(1, keepdim=True)
    return alpha * dssim + (1.0 - alpha) * l1


def in_view_mask(disp: torch.Tensor, erode: bool = False) -> torch.Tensor:
    """1 where the left pixel's match ``x - d`` lies inside the right image, else 0 (no gradient).

    With ``erode`` a pixel also needs its whole 3x3 neighbourhood in view: the SSIM window of a
    pixel next to an out-of-view one would otherwise compare against the zeros sampled there.
    """
    w = disp.shape[-1]
    xs = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, 1, w)
    x_src = xs - disp.detach()
    mask = ((x_src >= 0) & (x_src <= w - 1)).to(disp.dtype)
    if erode:
        mask = -F.max_pool2d(-mask, 3, stride=1, padding=1)
    return mask


def photometric_loss(
    left: torch.Tensor,
    right: torch.Tensor,
    disp: torch.Tensor,
    occ: torch.Tensor | None = None,
    alpha: float = 0.85,
    mask_out_of_view: bool = True,
) -> torch.Tensor:
    """Eq. 1: occlusion-aware photometric loss, weighted by ``S(1 - O)``, normalised by its sum.

    ``occ`` is the occlusion probability (1 = occluded) or None (every pixel visible).
    """
    err = photometric_error(left, warp_right_to_left(right, disp), alpha)
    weight = torch.ones_like(err) if occ is None else (1.0 - occ.detach()).clamp(0.0, 1.0)
    if mask_out_of_view:
        weight = weight * in_view_mask(disp, erode=True)
    return (err * weight).sum() / weight.sum().clamp_min(_EPS)


def smoothness_loss(image: torch.Tensor, disp: torch.Tensor, normalize: bool = True, order: int = 1) -> torch.Tensor:
    """Eq. 2: edge-aware smoothness, ``|grad_d D| * exp(-|grad_d I|)`` over d in {x, y}.

    ``order`` 1 is the paper's first-order term; 2 penalises the second difference
    ``|D(x-1) - 2 D(x) + D(x+1)|`` instead, which is zero on any plane, so slanted surfaces (a
    car side, the road) are not pulled towards fronto-parallel where the image has no texture.
    Each direction's term is averaged over its pixels and the two are summed. The image gradient
    is the mean absolute difference over the colour channels. With ``normalize`` the disparity is
    divided by its per-image mean first (Godard et al.), which makes the weight ``l1`` independent
    of the disparity range of the rig. The mean is stop-gradiented: through it the loss would fall
    by adding a constant to every disparity, a drift measured to push predictions out of range.
    """
    if order not in (1, 2):
        raise ValueError(f"smoothness order must be 1 or 2, got {order!r}")
    if normalize:
        disp = disp / disp.mean(dim=(2, 3), keepdim=True).detach().clamp_min(_EPS)
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    dx_d = disp[..., :, 1:] - disp[..., :, :-1]
    dy_d = disp[..., 1:, :] - disp[..., :-1, :]
    if order == 2:  # second differences, weighted by the larger image step on either side
        dx_d, dx_i = dx_d[..., :, 1:] - dx_d[..., :, :-1], torch.maximum(dx_i[..., :, 1:], dx_i[..., :, :-1])
        dy_d, dy_i = dy_d[..., 1:, :] - dy_d[..., :-1, :], torch.maximum(dy_i[..., 1:, :], dy_i[..., :-1, :])
    return (dx_d.abs() * torch.exp(-dx_i)).mean() + (dy_d.abs() * torch.exp(-dy_i)).mean()


def smooth_l1(x: torch.Tensor) -> torch.Tensor:
    """The paper's l(x): ``x - 0.5`` for ``|x| >= 1``, ``x^2 / 2`` below (Huber with delta 1)."""
    ax = x.abs()
    return torch.where(ax >= 1.0, ax - 0.5, 0.5 * ax * ax)


def augmentation_loss(target: torch.Tensor, pred: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Eq. 3: ``sum l(|S(D~) - D~*|) S(O~) / sum S(O~)``; ``target`` = D~ (teacher), ``pred`` = D~*."""
    w = weight.detach().clamp_min(0.0)
    return (smooth_l1(target.detach() - pred) * w).sum() / w.sum().clamp_min(_EPS)


def prior_loss(disp: torch.Tensor, prior: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 of ``disp - prior`` weighted by ``weight`` (the occlusion map that drops pixels from
    L_ph), averaged over all pixels: holds the pixels no photometric signal reaches near a fixed
    network's estimate (not in the paper; ``coteach.l3``)."""
    return (smooth_l1(disp - prior.detach()) * weight.detach()).mean()


def supervised_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Smooth-L1 of ``pred - gt`` averaged over pixels with ground truth (synthetic pretraining)."""
    if valid is None:
        valid = torch.isfinite(gt)
    valid = valid.to(torch.bool) & torch.isfinite(gt)
    w = valid.to(pred.dtype)
    diff = torch.where(valid, pred - torch.nan_to_num(gt), torch.zeros_like(pred))
    return (smooth_l1(diff) * w).sum() / w.sum().clamp_min(1.0)
