"""StereoEngine: numpy in/out, scale, occlusion, ONNX Runtime parity, input validation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cot_stereo_ros.engine import StereoEngine, StereoOutput, export_onnx
from cot_stereo_ros.models import CheckpointError, StereoModel, build_model, save_checkpoint


def _active(model: StereoModel, seed: int = 0) -> StereoModel:
    """Perturb every parameter (zero-initialised heads included) so every path carries signal."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    return model.eval()


@pytest.fixture(scope="module")
def fast_model():
    torch.manual_seed(0)
    return _active(build_model("fast", max_disp=48))


def _pair(h=45, w=83, n=None, seed=0, shift=6):
    rng = np.random.default_rng(seed)
    shape = (h, w + shift, 3) if n is None else (n, h, w + shift, 3)
    base = rng.integers(0, 256, shape, dtype=np.uint8)
    return np.ascontiguousarray(base[..., shift:, :]), np.ascontiguousarray(base[..., :-shift, :])


class _Const(StereoModel):
    """Disparity = 4 px everywhere in network pixels (to check scale handling)."""

    name = "const"
    size_divisor = 8

    def __init__(self):
        super().__init__({}, 32)

    def predict(self, left, right, all_stages=False):
        d = torch.full_like(left[:, :1], 4.0)
        return [d] if all_stages else d


def test_infer_shapes_dtypes_single_and_batch(fast_model):
    engine = StereoEngine(fast_model, threads=1)
    left, right = _pair()
    out = engine.infer(left, right)
    assert isinstance(out, StereoOutput)
    assert out.disparity.shape == (45, 83) and out.disparity.dtype == np.float32
    assert out.occlusion.shape == (45, 83) and out.occlusion.dtype == np.float32
    assert 0 <= out.occlusion.min() and out.occlusion.max() <= 1
    lb, rb = _pair(n=2)
    outb = engine.infer(lb, rb)
    assert outb.disparity.shape == (2, 45, 83) and outb.occlusion.shape == (2, 45, 83)
    single = engine.infer(lb[1], rb[1])
    assert np.allclose(outb.disparity[1], single.disparity, atol=1e-4)
    assert engine.infer(left, right, occlusion=False).occlusion is None


def test_occlusion_none_and_lrcheck(fast_model):
    left, right = _pair()
    assert StereoEngine(fast_model, occlusion="none").infer(left, right).occlusion is None
    occ = StereoEngine(fast_model, occlusion="lrcheck").infer(left, right).occlusion
    assert set(np.unique(occ)) <= {0.0, 1.0}


def test_engine_occlusion_uses_the_flipped_swapped_pass():
    """With a constant network, the right view's disparity is constant too: the range map leaves
    exactly the left border (x < d) occluded."""
    engine = StereoEngine(_Const(), occlusion="range")
    out = engine.infer(*_pair(20, 40))
    assert np.all(out.occlusion[:, :4] == 1) and np.all(out.occlusion[:, 4:] == 0)


class _LeftBlob(_Const):
    """4 px everywhere, except a 20 px patch in the FIRST image of the batch (the left view's pass):
    the right view (second image) does not confirm it."""

    def predict(self, left, right, all_stages=False):
        d = torch.full_like(left[:, :1], 4.0)
        d[0, :, 5:12, 15:25] = 20.0
        return [d] if all_stages else d


@pytest.mark.parametrize("occlusion", ["none", "range"])
def test_fill_inconsistent_replaces_what_the_right_view_does_not_confirm(occlusion):
    pair = _pair(20, 40)
    raw = StereoEngine(_LeftBlob(), occlusion=occlusion).infer(*pair).disparity
    assert np.all(raw[5:12, 15:25] == 20.0)
    engine = StereoEngine(_LeftBlob(), occlusion=occlusion, fill_inconsistent=True)
    out = engine.infer(*pair)
    assert np.allclose(out.disparity, 4.0)  # the patch and the left border (x < d) take the background
    assert (out.occlusion is None) == (occlusion == "none")
    assert "left-right fill" in engine.describe()
    with pytest.raises(ValueError, match="fill_inconsistent"):
        StereoEngine(_Const(), fill_inconsistent="yes")


class _RightHigher(_Const):
    """4 px in the left view's pass (first half of the batch), 4.4 px in the right view's."""

    def predict(self, left, right, all_stages=False):
        d = torch.full_like(left[:, :1], 4.0)
        d[d.shape[0] // 2:] = 4.4
        return [d] if all_stages else d


def test_fill_inconsistent_blends_the_two_views_where_they_agree():
    pair = _pair(20, 40)
    assert np.allclose(StereoEngine(_RightHigher(), fill_inconsistent=True, lr_blend=0.25).infer(*pair).disparity, 4.1)
    assert np.allclose(StereoEngine(_RightHigher(), fill_inconsistent=True, lr_blend=0.0).infer(*pair).disparity, 4.0)
    assert np.allclose(StereoEngine(_RightHigher()).infer(*pair).disparity, 4.0)  # no fill: the left view alone
    for bad in (-0.1, 1.5, "0.5", True):
        with pytest.raises(ValueError, match="lr_blend"):
            StereoEngine(_Const(), fill_inconsistent=True, lr_blend=bad)


def test_scale_resizes_and_scales_disparity_values():
    engine = StereoEngine(_Const(), scale=0.5, occlusion="none")
    out = engine.infer(*_pair(40, 80))
    assert out.disparity.shape == (40, 80)
    assert np.allclose(out.disparity, 8.0, atol=1e-4)  # 4 px at half width = 8 px at full width
    assert engine.max_disp == 32 and engine.model_name == "const"


def test_upsampled_inference_is_the_network_on_bicubic_views_over_a_widened_range(fast_model):
    """scale 1.5: the views upsampled (bicubic), the network matching over 1.5x its range (so the
    original image's max_disp px), its disparity resized back and divided by 1.5."""
    import cv2

    left, right = _pair(40, 72)
    engine = StereoEngine(fast_model, scale=1.5, occlusion="none", threads=1)
    out = engine.infer(left, right).disparity
    up = [cv2.resize(im, (108, 60), interpolation=cv2.INTER_CUBIC) for im in (left, right)]
    t = [torch.from_numpy(im).permute(2, 0, 1)[None].float() / 255 for im in up]
    with torch.inference_mode(), fast_model.disparity_range(8 * math.ceil(fast_model.max_disp * 1.5 / 8)):
        d = fast_model(*t)[0, 0].numpy()
    want = cv2.resize(d, (72, 40), interpolation=cv2.INTER_LINEAR) / 1.5
    assert out.shape == (40, 72) and np.allclose(out, want, atol=1e-3)
    assert fast_model.match_levels == fast_model.levels  # the range is back to the trained one after the call
    assert "upsampled" in engine.describe()


def test_checkpoint_path_and_describe(tmp_path, fast_model):
    path = save_checkpoint(tmp_path / "m.pt", fast_model, provenance={"steps": 7})
    engine = StereoEngine(str(path), threads=1)
    text = engine.describe()
    assert "fast" in text and "m.pt" in text and "7 steps" in text and "\n" not in text
    left, right = _pair()
    assert np.allclose(engine.infer(left, right).disparity, StereoEngine(fast_model).infer(left, right).disparity)


@pytest.mark.parametrize("name,kw,hw,occ", [("fast", {"max_disp": 48}, (45, 83), "range"),
                                            ("leastereo", {"max_disp": 24}, (24, 48), "none")])
def test_onnxruntime_matches_torch(tmp_path, name, kw, hw, occ):
    torch.manual_seed(1)
    model = _active(build_model(name, **kw), seed=1)
    left, right = _pair(*hw, seed=3)
    ref = StereoEngine(model, threads=1, occlusion=occ).infer(left, right)
    onnx_path = export_onnx(model, tmp_path / "m.onnx", *hw)
    ort = StereoEngine(model, backend="onnxruntime", onnx_path=onnx_path, threads=1, occlusion=occ).infer(left, right)
    # stated tolerance: 1e-3 px on disparity (float32 kernels differ in summation order)
    assert np.abs(ref.disparity - ort.disparity).max() < 1e-3
    if occ != "none":
        assert np.abs(ref.occlusion - ort.occlusion).mean() < 1e-3
    if name == "fast":
        # the .onnx file alone (as the node's checkpoint parameter) carries what the engine needs
        bare = StereoEngine(str(onnx_path), backend="onnxruntime", occlusion=occ)
        assert bare.max_disp == model.max_disp and bare.model_name == "fast" and "m.onnx" in bare.describe()
        assert np.abs(bare.infer(left, right).disparity - ref.disparity).max() < 1e-3
        # the file has a fixed size: larger inputs are refused with a clear message
        with pytest.raises(ValueError, match="exported for"):
            bare.infer(*_pair(hw[0] + 40, hw[1], seed=4))
        with pytest.raises(ValueError, match="onnxruntime"):
            StereoEngine(str(onnx_path), backend="torch")


def test_onnxruntime_exports_on_demand_per_size():
    engine = StereoEngine(_Const(), backend="onnxruntime", scale=0.5, occlusion="range")
    for hw in ((20, 40), (33, 57)):
        out = engine.infer(*_pair(*hw))
        assert out.disparity.shape == hw and np.allclose(out.disparity, 4.0 * hw[1] / round(hw[1] * 0.5), atol=1e-4)
        assert out.occlusion.shape == hw


def test_bad_inputs_are_value_errors_before_torch(fast_model):
    engine = StereoEngine(fast_model)
    left, right = _pair()
    cases = {
        "differ in size": (left, right[:, :-1]),
        "3 channels": (left[..., :2], right[..., :2]),
        "uint8": (left.astype(np.float32), right.astype(np.float32)),
        "empty": (left[:0], right[:0]),
        "numpy array": (left.tolist(), right),
        "HxWx3": (left[..., 0], right[..., 0]),
    }
    for needle, (l, r) in cases.items():
        with pytest.raises(ValueError, match=needle):
            engine.infer(l, r)


def test_bad_engine_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown backend"):
        StereoEngine(_Const(), backend="tensorrt")
    with pytest.raises(ValueError, match="unknown occlusion"):
        StereoEngine(_Const(), occlusion="magic")
    with pytest.raises(ValueError, match=r"scale must be in \(0, 2\]"):
        StereoEngine(_Const(), scale=2.5)
    with pytest.raises(ValueError, match="trained range"):  # upsampled inference needs a range that widens
        StereoEngine(_Const(), scale=1.5)
    with pytest.raises(ValueError, match="torch backend only"):
        StereoEngine(_Const(), scale=1.5, backend="onnxruntime")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            StereoEngine(_Const(), device="cuda")
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="junk.pt"):
        StereoEngine(str(tmp_path / "junk.pt"))
    with pytest.raises(CheckpointError, match="nope.pt"):
        StereoEngine(str(tmp_path / "nope.pt"))


def test_no_checkpoint_means_shipped_default_or_clear_error():
    try:
        engine = StereoEngine(None)
    except CheckpointError as exc:
        assert "no shipped weights" in str(exc)
    else:
        assert engine.model_name in ("fast", "leastereo")


def test_bad_precision_arguments():
    with pytest.raises(ValueError, match="unknown precision"):
        StereoEngine(_Const(), precision="int4")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
            StereoEngine(_Const(), precision="fp16")
    with pytest.raises(ValueError, match="needs backend='torch'"):
        StereoEngine(build_model("fast", max_disp=48), backend="onnxruntime", precision="bf16")
    assert StereoEngine(_Const()).precision == ("fp16" if torch.cuda.is_available() else "fp32")


@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="this CPU has no native bfloat16")
def test_bf16_keeps_the_shipped_networks_disparity():
    """bf16 convolutions, float32 disparity arithmetic: the shipped network's output moves by a
    fraction of a pixel (convolving everything in bf16, soft-argmin included, moved it 0.56 px on
    average at 1242x375) and its error against the truth does not grow."""
    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.metrics import disparity_metrics

    e32 = StereoEngine(None, occlusion="none")
    e16 = StereoEngine(None, occlusion="none", precision="bf16")
    assert "bf16" in e16.describe()
    s = render_pair(1, {"rig": {"width": 624, "height": 192}})
    d32, d16 = e32.infer(s.left, s.right).disparity, e16.infer(s.left, s.right).disparity
    assert d16.dtype == np.float32
    diff = np.abs(d32 - d16)
    assert np.median(diff) < 0.1 and diff.mean() < 0.2
    epe32 = disparity_metrics(d32, s.disp_left)["epe_all"]
    epe16 = disparity_metrics(d16, s.disp_left)["epe_all"]
    assert epe16 < epe32 + 0.05


def test_read_only_images_infer_without_a_warning(fast_model):
    """Images decoded straight from a message buffer are read-only (infer_bag on raw bags)."""
    import warnings

    left = np.random.default_rng(0).integers(0, 255, (32, 64, 3), np.uint8)
    right = np.roll(left, -3, axis=1)
    left.flags.writeable = right.flags.writeable = False
    engine = StereoEngine(fast_model)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = engine.infer(left, right)
    assert out.disparity.shape == (32, 64)


def test_calibrate_scale_picks_a_realtime_scale_and_keeps_it(fast_model):
    from cot_stereo_ros.profiles import REALTIME_SCALES

    left = np.random.default_rng(1).integers(0, 255, (48, 96, 3), np.uint8)
    right = np.roll(left, -3, axis=1)
    engine = StereoEngine(fast_model, occlusion="none")
    scale, timing = engine.calibrate_scale(left, right, runs=1)
    assert scale in REALTIME_SCALES and engine.scale == scale
    assert timing["sgbm_s"] > 0 and scale in timing["network_s"] and not timing["fusion_dropped"]
    assert engine.infer(left, right).disparity.shape == (48, 96)


def test_calibrate_scale_drops_a_fusion_slower_than_sgbm_at_every_scale(fast_model, monkeypatch):
    import cot_stereo_ros.confident as confident

    left = np.random.default_rng(1).integers(0, 255, (48, 96, 3), np.uint8)
    right = np.roll(left, -3, axis=1)
    real = confident.proxy_labels

    def slow_labels(*a, **k):  # a fusion far slower than SGBM on this frame
        import time
        time.sleep(0.05)
        return real(*a, **k)

    monkeypatch.setattr(confident, "proxy_labels", slow_labels)
    engine = StereoEngine(fast_model, occlusion="none", fuse_sgbm=True, sgbm_select={"enabled": False},
                          planes={"enabled": False})
    scale, timing = engine.calibrate_scale(left, right, runs=1)
    assert timing["fusion_dropped"] and not engine.fuse_sgbm and timing["fused"]["ratio"][0.5] > 1.0
    assert engine.scale == scale

    fused = StereoEngine(fast_model, occlusion="none", fuse_sgbm=True)
    with pytest.raises(ValueError):  # bad input: the engine stays as it was
        fused.calibrate_scale(left.astype(np.float32), right.astype(np.float32), runs=1)
    assert fused.scale == 1.0 and fused.fuse_sgbm


NO_PLANES = {"enabled": False}  # the fusion's steps before the plane completion (test_planes.py has that one)


def test_fuse_sgbm_puts_the_confident_sgbm_matches_in_place_of_the_network():
    from cot_stereo_ros.confident import ProxyConfig, proxy_labels
    from cot_stereo_ros.metrics import disparity_metrics
    from cot_stereo_ros.synthetic.scenes import render_pair

    s = render_pair(3, {"render_scale": 0.3})
    plain = StereoEngine(_Const(), occlusion="none").infer(s.left, s.right).disparity
    fused_engine = StereoEngine(_Const(), occlusion="none", fuse_sgbm=True, fusion={"num_disp": 64},
                                sgbm_select={"enabled": False}, planes=NO_PLANES)
    fused = fused_engine.infer(s.left, s.right).disparity
    sgbm, confident = proxy_labels(s.left, s.right, ProxyConfig.from_dict({"num_disp": 64}))
    assert 0.2 < confident.mean() < 1.0  # a real share of the pixels, not all of them
    assert np.array_equal(fused[confident], sgbm[confident])
    assert np.array_equal(fused[~confident], plain[~confident])
    truth = s.disp_left
    assert (disparity_metrics(fused, truth, s.valid)["d1_all"] < disparity_metrics(plain, truth, s.valid)["d1_all"])
    assert "confident SGBM matches fused" in fused_engine.describe()
    batch = fused_engine.infer(np.stack([s.left, s.left]), np.stack([s.right, s.right])).disparity
    assert np.array_equal(batch[1], fused)
    with pytest.raises(ValueError, match="fuse_sgbm must be True or False"):
        StereoEngine(_Const(), fuse_sgbm="yes")
    with pytest.raises(ValueError, match="unknown proxy key"):
        StereoEngine(_Const(), fuse_sgbm=True, fusion={"uniquness": 20})
    with pytest.raises(ValueError, match="agree_network"):
        StereoEngine(_Const(), fuse_sgbm=True, fusion={"agree_network": 2.0})


def test_fuse_bm_puts_the_confident_stereobm_matches_in_place_of_the_network():
    from cot_stereo_ros.confident import BMConfig, bm_confident, proxy_labels
    from cot_stereo_ros.metrics import disparity_metrics
    from cot_stereo_ros.synthetic.scenes import render_pair

    s = render_pair(3, {"render_scale": 0.5})
    plain = StereoEngine(_Const(), occlusion="none").infer(s.left, s.right).disparity
    engine = StereoEngine(_Const(), occlusion="none", fuse_bm=True, planes=NO_PLANES)
    fused = engine.infer(s.left, s.right).disparity
    bm, confident = bm_confident(s.left, s.right, BMConfig.from_dict())
    assert 0.1 < confident.mean() < 1.0
    xs = np.arange(s.left.shape[1])[None, :]  # padded views: the first num_disp columns are matched too
    assert confident[:, :BMConfig.from_dict().num_disp].mean() > 0.05 and not (confident & (xs < bm)).any()
    assert np.array_equal(fused[confident], bm[confident]) and np.array_equal(fused[~confident], plain[~confident])
    m = confident & s.valid & ~s.occ_left
    assert (np.abs(bm - s.disp_left)[m] > 3).mean() < 0.06  # its checks keep few gross errors
    truth = s.disp_left
    assert disparity_metrics(fused, truth, s.valid)["d1_all"] < disparity_metrics(plain, truth, s.valid)["d1_all"]
    assert "confident StereoBM matches fused" in engine.describe()
    assert engine.fused_share == pytest.approx(confident.mean())
    with pytest.raises(ValueError, match="unknown StereoBM key"):
        StereoEngine(_Const(), fuse_bm=True, bm_fusion={"num_disparities": 64})
    with pytest.raises(ValueError, match="odd block_size"):
        StereoEngine(_Const(), fuse_bm=True, bm_fusion={"block_size": 8})
    both = StereoEngine(_Const(), occlusion="none", fuse_sgbm=True, fuse_bm=True,  # SGBM first, StereoBM elsewhere
                        sgbm_select={"enabled": False}, planes=NO_PLANES)
    union = both.infer(s.left, s.right).disparity
    sgbm, sure = proxy_labels(s.left, s.right)
    assert np.array_equal(union[sure], sgbm[sure])
    assert np.array_equal(union[confident & ~sure], bm[confident & ~sure])
    assert np.array_equal(union[~confident & ~sure], plain[~confident & ~sure])
    assert both.fused_share == pytest.approx((confident | sure).mean())
    assert "confident SGBM and StereoBM matches fused" in both.describe()


def test_sgbm_select_takes_sgbm_where_its_census_cost_is_clearly_lower():
    """Where SGBM is not confident, its unfiltered match replaces the network's disparity only
    where the two differ by more than min_gap and the match's census cost is below ratio x the
    network's; everywhere else the confident-only fusion stands."""
    from cot_stereo_ros.baselines import grey
    from cot_stereo_ros.census import census_cost, census_transform
    from cot_stereo_ros.confident import ProxyConfig, SelectConfig, proxy_labels, select_by_cost
    from cot_stereo_ros.metrics import disparity_metrics
    from cot_stereo_ros.synthetic.scenes import render_pair

    s = render_pair(3, {"render_scale": 0.3})
    plain = StereoEngine(_Const(), occlusion="none").infer(s.left, s.right).disparity
    confident_only = StereoEngine(_Const(), occlusion="none", fuse_sgbm=True, fusion={"num_disp": 64},
                                  sgbm_select={"enabled": False}, planes=NO_PLANES)
    engine = StereoEngine(_Const(), occlusion="none", fuse_sgbm=True, fusion={"num_disp": 64}, planes=NO_PLANES)
    before, fused = confident_only.infer(s.left, s.right).disparity, engine.infer(s.left, s.right).disparity
    proxy, cfg = ProxyConfig.from_dict({"num_disp": 64}), SelectConfig.from_dict()
    _, confident = proxy_labels(s.left, s.right, proxy)
    match, chosen = select_by_cost(plain, confident, s.left, s.right, proxy, cfg)
    assert 0.01 < chosen.mean() and not (chosen & confident).any()
    assert (match[:, :64] >= 0).mean() > 0.5  # padded views: the first num_disp columns have a match too
    assert np.array_equal(fused[chosen], match[chosen]) and np.array_equal(fused[~chosen], before[~chosen])
    census_l, census_r = census_transform(grey(s.left)), census_transform(grey(s.right))
    cost_net, cost_match = (census_cost(census_l, census_r, d, cfg.window) for d in (plain, match))
    assert (cost_match[chosen] < cfg.ratio * cost_net[chosen]).all()
    assert (np.abs(match - plain)[chosen] > cfg.min_gap).all()
    truth = s.disp_left
    assert disparity_metrics(fused, truth, s.valid)["d1_all"] < disparity_metrics(before, truth, s.valid)["d1_all"]
    assert engine.fused_share == pytest.approx((confident | chosen).mean())
    assert "census cost" in engine.describe() and "census cost" not in confident_only.describe()
    for bad, message in (({"ratio": 0.0}, "ratio in"), ({"window": 8}, "odd window"), ({"census_radius": 4}, "census_radius"),
                         ({"window": 9.0}, "odd window"),
                         ({"enabled": "yes"}, "true or false"), ({"ration": 0.5}, "unknown sgbm_select key")):
        with pytest.raises(ValueError, match=message):
            StereoEngine(_Const(), fuse_sgbm=True, sgbm_select=bad)


@pytest.mark.parametrize("shape", [(8, 8), (5, 100), (7, 24), (100, 16)])
def test_fusion_on_images_too_small_for_the_matchers_keeps_the_network(shape):
    """OpenCV's matchers refuse tiny images; the fused engines then return the network's disparity."""
    rng = np.random.default_rng(1)
    left, right = (rng.integers(0, 255, (*shape, 3), dtype=np.uint8) for _ in range(2))
    plain = StereoEngine(_Const(), occlusion="none").infer(left, right).disparity
    half = {"fuse_sgbm": True, "fusion": {"resolution": 0.5, "grey": True, "lr_tolerance": 0.0},
            "sgbm_select": {"enabled": False}, "planes": {"enabled": False}}  # the realtime profile's: smaller still
    for opts in ({"fuse_sgbm": True}, {"fuse_bm": True}, half):
        np.testing.assert_array_equal(StereoEngine(_Const(), occlusion="none", **opts).infer(left, right).disparity, plain)


def test_fill_order_after_makes_the_confident_matches_fill_sources(monkeypatch):
    import cot_stereo_ros.confident as confident_module
    from cot_stereo_ros.metrics import kitti_fill

    h, w = 4, 12
    left = right = np.zeros((h, w, 3), np.uint8)
    network = np.full((h, w), 30.0, np.float32)  # a near surface everywhere ...
    consistent = np.ones((h, w), bool)
    consistent[:, 4:8] = False  # ... that the right view does not confirm in a band
    matched = np.full((h, w), 5.0, np.float32)
    sure = np.zeros((h, w), bool)
    sure[:, 8:] = True  # SGBM: confident background right of the band
    monkeypatch.setattr(confident_module, "proxy_labels", lambda left, right, cfg=None: (matched, sure))
    after = StereoEngine(_Const(), fuse_sgbm=True, sgbm_select={"enabled": False}, fill_order="after", planes=NO_PLANES)
    out, share = after._fused(network, left, right, consistent)
    assert np.all(out[:, :4] == 30) and np.all(out[:, 4:] == 5)  # the band takes the background beside it
    assert share == pytest.approx(sure.mean())
    before = StereoEngine(_Const(), fuse_sgbm=True, sgbm_select={"enabled": False}, fill_order="before",
                          planes=NO_PLANES)
    out, _ = before._fused(kitti_fill(network, consistent), left, right)
    assert np.all(out[:, :8] == 30) and np.all(out[:, 8:] == 5)  # filled from the network alone
    assert "the fill after the fusion" not in after.describe()  # no fill asked for
    filled = StereoEngine(_Const(), fill_inconsistent=True, fuse_sgbm=True, fill_order="before")
    assert "the fill before the fusion" in filled.describe()
    with pytest.raises(ValueError, match="unknown fill_order 'late' .known: after, before"):
        StereoEngine(_Const(), fill_order="late")


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_fill_order_after_runs_at_every_scale_and_batch(scale):
    from cot_stereo_ros.synthetic.scenes import render_pair

    s = render_pair(3, {"render_scale": 0.3})
    outs = {}
    for order in ("after", "before"):
        engine = StereoEngine(_Const(), fill_inconsistent=True, fuse_sgbm=True, fusion={"num_disp": 64},
                              scale=scale, fill_order=order)
        outs[order] = engine.infer(np.stack([s.left, s.left]), np.stack([s.right, s.right])).disparity
        assert outs[order].shape == (2, *s.left.shape[:2]) and np.isfinite(outs[order]).all()
        assert np.array_equal(outs[order][0], outs[order][1])
    plain = StereoEngine(_Const(), fill_inconsistent=True, scale=scale).infer(s.left, s.right).disparity
    for order in ("after", "before"):  # without a fusion the order changes nothing
        alone = StereoEngine(_Const(), fill_inconsistent=True, scale=scale, fill_order=order)
        assert np.array_equal(alone.infer(s.left, s.right).disparity, plain)


def test_a_broken_fill_order_in_the_shipped_config_is_one_clear_error(monkeypatch, tmp_path):
    import cot_stereo_ros.config as config
    from cot_stereo_ros.config import ConfigError
    from cot_stereo_ros.engine import shipped_fill_order

    assert shipped_fill_order() in ("after", "before")
    broken = tmp_path / "fusion.yaml"
    broken.write_text("fill_order: sideways\n")
    monkeypatch.setattr(config, "config_path", lambda name: broken)
    with pytest.raises(ConfigError, match="fill_order must be one of after, before, got 'sideways'"):
        shipped_fill_order()
    broken.write_text("bm: {}\n")
    with pytest.raises(ConfigError, match="got None"):
        StereoEngine(_Const(), fill_inconsistent=True, fuse_sgbm=True)
