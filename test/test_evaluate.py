"""evaluate CLI and the OpenCV baselines on tiny synthetic folders."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest

from cot_stereo_ros.baselines import BaselineError, bm_disparity, sgbm_disparity
from cot_stereo_ros.datasets.readers import save_synthetic_folder
from cot_stereo_ros.synthetic.scenes import render_pair
from cot_stereo_ros.evaluate import evaluate, format_table, main
from cot_stereo_ros.metrics import disparity_metrics

CFG = {"render_scale": 0.25, "max_disparity": 100.0}  # 310x94 images, disparities < 25 px


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval") / "syn"
    return save_synthetic_folder([render_pair(s, CFG) for s in (1, 2)], root)


def test_baselines_mark_invalid_and_beat_a_constant(folder):
    s = render_pair(1, CFG)
    for fn in (sgbm_disparity, bm_disparity):
        d = fn(s.left, s.right, num_disp=32)
        assert d.dtype == np.float32 and d.shape == s.disp_left.shape
        assert np.isnan(d[:, :10]).all()  # the left border has no match in the search range
        m = disparity_metrics(d, s.disp_left, occ=s.occ_left)
        const = disparity_metrics(np.full_like(d, np.median(s.disp_left)), s.disp_left)
        assert 0 < m["density"] < 100 and m["epe_noc"] < 0.5 * const["epe_all"], (fn.__name__, m)
        filled = fn(s.left, s.right, num_disp=32, fill=True)
        assert np.isfinite(filled).all()
    with pytest.raises(BaselineError, match="left image"):
        sgbm_disparity(s.left, s.right[:-1])


def test_padded_sgbm_matches_the_left_columns_inside_the_right_view():
    s = render_pair(1, CFG)
    plain, padded = (sgbm_disparity(s.left, s.right, num_disp=32, pad=pad) for pad in (False, True))
    assert np.isnan(plain[:, :32]).all() and np.isfinite(padded[:, :32]).mean() > 0.5
    xs = np.arange(padded.shape[1])[None, :]
    assert not (padded > xs).any()  # no match outside the right view (NaN compares False)
    band = np.isfinite(padded[:, :32]) & s.valid[:, :32] & ~s.occ_left[:, :32]
    assert (np.abs(padded[:, :32] - s.disp_left[:, :32])[band] <= 3).mean() > 0.8


def test_cli_prints_table_writes_json_and_panels(folder, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main([str(folder), "--methods", "sgbm,bm", "--json", str(out), "--panels", str(tmp_path / "p"),
               "--num-disp", "32", "--max-pairs", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    lines = text.strip().splitlines()
    assert lines[0].split()[:3] == ["method", "EPE", "D1%"]
    assert [ln.split()[0] for ln in lines[1:]] == ["sgbm", "bm"]
    assert "NaN" not in out.read_text()  # strict JSON: metrics without pixels are null
    res = json.loads(out.read_text())
    assert res["pairs"] == 1 and res["layout"] == "synthetic"
    assert set(res["methods"]) == {"sgbm", "bm"} and res["methods"]["sgbm"]["n_all"] > 0
    assert float(lines[1].split()[1]) == pytest.approx(res["methods"]["sgbm"]["epe_all"], abs=1e-3)
    assert len(list((tmp_path / "p").glob("*.png"))) == 1


@pytest.mark.slow
def test_cli_subprocess_ok_and_bad_inputs(folder, tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "cot_stereo_ros.evaluate", *args], capture_output=True,
                              text=True, timeout=120)

    ok = run(str(folder), "--methods", "bm", "--num-disp", "32")
    assert ok.returncode == 0, ok.stderr
    assert "bm" in ok.stdout and "EPE" in ok.stdout
    missing = run(str(tmp_path / "nope"), "--methods", "bm")
    assert missing.returncode != 0 and missing.stderr.strip().count("\n") == 0
    assert "no such directory" in missing.stderr
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "a.txt").write_text("x")
    unknown = run(str(tmp_path / "junk"), "--methods", "bm")
    assert unknown.returncode != 0 and unknown.stderr.strip().count("\n") == 0
    assert "no known stereo dataset layout" in unknown.stderr
    bad_method = run(str(folder), "--methods", "sgbm,magic")
    assert bad_method.returncode != 0 and "unknown method" in bad_method.stderr
    missing_ckpt = run(str(folder), "--methods", "model", "--checkpoint", str(tmp_path / "none.pt"))
    assert missing_ckpt.returncode != 0 and missing_ckpt.stderr.strip().count("\n") == 0


def test_format_table_dashes_missing_values():
    t = format_table({"a": {"epe_all": 1.5, "density": float("nan")}})
    assert t.splitlines()[1].split()[:3] == ["a", "1.500", "-"]


@pytest.mark.skipif(importlib.util.find_spec("cot_stereo_ros.engine") is None, reason="engine not written yet")
def test_checkpoint_through_engine(folder, tmp_path):
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.models.checkpoint import save_checkpoint

    ckpt = save_checkpoint(tmp_path / "tiny.pt", build_model("fast", max_disp=32))
    res = evaluate(folder, ["model", "sgbm"], checkpoint=str(ckpt), max_pairs=1, num_disp=32, log=lambda s: None)
    m = res["methods"]["model"]
    assert np.isfinite(m["epe_all"]) and m["density"] == pytest.approx(100.0)
    assert "occ_f1" in m


def test_int8_runs_on_onnx_runtime_without_a_backend_flag(folder, tmp_path):
    from cot_stereo_ros.choices import backend_for
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.models.checkpoint import save_checkpoint

    assert [backend_for(p) for p in ("auto", "fp32", "bf16", "int8")] == ["torch"] * 3 + ["onnxruntime"]
    ckpt = str(save_checkpoint(tmp_path / "tiny.pt", build_model("fast", max_disp=32)))
    res = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, precision="int8")
    assert res["precision"] == "int8" and np.isfinite(res["methods"]["model"]["epe_all"])


@pytest.mark.skipif(importlib.util.find_spec("cot_stereo_ros.engine") is None, reason="engine not written yet")
def test_scale_runs_the_network_smaller_and_scores_at_full_size(folder, tmp_path):
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.models.checkpoint import save_checkpoint

    ckpt = str(save_checkpoint(tmp_path / "tiny.pt", build_model("fast", max_disp=32)))
    full = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None)
    half = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, scale=0.5)
    assert half["scale"] == 0.5 and full["scale"] == 1.0
    assert half["methods"]["model"]["n_all"] == full["methods"]["model"]["n_all"]  # scored on the same pixels
    assert half["methods"]["model"]["epe_all"] != full["methods"]["model"]["epe_all"]
    up = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, scale=1.5)  # upsampled
    assert up["scale"] == 1.5 and up["methods"]["model"]["n_all"] == full["methods"]["model"]["n_all"]
    with pytest.raises(ValueError, match=r"--scale must be in \(0, 2\]"):
        evaluate(folder, ["model"], checkpoint=ckpt, scale=2.5, log=lambda s: None)


def test_fill_and_blend_are_recorded_and_a_bad_blend_is_one_clear_error(folder, tmp_path):
    from cot_stereo_ros.engine import LR_BLEND
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.models.checkpoint import save_checkpoint

    ckpt = str(save_checkpoint(tmp_path / "tiny.pt", build_model("fast", max_disp=32)))
    plain = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None)
    filled = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, fill_inconsistent=True)
    left_only = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None,
                         fill_inconsistent=True, lr_blend=0.0)
    assert plain["lr_blend"] is None and filled["lr_blend"] == LR_BLEND and left_only["lr_blend"] == 0.0
    assert filled["methods"]["model"]["epe_all"] != left_only["methods"]["model"]["epe_all"]
    with pytest.raises(ValueError, match="lr_blend must be"):
        evaluate(folder, ["model"], checkpoint=ckpt, fill_inconsistent=True, lr_blend=1.5, log=lambda s: None)


def test_profiles_score_what_the_node_would_publish(folder, tmp_path):
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.models.checkpoint import save_checkpoint
    from cot_stereo_ros.profiles import REALTIME_SCALES

    ckpt = str(save_checkpoint(tmp_path / "tiny.pt", build_model("fast", max_disp=32)))
    said = []
    rt = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=said.append, profile="realtime")
    assert rt["profile"] == "realtime" and rt["scale"] in REALTIME_SCALES and rt["lr_blend"] is None
    assert any(s.startswith("profile realtime: scale auto") for s in said)
    fixed = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, profile="realtime", scale=0.6)
    assert fixed["scale"] == 0.6
    acc = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, profile="accurate")
    assert acc["fill_inconsistent"] and acc["scale"] == 1.0 and acc["fuse_sgbm"] and not acc["fuse_bm"]
    bal = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, profile="balanced")
    assert bal["fuse_sgbm"] and not bal["fuse_bm"] and bal["scale"] == 0.8
    assert bal["fuse_sgbm_config"]["fusion"]["resolution"] == 0.5
    off = evaluate(folder, ["model"], checkpoint=ckpt, max_pairs=1, log=lambda s: None, profile="balanced",
                   fuse_sgbm=False)
    assert not off["fuse_sgbm"] and not off["fuse_bm"]
    with pytest.raises(ValueError, match="accurate, balanced, realtime"):
        evaluate(folder, ["model"], checkpoint=ckpt, log=lambda s: None, profile="quick")


def test_fuse_sgbm_config_reaches_the_engine_and_bad_files_are_one_line_errors(folder, tmp_path, capsys):
    from cot_stereo_ros.evaluate import main
    from cot_stereo_ros.models import build_model
    from cot_stereo_ros.models.checkpoint import save_checkpoint

    ckpt = str(save_checkpoint(tmp_path / "tiny.pt", build_model("fast", max_disp=32)))
    off = tmp_path / "off.yaml"
    off.write_text("sgbm_select: {enabled: false}\nuniqueness: 20\n")
    run = dict(checkpoint=ckpt, max_pairs=1, log=lambda s: None, fuse_sgbm=True)
    default = evaluate(folder, ["model"], **run)
    confident_only = evaluate(folder, ["model"], fuse_sgbm_config=off, **run)
    assert confident_only["fuse_sgbm_config"] == {"fusion": {"uniqueness": 20}, "sgbm_select": {"enabled": False},
                                                  "planes": None}
    assert default["fuse_sgbm_config"] is None
    assert default["methods"]["model"]["epe_all"] != confident_only["methods"]["model"]["epe_all"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("sgbm_select: {ratio: 2.0}\n")
    with pytest.raises(ValueError, match="--fuse-sgbm-config .*bad.yaml.*ratio in"):
        evaluate(folder, ["model"], fuse_sgbm_config=bad, **run)
    from cot_stereo_ros.cli_common import run_cli

    assert run_cli(main, [str(folder), "--methods", "model", "--checkpoint", ckpt, "--fuse-sgbm",
                          "--fuse-sgbm-config", str(tmp_path / "none.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--fuse-sgbm-config" in err[0] and "no such config file" in err[0]
