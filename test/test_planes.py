"""Plane completion of the fusion (cot_stereo_ros.planes)."""
from __future__ import annotations

import numpy as np
import pytest

from cot_stereo_ros.planes import PlaneConfig, PlaneError, complete_planes, fit_planes, segments

H, W = 60, 120


def two_regions() -> tuple[np.ndarray, np.ndarray]:
    """An image of two flat colours (left and right halves, a little noise) and its true disparity:
    a slanted plane on the left half, a fronto-parallel one on the right."""
    rng = np.random.default_rng(0)
    image = np.zeros((H, W, 3), np.uint8)
    image[:, : W // 2] = (200, 60, 40)
    image[:, W // 2:] = (30, 90, 210)
    image = np.clip(image + rng.integers(-3, 4, image.shape), 0, 255).astype(np.uint8)
    ys, xs = np.mgrid[0:H, 0:W]
    truth = np.where(xs < W // 2, 10.0 + 0.05 * xs + 0.1 * ys, 30.0).astype(np.float32)
    return image, truth


def test_a_segment_gets_the_plane_of_its_confident_matches_despite_outliers():
    image, truth = two_regions()
    rng = np.random.default_rng(1)
    confident = rng.random((H, W)) < 0.2
    disp = truth + 8.0  # the network is wrong everywhere ...
    disp[confident] = truth[confident]  # ... the matchers right where they are confident,
    wrong = confident & (rng.random((H, W)) < 0.1)
    disp[wrong] += 25.0  # but for a tenth of their matches
    out, put = complete_planes(disp, image, confident, confident, PlaneConfig.from_dict())
    assert not (put & confident).any() and put.sum() > 0.95 * (~confident).sum()  # all but thin border segments
    np.testing.assert_allclose(out[put], truth[put], atol=0.05)
    np.testing.assert_array_equal(out[~put], disp[~put])  # kept pixels never change


def test_no_plane_where_the_matches_do_not_lie_on_one():
    image, truth = two_regions()
    rng = np.random.default_rng(2)
    confident = rng.random((H, W)) < 0.2
    disp = truth + 8.0
    disp[confident] = np.where(rng.random(confident.sum()) < 0.5, 10.0, 40.0)  # two depths in each segment
    out, put = complete_planes(disp, image, confident, confident, PlaneConfig.from_dict())
    assert not put.any()
    np.testing.assert_array_equal(out, disp)


def test_no_plane_from_too_few_matches_and_none_where_it_already_agrees():
    image, truth = two_regions()
    confident = np.zeros((H, W), bool)
    confident[5:9, 5:9] = True  # 16 matches in the left half: fewer than min_matches
    disp = truth + 8.0
    disp[confident] = truth[confident]
    cfg = PlaneConfig.from_dict()
    assert confident.sum() < cfg.min_matches
    out, put = complete_planes(disp, image, confident, confident, cfg)
    assert not put.any()
    confident[:, W // 2:] = True  # the right half fully matched
    near = truth + 0.5  # within min_gap of the plane: left as it is
    near[confident] = truth[confident]
    out, put = complete_planes(near, image, confident, confident, cfg)
    assert not put[:, W // 2:].any()


def test_fit_planes_recovers_each_segments_plane():
    labels = np.zeros((H, W), np.int64)
    labels[:, W // 2:] = 1
    ys, xs = np.mgrid[0:H, 0:W]
    disp = np.where(labels == 0, 5.0 + 0.2 * xs - 0.1 * ys, 50.0 - 0.3 * ys)
    mask = (xs + ys) % 3 == 0
    coef, residual = fit_planes(labels, disp, mask, cauchy_px=2.0, iterations=3)
    np.testing.assert_allclose(coef[0], [20.0, -10.0, 5.0], atol=1e-3)  # per 100 px
    np.testing.assert_allclose(coef[1][:2], [0.0, -30.0], atol=1e-3)
    assert np.abs(residual).max() < 1e-2


def irls_plane(x: np.ndarray, y: np.ndarray, d: np.ndarray, cauchy_px: float, iterations: int) -> np.ndarray:
    """One segment's robust plane, the textbook way: weighted least squares, reweighted by Cauchy."""
    a, w = np.stack([x, y, np.ones_like(x)], 1), np.ones_like(x)
    for _ in range(iterations):
        normal = (a * w[:, None]).T @ a + np.diag([1e-3, 1e-3, 1e-9])  # the fit's ridge
        coef = np.linalg.solve(normal, (a * w[:, None]).T @ d)
        w = 1.0 / (1.0 + ((d - a @ coef) / cauchy_px) ** 2)
    return coef


def test_fit_planes_is_each_segments_reweighted_least_squares():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 7, (H, W))  # seven segments, pixels interleaved
    ys, xs = np.mgrid[0:H, 0:W]
    disp = 12.0 + 0.1 * xs - 0.05 * ys + labels * 3.0 + rng.normal(0, 0.3, (H, W))
    disp[rng.random((H, W)) < 0.1] += 25.0  # outliers
    mask = rng.random((H, W)) < 0.5
    coef, residual = fit_planes(labels, disp, mask, cauchy_px=2.0, iterations=4)
    for k in range(7):
        m = mask & (labels == k)
        expected = irls_plane(xs[m] / 100.0, ys[m] / 100.0, disp[m], 2.0, 4)
        np.testing.assert_allclose(coef[k], expected, rtol=1e-9, atol=1e-9)
    my, mx = np.nonzero(mask)
    plane = coef[labels[my, mx], 0] * mx / 100.0 + coef[labels[my, mx], 1] * my / 100.0 + coef[labels[my, mx], 2]
    np.testing.assert_allclose(residual, disp[my, mx] - plane, atol=1e-9)


def test_a_pixel_without_a_finite_disparity_takes_its_segments_plane():
    image, truth = two_regions()
    confident = np.random.default_rng(2).random((H, W)) < 0.3
    disp = truth.copy()
    disp[~confident & (np.arange(W) < W // 2)] = np.nan
    out, put = complete_planes(disp, image, confident, confident, PlaneConfig.from_dict())
    assert out.dtype == np.float32 and np.isfinite(out[:, : W // 2 - 3]).all()
    np.testing.assert_allclose(out[:, : W // 2 - 3], truth[:, : W // 2 - 3], atol=0.05)
    assert not put[confident].any()


def test_segments_follow_colour_at_full_and_half_resolution():
    image, _ = two_regions()
    for resolution in (1.0, 0.5):
        labels = segments(image, PlaneConfig.from_dict({"resolution": resolution}))
        assert labels.shape == (H, W)
        left, right = labels[:, : W // 2 - 3], labels[:, W // 2 + 3:]
        assert not set(np.unique(left)) & set(np.unique(right))  # no segment crosses the colour edge
        for side in (left, right):
            assert np.bincount(side.ravel()).max() > 0.9 * side.size  # each flat colour mostly one segment


def test_large_images_are_segmented_within_max_pixels():
    from cot_stereo_ros.planes import segment_resolution

    cfg = PlaneConfig.from_dict()
    assert segment_resolution(375, 1242, cfg) == cfg.resolution == 1.0  # KITTI size: as configured
    factor = segment_resolution(1080, 1920, cfg)
    assert factor < 1 and (1080 * factor) * (1920 * factor) == pytest.approx(cfg.max_pixels)
    image, _ = two_regions()
    small = PlaneConfig.from_dict({"max_pixels": H * W // 4})  # as if the image were four times too large
    assert segment_resolution(H, W, small) == pytest.approx(0.5)
    assert segments(image, small).shape == (H, W)


@pytest.mark.parametrize("bad, message", [
    ({"enabled": "yes"}, "true or false"), ({"min_matchs": 3}, "unknown planes key"),
    ({"resolution": 0}, "resolution in"), ({"max_pixels": 0}, "max_pixels >= 1"), ({"min_matches": 2}, "min_matches >= 3"),
    ({"min_inliers": 1.5}, "min_inliers in"), ({"inlier_px": 0}, "inlier_px > 0"), ("on", "must be a mapping")])
def test_bad_settings_are_refused_with_what_is_wrong(bad, message):
    with pytest.raises(PlaneError, match=message):
        PlaneConfig.from_dict(bad)


def test_the_engine_ends_its_sgbm_fusion_with_the_planes_unless_disabled():
    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(None, fuse_sgbm=True)
    assert engine.planes.enabled and "planes of image segments" in engine.describe()
    off = StereoEngine(None, fuse_sgbm=True, planes={"enabled": False})
    assert "planes" not in off.describe()
    with pytest.raises(ValueError, match="unknown planes key"):
        StereoEngine(None, fuse_sgbm=True, planes={"scal": 10})
    assert StereoEngine(None, fuse_bm=True).planes is None  # StereoBM's cheap fusion goes without


def test_a_fusion_file_carries_plane_settings_and_bad_ones_are_refused(tmp_path):
    from cot_stereo_ros.confident import fusion_file

    good = tmp_path / "fusion.yaml"
    good.write_text("uniqueness: 20\nplanes: {enabled: false, min_inliers: 0.7}\n")
    assert fusion_file(good) == {"fusion": {"uniqueness": 20}, "sgbm_select": None,
                                 "planes": {"enabled": False, "min_inliers": 0.7}}
    (tmp_path / "bad.yaml").write_text("planes: {min_inlier: 0.7}\n")
    with pytest.raises(ValueError, match="unknown planes key"):
        fusion_file(tmp_path / "bad.yaml")


def test_proxy_labels_densified_by_the_planes_cover_more_and_stay_right():
    from cot_stereo_ros.confident import ProxyConfig, proxy_labels
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.synthetic.scenes import render_pair

    s = render_pair(3, {"render_scale": 0.5})
    plain, kept = proxy_labels(s.left, s.right, ProxyConfig.from_dict())
    dense, covered = proxy_labels(s.left, s.right, ProxyConfig.from_dict({"planes": True}))
    assert (covered >= kept).all() and covered.mean() > kept.mean() + 0.02
    np.testing.assert_array_equal(dense[kept], plain[kept])
    added = covered & ~kept & s.valid & ~s.occ_left
    error = np.abs(dense - s.disp_left)[added]
    assert added.sum() > 100 and (error > 3).mean() < 0.15  # the planes' labels are mostly right
    assert (dense[~covered] == 0).all()
    with pytest.raises(ValueError, match="planes must be true or false"):
        ProxyConfig.from_dict({"planes": "yes"})
    with pytest.raises(ValueError, match="leave proxy planes false"):
        StereoEngine(None, fuse_sgbm=True, fusion={"planes": True})


def test_the_engines_planes_are_the_plane_completion_of_its_fusion_for_every_pair_of_a_batch():
    from cot_stereo_ros.confident import proxy_labels
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.synthetic.scenes import render_pair

    s = render_pair(4, {"render_scale": 0.4})
    kw = dict(occlusion="none", fuse_sgbm=True, sgbm_select={"enabled": False})
    before = StereoEngine(None, planes={"enabled": False}, **kw).infer(s.left, s.right).disparity
    engine = StereoEngine(None, **kw)  # the segmentation runs on the engine's worker thread
    _, confident = proxy_labels(s.left, s.right)
    expected, put = complete_planes(before, s.left, confident, confident, PlaneConfig.from_dict())
    assert put.mean() > 0.01
    np.testing.assert_array_equal(engine.infer(s.left, s.right).disparity, expected)
    batch = engine.infer(np.stack([s.left, s.left[:, ::-1].copy()]), np.stack([s.right, s.right[:, ::-1].copy()]))
    # a batch of two convolves a little differently (1e-5 px), which may tip a pixel across min_gap
    assert np.isclose(batch.disparity[0], expected, atol=1e-3).mean() > 0.999
