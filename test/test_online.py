"""Online adaptation: the pair memory, the duty cycle, the check, and the learner inside the node.

The domain the shipped weights handle badly: synthetic street scenes seen through a hazy,
low-contrast camera (``0.35 I + 100``), where the network's D1 roughly doubles while SGBM's
confident matches stay right (docs/EXPERIMENTS.md "Online adaptation").
"""
from __future__ import annotations

import time
import types

import numpy as np
import pytest

from cot_stereo_ros.adaptation.check import Score, score, verdict
from cot_stereo_ros.adaptation.online import DutyCycle, OnlineError, OnlineLearner, OnlineSettings
from cot_stereo_ros.adaptation.reservoir import PairReservoir, ReservoirError


def hazy(img: np.ndarray) -> np.ndarray:
    return (img * 0.35 + 100).astype(np.uint8)


@pytest.fixture(scope="module")
def hazy_scenes():
    from cot_stereo_ros.synthetic.scenes import render_pair

    scenes = [render_pair(seed, {"render_scale": 0.4}) for seed in range(7000, 7008)]
    for s in scenes:
        s.left, s.right = hazy(s.left), hazy(s.right)
    return scenes


def _frame(value: int, shape=(24, 40)) -> np.ndarray:
    rng = np.random.default_rng(value)
    return rng.integers(0, 255, (*shape, 3), dtype=np.uint8)


# --- the pair memory ---------------------------------------------------------------------------
def test_reservoir_keeps_recent_and_older_pairs_and_holds_some_out():
    res = PairReservoir(capacity=6, recent_share=0.5, held_out=2, held_out_every=4, min_change=0.0, seed=1)
    kinds = [res.offer(_frame(i), _frame(i), {"i": i}) for i in range(40)]
    assert kinds.count("held_out") == 10 and kinds[3] == "held_out" and kinds[0] == "train"
    train = [e.extras["i"] for e in res.train_entries()]
    assert len(train) == 6 == len(res)
    newest = [i for i in range(40) if i % 4 != 3][-3:]
    assert train[:3] == newest  # the newest three ...
    assert all(i < newest[0] for i in train[3:])  # ... and three of the older ones
    assert [e.extras["i"] for e in res.held_out()] == [35, 39]  # never among the training pairs
    assert not set(train) & {3, 7, 35, 39}
    version = res.held_out_version
    res.clear()
    assert len(res) == 0 and res.held_out() == [] and res.held_out_version > version


def test_reservoir_older_pairs_span_the_drive():
    res = PairReservoir(capacity=20, recent_share=0.25, held_out=0, held_out_every=2, min_change=0.0, seed=0)
    for i in range(2000):
        res.offer(_frame(i % 7), _frame(0), {"i": i})
    older = sorted(e.extras["i"] for e in res.train_entries()[5:])
    assert len(older) == 15 and older[0] < 700 and older[-1] > 1300  # uniform over the stream, not the newest


def test_reservoir_skips_near_duplicates_and_rejects_bad_sizes():
    res = PairReservoir(capacity=4, recent_share=0.5, held_out=1, held_out_every=3, min_change=1.0)
    a = _frame(1)
    assert res.offer(a, a) == "train"
    assert res.offer(a.copy(), a) == "similar" and res.skipped_similar == 1
    assert res.offer(_frame(2), a) == "train"
    with pytest.raises(ReservoirError, match="capacity"):
        PairReservoir(capacity=0, recent_share=0.5, held_out=1, held_out_every=3, min_change=0.0)


def test_duty_cycle_keeps_to_its_share():
    now = [0.0]
    duty = DutyCycle(0.25, clock=lambda: now[0])
    for _ in range(100):
        now[0] += duty.rest_left()
        start = now[0]
        now[0] += 0.1  # 0.1 s of work
        duty.add(start, now[0])
    assert duty.rest_left() == pytest.approx(0.3)
    assert duty.measured() == pytest.approx(0.25, abs=0.01)


def test_check_verdicts():
    start = Score(5.0, 4.0, 0.10, 4)
    assert verdict(start, Score(4.9, 3.9, 0.10, 4), 0.0) == "better"
    assert verdict(start, Score(5.1, 3.9, 0.10, 4), 0.0) == "worse"
    assert verdict(start, Score(5.1, 3.9, 0.10, 4), 0.05) == "better"
    assert verdict(start, Score(4.9, 3.9, 0.20, 4), 0.0, lr_failure_tolerance=0.05) == "worse"
    assert verdict(start, Score(float("inf"), 3.9, 0.1, 4), 1.0) == "worse"
    assert verdict(None, start, 0.0) == "unchecked"
    labelled = Score(5.0, 4.0, 0.10, 4, proxy_d1=3.0)
    assert verdict(labelled, Score(4.9, 3.9, 0.10, 4, proxy_d1=3.4), 0.0, proxy_tolerance=0.5) == "better"
    assert verdict(labelled, Score(4.9, 3.9, 0.10, 4, proxy_d1=3.6), 0.0, proxy_tolerance=0.5) == "worse"
    assert verdict(labelled, Score(4.9, 3.9, 0.10, 4, proxy_d1=9.0), 0.0) == "better"  # not judged
    assert verdict(start, Score(4.9, 3.9, 0.10, 4, proxy_d1=9.0), 0.0, proxy_tolerance=0.5) == "better"  # no labels


def test_check_scores_disparities_against_the_proxy_labels():
    class Constant:  # an "engine" whose disparity is 10 px everywhere, no occlusion
        def infer(self, left, right):
            return types.SimpleNamespace(disparity=np.full(left.shape[:2], 10.0, np.float32), occlusion=None)

    img = _frame(3)
    proxy = np.full(img.shape[:2], 10.0, np.float32)
    proxy[:, :8] = 20.0  # 8 columns where the labels say 20 px: a miss by the D1 rule
    ok = np.ones(img.shape[:2], bool)
    ok[:, -4:] = False  # unlabelled columns do not count
    s = score(Constant(), [(img, img), (img, img)], labels=[(proxy, ok), None])
    assert s.proxy_d1 == pytest.approx(100.0 * 8 / (img.shape[1] - 4))
    assert score(Constant(), [(img, img)]).proxy_d1 is None


def test_settings_are_checked():
    with pytest.raises(OnlineError, match="max_share"):
        OnlineSettings(max_share=0.0, lr=1e-4)
    with pytest.raises(OnlineError, match="lr"):
        OnlineSettings(max_share=0.3, lr=0.0)


# --- the learner -------------------------------------------------------------------------------
def test_learner_needs_the_torch_backend():
    class NotAnEngine:
        pass

    with pytest.raises(OnlineError, match="torch backend"):
        OnlineLearner(NotAnEngine(), OnlineSettings(max_share=0.3, lr=1e-4))


def _learner(engine, **check):
    cfg = {"reservoir": {"held_out_every": 2, "min_train_pairs": 1, "min_change": 0.0},
           "check": {"every_steps": 1, **check}, "step": {"crop": [64, 128]}}
    return OnlineLearner(engine, OnlineSettings(max_share=1.0, lr=1e-4), cfg)


def test_weights_made_worse_are_refused_and_repeated_refusals_pause(hazy_scenes):
    import torch

    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(occlusion="none")
    learner = _learner(engine, max_failures=2)
    for s in hazy_scenes[:4]:
        learner._admit(s.left, s.right)
    assert len(learner.reservoir) == 2 and len(learner.reservoir.held_out()) == 2
    before = engine.weights()
    bad = {k: (v + 0.5 * v.std() * torch.randn_like(v) if v.is_floating_point() and v.numel() > 1 else v)
           for k, v in before.items()}
    learner.candidate = lambda: bad
    learner._check_and_hand_over()
    assert learner.refused == 1 and learner.version == 0 and not learner.paused_reason
    assert "refused" in learner.last_check
    assert all(torch.equal(before[k], v) for k, v in engine.weights().items())  # still serving the start
    learner._check_and_hand_over()
    assert learner.paused_reason and "2 candidates in a row" in learner.paused_reason
    learner.candidate = lambda: before  # the weights in use are no worse than themselves
    learner.set_enabled(True)  # re-enabling clears the pause
    assert not learner.paused_reason
    learner._check_and_hand_over()
    assert learner.version == 1 and learner.handovers == 1


def test_the_proxy_check_refuses_what_the_photometric_check_would_pass(hazy_scenes):
    import torch

    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(occlusion="none")
    learner = _learner(engine, proxy_tolerance=0.5)
    for s in hazy_scenes[:4]:
        learner._admit(s.left, s.right)
    start = engine.weights()
    torch.manual_seed(0)
    bad = {k: (v + 0.5 * v.std() * torch.randn_like(v) if v.is_floating_point() and v.numel() > 1 else v)
           for k, v in start.items()}
    learner.candidate = lambda: bad
    learner._tolerance, learner._lr_tolerance = float("inf"), None  # the photometric figures pass anything
    learner._check_and_hand_over()
    assert learner.refused == 1 and learner.version == 0, learner.last_check
    assert "D1 against SGBM's confident matches" in learner.last_check
    learner._proxy_tolerance = None  # without the proxy check the same weights go through
    learner._check_and_hand_over()
    assert learner.version == 1


def test_a_step_changes_the_learner_not_the_served_weights(hazy_scenes):
    import torch

    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(occlusion="none")
    learner = _learner(engine)
    for s in hazy_scenes[:4]:
        learner._admit(s.left, s.right)
    served = engine.weights()
    logs = learner._step()
    assert np.isfinite(logs["loss"]) and logs["px_A"] > 0  # the proxy labels are what it learns from
    assert learner.steps == 1
    assert not all(torch.equal(served[k], v) for k, v in learner.nets[0].state_dict().items())
    assert all(torch.equal(served[k], v) for k, v in engine.weights().items())


def test_saved_weights_load_and_reproduce(tmp_path, hazy_scenes):
    import torch

    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.models import read_checkpoint

    engine = StereoEngine(occlusion="none")
    learner = _learner(engine)
    for s in hazy_scenes[:4]:
        learner._admit(s.left, s.right)
    for _ in range(2):
        learner._step()
    learner.candidate = lambda: {k: v.clone() for k, v in learner.nets[0].state_dict().items()}
    learner.settings = OnlineSettings(max_share=1.0, lr=1e-4, save_path=str(tmp_path / "adapted.pt"))
    learner._tolerance = float("inf")  # hand over whatever the two steps made
    learner._check_and_hand_over()
    assert learner.version == 1
    s = hazy_scenes[5]
    served = engine.infer(s.left, s.right).disparity
    path = learner.stop()
    prov = read_checkpoint(path)["provenance"]
    assert prov["online"]["version"] == 1 and prov["online"]["steps"] == 2
    again = StereoEngine(checkpoint=path, occlusion="none").infer(s.left, s.right).disparity
    np.testing.assert_array_equal(served, again)
    learner.reset()
    learner._do_reset()
    start = StereoEngine(occlusion="none")
    assert all(torch.equal(v, start.model.state_dict()[k]) for k, v in engine.weights().items())


# --- inside the node ---------------------------------------------------------------------------
SEC = 1_000_000_000


def _node_harness(ros_context, engine, params):
    pytest.importorskip("rclpy")
    from test_node import Harness

    return Harness(ros_context, engine, params={"fill_inconsistent": False, "occlusion.method": "none", **params},
                   listen=("disparity",))


def _published(h, stamp_ns: int, timeout: float = 60.0) -> np.ndarray:
    """The disparity published for the pair stamped ``stamp_ns``: a frame streamed before it may
    still be in the node's hands, and its output comes first."""
    from test_node import _disp, wait_for

    from cot_stereo_ros.sync import stamp_to_ns

    def found():
        return next((m for m in reversed(h.received["disparity"]) if stamp_to_ns(m.header.stamp) == stamp_ns), None)

    wait_for(lambda: found() is not None, timeout, f"the disparity stamped {stamp_ns} ns")
    return _disp(found())


def _pass_d1(h, scenes, stamp0: int) -> tuple[float, list[np.ndarray]]:
    """Publish each scene once (waiting for its output); mean D1 against the truth."""
    from cot_stereo_ros.metrics import disparity_metrics

    d1, maps = [], []
    for i, s in enumerate(scenes):
        stamp = stamp0 + i * SEC // 10
        h.publish(stamp, s.left, s.right, rig=s.rig)
        d = _published(h, stamp)
        maps.append(d)
        d1.append(disparity_metrics(d, s.disp_left, s.valid)["d1_all"])
    return float(np.mean(d1)), maps


@pytest.mark.slow
def test_node_adapts_online_and_saves_what_it_serves(ros_context, hazy_scenes, tmp_path):
    from cot_stereo_ros.engine import StereoEngine

    cfg = tmp_path / "online.yaml"
    cfg.write_text("reservoir: {held_out_every: 4, min_train_pairs: 6}\ncheck: {every_steps: 10, max_failures: 30}\n"
                   "step: {crop: [128, 256]}\ntrain: {optim: {ema: 0.9}}\n")  # a bounded run: a faster rate than shipped
    engine = StereoEngine(occlusion="none")
    save = tmp_path / "adapted.pt"
    h = _node_harness(ros_context, engine, {"adapt.enabled": True, "adapt.max_share": 0.9, "adapt.every_n_frames": 1,
                                            "adapt.lr": 1e-4,
                                            "adapt.save_path": str(save), "adapt.config": str(cfg)})
    try:
        before, _ = _pass_d1(h, hazy_scenes, 1 * SEC)
        learner = h.node.learner
        assert learner is not None and learner.enabled
        deadline, k = time.monotonic() + 240, 0
        while not (learner.version >= 4 or learner.paused_reason):  # the camera keeps streaming the scenes
            assert time.monotonic() < deadline, f"no four hand-overs: {learner.status()}"
            s = hazy_scenes[k % len(hazy_scenes)]
            h.publish(50 * SEC + k * SEC // 10, s.left, s.right, rig=s.rig, info=False)
            k += 1
            time.sleep(0.2)
        assert not learner.paused_reason, learner.paused_reason
        after, _ = _pass_d1(h, hazy_scenes, 50 * SEC + (k + 10) * SEC // 10)  # stamps after the stream's
        assert after < before - 1.0, (before, after)
        status = {kv.key: kv.value for d in h.diagnostics for st in d.status for kv in st.values}
        assert "weights version in use" in status and "adaptation share of compute" in status
        path = h.node.stop_learner()  # what shutdown does: stop, then save the weights in use
        assert path == save and save.is_file()
        s = hazy_scenes[0]
        h.publish(1000 * SEC, s.left, s.right, rig=s.rig)
        last = _published(h, 1000 * SEC)
    finally:
        h.close()
    again = StereoEngine(checkpoint=save, occlusion="none").infer(s.left, s.right).disparity
    valid = last >= 0  # the message marks pixels without a usable disparity below min_disparity (0)
    assert valid.mean() > 0.9
    np.testing.assert_allclose(again[valid], last[valid], atol=1e-4)


@pytest.mark.slow
def test_without_adaptation_nothing_changes_and_a_burst_stays_bounded(ros_context, hazy_scenes, tmp_path):
    from test_node import wait_for

    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.sync import stamp_to_ns

    scenes = hazy_scenes[:3]
    h = _node_harness(ros_context, StereoEngine(occlusion="none"), {})
    try:
        _, first = _pass_d1(h, scenes, 1 * SEC)
        _, second = _pass_d1(h, scenes, 10 * SEC)
        for a, b in zip(first, second):
            np.testing.assert_array_equal(a, b)
        assert h.node.learner is None
        # now on, at runtime; then a 30 Hz burst
        cfg = tmp_path / "online.yaml"
        cfg.write_text("reservoir: {held_out_every: 3, min_train_pairs: 1}\ncheck: {every_steps: 5}\n"
                       "step: {crop: [128, 256]}\n")
        assert not h.node.set_parameters([rclpy_parameter("adapt.config", str(cfg))])[0].successful  # read-only
        assert h.node.set_parameters([rclpy_parameter("adapt.max_share", 0.5),
                                      rclpy_parameter("adapt.every_n_frames", 1)])[0].successful
        assert h.node.set_parameters([rclpy_parameter("adapt.enabled", True)])[0].successful
        learner = h.node.learner
        k = 0
        while learner.total_steps == 0 and k < 300:  # feed it until it learns (the shipped memory wants 4 pairs)
            s = scenes[k % len(scenes)]
            h.publish(15 * SEC + k * SEC // 30, s.left, s.right, rig=s.rig, info=False)
            k += 1
            time.sleep(0.1)
        steps0 = learner.total_steps
        assert steps0 > 0
        n0, pairs0 = h.count(), h.node.statistics()["pairs"]
        for i in range(60):
            s = scenes[i % len(scenes)]
            h.publish(50 * SEC + i * SEC // 30, s.left, s.right, rig=s.rig, info=i == 0)
            time.sleep(1 / 30)
        stats = h.node.statistics()
        wait_for(lambda: h.node.statistics()["published"] + h.node.statistics()["dropped_busy"]
                 >= stats["pairs"] - (0 if not h.node._slot.pending else 1) and not h.node._processing, 60,
                 "the burst to drain")
        stats = h.node.statistics()
        stamps = [stamp_to_ns(m.header.stamp) for m in h.received["disparity"]]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert stats["pairs"] - pairs0 == 60
        # every pair of the burst was published or dropped as superseded: nothing queued up behind the learner
        assert stats["published"] + stats["dropped_busy"] == stats["pairs"]
        assert h.count() > n0 and learner.total_steps > steps0  # it learned during the burst
        # weights made worse on purpose: refused by the check, and the node keeps serving the ones it had
        import torch

        bad = {k: (v + 0.5 * v.std() * torch.randn_like(v) if v.is_floating_point() and v.numel() > 1 else v)
               for k, v in learner.engine.weights().items()}
        learner.candidate = lambda: bad
        k = 0

        def stream_until_refused(refused: int) -> None:
            nonlocal k
            while learner.refused == refused and k < 1200:
                s = scenes[k % len(scenes)]
                h.publish(60 * SEC + k * SEC // 10, s.left, s.right, rig=s.rig, info=False)
                k += 1
                time.sleep(0.1)
            assert learner.refused > refused, learner.status()

        stream_until_refused(learner.refused)  # a check already under way may still have handed over
        served, version0, n1 = learner.engine.weights(), learner.version, h.count()
        stream_until_refused(learner.refused)
        assert learner.version == version0
        assert all(torch.equal(served[key], v) for key, v in learner.engine.weights().items())
        wait_for(lambda: h.count() > n1 + 2, 30, "outputs after the refusal")
        del learner.candidate
        assert h.node.set_parameters([rclpy_parameter("adapt.reset", True)])[0].successful
        wait_for(lambda: learner.version == 0 and "reset" in learner.last_check, 30, "the reset")
        wait_for(lambda: h.node.get_parameter("adapt.reset").value is False, 10, "adapt.reset to flip back")
    finally:
        h.close()


def rclpy_parameter(name, value):
    from rclpy.parameter import Parameter

    return Parameter(name, value=value)
