"""Stereo-consistent augmentation: each transform's target warps its right image onto its left image."""
from __future__ import annotations

import math

import pytest
import torch

from cot_stereo_ros.training import augment
from cot_stereo_ros.warp import warp_right_to_left

H, W = 32, 64


def _texture(u: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A smooth analytic RGB texture (periods >= 13 px), so any resampling of it is exact enough."""
    chans = []
    for c in range(3):
        v = sum(
            torch.sin(2 * math.pi * (u / px + y / py) + ph + c)
            for px, py, ph in ((13.0, 31.0, 0.3), (19.0, -17.0, 1.1), (15.0, 43.0, 2.0))
        )
        chans.append(0.5 + v / 6.0)
    return torch.stack(chans, 0)


def slanted_plane(batch: int = 2, a: float = 3.0, b: float = 0.06):
    """A slanted plane ``d_L(x) = a + b x`` with exact right view and right-view disparity.

    ``L(x) = T(x)``, ``R(x') = T((x' + a) / (1 - b))``, ``d_R(x') = a + b (x' + a) / (1 - b)``: left and
    right disparities differ, so a flip that forgot the swap (or used the wrong view) is caught.
    """
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    left = _texture(x, y)
    right = _texture((x + a) / (1 - b), y)
    d_left = (a + b * x)[None]
    d_right = (a + b * (x + a) / (1 - b))[None]
    rep = lambda t: t[None].repeat(batch, 1, 1, 1)  # noqa: E731
    return rep(left), rep(right), rep(d_left), rep(d_right)


def _err(left, right, disp, valid) -> float:
    """Mean |L - warp(R, d)| over valid pixels away from the borders (border-padded resampling)."""
    w = disp.shape[-1]
    xs = torch.arange(w, dtype=disp.dtype).view(1, 1, 1, w)
    inside = ((xs - disp) >= 8) & ((xs - disp) <= w - 9) & (xs >= 8) & (xs <= w - 9) & valid
    e = (left - warp_right_to_left(right, disp)).abs().mean(1, keepdim=True)
    assert inside.float().mean() > 0.3
    return float(e[inside].mean())


OFF = dict(spatial=False, occlusion=False, appearance=False)
CASES = {
    "flip_swap": dict(OFF, spatial=True, scale=[1.0, 1.0], aspect=0.0, shift=0.0, flip=1.0),
    "shift": dict(OFF, spatial=True, scale=[1.0, 1.0], aspect=0.0, shift=4.0, flip=0.0),
    "scale_crop": dict(OFF, spatial=True, scale=[1.15, 1.3], aspect=0.05, shift=0.0, flip=0.0),
    "zoom_out": dict(OFF, spatial=True, scale=[0.7, 0.85], aspect=0.05, shift=0.0, flip=0.0),
    "spatial_all": dict(OFF, spatial=True, flip=0.5),
    "occlusion": dict(OFF, occlusion=True, patch_prob=1.0),
    "appearance": dict(OFF, appearance=True, blur_prob=1.0),
    "everything": dict(patch_prob=1.0, flip=0.5),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_transformed_target_warps_transformed_right_onto_transformed_left(name):
    cfg = augment.AugmentConfig.from_dict(CASES[name])
    left, right, d_left, d_right = slanted_plane(batch=4)
    assert _err(left, right, d_left, torch.ones_like(d_left, dtype=torch.bool)) < 0.01  # the fixture itself
    p = augment.sample(cfg, (4, H, W), torch.Generator().manual_seed(3))
    l2, r2 = augment.transform_images(p, left, right)
    d2, valid = augment.transform_disparity(p, d_left, d_right)
    vis = augment.transform_mask(p, torch.ones_like(d_left), torch.ones_like(d_right))
    assert torch.allclose(vis, torch.ones_like(vis))
    if p.patch_mask is not None:
        assert p.patch_mask.any()
        # the pasted noise has no match, by design: drop left pixels whose match falls in a patch
        valid = valid & (warp_right_to_left(p.patch_mask.float(), d2) == 0)
    valid = valid & (warp_right_to_left(valid.float(), d2) > 0.999)  # the match lies in the footprint too
    good = _err(l2, r2, d2, valid)
    # the untransformed target, or (when the transform leaves the target unchanged) a 2 px wrong one
    ref = d_left if not torch.allclose(d2, d_left, atol=0.5) else d_left + 2.0
    bad = _err(l2, r2, ref, valid)
    tol = 0.05 if cfg.appearance else 0.01  # appearance adds independent sensor noise per view
    assert good < tol, (name, good)
    assert good < 0.3 * bad, (name, good, bad)


def test_flip_uses_the_right_view_disparity():
    cfg = augment.AugmentConfig.from_dict(CASES["flip_swap"])
    left, right, d_left, d_right = slanted_plane(batch=1)
    p = augment.sample(cfg, (1, H, W), torch.Generator().manual_seed(0))
    d2, _ = augment.transform_disparity(p, d_left, d_right)
    assert torch.allclose(d2, d_right.flip(-1), atol=1e-4)
    l2, r2 = augment.transform_images(p, left, right)
    assert torch.allclose(l2, right.flip(-1), atol=1e-5) and torch.allclose(r2, left.flip(-1), atol=1e-5)


def test_spatial_transform_keeps_rows_aligned_and_scales_disparity():
    cfg = augment.AugmentConfig.from_dict(dict(OFF, spatial=True, flip=0.0))
    p = augment.sample(cfg, (8, H, W), torch.Generator().manual_seed(5))
    assert (p.sx >= 0.8 / 1.06).all() and (p.sy <= 1.25 * 1.06).all() and (p.shift.abs() <= 4).all()
    # a map that only depends on y is moved identically in both views: no relative vertical shift
    rows = torch.arange(H, dtype=torch.float32).view(1, 1, H, 1).expand(8, 3, H, W) / H
    l2, r2 = augment.transform_images(p, rows, rows)
    assert torch.allclose(l2, r2, atol=1e-5)
    d2, _ = augment.transform_disparity(p, torch.full((8, 1, H, W), 2.0), torch.full((8, 1, H, W), 2.0))
    assert torch.allclose(d2, (2.0 * p.sx + p.shift).view(8, 1, 1, 1).expand_as(d2), atol=1e-4)


def test_sampling_is_reproducible_and_marks_out_of_range_targets():
    cfg = augment.AugmentConfig.from_dict({"max_disp": 6.0, "scale": [1.0, 1.25]})  # zoom in: no border
    a = augment.sample(cfg, (2, H, W), torch.Generator().manual_seed(9))
    b = augment.sample(cfg, (2, H, W), torch.Generator().manual_seed(9))
    assert torch.equal(a.sx, b.sx) and torch.equal(a.appearance["noise_left"], b.appearance["noise_left"])
    d2, valid = augment.transform_disparity(a, torch.full((2, 1, H, W), 7.0), torch.full((2, 1, H, W), 7.0), max_disp=6.0)
    assert not valid[d2 >= 6.0].any() and valid[(d2 >= 0) & (d2 < 6.0)].all()


def test_zoomed_out_borders_are_invalid_targets():
    cfg = augment.AugmentConfig.from_dict(dict(OFF, spatial=True, scale=[0.7, 0.7], aspect=0.0, shift=0.0, flip=0.0))
    p = augment.sample(cfg, (2, H, W), torch.Generator().manual_seed(0))
    _, valid = augment.transform_disparity(p, torch.full((2, 1, H, W), 3.0), torch.full((2, 1, H, W), 3.0))
    frac = valid.float().mean().item()
    assert frac == pytest.approx(0.7 * 0.7, abs=0.08)  # only the image's footprint in the window


@pytest.mark.parametrize("bad", [{"rotation": 1.0}, {"scale": [0.0, 1.0]}, {"flip": 2.0}, {"gamma": [2.0, 1.0]}])
def test_bad_settings_are_clear_errors(bad):
    with pytest.raises(augment.AugmentError):
        augment.AugmentConfig.from_dict(bad)


CAMERA_OFF = dict(enabled=True, grey_prob=0.0, misalign_prob=0.0, gain=0.0, gamma=0.0, vignetting=0.0, blur_prob=0.0,
                  shot=0.0, read=0.0, jpeg_prob=0.0)
CAMERA_CASES = {
    "grey": dict(CAMERA_OFF, grey_prob=1.0),
    "misalign": dict(CAMERA_OFF, misalign_prob=1.0, misalign_px=0.5),
    "exposure": dict(CAMERA_OFF, gain=0.15, gamma=0.15),
    "vignetting": dict(CAMERA_OFF, vignetting=0.3),
    "defocus": dict(CAMERA_OFF, blur_prob=1.0, blur_sigma=1.2),
    "noise": dict(CAMERA_OFF, shot=0.03, read=0.01),
    "jpeg": dict(CAMERA_OFF, jpeg_prob=1.0, jpeg_quality=[60, 70]),
    "everything": dict(enabled=True, grey_prob=0.5, misalign_prob=1.0, blur_prob=1.0, jpeg_prob=1.0),
}


@pytest.mark.parametrize("name", sorted(CAMERA_CASES))
def test_camera_realism_keeps_the_stereo_geometry(name):
    """The untouched truth still warps the transformed right view onto the transformed left view far
    better than a disparity 2 px off; each effect changes the images (it is not a no-op)."""
    from cot_stereo_ros.training.camera import CameraConfig, apply_camera

    left, right, d_left, _ = slanted_plane()
    cfg = CameraConfig.from_dict(CAMERA_CASES[name])
    l2, r2 = apply_camera(cfg, left, right, torch.Generator().manual_seed(3))
    assert l2.shape == left.shape and 0.0 <= float(l2.min()) and float(r2.max()) <= 1.0
    assert (l2 - left).abs().max() > 1e-3 or (r2 - right).abs().max() > 1e-3
    valid = torch.ones_like(d_left, dtype=torch.bool)
    assert _err(l2, r2, d_left, valid) < 0.5 * _err(l2, r2, d_left + 2.0, valid)
    if name == "grey":
        assert torch.allclose(l2[:, 0], l2[:, 1]) and torch.allclose(r2[:, 1], r2[:, 2])


def test_camera_realism_off_is_the_identity_and_bad_settings_fail():
    from cot_stereo_ros.training.camera import CameraConfig, CameraError, apply_camera

    left, right, _, _ = slanted_plane()
    l2, r2 = apply_camera(CameraConfig.from_dict({"enabled": False}), left, right, torch.Generator().manual_seed(0))
    assert l2 is left and r2 is right
    with pytest.raises(CameraError, match="probability"):
        CameraConfig.from_dict({"grey_prob": 2.0})
    with pytest.raises(CameraError, match="jpeg_quality"):
        CameraConfig.from_dict({"jpeg_quality": [90, 10]})
    with pytest.raises(CameraError, match="unknown camera key"):
        CameraConfig.from_dict({"gray_prob": 0.1})


@pytest.mark.parametrize("sx, sy", [(0.7, 0.7), (1.3, 1.2), (0.75, 0.85)])
def test_zoom_keeps_the_stereo_geometry(sx, sy):
    """A zoomed sample's truth (nearest, times the realised sx) warps its right view onto its left
    view, far better than the unscaled truth; masks stay masks."""
    from cot_stereo_ros.training.zoom import zoom_sample

    left, right, d_left, _ = slanted_plane(batch=1)
    sample = {"left": left[0], "right": right[0], "disp": d_left[0], "valid": torch.ones_like(d_left[0], dtype=torch.bool)}
    z = zoom_sample(sample, sx, sy)
    h, w = z["left"].shape[-2:]
    assert (h, w) == (round(H * sy), round(W * sx)) and z["valid"].dtype == torch.bool and z["valid"].all()
    realised = w / W
    assert float(z["disp"].max()) == pytest.approx(float(d_left.max()) * realised, rel=0.05)
    valid = z["valid"][None]
    good = _err(z["left"][None], z["right"][None], z["disp"][None], valid)
    bad = _err(z["left"][None], z["right"][None], z["disp"][None] / realised + (2.0 if abs(realised - 1) < 0.2 else 0.0), valid)
    assert good < 0.03 and good < 0.3 * bad, (good, bad)


def test_zoom_draw_fits_the_crop_and_crop_dataset_is_reproducible():
    import numpy as np

    from cot_stereo_ros.training.trainer import CropDataset
    from cot_stereo_ros.training.zoom import ZoomError, check_zoom, draw_zoom

    rng = np.random.default_rng(0)
    draws = [draw_zoom(rng, (0.5, 1.5), 0.1, (H, W), (24, 48)) for _ in range(200)]
    assert all(H * sy >= 24 - 1e-6 and W * sx >= 48 - 1e-6 for sx, sy in draws)
    assert max(sx for sx, _ in draws) > 1.3 and min(sy for _, sy in draws) < 0.8  # both ways, where they fit
    assert all(1 / (1.1 ** 2 * 1.01) <= sx / sy <= 1.1 ** 2 * 1.01 for sx, sy in draws)  # the stretch

    left, right, d_left, _ = slanted_plane(batch=1)
    base = [{"left": left[0], "right": right[0], "disp": d_left[0], "valid": torch.ones_like(d_left[0], dtype=torch.bool)}]
    plain, zoomed = CropDataset(base, (24, 48)), CropDataset(base, (24, 48), (0.6, 1.6), 0.1)
    a, b = zoomed[(0, 5)], zoomed[(0, 5)]
    assert all(torch.equal(a[k], b[k]) for k in a) and a["left"].shape[-2:] == (24, 48)
    assert not torch.allclose(plain[(0, 5)]["disp"], a["disp"])  # the zoom changed the disparities
    for bad in ([0.0, 1.0], [1.2, 0.8], [1.0]):
        with pytest.raises(ZoomError, match="data.zoom"):
            check_zoom(bad, 0.0)
    assert check_zoom(None, 0.0) is None
