"""INT8: the quantised graph serves through the engine and stays close to float32."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from cot_stereo_ros.engine import StereoEngine  # noqa: E402
from cot_stereo_ros.quantize import QuantizeError, has_vnni, quantize_model, synthetic_pairs  # noqa: E402

H, W = 96, 192


@pytest.fixture(scope="module")
def int8_model(tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "model_int8.onnx"
    return quantize_model(None, out, H, W, synthetic_pairs(H, W, n=4), vnni=False)


def test_int8_output_is_close_to_fp32(int8_model):
    left, right = next(synthetic_pairs(H, W, n=1, seed=123))
    fp32 = StereoEngine(occlusion="none").infer(left, right).disparity
    q = StereoEngine(int8_model, backend="onnxruntime", precision="int8", occlusion="none")
    d = q.infer(left, right).disparity
    assert d.shape == fp32.shape and np.isfinite(d).all()
    err = np.abs(d - fp32)
    # stated tolerance: median within 0.25 px, and fewer than 5 % of pixels off by more than 3 px
    assert np.median(err) < 0.25 and (err > 3).mean() < 0.05, (np.median(err), (err > 3).mean())
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(int8_model)).metadata_props}
    assert meta["precision"] == "int8" and meta["calibration_pairs"] == "8" and meta["reduce_range"] == "True"
    ops = {n.op_type for n in onnx.load(str(int8_model)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops


def test_first_layer_and_heads_stay_float(int8_model):
    import onnx

    graph = onnx.load(str(int8_model)).graph
    producer = {o: n for n in graph.node for o in n.output}
    quantised = {n.name: n.input[1] in producer and producer[n.input[1]].op_type == "DequantizeLinear"
                 for n in graph.node if n.op_type == "Conv"}
    meta = {p.key: p.value for p in onnx.load(str(int8_model)).metadata_props}
    kept = meta["float_convs"].split(",")
    # the stem (the only convolution with no convolution upstream) and the three output heads of the fast backbone
    assert len(kept) == 4 and {"/ctx_out/Conv", "/ref_out/Conv"} <= set(kept), kept
    assert not any(quantised[k] for k in kept)
    assert sum(quantised.values()) == len(quantised) - len(kept) > 20


def test_calibration_scenes_come_clean_and_through_a_camera():
    pairs = list(synthetic_pairs(H, W, n=2))
    assert len(pairs) == 4 and all(p.shape == (H, W, 3) and p.dtype == np.uint8 for pair in pairs for p in pair)
    assert not np.array_equal(pairs[0][0], pairs[1][0])  # the camera's copy differs from the render
    assert len(list(synthetic_pairs(H, W, n=2, camera=False))) == 2


def test_int8_needs_onnxruntime_and_calibration():
    with pytest.raises(ValueError, match="precision int8 needs backend='onnxruntime'"):
        StereoEngine(precision="int8")
    with pytest.raises(ValueError, match="unknown precision 'int4'.*int8"):
        StereoEngine(precision="int4")
    with pytest.raises(QuantizeError, match="no calibration pairs"):
        quantize_model(None, "/tmp/never.onnx", H, W, [], vnni=False)


def test_vnni_flag_detection():
    assert has_vnni({"avx2", "avx512_vnni"}) and has_vnni({"avx_vnni"}) and not has_vnni({"avx2", "fma"})
