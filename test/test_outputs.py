"""outputs.py: DisparityImage fields, REP-118 depth, organised point cloud, occlusion, colour."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cot_stereo_ros.codec import decode_image
from cot_stereo_ros.geometry import StereoRig
from cot_stereo_ros.outputs import (OutputError, OutputOptions, compute_outputs, point_cloud_array,
                                    point_field_layout, valid_mask, valid_window)

H, W = 24, 64
F, B = 50.0, 0.2


def _img(fields):
    return decode_image(SimpleNamespace(**fields), to_rgb8=False)


def _ramp(d0=8.0):
    return np.full((H, W), d0, np.float32) + np.linspace(0, 4, W, dtype=np.float32)[None, :]


def test_disparity_metadata_and_values_parallel_rig():
    rig = StereoRig.synthetic(F, B, W, H)
    d = _ramp()
    opts = OutputOptions(disparity_range=48.0, delta_d=1 / 16)
    out = compute_outputs(d, rig, opts, want=["disparity"]).fields["disparity"]
    assert out["f"] == pytest.approx(F) and out["t"] == pytest.approx(B)
    assert out["min_disparity"] == 0.0 and out["max_disparity"] == 48.0 and out["delta_d"] == 1 / 16
    assert out["image"]["encoding"] == "32FC1"
    img = _img(out["image"])
    # x - d < -0.5 is out of the right view: columns 0..8 (d ~ 8) are invalid, below min_disparity.
    valid = img >= out["min_disparity"]
    first = int(np.flatnonzero(valid[0])[0])
    assert 8 <= first <= 9 and np.all(img[:, :first] == -1.0)
    np.testing.assert_allclose(img[:, first:], d[:, first:])
    vw = out["valid_window"]
    assert (vw["x_offset"], vw["y_offset"], vw["width"], vw["height"]) == (first, 0, W - first, H)


def test_verged_rig_applies_cx_offset_everywhere():
    rig = StereoRig.synthetic(F, B, W, H, cx_offset=3.0)
    d_raw = np.full((H, W), 10.0, np.float32)
    out = compute_outputs(d_raw, rig, OutputOptions(disparity_range=40.0), want=["disparity", "depth"]).fields
    disp = out["disparity"]
    assert disp["min_disparity"] == -3.0 and disp["max_disparity"] == 37.0
    img = _img(disp["image"])
    assert np.all(img[:, 20:] == 7.0) and np.all(img[:, :5] == -4.0)  # invalid = min - 1
    depth = _img(out["depth"])
    np.testing.assert_allclose(depth[:, 20:], F * B / 7.0, rtol=1e-6)
    # Z = f t / d with the published d: the DisparityImage is self-consistent.
    np.testing.assert_allclose(depth[:, 20:], disp["f"] * disp["t"] / img[:, 20:], rtol=1e-6)


def test_invalid_pixels_nan_depth_and_excluded_from_window():
    rig = StereoRig.synthetic(F, B, W, H)
    d = np.full((H, W), 5.0, np.float32)
    d[3, 30] = np.nan
    d[4, 31] = np.inf
    d[5, 32] = -2.0
    d[6, 33] = 500.0  # beyond the network range
    d[:2, :] = np.nan
    opts = OutputOptions(disparity_range=32.0)
    out = compute_outputs(d, rig, opts, want=["disparity", "depth", "points2"])
    img, depth = _img(out.fields["disparity"]["image"]), _img(out.fields["depth"])
    for y, x in [(3, 30), (4, 31), (5, 32), (6, 33), (0, 40)]:
        assert img[y, x] < out.fields["disparity"]["min_disparity"]
        assert np.isnan(depth[y, x])
    assert np.isfinite(depth[10, 40]) and depth[10, 40] == pytest.approx(F * B / 5.0)
    assert out.fields["disparity"]["valid_window"]["y_offset"] == 2
    assert 0 < out.valid_fraction < 1


def test_nothing_valid_gives_an_empty_window():
    assert valid_window(np.zeros((4, 5), bool)) == {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                                                    "do_rectify": False}


def test_missing_camera_info_still_gives_disparity_with_f_t_zero_and_no_depth():
    out = compute_outputs(_ramp(), None, OutputOptions(disparity_range=32.0))
    assert set(out.fields) == {"disparity", "disparity_image"} and not out.has_geometry
    assert out.fields["disparity"]["f"] == 0.0 and out.fields["disparity"]["t"] == 0.0
    assert out.fields["disparity"]["min_disparity"] == 0.0


def test_point_cloud_reprojects_a_fronto_parallel_plane_with_colour():
    rig = StereoRig.synthetic(F, B, W, H, cx=30.0, cy=11.0)
    d = np.full((H, W), 4.0, np.float32)
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10, 20, 30
    out = compute_outputs(d, rig, OutputOptions(disparity_range=32.0), left_rgb=rgb, want=["points2"])
    pc = out.fields["points2"]
    assert (pc["height"], pc["width"], pc["point_step"], pc["row_step"]) == (H, W, 16, 16 * W)
    assert [f["name"] for f in pc["fields"]] == ["x", "y", "z", "rgb"]
    assert [f["offset"] for f in pc["fields"]] == [0, 4, 8, 12] and pc["is_dense"] is False
    cloud = pc["data"].view(np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])).reshape(H, W)
    z = F * B / 4.0
    assert np.all(np.isnan(cloud["z"][:, :3]))  # out of the right view
    np.testing.assert_allclose(cloud["z"][:, 10:], z, rtol=1e-6)
    np.testing.assert_allclose(cloud["x"][5, 40], (40 - 30.0) * z / F, rtol=1e-5)
    np.testing.assert_allclose(cloud["y"][20, 40], (20 - 11.0) * z / F, rtol=1e-5)
    packed = cloud["rgb"][7, 40:41].view("<u4")[0]
    assert ((packed >> 16) & 255, (packed >> 8) & 255, packed & 255) == (10, 20, 30)


def test_point_cloud_without_colour():
    rig = StereoRig.synthetic(F, B, W, H)
    cloud = point_cloud_array(np.ones((H, W), np.float32), rig, None)
    assert cloud.dtype.names == ("x", "y", "z") and len(point_field_layout(rgb=False)) == 3
    out = compute_outputs(np.ones((H, W), np.float32), rig, OutputOptions(point_cloud_rgb=False),
                          left_rgb=np.zeros((H, W, 3), np.uint8), want=["points2"])
    assert out.fields["points2"]["point_step"] == 12


def test_occlusion_probability_and_mask():
    occ = np.zeros((H, W), np.float32)
    occ[:, :10] = 0.9
    occ[0, 0] = np.nan
    occ[1, 1] = 3.0
    prob = compute_outputs(np.ones((H, W), np.float32), None, OutputOptions(), occlusion=occ, want=["occlusion"])
    p = _img(prob.fields["occlusion"])
    assert prob.fields["occlusion"]["encoding"] == "32FC1"
    assert p.min() >= 0 and p.max() <= 1 and p[0, 0] == 1.0 and p[5, 5] == pytest.approx(0.9)
    mask = compute_outputs(np.ones((H, W), np.float32), None,
                           OutputOptions(occlusion_format="mask", occlusion_threshold=0.5), occlusion=occ,
                           want=["occlusion"]).fields["occlusion"]
    m = _img(mask)
    assert mask["encoding"] == "mono8" and set(np.unique(m)) == {0, 255}
    assert np.all(m[:, :10] == 255) and np.all(m[:, 10:][2:] == 0)


def test_mask_occluded_invalidates_disparity():
    occ = np.zeros((H, W), np.float32)
    occ[:, 30:35] = 1.0
    opts = OutputOptions(disparity_range=32.0, mask_occluded=True)
    valid = valid_mask(np.full((H, W), 2.0, np.float32), opts, occ)
    assert not valid[:, 30:35].any() and valid[:, 40:].all()


def test_colourised_disparity_is_rgb8_with_black_invalid():
    d = _ramp()
    d[0, 40] = np.nan
    out = compute_outputs(d, None, OutputOptions(disparity_range=32.0), want=["disparity_image"])
    img = _img(out.fields["disparity_image"])
    assert out.fields["disparity_image"]["encoding"] == "rgb8" and img.shape == (H, W, 3)
    assert np.all(img[0, 40] == 0) and np.all(img[:, 0] == 0) and img[10, 40].any()


@pytest.mark.parametrize("kwargs", [dict(disparity_range=0), dict(delta_d=-1), dict(occlusion_format="jet"),
                                    dict(occlusion_threshold=1.5)])
def test_bad_options_rejected(kwargs):
    with pytest.raises(OutputError):
        OutputOptions(**kwargs)


def test_bad_shapes_rejected_with_clear_errors():
    rig = StereoRig.synthetic(F, B, W, H)
    with pytest.raises(OutputError, match="camera_info is 64x24"):
        compute_outputs(np.ones((H, W + 1), np.float32), rig, OutputOptions())
    with pytest.raises(OutputError, match="occlusion map"):
        compute_outputs(np.ones((H, W), np.float32), rig, OutputOptions(), occlusion=np.ones((2, 2)))
    with pytest.raises(OutputError, match="HxW"):
        compute_outputs(np.ones((2, 3, 4), np.float32), None, OutputOptions())
    with pytest.raises(OutputError, match="unknown outputs"):
        compute_outputs(np.ones((H, W), np.float32), None, OutputOptions(), want=["depht"])


def test_options_for_engine_use_its_range_at_its_scale():
    class E:
        max_disp, scale = 192, 0.5
    opts = OutputOptions.for_engine(E, occlusion_format="mask")
    assert opts.disparity_range == 384.0 and opts.delta_d == 1 / 8 and opts.occlusion_format == "mask"
