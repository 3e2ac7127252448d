"""Losses (paper Eq. 1-3) against hand-computed values, minimality at the true disparity, stop-gradients."""
from __future__ import annotations

import math

import pytest
import torch

from cot_stereo_ros.training import losses


def _img(values) -> torch.Tensor:
    """1x3xHxW image with the same values on the three channels."""
    t = torch.tensor(values, dtype=torch.float32)
    return t.view(1, 1, *t.shape).repeat(1, 3, 1, 1)


def test_smooth_l1_hand_values():
    x = torch.tensor([0.5, 1.0, 2.0, -3.0, 0.0])
    assert torch.allclose(losses.smooth_l1(x), torch.tensor([0.125, 0.5, 1.5, 2.5, 0.0]))


def test_ssim_of_constant_images_hand_value():
    a, b = 0.2, 0.6
    s = losses.ssim(torch.full((1, 1, 4, 4), a), torch.full((1, 1, 4, 4), b))
    expected = (2 * a * b + 0.01**2) / (a * a + b * b + 0.01**2)  # variances are 0: the C2 factor is 1
    assert torch.allclose(s, torch.full_like(s, expected), atol=1e-4)  # float32 variances
    x = torch.rand(1, 3, 6, 7, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(losses.ssim(x, x), torch.ones_like(x), atol=1e-5)


def test_photometric_loss_hand_value_weighted_by_visibility():
    # disparity 0: the warped right image is the right image itself
    left = _img([[0.2, 0.2, 0.2]] * 3)
    right = _img([[0.6, 0.6, 0.6]] * 3)
    disp = torch.zeros(1, 1, 3, 3)
    occ = torch.tensor([0.0, 0.5, 1.0]).view(1, 1, 1, 3).expand(1, 1, 3, 3)
    s = (2 * 0.2 * 0.6 + 1e-4) / (0.04 + 0.36 + 1e-4)
    per_pixel = 0.85 * (1 - s) / 2 + 0.15 * 0.4
    got = losses.photometric_loss(left, right, disp, occ, alpha=0.85)
    assert got.item() == pytest.approx(per_pixel, rel=1e-4)  # a constant error: any weighting gives it
    # pure L1 (alpha 0) with per-pixel errors 0.1, 0.3, 0.5 and weights 1, 0.5, 0
    right = _img([[0.3, 0.5, 0.7]] * 3)
    got = losses.photometric_loss(left, right, disp, occ, alpha=0.0)
    assert got.item() == pytest.approx((0.1 * 1 + 0.3 * 0.5 + 0.5 * 0) / 1.5, rel=1e-5)


def test_photometric_loss_masks_out_of_view_pixels():
    g = torch.Generator().manual_seed(1)
    left, right = torch.rand(1, 3, 4, 8, generator=g), torch.rand(1, 3, 4, 8, generator=g)
    disp = torch.zeros(1, 1, 4, 8)
    disp[..., :2] = 5.0  # x - d < 0 for the first two columns: out of view
    err = losses.photometric_error(left, losses.warp_right_to_left(right, disp), alpha=0.5)
    expected = err[..., 3:].mean()  # column 2 is dropped too: its SSIM window sees column 1
    assert losses.photometric_loss(left, right, disp, alpha=0.5).item() == pytest.approx(expected.item(), rel=1e-5)
    unmasked = losses.photometric_loss(left, right, disp, alpha=0.5, mask_out_of_view=False)
    assert unmasked.item() == pytest.approx(err.mean().item(), rel=1e-5)


def _shifted_pair(d: int, h: int = 16, w: int = 40, seed: int = 0):
    """A smooth random texture and the same texture shifted by ``d`` px: L(x) = R(x - d)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, h // 2, (w + d) // 2 + 1, generator=g)
    tex = torch.nn.functional.interpolate(coarse, size=(h, w + d), mode="bilinear", align_corners=True)
    return tex[..., :w].contiguous(), tex[..., d : w + d].contiguous()


def test_photometric_loss_is_minimal_at_the_true_disparity():
    left, right = _shifted_pair(3)
    candidates = torch.arange(0.0, 6.01, 0.25)
    values = [losses.photometric_loss(left, right, torch.full((1, 1, 16, 40), float(c))).item() for c in candidates]
    assert candidates[int(torch.tensor(values).argmin())].item() == pytest.approx(3.0)
    assert min(values) < 1e-4


def test_smoothness_hand_values():
    flat = torch.zeros(1, 3, 2, 3)
    disp = torch.tensor([[1.0, 2.0, 4.0], [1.0, 1.0, 1.0]]).view(1, 1, 2, 3)
    # dx: |1|, |2|, 0, 0 -> mean 3/4 ; dy: 0, 1, 3 -> mean 4/3
    got = losses.smoothness_loss(flat, disp, normalize=False)
    assert got.item() == pytest.approx(0.75 + 4 / 3, rel=1e-6)
    # an image edge of height 1 between columns 1 and 2 damps that x-gradient by e^-1
    edge = torch.zeros(1, 3, 2, 3)
    edge[..., 2] = 1.0
    got = losses.smoothness_loss(edge, disp, normalize=False)
    assert got.item() == pytest.approx((1 + 2 * math.exp(-1)) / 4 + 4 / 3, rel=1e-6)
    # mean-normalised: scale-free
    a = losses.smoothness_loss(edge, disp, normalize=True)
    b = losses.smoothness_loss(edge, 7.0 * disp, normalize=True)
    assert a.item() == pytest.approx(b.item(), rel=1e-5)


def test_second_order_smoothness_is_zero_on_planes_and_hand_values():
    flat = torch.zeros(1, 3, 4, 5)
    ys, xs = torch.meshgrid(torch.arange(4.0), torch.arange(5.0), indexing="ij")
    plane = (3.0 + 0.7 * xs - 0.4 * ys).view(1, 1, 4, 5)
    assert losses.smoothness_loss(flat, plane, normalize=False, order=2).item() == pytest.approx(0.0, abs=1e-6)
    assert losses.smoothness_loss(flat, plane, normalize=False, order=1).item() > 1.0  # first order penalises the slope
    disp = torch.tensor([[1.0, 2.0, 4.0]]).view(1, 1, 1, 3)  # second difference in x: 4 - 2*2 + 1 = 1
    disp3 = disp.expand(1, 1, 3, 3)
    got = losses.smoothness_loss(torch.zeros(1, 3, 3, 3), disp3, normalize=False, order=2)
    assert got.item() == pytest.approx(1.0, rel=1e-6)  # x: 1 per row, mean 1; y: rows equal, 0
    edge = torch.zeros(1, 3, 3, 3)
    edge[..., 2] = 1.0  # an image step between columns 1 and 2 damps the second difference centred on column 1
    got = losses.smoothness_loss(edge, disp3, normalize=False, order=2)
    assert got.item() == pytest.approx(math.exp(-1), rel=1e-6)
    with pytest.raises(ValueError, match="order"):
        losses.smoothness_loss(flat, plane, order=3)


def test_augmentation_loss_hand_value():
    target = torch.zeros(1, 1, 2, 2)
    pred = torch.tensor([[0.5, 2.0], [1.0, 0.0]]).view(1, 1, 2, 2)
    weight = torch.tensor([[1.0, 1.0], [0.0, 2.0]]).view(1, 1, 2, 2)
    # l = 0.125, 1.5, 0.5, 0 ; weighted sum 1.625 over sum of weights 4
    assert losses.augmentation_loss(target, pred, weight).item() == pytest.approx(1.625 / 4)


def test_supervised_loss_hand_value_ignores_invalid():
    pred = torch.tensor([1.0, 3.0, 9.0, 5.0]).view(1, 1, 1, 4)
    gt = torch.tensor([1.5, 0.0, float("nan"), 0.0]).view(1, 1, 1, 4)
    valid = torch.tensor([True, True, True, False]).view(1, 1, 1, 4)
    assert losses.supervised_loss(pred, gt, valid).item() == pytest.approx((0.125 + 2.5) / 2)
    assert losses.supervised_loss(pred[..., :2], gt[..., :2]).item() == pytest.approx((0.125 + 2.5) / 2)


def test_no_gradient_reaches_occlusion_or_augmentation_masks():
    left, right = _shifted_pair(2)
    disp = torch.full((1, 1, 16, 40), 1.5, requires_grad=True)
    occ = torch.rand(1, 1, 16, 40, requires_grad=True)
    occ_t = torch.rand(1, 1, 16, 40, requires_grad=True)
    target = torch.rand(1, 1, 16, 40, requires_grad=True)
    pred = torch.rand(1, 1, 16, 40, requires_grad=True)
    total = losses.photometric_loss(left, right, disp, occ) + losses.augmentation_loss(target, pred, occ_t)
    total.backward()
    assert occ.grad is None and occ_t.grad is None and target.grad is None
    assert disp.grad is not None and disp.grad.abs().sum() > 0
    assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_prior_loss_pulls_only_the_weighted_pixels_toward_the_prior():
    prior = torch.full((1, 1, 4, 6), 3.0)
    weight = torch.zeros(1, 1, 4, 6)
    weight[..., :2] = 1.0  # the pixels the occlusion mask drops from L_ph
    disp = torch.zeros(1, 1, 4, 6, requires_grad=True)
    loss = losses.prior_loss(disp, prior, weight)
    loss.backward()
    assert loss.item() == pytest.approx((3.0 - 0.5) * 8 / 24)  # smooth-L1 of 3 px on 8 of 24 pixels
    assert (disp.grad[..., :2] < 0).all() and (disp.grad[..., 2:] == 0).all()  # descent raises them toward 3
    assert losses.prior_loss(prior.clone(), prior, weight).item() == 0.0
