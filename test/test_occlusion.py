"""Occlusion estimators on a foreground box over a background, given the true disparities."""
from __future__ import annotations

import pytest
import torch

from cot_stereo_ros.occlusion import (estimate_occlusion, fuse_left_right, left_right_disparities, lr_check_occlusion,
                                      range_map_occlusion)


H, W = 40, 96
Y1, Y2, X1, X2 = 10, 30, 40, 70  # the box in the LEFT view


def box_scene(d0: float, d1: float):
    """True left/right disparities and the true occlusion of the left view (incl. out of view)."""
    xs = torch.arange(W, dtype=torch.float32).view(1, 1, 1, W).expand(1, 1, H, W)
    rows = torch.zeros(1, 1, H, W, dtype=torch.bool)
    rows[..., Y1:Y2, :] = True
    in_box_left = rows & (xs >= X1) & (xs < X2)
    in_box_right = rows & (xs >= X1 - d1) & (xs < X2 - d1)  # the box seen from the right camera
    d_left = torch.where(in_box_left, torch.tensor(d1), torch.tensor(d0))
    d_right = torch.where(in_box_right, torch.tensor(d1), torch.tensor(d0))
    # a left background pixel is occluded when its match x - d0 is covered by the box in the right view
    xr = xs - d_left
    hidden = rows & ~in_box_left & (xr >= X1 - d1) & (xr < X2 - d1)
    occ = hidden | (xr < 0)
    return d_left, d_right, occ


def iou(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a & b).sum()) / float((a | b).sum())


@pytest.mark.parametrize("d0,d1", [(4.0, 12.0), (3.5, 19.25), (0.0, 9.0)])
@pytest.mark.parametrize("method", ["range", "lrcheck", "union"])
def test_box_occlusion_band_matches_truth(method, d0, d1):
    d_left, d_right, truth = box_scene(d0, d1)
    occ = estimate_occlusion(d_left, d_right, method)
    assert occ.shape == (1, 1, H, W) and occ.dtype == torch.float32
    assert float(occ.min()) >= 0.0 and float(occ.max()) <= 1.0
    assert truth[..., Y1:Y2, :].sum() > 0  # the band exists
    assert iou(occ > 0.5, truth) >= 0.9
    # the band to the left of the box specifically (not just the border column)
    band = truth.clone()
    band[..., : int(d0) + 1] = False
    assert iou((occ > 0.5) & band, band) >= 0.9


def test_range_map_no_occlusion_for_constant_disparity():
    d = torch.full((2, 1, 8, 32), 5.0)
    occ = range_map_occlusion(d)
    assert torch.all(occ[..., 5:] == 0) and torch.all(occ[..., :5] == 1)


def test_range_map_fractional_weights_conserve_mass():
    d = torch.full((1, 1, 4, 32), 2.25)
    occ = range_map_occlusion(d)
    # left column 2 gets weight 0.75 from right x'=0: partially visible
    assert torch.allclose(occ[..., 2], torch.tensor(0.25))
    assert torch.all(occ[..., 3:] == 0)


def test_occlusion_is_no_grad_and_vectorised_batch():
    d_left, d_right, truth = box_scene(4.0, 12.0)
    d_left = d_left.repeat(3, 1, 1, 1).requires_grad_()
    d_right = d_right.repeat(3, 1, 1, 1).requires_grad_()
    for occ in (range_map_occlusion(d_right), lr_check_occlusion(d_left, d_right)):
        assert not occ.requires_grad and occ.shape == (3, 1, H, W)
        assert torch.equal(occ[0], occ[2])


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="Bx1xHxW"):
        range_map_occlusion(torch.zeros(1, 3, 4, 4))
    with pytest.raises(ValueError, match="differ in shape"):
        lr_check_occlusion(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 5))
    with pytest.raises(ValueError, match="unknown occlusion method"):
        estimate_occlusion(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 4), "magic")


class _CountingShift(torch.nn.Module):
    """A stand-in network: disparity = mean intensity of the left input per column (position-dependent)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[int] = []

    def forward(self, left, right):
        self.calls.append(left.shape[0])
        return left.mean(1, keepdim=True) * 10 + right[:, :1] * 0


def test_left_right_disparities_one_batched_forward_and_flip():
    torch.manual_seed(0)
    left, right = torch.rand(2, 3, 8, 16), torch.rand(2, 3, 8, 16)
    net = _CountingShift()
    d_left, d_right = left_right_disparities(net, left, right)
    assert net.calls == [4]  # one forward, left and flipped-swapped pair batched
    assert torch.allclose(d_left, net(left, right))
    # right-view disparity = flip(net(flip(right), flip(left)))
    assert torch.allclose(d_right, net(right.flip(-1), left.flip(-1)).flip(-1))
    assert not d_left.requires_grad


def test_left_right_disparities_with_grad_keeps_left_graph():
    net = torch.nn.Conv2d(3, 1, 1)
    wrapped = lambda l, r: net(l)  # noqa: E731
    d_left, d_right = left_right_disparities(wrapped, torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 4), with_grad=True)
    assert d_left.requires_grad and not d_right.requires_grad


def test_union_is_the_larger_of_the_two_maps():
    torch.manual_seed(0)
    d_left = 6.0 + 3.0 * torch.rand(2, 1, 12, 40)
    d_right = 6.0 + 3.0 * torch.rand(2, 1, 12, 40)
    u = estimate_occlusion(d_left, d_right, "union")
    assert torch.equal(u, torch.maximum(range_map_occlusion(d_right), lr_check_occlusion(d_left, d_right)))
    assert (u > range_map_occlusion(d_right)).any() and (u > lr_check_occlusion(d_left, d_right)).any()


def test_fuse_left_right_blends_where_the_views_agree_and_marks_the_rest():
    d_left = torch.full((1, 1, 6, 30), 4.0)
    d_right = torch.full((1, 1, 6, 30), 4.4)  # within the check's tolerance of d_left
    d_left[..., 10:14] = 12.0  # a patch the right view does not confirm
    fused, consistent = fuse_left_right(d_left, d_right, 0.25)
    ok = consistent[0, 0]
    assert not ok[:, 10:14].any() and not ok[:, :4].any()  # the patch and the out-of-view border
    assert ok[:, 14:].all()
    assert torch.allclose(fused[0, 0][ok], torch.tensor(4.1))  # 0.75 * 4 + 0.25 * 4.4
    assert torch.equal(fused[0, 0][~ok], d_left[0, 0][~ok])  # left alone, for the caller to fill
    assert torch.equal(fuse_left_right(d_left, d_right, 0.0)[0], d_left)
    assert torch.equal(consistent.float(), 1.0 - lr_check_occlusion(d_left, d_right))  # one check
    with pytest.raises(ValueError, match="right_weight"):
        fuse_left_right(d_left, d_right, 1.5)
