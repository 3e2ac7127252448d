"""Synthetic scenes: exact ground truth (warp, brute-force occlusion), determinism, drives, dataset."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cot_stereo_ros.config import ConfigError
from cot_stereo_ros.datasets.torch_datasets import SyntheticStereoDataset
from cot_stereo_ros.synthetic.scenes import (
    StereoSample,
    Surface,
    render_drive,
    render_pair,
    render_surfaces,
    synthetic_config,
)
from cot_stereo_ros.geometry import StereoRig
from cot_stereo_ros.warp import warp_right_to_left

SMALL = {"render_scale": 0.3}  # 373x112: fast, still a full street
CLEAN = {  # identical cameras, no blur, no vignetting, no gamma: only noise differs
    "render_scale": 0.3,
    "photometric": {"exposure": 1.0, "right_gain_std": 0.0, "right_exposure": 1.0, "vignetting": 0.0,
                    "blur_sigma": 0.0, "gamma": 1.0, "noise_sigma": 0.0},
}


def _with_noise(sigma: float) -> dict:
    cfg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in CLEAN.items()}
    cfg["photometric"]["noise_sigma"] = sigma
    return cfg


def _warp_error(s: StereoSample, disp: np.ndarray) -> np.ndarray:
    right = torch.from_numpy(s.right).permute(2, 0, 1)[None].float()
    warped = warp_right_to_left(right, torch.from_numpy(disp)[None, None])[0].permute(1, 2, 0).numpy()
    return np.abs(warped - s.left.astype(np.float32)).mean(axis=2)


def test_sample_types_and_rig():
    s = render_pair(1, SMALL)
    h, w = s.disp_left.shape
    assert s.left.shape == s.right.shape == (h, w, 3) and s.left.dtype == s.right.dtype == np.uint8
    assert s.disp_left.dtype == s.disp_right.dtype == np.float32 and s.disp_right.shape == (h, w)
    assert s.occ_left.dtype == bool and s.occ_left.shape == (h, w)
    assert (s.rig.width, s.rig.height) == (w, h) == (round(1242 * 0.3), round(375 * 0.3))
    assert s.rig.f == pytest.approx(720.0 * w / 1242) and s.rig.baseline == pytest.approx(0.54)
    assert np.isfinite(s.disp_left).all() and (s.disp_left >= 0).all() and (s.disp_right >= 0).all()
    # a street: road at the bottom (large disparity), sky or far things at the top, some occlusion
    assert s.disp_left[-1].mean() > 2 * max(s.disp_left[0].mean(), 0.1)
    assert 0.005 < s.occ_left.mean() < 0.5
    # the left border is out of the right view wherever the disparity exceeds the column
    cols = np.arange(w)[None, :]
    assert s.occ_left[cols < s.disp_left - 1e-3].all()


def test_same_seed_same_scene_other_seed_other_scene():
    a, b, c = render_pair(7, SMALL), render_pair(7, SMALL), render_pair(8, SMALL)
    for name in ("left", "right", "disp_left", "disp_right", "occ_left"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.disp_left, c.disp_left)
    one = render_pair(7, {**SMALL, "threads": 1})  # the two views on one thread or two: same result
    for name in ("left", "right", "disp_left", "disp_right", "occ_left"):
        np.testing.assert_array_equal(getattr(a, name), getattr(one, name))


def test_true_disparity_warps_right_onto_left_at_noise_level():
    sigma = 2.0
    for seed in (3, 4):
        s = render_pair(seed, _with_noise(sigma))
        vis = ~s.occ_left
        err = _warp_error(s, s.disp_left)[vis].mean()
        wrong = _warp_error(s, s.disp_left + 2.0)[vis].mean()
        # two independent N(0, sigma) noises: E|a - b| = 2 sigma / sqrt(pi) ~ 1.13 sigma (bilinear
        # interpolation of the right view lowers it); texture resampling adds a little
        assert err < 1.6 * sigma, (seed, err)
        assert wrong > 2.0 * err, (seed, err, wrong)
        noiseless = render_pair(seed, CLEAN)
        assert _warp_error(noiseless, noiseless.disp_left)[~noiseless.occ_left].mean() < 1.5


def test_right_disparity_is_consistent_with_left():
    s = render_pair(7, SMALL)  # a scene with a slanted fence
    h, w = s.disp_left.shape
    dl, dr_map = s.disp_left, s.disp_right
    ys, xs = np.nonzero(~s.occ_left[:, 1:-1])
    xs = xs + 1
    xr = xs - dl[ys, xs]
    xi = np.clip(np.round(xr).astype(int), 1, w - 2)
    dr = dr_map[ys, xi]
    # a visible left pixel's match has the same disparity at the nearest right pixel, where both
    # views are smooth there; sub-pixel structures (a slanted fence's bars, 3 per pixel far away)
    # can put pixel centres on a bar and the exact match in a gap, hence "nearly all"
    smooth = ((np.abs(dr_map[ys, xi - 1] - dr) < 0.5) & (np.abs(dr_map[ys, xi + 1] - dr) < 0.5)
              & (np.abs(dl[ys, xs - 1] - dl[ys, xs]) < 0.5) & (np.abs(dl[ys, xs + 1] - dl[ys, xs]) < 0.5))
    assert smooth.mean() > 0.8
    agree = np.abs(dr[smooth] - dl[ys, xs][smooth]) < 0.5
    assert agree.mean() > 0.995, agree.mean()


# --- exactness against an independent brute-force ray caster -------------------------------------
def _quad(centre, width, height, yaw=0.0, tilt=0.0, shape="rect") -> Surface:
    c, s = math.cos(yaw), math.sin(yaw)
    U = np.array([c, 0.0, -s])
    V = np.array([0.0, math.cos(tilt), math.sin(tilt)])
    V = V - (V @ U) * U
    V /= np.linalg.norm(V)
    n = np.cross(U, V)
    O = np.asarray(centre, float) - U * width / 2 - V * height / 2
    return Surface(O, U, V, (width, height), n, shape=shape)


def _brute_force(surfaces, rig: StereoRig):
    """Per-pixel ray casting in float64 with Python loops: disparity and occlusion of the left view."""
    f, cx, cy, B, W, H = rig.fx, rig.cx, rig.cy, rig.baseline, rig.width, rig.height

    def cast(C, x, y):
        r = np.array([(x - cx) / f, (y - cy) / f, 1.0])
        best = np.inf
        for s in surfaces:
            den = s.normal @ r
            if abs(den) < 1e-12:
                continue
            t = s.normal @ (s.origin - C) / den
            if t <= 0.05:
                continue
            q = C + t * r - s.origin
            u, v = q @ s.u_axis, q @ s.v_axis
            Lu, Lv = s.size
            inside = 0 <= u <= Lu and 0 <= v <= Lv
            if s.shape == "ellipse":
                inside = inside and (2 * u / Lu - 1) ** 2 + (2 * v / Lv - 1) ** 2 <= 1
            if inside and t < best:
                best = t
        return best

    disp = np.zeros((H, W))
    occ = np.zeros((H, W), bool)
    left, right = np.zeros(3), np.array([B, 0.0, 0.0])
    for y in range(H):
        for x in range(W):
            t = cast(left, x, y)
            d = f * B / t if np.isfinite(t) else 0.0
            disp[y, x] = d
            xr = x - d
            if xr < 0 or xr > W - 1:
                occ[y, x] = True
                continue
            tr = cast(right, xr, y)
            if np.isfinite(t):
                occ[y, x] = tr < t * (1 - 1e-5)
            else:
                occ[y, x] = np.isfinite(tr)
    return disp, occ


@pytest.mark.parametrize("span_min_area", [0, 10**9])  # coverage by row spans, and per pixel
def test_occlusion_mask_is_exactly_the_unmatched_pixels_brute_force(monkeypatch, span_min_area):
    import cot_stereo_ros.synthetic.render as render

    monkeypatch.setattr(render, "SPAN_MIN_AREA", span_min_area)
    rig = StereoRig.synthetic(f=40.0, baseline=0.5, width=64, height=28)
    surfaces = [
        _quad([0.0, 0.0, 12.0], 14.0, 6.0, yaw=0.5),            # slanted wall
        _quad([-0.7, 0.3, 3.1], 1.1, 1.3),                      # fronto-parallel box face, near
        _quad([1.3, -0.6, 5.3], 0.13, 4.0, yaw=-0.3),           # thin pole
        _quad([0.6, 0.5, 4.2], 1.7, 0.9, yaw=0.8, tilt=0.4, shape="ellipse"),  # posed disc
        _quad([-3.0, 1.4, 6.0], 5.0, 0.6, yaw=1.2, tilt=1.3),   # strongly slanted strip
    ]
    _, _, dl, _, occ = render_surfaces(surfaces, rig)
    bd, bocc = _brute_force(surfaces, rig)
    np.testing.assert_allclose(dl, bd, rtol=1e-4, atol=1e-4)
    assert occ.sum() > 40 and (~occ).sum() > 400
    np.testing.assert_array_equal(occ, bocc)


def test_gloss_reflects_at_disparity_zero_and_leaves_the_truth():
    """A mirror shows its environment by the direction of each pixel's ray, the same at the same
    pixel of both views (disparity 0), while the truth stays the surface's."""
    import dataclasses

    rig = StereoRig.synthetic(f=60.0, baseline=0.5, width=96, height=48)
    matte = dataclasses.replace(_quad([0.0, 0.0, 4.0], 8.0, 4.0, tilt=0.5), texture="proc:checker:0", density=8.0)
    out = {g: render_surfaces([dataclasses.replace(matte, gloss=g)], rig) for g in (0.0, 0.5, 1.0)}
    dl, dr = out[0.0][2], out[0.0][3]
    both = (dl > 0) & (dr > 0)
    assert both.sum() > 1000 and 6.0 < dl[both].mean() < 9.0
    same_pixel = {g: np.abs(o[0] - o[1]).max(axis=2)[both] for g, o in out.items()}
    for g, (_, _, gl, gr, occ) in out.items():
        np.testing.assert_array_equal(gl, dl)
        np.testing.assert_array_equal(gr, dr)
        np.testing.assert_array_equal(occ, out[0.0][4])
    assert same_pixel[0.0].mean() > 0.01  # a textured matte surface moves between the views
    assert same_pixel[1.0].max() < 1e-5   # the mirror does not
    np.testing.assert_allclose(same_pixel[0.5], 0.5 * same_pixel[0.0], rtol=1e-3, atol=1e-5)


def test_gloss_changes_only_the_glossy_classes():
    plain = render_pair(5, SMALL)
    shiny = render_pair(5, {**SMALL, "appearance": {"gloss": {"vehicle": [0.3, 0.5], "glass": 0.7}}})
    np.testing.assert_array_equal(shiny.disp_left, plain.disp_left)
    np.testing.assert_array_equal(shiny.occ_left, plain.occ_left)
    changed = np.abs(shiny.left.astype(int) - plain.left).max(axis=2) > 0
    assert 0.001 < changed.mean() < 0.5


def test_domains_and_config_errors():
    a = render_pair(11, SMALL)
    b = render_pair(11, SMALL, domain="shifted")
    assert b.domain == "shifted" and a.domain == "default"
    assert not np.array_equal(a.left, b.left)
    assert synthetic_config({"domain": "shifted"})["photometric"]["noise_sigma"] != synthetic_config()[
                            "photometric"]["noise_sigma"]
    with pytest.raises(ConfigError, match="unknown synthetic domain"):
        render_pair(0, SMALL, domain="mars")
    with pytest.raises(ConfigError, match="unknown config key"):
        render_pair(0, {"rigg": {}})


def test_drive_is_smooth_motion_through_one_world():
    cfg = {"render_scale": 0.25, "scene": {"cars": 0}}  # parked cars only: the world is static
    frames = list(render_drive(3, 21, cfg))
    assert [s.frame for s in frames] == [0, 1, 2]
    rig = frames[0].rig
    f, cx, cy, B = rig.fx, rig.cx, rig.cy, rig.baseline
    steps = [np.linalg.norm(b.pose[:3, 3] - a.pose[:3, 3]) for a, b in zip(frames, frames[1:])]
    assert all(0.3 < st < 2.0 for st in steps) and abs(steps[0] - steps[1]) < 0.1  # ~ speed / fps
    for a, b in zip(frames, frames[1:]):
        # every 3D point of frame a, moved into frame b's camera, has b's disparity there
        ys, xs = np.nonzero(a.disp_left > 0.5)
        Z = f * B / a.disp_left[ys, xs]
        P = np.stack([(xs - cx) / f * Z, (ys - cy) / f * Z, Z, np.ones_like(Z)])
        Q = np.linalg.inv(b.pose) @ a.pose @ P
        xb, yb = np.round(f * Q[0] / Q[2] + cx).astype(int), np.round(f * Q[1] / Q[2] + cy).astype(int)
        inside = (Q[2] > 0.5) & (xb >= 0) & (xb < rig.width) & (yb >= 0) & (yb < rig.height)
        pred = f * B / Q[2][inside]
        got = b.disp_left[yb[inside], xb[inside]]
        agree = np.abs(got - pred) < 0.05 * pred + 0.3
        assert inside.mean() > 0.7 and agree.mean() > 0.8, (inside.mean(), agree.mean())
    assert abs(frames[0].right.mean() - frames[1].right.mean()) < 8  # same cameras


def test_synthetic_dataset_contract_and_crop():
    ds = SyntheticStereoDataset(3, seed=2, cfg={"render_scale": 0.25}, size=(64, 128))
    assert len(ds) == 3
    x = ds[1]
    assert x["left"].shape == x["right"].shape == (3, 64, 128) and x["left"].dtype == torch.float32
    assert 0.0 <= float(x["left"].min()) and float(x["left"].max()) <= 1.0
    assert x["disp"].shape == x["valid"].shape == x["occ"].shape == (1, 64, 128)
    assert x["valid"].dtype == torch.bool and x["occ"].dtype == torch.bool
    assert torch.equal(x["valid"], x["disp"] > 0)  # truth on every surface, none on the sky (d = 0)
    assert 0.3 < float(x["valid"].float().mean()) < 1.0
    y = ds[1]
    assert torch.equal(x["left"], y["left"]) and torch.equal(x["disp"], y["disp"])
    full = SyntheticStereoDataset(1, seed=2, cfg={"render_scale": 0.25})[0]
    assert full["left"].shape[1:] == (94, 310)
    with pytest.raises(IndexError):
        ds[3]
    with pytest.raises(ValueError, match="crop size"):
        SyntheticStereoDataset(1, cfg={"render_scale": 0.25}, size=(500, 128))


def test_folder_cli(tmp_path, capsys):
    from cot_stereo_ros.datasets.readers import open_folder
    from cot_stereo_ros.synthetic.scenes import main

    assert main([str(tmp_path / "d"), "--pairs", "2", "--scale", "0.1", "--drive"]) == 0
    r = open_folder(tmp_path / "d")
    assert len(r) == 2 and r[0].disp is not None
    with pytest.raises(ConfigError, match="already exists"):
        main([str(tmp_path / "d")])
    with pytest.raises(ConfigError, match="unknown synthetic domain"):
        main([str(tmp_path / "e"), "--domain", "mars"])
    assert not (tmp_path / "e").exists()
    with pytest.raises(ConfigError, match="unknown config key 'nope'"):
        main([str(tmp_path / "f"), "--set", "objects.nope=1"])
    assert not (tmp_path / "f").exists()
    for bad, says in (("scene.cars=[5, 1]", "lo <= hi"), ("objects.wall_flat_prob=1.5", r"probability in \[0, 1\]"),
                      ("rig.width=wide", "must be a number")):
        with pytest.raises(ConfigError, match=says):
            main([str(tmp_path / "h"), "--set", bad])
        assert not (tmp_path / "h").exists()
    # --set reaches the generator: a wider rig is rendered wider
    assert main([str(tmp_path / "g"), "--pairs", "1", "--scale", "0.1", "--set", "rig.width=2484"]) == 0
    assert open_folder(tmp_path / "g")[0].left.shape[1] == 2 * r[0].left.shape[1]


def test_float32_inwards_bounds_compare_like_the_float64_ones():
    """The z-buffer compares float32 pixel coordinates against row-span bounds rounded to float32;
    rounded inwards, no comparison may change (bounds just off float32 values, huge, infinite)."""
    from cot_stereo_ros.synthetic.render import float32_inwards

    rng = np.random.default_rng(0)
    base = rng.uniform(-50, 1300, 2000).astype(np.float32).astype(np.float64)
    eps = np.abs(base) * 2.0 ** -30 + 1e-30  # far below a float32 step: between two float32 values
    lo = np.concatenate([base - eps, base + eps, base, [-np.inf, np.inf, 1e300, -1e300]])
    hi = lo[::-1].copy()
    lo32, hi32 = float32_inwards(lo, hi)
    assert lo32.dtype == hi32.dtype == np.float32
    x = np.concatenate([base, np.nextafter(base.astype(np.float32), np.float32(np.inf)),
                        np.nextafter(base.astype(np.float32), np.float32(-np.inf))]).astype(np.float32)
    for name, b64, b32 in (("lo", lo, lo32), ("hi", hi, hi32)):
        xs = x[None, :400]
        ref = xs.astype(np.float64) >= b64[:, None] if name == "lo" else xs.astype(np.float64) <= b64[:, None]
        got = xs >= b32[:, None] if name == "lo" else xs <= b32[:, None]
        assert np.array_equal(ref, got), name
    with np.errstate(over="ignore"):
        naive = lo.astype(np.float32)  # plain rounding does change comparisons: the test can fail
    assert not np.array_equal(x[None, :400] >= naive[:, None], x[None, :400].astype(np.float64) >= lo[:, None])


# --- the objects family (Scene Flow-like) ---------------------------------------------------------
OBJECTS = {"family": "objects"}


WALLS = {"family": "objects", "objects": {"wall_flat_prob": 1.0, "shelves": [4, 8]}}


@pytest.mark.parametrize("seed,family", [(1, OBJECTS), (2, OBJECTS), (3, WALLS)])
def test_objects_family_truth_warps_and_occlusion_matches_a_left_right_check(seed, family):
    """Every pair of the objects family (also with a flat wall and shelves): the true disparity warps
    the right image onto the left on non-occluded pixels, and the occlusion mask is what a left-right
    check of the true disparities says."""
    s = render_pair(seed, {**_with_noise(2.0), **family})
    vis = ~s.occ_left
    grey = s.left.astype(np.float32).mean(axis=2)
    tex = vis & (np.abs(np.gradient(grey, axis=1)) > 4.0)  # a 2 px shift shows only where there is texture
    truth_err = _warp_error(s, s.disp_left)
    err, wrong = truth_err[tex].mean(), _warp_error(s, s.disp_left + 2.0)[tex].mean()
    assert truth_err[vis].mean() < 1.6 * 2.0 and wrong > 2.0 * err, (err, wrong)
    assert (s.disp_left > 0).all()  # a wall behind everything: truth on every pixel
    assert s.disp_left.max() > 2 * s.disp_left.min()  # objects well in front of the wall
    h, w = s.disp_left.shape
    xs = np.arange(w)[None, :].repeat(h, 0)
    xr = np.round(xs - s.disp_left).astype(int)
    inside = (xr >= 0) & (xr < w)
    dr = np.take_along_axis(s.disp_right, np.clip(xr, 0, w - 1), axis=1)
    lr_fail = ~inside | (np.abs(dr - s.disp_left) > 1.0)
    interior = np.ones_like(vis)
    interior[:, :2] = interior[:, -2:] = False  # the pixel rounding of the check at the image border
    agree = (lr_fail == s.occ_left)[interior].mean()
    assert agree > 0.97, agree
    assert 0.005 < s.occ_left.mean() < 0.5


def test_objects_family_reaches_close_range_and_is_deterministic():
    a, b = render_pair(5, {**SMALL, **OBJECTS}), render_pair(5, {**SMALL, **OBJECTS})
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.disp_left, b.disp_left)
    near = max(render_pair(s, {**SMALL, **OBJECTS}).disp_left.max() / 0.3 for s in range(6))
    assert near > 100  # full-resolution disparities deep into the network's range
    with pytest.raises(ConfigError, match="unknown synthetic family"):
        render_pair(1, {**SMALL, "family": "forest"})


def test_flat_wall_and_shelves_leave_other_scenes_unchanged_and_add_boards():
    """The wall options draw from their own generator: off, a scene is what it was; a flat wall is
    textureless, and shelves stand nearer than the wall in long horizontal runs."""
    bare = {**SMALL, "family": "objects", "objects": {"count": [0, 0], "floor_prob": 0.0}}
    plain = render_pair(7, {**SMALL, **OBJECTS})
    off = render_pair(7, {**SMALL, "family": "objects", "objects": {"wall_flat_prob": 0.0}})
    np.testing.assert_array_equal(plain.left, off.left)

    def spread(seed: int, wall_flat_prob: float) -> float:
        objects = {"count": [0, 0], "floor_prob": 0.0, "wall_flat_prob": wall_flat_prob}
        return float(render_pair(seed, {**CLEAN, "family": "objects", "objects": objects}).left.std(axis=(0, 1)).max())

    assert max(spread(s, 1.0) for s in range(4)) < 3.0 < max(spread(s, 0.0) for s in range(4))
    boards = render_pair(7, {**bare, "objects": {**bare["objects"], "shelves": [6, 6]}})
    wall = render_pair(7, {**bare})
    nearer = boards.disp_left > wall.disp_left + 0.5
    assert 0.01 < nearer.mean() < 0.6
    runs = [np.diff(np.flatnonzero(np.diff(np.r_[0, r.astype(np.int8), 0]))) for r in nearer]
    assert max(max(r[::2], default=0) for r in runs) > 0.2 * nearer.shape[1]  # a board spans a fifth of a row


def test_photo_folder_crops_join_the_photo_textures_and_keep_the_truth(tmp_path):
    """Square crops of a folder's images become photo textures (a 3:1 image gives three); a scene
    drawing them still has exact truth; a folder with no image is refused."""
    import cv2

    from cot_stereo_ros.synthetic.textures import photo_crops, texture_bank

    rng = np.random.default_rng(0)
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "wide.png"), rng.integers(0, 255, (40, 120, 3), dtype=np.uint8))
    cv2.imwrite(str(folder / "square.jpg"), rng.integers(0, 255, (50, 50, 3), dtype=np.uint8))
    (folder / "notes.txt").write_text("not an image")
    crops = photo_crops(folder, 32)
    assert sorted(crops) == ["frames/square#0", "frames/wide#0", "frames/wide#1", "frames/wide#2"]
    assert all(c.shape == (32, 32, 3) and c.dtype == np.float32 for c in crops.values())
    assert not np.allclose(crops["frames/wide#0"], crops["frames/wide#2"])  # spread along the row
    bank = texture_bank(64, [str(folder)])
    photos = bank.matching("photo")
    assert {f"photo:{n}" for n in crops} <= set(photos) and len(photos) > len(texture_bank(64).matching("photo"))
    cfg = {**_with_noise(2.0), "family": "objects", "photo_dirs": [str(folder)], "appearance": {"photo_prob": 1.0}}
    s = render_pair(4, cfg)
    vis = ~s.occ_left
    assert _warp_error(s, s.disp_left)[vis].mean() < 1.6 * 2.0
    assert not np.array_equal(s.left, render_pair(4, {**cfg, "photo_dirs": []}).left)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no readable image"):
        photo_crops(tmp_path / "empty", 32)
    with pytest.raises(ConfigError, match="no such directory"):
        photo_crops(tmp_path / "missing", 32)
    from cot_stereo_ros.synthetic.scenes import main
    with pytest.raises(ConfigError, match="no readable image"):  # the CLI: before anything is written
        main([str(tmp_path / "out"), "--pairs", "1", "--set", f"photo_dirs=[{tmp_path / 'empty'}]"])
    assert not (tmp_path / "out").exists()
    with pytest.raises(ConfigError, match="list of folders"):
        synthetic_config({"photo_dirs": 3})
