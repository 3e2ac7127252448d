"""Adaptation pieces beyond the bag path: proxy labels (confident SGBM matches) and their loss,
folders of rectified pairs as train_from_bag input, and the rule that a worse network is never
shipped silently."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cot_stereo_ros import train_from_bag
from cot_stereo_ros.datasets.readers import open_folder, write_image
from cot_stereo_ros.confident import near_side_of_edges
from cot_stereo_ros.proxy import ProxyConfig, ProxyError, ProxyLabelDataset, proxy_labels

FAST = ["--steps", "2", "--batch-size", "2", "--crop", "32", "64", "--no-progress", "--device", "cpu",
        "--val-fraction", "0.34"]


@pytest.fixture(scope="module")
def street():
    from cot_stereo_ros.synthetic.scenes import render_pair

    return render_pair(11, {"render_scale": 0.5})


def test_confident_proxy_pixels_agree_with_the_truth(street):
    """SGBM's own tests alone: few gross errors; within 1 px for >= 95 % needs the network agreement
    test (below): the synthetic cameras' noise and blur cost SGBM sub-pixel accuracy."""
    d, ok = proxy_labels(street.left, street.right)
    truth_ok = ok & street.valid & ~street.occ_left
    assert truth_ok.mean() > 0.1  # a useful share of the image is labelled (sky and occlusions have no truth)
    err = np.abs(d - street.disp_left)[truth_ok]
    assert (err <= 1.0).mean() >= 0.85 and (err > 3.0).mean() <= 0.06
    xs = np.arange(d.shape[1])[None, :]
    inner = truth_ok & (xs >= 192) & (xs < d.shape[1] - 192)  # away from the columns the padding opens up
    assert (np.abs(d - street.disp_left)[inner] > 3.0).mean() <= 0.05
    raw = np.asarray(__import__("cot_stereo_ros.baselines", fromlist=["x"]).sgbm_disparity(street.left, street.right))
    raw_err = np.abs(raw - street.disp_left)[np.isfinite(raw) & street.valid & ~street.occ_left]
    assert (err > 3.0).mean() < (raw_err > 3.0).mean()  # the tests reject more bad matches than good ones
    assert np.all(d[~ok] == 0)


def test_confident_matches_reach_the_left_columns(street):
    """OpenCV gives the first num_disp columns no match; the views are padded, so those columns are
    labelled where their match lies inside the right view (and only there), as right as the rest."""
    cfg = ProxyConfig.from_dict()
    d, ok = proxy_labels(street.left, street.right, cfg)
    xs = np.arange(d.shape[1], dtype=np.float32)[None, :]
    band = ok & (xs < cfg.num_disp)
    truth = street.valid & ~street.occ_left & (xs >= street.disp_left)
    assert band.sum() > 0.3 * (truth & (xs < cfg.num_disp)).sum()
    assert not np.any(ok & (xs - d < 0))
    err = np.abs(d - street.disp_left)[band & truth]
    assert (err > 3.0).mean() <= 0.05
    assert ok[:, -cfg.num_disp:].mean() > 0.5 * ok[:, cfg.num_disp:-cfg.num_disp].mean()  # the mirrored check too


def test_confident_matches_at_half_resolution_are_in_full_size_pixels_and_right(street):
    """``resolution`` 0.5 (the realtime profile's fusion): SGBM on the views at half size, its
    matches scaled back to the full-size pixels; about as many of them, less often right."""
    full_d, full_ok = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"lr_tolerance": 0}))
    d, ok = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"lr_tolerance": 0, "resolution": 0.5}))
    assert d.shape == street.disp_left.shape and ok.shape == d.shape and np.all(d[~ok] == 0)
    truth, full_truth = (m & street.valid & ~street.occ_left for m in (ok, full_ok))
    err, full_err = np.abs(d - street.disp_left)[truth], np.abs(full_d - street.disp_left)[full_truth]
    assert 0.8 * full_ok.mean() < ok.mean() and np.median(err) < 1.0  # on a 621x188 scene matched at 310x94:
    assert (err > 3.0).mean() < 2 * (full_err > 3.0).mean()  # 12 % gross errors against 7 % at full size
    assert np.median(d[truth] / street.disp_left[truth]) == pytest.approx(1.0, abs=0.05)  # not half-size px
    assert ProxyConfig.from_dict({"resolution": 0.5}).matched_range == 96
    with pytest.raises(ProxyError, match="resolution"):
        ProxyConfig.from_dict({"resolution": 0.0})
    dg, okg = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"lr_tolerance": 0, "resolution": 0.5,
                                                                             "grey": True}))
    grey_err = np.abs(dg - street.disp_left)[okg & street.valid & ~street.occ_left]  # one channel: other matches,
    assert not np.array_equal(okg, ok) and (grey_err > 3.0).mean() < 0.2 and np.median(grey_err) < 1.0  # most right
    with pytest.raises(ProxyError, match="grey"):
        ProxyConfig.from_dict({"grey": "yes"})


def test_stricter_tests_keep_fewer_pixels(street):
    loose = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"uniqueness": 5, "lr_tolerance": 0}))[1]
    strict = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"uniqueness": 25, "lr_tolerance": 0.5}))[1]
    assert strict.sum() < loose.sum()


def test_near_side_of_edges_is_the_band_beside_a_farther_match():
    disp = np.where(np.arange(100)[None, :] < 50, 40.0, 10.0).astype(np.float32).repeat(20, axis=0)
    ok = np.ones_like(disp, bool)
    ok[:, 70] = False
    disp[:, 70] = 0.0  # not a match: never a farther neighbour
    near = near_side_of_edges(disp, ok, 2, 3.0)
    np.testing.assert_array_equal(np.nonzero(near.any(axis=0))[0], [48, 49])
    assert near[:, 48:50].all() and not near[~ok].any()
    assert not near_side_of_edges(disp, ok, 2, 31.0).any()  # a step under edge_step is no edge


def test_the_edge_margin_drops_mostly_wrong_matches(street):
    d, ok = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"edge_margin": 0}))
    d2, ok2 = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"edge_margin": 2}))
    truth = street.valid & ~street.occ_left
    dropped, kept = ok & ~ok2 & truth, ok2 & truth
    assert not (ok2 & ~ok).any() and dropped.sum() > 0.005 * ok.sum()
    np.testing.assert_array_equal(d2[ok2], d[ok2])
    wrong = np.abs(d - street.disp_left) > 3.0
    assert wrong[dropped].mean() > 3 * wrong[kept].mean()


def test_proxy_config_rejects_bad_values():
    with pytest.raises(ProxyError, match="unknown proxy key"):
        ProxyConfig.from_dict({"uniquness": 10})
    with pytest.raises(ProxyError, match="odd block_size"):
        ProxyConfig.from_dict({"block_size": 4})
    for bad in ({"edge_margin": -1}, {"edge_margin": 1.5}, {"edge_margin": True}, {"edge_step": 0}):
        with pytest.raises(ProxyError, match="edge_margin"):
            ProxyConfig.from_dict(bad)
    with pytest.raises(ProxyError, match="uint8"):
        proxy_labels(np.zeros((8, 8, 3), np.float32), np.zeros((8, 8, 3), np.float32))


def test_proxy_loss_has_no_gradient_on_rejected_pixels():
    from cot_stereo_ros.training import coteach

    cfg = coteach.CoTeachConfig.from_dict({"mode": "single", "photometric": False, "smoothness": False,
                                           "augmentation": False, "proxy": 1.0})
    D = torch.full((1, 1, 4, 6), 5.0, requires_grad=True)
    target = torch.full((1, 1, 4, 6), 7.0)
    keep = torch.zeros((1, 1, 4, 6), dtype=torch.bool)
    keep[..., :2, :3] = True
    target[~keep] = 1000.0  # a wild label where the test failed must not matter
    out = coteach.Outputs(D, torch.zeros_like(D), None, None, None)
    terms = coteach.hybrid_loss(torch.rand(1, 3, 4, 6), torch.rand(1, 3, 4, 6), out, out.O, None, cfg,
                                proxy=(target, keep))
    terms["loss"].backward()
    assert torch.all(D.grad[~keep] == 0) and torch.all(D.grad[keep] < 0)
    assert terms["px"].item() == pytest.approx(1.5)  # smooth-L1 of a 2 px error


def test_proxy_dataset_adds_labels_once(street):
    from cot_stereo_ros.datasets.torch_datasets import sample_dict

    class One(torch.utils.data.Dataset):
        calls = 0

        def __len__(self):
            return 1

        def __getitem__(self, i):
            One.calls += 1
            return sample_dict(street.left, street.right)

    ds = ProxyLabelDataset(One())
    a, b = ds[0], ds[0]
    assert a["proxy"].shape == (1, *street.left.shape[:2]) and a["proxy_valid"].dtype == torch.bool
    assert torch.equal(a["proxy"], b["proxy"]) and a["proxy_valid"].any()


@pytest.fixture(scope="module")
def pair_folder(tmp_path_factory):
    """Six small rectified pairs as left/ + right/ PNGs (a user's folder, no ground truth)."""
    from cot_stereo_ros.synthetic.scenes import render_pair

    root = tmp_path_factory.mktemp("pairs") / "rig"
    for i in range(6):
        s = render_pair(100 + i, {"render_scale": 0.12})
        write_image(root / "left" / f"{i:03d}.png", s.left)
        write_image(root / "right" / f"{i:03d}.png", s.right)
    return root


def test_pairs_layout_reads_images_only(pair_folder):
    reader = open_folder(pair_folder)
    assert reader.layout == "pairs" and len(reader) == 6 and not reader.has_ground_truth
    left, right = reader.images(0)
    assert left.shape == right.shape and left.dtype == np.uint8


@pytest.mark.slow
def test_train_from_bag_takes_a_folder_of_pairs(pair_folder, tmp_path, capsys):
    out = tmp_path / "o"
    rc = train_from_bag.cli([str(pair_folder), "--out", str(out), "--init", "scratch", *FAST,
                             "--set", "train.coteach.proxy=1.0"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "proxy labels: 4 pairs" in cap.out  # labelled once, before the step timing
    report = json.loads((out / "report.json").read_text())
    assert report["pairs"] == {"total": 6, "train": 4, "held_out": 2, "evaluated": 2}
    assert report["check"]["verdict"] in ("better", "worse") and (out / "adapted.pt").is_file()


@pytest.mark.parametrize("case,match", [
    ("left_only", "neither a bag folder"),
    ("mixed", "not both"),
    ("missing", "no such file"),
])
def test_bad_folder_inputs_one_line(case, match, pair_folder, tmp_path, capsys):
    if case == "left_only":
        (tmp_path / "x" / "left").mkdir(parents=True)
        write_image(tmp_path / "x" / "left" / "a.png", np.zeros((8, 8, 3), np.uint8))
        args = [str(tmp_path / "x")]
    elif case == "mixed":
        bag = tmp_path / "d.bag"
        bag.write_bytes(b"#ROSBAG V2.0\n")
        args = [str(pair_folder), str(bag)]
    else:
        args = [str(tmp_path / "nothing")]
    rc = train_from_bag.cli([*args, "--out", str(tmp_path / "o"), *FAST])
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.startswith("error:")]
    assert rc == 2 and len(lines) == 1 and match in lines[0], err
    assert not (tmp_path / "o" / "adapted.pt").exists()


@pytest.mark.slow
def test_a_worse_adaptation_keeps_the_starting_weights(pair_folder, tmp_path, capsys):
    from cot_stereo_ros.models.checkpoint import default_checkpoint_path

    out = tmp_path / "o"
    argv = [str(pair_folder), "--out", str(out), "--init", "default", *FAST, "--steps", "3",
            "--set", "train.optim.lr=1.0", "--set", "train.optim.ema=null"]  # a destroyed learning rate
    assert train_from_bag.cli(argv) == 0
    text = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    after = report["after"]["photometric_l1_in_view"]  # None: the destroyed network left no pixel to score
    assert after is None or after > report["before"]["photometric_l1_in_view"]
    assert report["check"] == {"verdict": "worse", "tolerance": 0.0, "proxy_tolerance": 0.5, "kept_starting_weights": True,
                               "adapted_weights": str(out / "train" / "blended.pt")}
    assert report["blend"] == 0.5 and report["trained_weights"] == str(out / "train" / "network_a.pt")
    assert (out / "adapted.pt").read_bytes() == Path(default_checkpoint_path()).read_bytes()
    assert "WARNING: the adapted network is worse" in text and "STARTING weights" in text
    assert "worse on the held-out pairs" in (out / "report.md").read_text()
    assert train_from_bag.cli(argv + ["--out", str(tmp_path / "forced"), "--keep-worse"]) == 0
    assert (tmp_path / "forced" / "adapted.pt").read_bytes() != Path(default_checkpoint_path()).read_bytes()


def test_the_held_out_check_sees_disparities_the_photometric_error_misses(tmp_path):
    """Weights with noise added: the check's D1 against the held-out pairs' confident SGBM matches
    calls them worse even where the photometric tolerance would let anything through."""
    from cot_stereo_ros.adaptation.check import verdict
    from cot_stereo_ros.adaptation.offline import evaluate, held_out_labels
    from cot_stereo_ros.models import load_checkpoint, save_checkpoint
    from cot_stereo_ros.models.checkpoint import default_checkpoint_path
    from cot_stereo_ros.synthetic.scenes import render_pair

    class Pairs:  # the pair source interface the check reads: load(i) -> (left, right)
        scenes = [render_pair(200 + i, {"render_scale": 0.5}) for i in range(2)]

        def load(self, i):
            return self.scenes[i].left, self.scenes[i].right

    model, _ = load_checkpoint(default_checkpoint_path())
    torch.manual_seed(0)
    with torch.no_grad():
        for v in model.parameters():
            if v.numel() > 1:
                v.add_(0.5 * v.std() * torch.randn_like(v))
    noisy = save_checkpoint(tmp_path / "noisy.pt", model)
    labels = held_out_labels(Pairs(), [0, 1], None)
    assert all(ok.mean() > 0.1 for _, ok in labels)
    before = evaluate(Path(default_checkpoint_path()), Pairs(), [0, 1], 0, labels=labels)
    after = evaluate(noisy, Pairs(), [0, 1], 0, labels=labels)
    assert before.proxy_d1 is not None and after.proxy_d1 > before.proxy_d1 + 0.5, (before, after)
    assert verdict(before, after, float("inf"), proxy_tolerance=0.5) == "worse"
    assert verdict(before, after, float("inf")) == "better"  # what the photometric check alone would say


def test_network_agreement_removes_gross_errors(street):
    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(occlusion="none")
    cfg = ProxyConfig.from_dict({"uniqueness": 25, "lr_tolerance": 0.5, "agree_network": 1.0})
    d, ok = proxy_labels(street.left, street.right, cfg, lambda a, b: engine.infer(a, b).disparity)
    plain = proxy_labels(street.left, street.right, ProxyConfig.from_dict({"uniqueness": 25, "lr_tolerance": 0.5}))[1]
    assert ok.sum() < plain.sum() and not (ok & ~plain).any()
    m = ok & street.valid & ~street.occ_left
    assert (np.abs(d - street.disp_left)[m] <= 1.0).mean() >= 0.95
    with pytest.raises(ProxyError, match="no reference network"):
        proxy_labels(street.left, street.right, cfg)


@pytest.mark.slow
def test_an_unfinished_run_resumes_where_it_stopped(pair_folder, tmp_path, capsys):
    out = tmp_path / "o"
    argv = [str(pair_folder), "--out", str(out), "--init", "scratch", *FAST]
    argv[argv.index("--steps") + 1] = "4"
    assert train_from_bag.cli(argv + ["--set", "train.budget.steps=2"]) == 0  # stops at step 2 of 4, like a kill
    assert json.loads((out / "report.json").read_text())["steps"] == 2
    capsys.readouterr()
    assert train_from_bag.cli(argv) == 0
    text = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert "resuming the unfinished run" in text and "at step 2 of 4" in text
    assert report["resumed"] and report["steps"] == 4 and report["total_steps"] == 4
    assert train_from_bag.cli(argv) == 0  # a finished run in OUT: a fresh start
    assert not json.loads((out / "report.json").read_text())["resumed"]
    assert train_from_bag.cli(argv + ["--resume"]) == 2
    assert "is complete" in capsys.readouterr().err


def test_garbage_bag_folder_gives_one_short_printable_line(tmp_path, capsys):
    """A folder of random files with a garbage metadata.yaml: one capped, printable error line."""
    from cot_stereo_ros import infer_bag
    from cot_stereo_ros.cli_common import MAX_ERROR_CHARS

    bag = tmp_path / "garbage"
    bag.mkdir()
    rng = np.random.default_rng(0)
    (bag / "metadata.yaml").write_bytes(rng.integers(0, 256, 12_000, dtype=np.uint8).tobytes())
    (bag / "garbage_0.mcap").write_bytes(rng.integers(0, 256, 4_000, dtype=np.uint8).tobytes())
    for entry, extra in ((train_from_bag.cli, ["--out", str(tmp_path / "o")]), (infer_bag.cli, ["--out", str(tmp_path / "o2")])):
        assert entry([str(bag), *extra]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:"), lines
        assert len(lines[0]) <= MAX_ERROR_CHARS + len("error: ") and lines[0].isprintable()


def test_a_folder_of_pairs_of_different_sizes_trains_with_a_fitting_crop(tmp_path, capsys):
    from cot_stereo_ros.synthetic.scenes import render_pair

    root = tmp_path / "mixed"
    for i, scale in enumerate((0.12, 0.12, 0.1, 0.12)):
        s = render_pair(200 + i, {"render_scale": scale})
        write_image(root / "left" / f"{i:03d}.png", s.left)
        write_image(root / "right" / f"{i:03d}.png", s.right)
    argv = [str(root), "--out", str(tmp_path / "o"), "--init", "scratch", *FAST, "--val-fraction", "0.25"]
    assert train_from_bag.cli(argv) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "crop: 32x64 instead" not in out  # 32x64 fits every pair
    argv[argv.index("--crop") + 1: argv.index("--crop") + 3] = ["48", "160"]
    assert train_from_bag.cli(argv + ["--restart"]) == 0, capsys.readouterr().err
    assert "crop: 32x112 instead of 48x160: the smallest pair of the folder is 124x38" in capsys.readouterr().out


def test_the_report_shows_the_check_against_the_confident_matches():
    from cot_stereo_ros.adaptation.report import report_markdown

    def score(l1, lr, proxy):
        return {"photometric_l1_in_view": l1, "photometric_l1_non_occluded": l1, "occluded_fraction": lr,
                "lr_failure_fraction": lr, "proxy_d1_percent": proxy, "pairs": 2}

    report = {"bags": ["drive"], "topics": {}, "pairs": {"total": 8, "train": 6, "held_out": 2, "evaluated": 2},
              "image_size": [64, 32], "init": "default", "steps": 5, "total_steps": 5, "interrupted": False,
              "time_s": {"extract": 1.0, "train": 2.0, "total": 3.0}, "cache_reused": False, "checkpoint": "a.pt",
              "check": {"verdict": "worse", "kept_starting_weights": True, "adapted_weights": "n.pt"},
              "extraction": [], "before": score(9.0, 0.08, 2.18), "after": score(8.9, 0.07, 3.05)}
    text = report_markdown(report)
    assert "| D1 % against SGBM's confident matches | 2.18 | 3.05 |" in text
    assert "worse on the held-out pairs" in text
    report["after"] = score(8.9, 0.07, None)  # a network with no pixel scored against them: no row
    assert "confident matches" not in report_markdown(report)


def test_the_output_blend_is_the_weight_average_of_start_and_trained(tmp_path):
    import torch

    from cot_stereo_ros.adaptation.offline import AdaptError, blended, output_blend
    from cot_stereo_ros.models import build_model, load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    start = save_checkpoint(tmp_path / "start.pt", build_model("fast", max_disp=32))
    trained = save_checkpoint(tmp_path / "trained.pt", build_model("fast", max_disp=32))
    assert blended(start, trained, 1.0, tmp_path / "b.pt") == trained and not (tmp_path / "b.pt").exists()
    out = blended(start, trained, 0.25, tmp_path / "b.pt")
    s, t = (load_checkpoint(p)[0].state_dict() for p in (start, trained))
    for k, v in load_checkpoint(out)[0].state_dict().items():
        if v.is_floating_point():
            assert torch.allclose(v, 0.75 * s[k] + 0.25 * t[k], atol=1e-6), k
    assert output_blend({"blend": 0.5}, start) == 0.5 and output_blend({}, start) == 1.0
    assert output_blend({"blend": 0.5}, None) == 1.0  # from scratch: nothing to blend with
    for bad in (1.5, -0.1, "half", float("nan")):
        with pytest.raises(AdaptError, match="blend must be a number in"):
            output_blend({"blend": bad}, start)


def test_a_bad_blend_is_one_line_and_writes_nothing(pair_folder, tmp_path, capsys):
    rc = train_from_bag.cli([str(pair_folder), "--out", str(tmp_path / "o"), "--blend", "2", *FAST])
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("error:")]
    assert rc == 2 and len(lines) == 1 and "blend must be a number in [0, 1]" in lines[0]
    assert not (tmp_path / "o" / "adapted.pt").exists()
