"""train_from_bag / infer_bag / make_drive end to end on a tiny bag, and their bad-input behaviour:
one line on stderr, exit code 2, no traceback, nothing half-written."""
from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cot_stereo_ros import infer_bag, make_drive, train_from_bag
from cot_stereo_ros.codec import encode_image
from cot_stereo_ros.bags.writer import IMAGE, BagWriter, header, write_drive
from cot_stereo_ros.geometry import StereoRig

TINY = ["--frames", "8", "--scale", "0.12", "--seed", "1"]
FAST = ["--init", "scratch", "--steps", "2", "--batch-size", "2", "--crop", "32", "64", "--rate", "100",
        "--min-change", "0", "--no-progress", "--device", "cpu", "--val-fraction", "0.25"]


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tfb")
    bag = tmp / "tiny.bag"
    assert make_drive.main([str(bag), *TINY, "--unrectified"]) == 0
    return bag


@pytest.fixture(scope="module")
def trained(tiny_bag, tmp_path_factory):
    """One real run of the bare pipeline (tiny images, two steps), shared by the checks below."""
    out = tmp_path_factory.mktemp("run") / "out"
    cache = out.parent / "cache"
    rc = train_from_bag.cli([str(tiny_bag), "--out", str(out), "--cache", str(cache), *FAST])
    assert rc == 0
    return out


def run_cli(capsys, entry, argv):
    rc = entry(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def assert_one_line_error(rc, err, match):
    assert rc == 2, err
    lines = [line for line in err.strip().splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and match in lines[0], err
    assert "Traceback" not in err


@pytest.mark.slow
def test_end_to_end_writes_checkpoint_the_engine_loads(trained, tiny_bag):
    from cot_stereo_ros.bags.reader import extract_pairs
    from cot_stereo_ros.engine import StereoEngine

    for name in ("adapted.pt", "report.md", "report.json", "loss_curve.png", "before_after.png"):
        assert (trained / name).is_file(), name
    report = json.loads((trained / "report.json").read_text())
    assert report["pairs"]["total"] == 8 and report["pairs"]["train"] == 6 and report["pairs"]["held_out"] == 2
    assert report["steps"] == 2 and report["init"] == "scratch"
    for key in ("before", "after"):
        assert np.isfinite(report[key]["photometric_l1_in_view"]) and report[key]["pairs"] == 2
    assert report["time_s"]["total"] > 0 and report["loss"]
    assert "Held-out check" in (trained / "report.md").read_text()
    engine = StereoEngine(checkpoint=str(trained / "adapted.pt"))
    pairs, _ = extract_pairs([tiny_bag], log=lambda m: None)
    out = engine.infer(pairs[0].left, pairs[0].right)
    assert out.disparity.shape == pairs[0].left.shape[:2] and np.isfinite(out.disparity).all()


def test_auto_steps_fit_the_time_budget(tiny_bag, trained, capsys, tmp_path):
    argv = [str(tiny_bag), "--out", str(tmp_path / "auto"), "--cache", str(trained.parent / "cache"), *FAST]
    i = argv.index("--steps")
    argv[i + 1] = "auto"
    argv += ["--time-budget", "4", "--set", "max_steps=1", "--set", "report.eval_pairs=1"]
    rc, text, err = run_cli(capsys, train_from_bag.cli, argv)
    assert rc == 0, err
    assert "calibration:" in text and "s per step on this machine" in text and "cache: reusing" in text
    report = json.loads((tmp_path / "auto" / "report.json").read_text())
    assert report["total_steps"] == 1 and not (tmp_path / "auto" / "calibration").exists()
    rc, _, err = run_cli(capsys, train_from_bag.cli, argv[:-6] + ["--steps", "zero"])
    assert_one_line_error(rc, err, "steps must be a positive integer or 'auto'")


def test_auto_steps_stop_at_max_passes_over_the_training_pairs(tiny_bag, trained, capsys, tmp_path):
    """A budget that would fit many steps on a short drive: the run stops at max_passes passes over its
    training pairs (6 pairs, batch 2, 1 pass: 3 steps), says so, and does not call itself short of budget."""
    from cot_stereo_ros.adaptation.offline import step_cap

    assert step_cap({"max_steps": 3000, "max_passes": 120}, 11, 2) == 660
    assert step_cap({"max_steps": 500, "max_passes": 120}, 11, 2) == 500
    assert step_cap({"max_steps": 3000, "max_passes": None}, 11, 2) == 3000
    argv = [str(tiny_bag), "--out", str(tmp_path / "capped"), "--cache", str(trained.parent / "cache"), *FAST]
    argv[argv.index("--steps") + 1] = "auto"
    argv += ["--time-budget", "120", "--set", "max_passes=1", "--set", "report.eval_pairs=1"]
    rc, text, err = run_cli(capsys, train_from_bag.cli, argv)
    assert rc == 0, err
    report = json.loads((tmp_path / "capped" / "report.json").read_text())
    assert report["pairs"]["train"] == 6 and report["total_steps"] == 3, report
    assert "step cap: 3 steps (1 passes over 6 training pairs" in text + err
    assert "would fill the budget" not in text + err and "the cap allows 3" in text + err
    rc, _, err = run_cli(capsys, train_from_bag.cli, argv[:-4] + ["--set", "max_passes=0"])
    assert_one_line_error(rc, err, "max_passes must be > 0 or null")


def test_a_run_far_shorter_than_its_budget_says_so(tiny_bag, trained, capsys, tmp_path, monkeypatch):
    """A calibration on a busy machine plans too few steps: the console names the shortfall."""
    from cot_stereo_ros.adaptation import offline

    monkeypatch.setattr(offline, "plan_steps", lambda *a, **k: (1, 300.0))  # as if a step took 300 s
    argv = [str(tiny_bag), "--out", str(tmp_path / "short"), "--cache", str(trained.parent / "cache"), *FAST]
    argv[argv.index("--steps") + 1] = "auto"
    argv += ["--time-budget", "600", "--set", "report.eval_pairs=1"]
    rc, text, err = run_cli(capsys, train_from_bag.cli, argv)
    assert rc == 0, err
    assert "of the 10.0 min budget" in text + err and "would fill the budget" in text + err


def test_a_calibration_that_planned_too_few_steps_is_corrected_by_the_run(tiny_bag, trained, capsys, tmp_path,
                                                                          monkeypatch):
    """The calibration planned 8 steps; the run's own steps (1 s each on a stand-in clock) fit 18
    in the 20 s budget: it re-plans at step 4, says so, and runs them."""
    import types

    from cot_stereo_ros.adaptation import offline
    from cot_stereo_ros.training import trainer

    class Clock:
        t = 0.0

        def monotonic(self):
            Clock.t += 0.5  # two readings per step
            return Clock.t

    monkeypatch.setattr(offline, "plan_steps", lambda *a, **k: (8, 2.5))
    monkeypatch.setattr(trainer, "time", types.SimpleNamespace(monotonic=Clock().monotonic))
    argv = [str(tiny_bag), "--out", str(tmp_path / "replan"), "--cache", str(trained.parent / "cache"), *FAST]
    argv[argv.index("--steps") + 1] = "auto"
    argv += ["--time-budget", "20", "--set", "report.eval_pairs=1"]
    rc, text, err = run_cli(capsys, train_from_bag.cli, argv)
    assert rc == 0, err
    said = text + err
    assert "re-planned at step 4" in said and "steps instead of 8 fill the budget" in said, said
    state = torch.load(tmp_path / "replan" / "train" / "state.pt", map_location="cpu", weights_only=False)
    assert state["replanned"] and state["step"] == state["total_steps"] > 8


def test_infer_bag_adds_disparity_and_occlusion(trained, tiny_bag, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    out = tmp_path / "with_disp.bag"
    rc, text, err = run_cli(capsys, infer_bag.cli, [str(tiny_bag), "--out", str(out), "--checkpoint",
                                                    str(trained / "adapted.pt"), "--no-progress", "--depth"])
    assert rc == 0, err
    rig = None
    with AnyReader([out]) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        assert topics["/stereo/disparity"] == "stereo_msgs/msg/DisparityImage"
        assert topics["/stereo/occlusion"] == "sensor_msgs/msg/Image"
        for t in ("/stereo/left/image_raw", "/stereo/right/image_raw", "/stereo/left/camera_info", "/stereo/left/image_rect"):
            assert t in topics
        msgs: dict[str, list] = {}
        for conn, _t, raw in r.messages():
            msgs.setdefault(conn.topic, []).append(r.deserialize(raw, conn.msgtype))
    from cot_stereo_ros.codec import decode_image

    def stamp(m):
        return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec

    rig = msgs["/stereo/right/camera_info"][0]
    stamps_img = [stamp(m) for m in msgs["/stereo/left/image_raw"]]
    stamps_disp = [stamp(m) for m in msgs["/stereo/disparity"]]
    for msg in msgs["/stereo/disparity"]:
        assert msg.image.encoding == "32FC1" and msg.f == pytest.approx(rig.P[0])
        assert msg.T == pytest.approx(-rig.P[3] / rig.P[0], rel=1e-5)
        assert msg.max_disparity > msg.min_disparity
        d = decode_image(msg.image, to_rgb8=False)
        assert d.shape == (msg.image.height, msg.image.width) and (d >= msg.min_disparity - 1).all()
    for msg in msgs["/stereo/occlusion"]:
        occ = decode_image(msg, to_rgb8=False)
        assert occ.dtype == np.float32 and 0 <= occ.min() and occ.max() <= 1
    assert stamps_disp == stamps_img and len(stamps_disp) == 8
    assert "wrote" in text


def test_infer_bag_profile_realtime_writes_one_view(trained, tiny_bag, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    out = tmp_path / "realtime.bag"
    rc, text, err = run_cli(capsys, infer_bag.cli, [str(tiny_bag), "--out", str(out), "--checkpoint",
                                                    str(trained / "adapted.pt"), "--no-progress", "--profile", "realtime",
                                                    "--scale", "0.5", "--max-pairs", "2"])
    assert rc == 0, err
    assert "profile realtime: scale 0.5" in text and "fill_inconsistent false, occlusion none" in text
    with AnyReader([out]) as r:
        topics = {c.topic for c in r.connections}
    assert "/stereo/disparity" in topics and "/stereo/occlusion" not in topics
    with pytest.raises(SystemExit) as info:
        infer_bag.cli([str(tiny_bag), "--out", str(tmp_path / "x.bag"), "--profile", "fast"])
    assert info.value.code == 2 and "'accurate', 'balanced', 'realtime'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        infer_bag.cli([str(tiny_bag), "--out", str(tmp_path / "x.bag"), "--precision", "int4"])
    assert info.value.code == 2 and "'fp32', 'bf16', 'fp16', 'int8'" in capsys.readouterr().err
    rc, text, err = run_cli(capsys, infer_bag.cli, [str(tiny_bag), "--out", str(tmp_path / "y.bag"), "--checkpoint",
                                                    str(trained / "adapted.pt"), "--no-progress", "--precision", "int8",
                                                    "--max-pairs", "1"])  # int8: ONNX Runtime without a backend flag
    assert rc == 0, err
    with AnyReader([tmp_path / "y.bag"]) as r:
        assert "/stereo/disparity" in {c.topic for c in r.connections}
    (tmp_path / "typo.yaml").write_text("sgbm_select: {windw: 9}\n")
    out = tmp_path / "z.bag"
    rc, _, err = run_cli(capsys, infer_bag.cli, [str(tiny_bag), "--out", str(out), "--fuse-sgbm-config",
                                                 str(tmp_path / "typo.yaml")])
    assert_one_line_error(rc, err, "unknown sgbm_select key")
    assert "--fuse-sgbm-config" in err and "typo.yaml" in err
    assert not out.exists()  # refused before anything is written


def test_help_documents_every_option(capsys):
    for mod in (train_from_bag, infer_bag, make_drive):
        parser = mod.build_parser()
        with pytest.raises(SystemExit) as info:
            parser.parse_args(["--help"])
        assert info.value.code == 0
        text = capsys.readouterr().out
        for action in parser._actions:
            assert action.help, f"{mod.__name__}: {action.option_strings or action.dest} has no help"
            for opt in action.option_strings:
                assert opt in text


def test_make_drive_formats(tmp_path, capsys):
    from cot_stereo_ros.bags.reader import extract_pairs

    for fmt, extra in (("sqlite3", ["--compressed"]), ("mcap", ["--jitter-ms", "3"])):
        out = tmp_path / fmt
        rc, text, err = run_cli(capsys, make_drive.main, [str(out), "--format", fmt, "--frames", "2", "--scale", "0.1", *extra])
        assert rc == 0, err
        pairs, _ = extract_pairs([out], log=lambda m: None)
        assert len(pairs) == 2
    rc, _, err = run_cli(capsys, make_drive.main, [str(tmp_path / "sqlite3"), "--frames", "2"])
    assert_one_line_error(rc, err, "already exists")


# ------------------------------------------------------------------ bad input through the CLI
def _write(path: Path, messages):
    with BagWriter(path, "ros1") as w:
        for topic, stamp, fields in messages:
            w.write(topic, stamp, IMAGE, {"header": header(stamp, "cam"), **fields})


def _img(w=32, h=24, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def bad_bags(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    b = {}
    b["text"] = tmp / "notes.bag"
    b["text"].write_text("not a bag at all")
    b["truncated"] = tmp / "truncated.bag"
    good = tmp / "good.bag"
    write_drive(good, [(_img(), _img(seed=1))] * 3, StereoRig.synthetic(30.0, 0.1, 32, 24), fmt="ros1")
    b["truncated"].write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    b["noimages"] = tmp / "noimages.bag"
    with BagWriter(b["noimages"], "ros1") as w:
        w.write("/imu", 0, "std_msgs/msg/String", {"data": "x"})
    b["onecam"] = tmp / "onecam.bag"
    _write(b["onecam"], [("/camera/image_raw", i, encode_image(_img(), "rgb8")) for i in range(3)])
    b["mismatch"] = tmp / "mismatch.bag"
    _write(b["mismatch"], [("/s/left/image", 0, encode_image(_img(), "rgb8")),
                           ("/s/right/image", 0, encode_image(_img(w=40), "rgb8"))])
    b["encoding"] = tmp / "encoding.bag"
    _write(b["encoding"], [(f"/s/{s}/image", 0, {"height": 2, "width": 2, "encoding": "nv21", "step": 2,
                                                 "data": np.zeros(6, np.uint8)}) for s in ("left", "right")])
    b["nosync"] = tmp / "nosync.bag"
    _write(b["nosync"], [("/s/left/image", i * 100_000_000, encode_image(_img(), "rgb8")) for i in range(3)]
           + [("/s/right/image", i * 100_000_000 + 40_000_000, encode_image(_img(), "rgb8")) for i in range(3)])
    b["good"] = good
    b["tmp"] = tmp
    return b


@pytest.mark.parametrize("case, match", [
    ("missing", "no such file or directory"),
    ("text", "not a bag"),
    ("truncated", "corrupted or truncated"),
    ("noimages", "no image topics"),
    ("onecam", "only one camera"),
    ("mismatch", "left/right size mismatch"),
    ("encoding", "unsupported image encoding 'nv21'"),
    ("nosync", "no stereo pairs after synchronisation"),
])
def test_bad_input_one_line_nonzero_nothing_written(bad_bags, trained, case, match, capsys, tmp_path):
    bag = bad_bags["tmp"] / "absent.bag" if case == "missing" else bad_bags[case]
    cache = tmp_path / "cache"
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, train_from_bag.cli, [str(bag), "--out", str(out), "--cache", str(cache), *FAST])
    assert_one_line_error(rc, err, match)
    assert not cache.exists() or not any(cache.iterdir())
    assert not (out / "adapted.pt").exists()
    rc, _, err = run_cli(capsys, infer_bag.cli, [str(bag), "--out", str(tmp_path / "o.bag"), "--no-progress",
                                                 "--checkpoint", str(trained / "adapted.pt")])
    assert_one_line_error(rc, err, match)
    assert not (tmp_path / "o.bag").exists() and not list(tmp_path.glob(".o.bag*"))


def test_bad_options(bad_bags, capsys, tmp_path):
    good = str(bad_bags["good"])
    rc, _, err = run_cli(capsys, train_from_bag.cli, [good, "--init", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")])
    assert_one_line_error(rc, err, "no such checkpoint file")
    rc, _, err = run_cli(capsys, train_from_bag.cli, [good, "--set", "select.nope=1", "--out", str(tmp_path / "o")])
    assert_one_line_error(rc, err, "unknown config key 'nope'")
    rc, _, err = run_cli(capsys, train_from_bag.cli, [good, "--init", "scratch", "--rectify", "always",
                                                      "--tolerance", "99", "--out", str(tmp_path / "o")])
    assert_one_line_error(rc, err, "sync tolerance 99")


def test_out_of_disk_while_caching(bad_bags, capsys, tmp_path, monkeypatch):
    from cot_stereo_ros.bags import cache as cache_mod

    def full(path, mode="wb"):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(cache_mod, "atomic_write", full)
    cache = tmp_path / "cache"
    rc, _, err = run_cli(capsys, train_from_bag.cli, [str(bad_bags["good"]), "--out", str(tmp_path / "o"),
                                                      "--cache", str(cache), *FAST])
    assert_one_line_error(rc, err, "out of disk space writing the pair cache")
    assert not any(cache.iterdir())


def test_out_of_disk_while_writing_the_checkpoint(tiny_bag, capsys, tmp_path, monkeypatch):
    from cot_stereo_ros.training import trainer

    real = trainer.atomic_write

    def full_for_checkpoints(path, mode="wb"):
        if str(path).endswith(".pt"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, mode)

    monkeypatch.setattr(trainer, "atomic_write", full_for_checkpoints)
    out = tmp_path / "o"
    argv = [str(tiny_bag), "--out", str(out), "--cache", str(tmp_path / "cache"), *FAST]
    argv[argv.index("--steps") + 1] = "1"
    rc, _, err = run_cli(capsys, train_from_bag.cli, argv)
    assert_one_line_error(rc, err, "out of disk space")
    assert not (out / "adapted.pt").exists() and not (out / "train" / "network_a.pt").exists()
    assert not list(out.rglob("*.tmp"))


def test_every_trainer_key_can_be_set_and_typos_still_fail():
    from cot_stereo_ros.adaptation.offline import trainer_config

    parse = lambda *a: train_from_bag.load_settings(train_from_bag.build_parser().parse_args(["x.bag", *a]))  # noqa: E731
    cfg = parse("--set", "train.coteach.l1=0.5", "--set", "train.optim.lr=2e-4", "--batch-size", "3")
    tcfg = trainer_config(cfg)
    assert tcfg["coteach"]["l1"] == 0.5 and tcfg["optim"]["lr"] == 2e-4 and tcfg["data"]["batch_size"] == 3
    assert tcfg["data"]["crop"] == [256, 512]  # train_from_bag.yaml's own override survives
    from cot_stereo_ros.config import ConfigError

    with pytest.raises(ConfigError, match="unknown config key 'l11'"):
        parse("--set", "train.coteach.l11=0.5")
