"""disparity_node, launch-free: the node in its own rclpy context, in-process publishers/subscribers.

Most tests inject a stand-in engine (exact, controllable: constant disparity, a delay, failures);
``test_values_with_a_trained_model`` runs the real engine with a checkpoint trained here.
"""
from __future__ import annotations

import inspect
import threading
import time
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, QoSReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2  # noqa: E402
from stereo_msgs.msg import DisparityImage  # noqa: E402

from cot_stereo_ros.codec import decode_image, encode_compressed, encode_image  # noqa: E402
from cot_stereo_ros.geometry import StereoRig  # noqa: E402
from cot_stereo_ros.ros.messages import camera_info_msg, compressed_msg, image_msg, make_header  # noqa: E402
from cot_stereo_ros.ros.node import DisparityNode, NodeConfigError, node_executor  # noqa: E402

H, W = 32, 64
F, B = 40.0, 0.25
D_TRUE = 6.0
SEC = 1_000_000_000


class FakeEngine:
    """Stand-in engine: constant disparity, optional delay, failure on a marked frame."""

    model_name = "fake"
    max_disp = 48
    scale = 1.0

    def __init__(self, value: float = D_TRUE, delay: float = 0.0) -> None:
        self.value, self.delay = value, delay
        self.calls: list[dict[str, Any]] = []
        self.on_start: Callable[[np.ndarray], None] | None = None

    def describe(self) -> str:
        return "fake engine (tests)"

    def infer(self, left: np.ndarray, right: np.ndarray, occlusion: bool = True) -> SimpleNamespace:
        self.calls.append({"occlusion": occlusion, "marker": int(left[0, 0, 0])})
        if self.on_start is not None:
            self.on_start(left)
        if self.delay:
            time.sleep(self.delay)
        if left[0, 0, 0] == 13:
            raise RuntimeError("simulated model failure")
        d = np.full(left.shape[:2], self.value, np.float32)
        if left[0, 0, 0] == 14:
            d[:] = np.nan  # garbage out of the model
        occ = np.zeros(left.shape[:2], np.float32) if occlusion else None
        if occ is not None:
            occ[:, :8] = 1.0
        return SimpleNamespace(disparity=d, occlusion=occ)


def textured_pair(marker: int = 0, d: float = D_TRUE, h: int = H, w: int = W) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    left = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    right = np.roll(left, -int(d), axis=1)
    left[0, 0] = marker
    return left, right


RELIABLE = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE)


class Harness:
    """The node and a probe node, spun by one executor in a background thread."""

    def __init__(self, ctx: Any, engine: Any, params: dict[str, Any] | None = None,
                 listen: tuple[str, ...] = ("disparity", "occlusion", "depth", "points2"),
                 compressed: bool = False, cli_args: list[str] | None = None, topics: dict[str, str] | None = None):
        overrides = [Parameter(k, value=v) for k, v in (params or {}).items()]
        self.node = DisparityNode(engine=engine, context=ctx, parameter_overrides=overrides, cli_args=cli_args)
        self.probe = rclpy.create_node("probe", context=ctx)
        topics = {"left": "left/image_rect", "right": "right/image_rect", **(topics or {})}
        img_type = CompressedImage if compressed else Image
        self.pub = {s: self.probe.create_publisher(img_type, topics[s], RELIABLE) for s in ("left", "right")}
        self.info_pub = {s: self.probe.create_publisher(CameraInfo, f"{s}/camera_info", RELIABLE)
                         for s in ("left", "right")}
        types = {"disparity": DisparityImage, "occlusion": Image, "depth": Image, "points2": PointCloud2,
                 "disparity_image": Image}
        self.received: dict[str, list] = {n: [] for n in listen}
        self.recv_time: dict[str, list] = {n: [] for n in listen}
        for n in listen:
            self.probe.create_subscription(types[n], n, self._store(n), RELIABLE)
        self.diagnostics: list[DiagnosticArray] = []
        self.probe.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.executor = node_executor(ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()
        self.rig = StereoRig.synthetic(F, B, W, H)
        self.compressed = compressed
        wait_for(lambda: all(p.get_subscription_count() > 0 for p in [*self.pub.values(), *self.info_pub.values()])
                 and all(self.node.publishers_by_output[n].get_subscription_count() > 0 for n in listen), 15,
                 "discovery")

    def _store(self, name: str):
        def cb(msg):
            self.received[name].append(msg)
            self.recv_time[name].append(time.monotonic())
        return cb

    def _holds_info(self, stamps: tuple[int, int]) -> bool:
        with self.node._info_lock:  # the executor thread appends to the cache meanwhile
            return all(any(s == st for s, _ in self.node._info[side]) for side, st in zip(("left", "right"), stamps))

    def publish(self, stamp_ns: int, left: np.ndarray, right: np.ndarray, info: bool = True,
                right_stamp_ns: int | None = None, rig: StereoRig | None = None) -> None:
        rig = rig or self.rig
        hl, hr = make_header(stamp_ns, "left_optical"), make_header(stamp_ns if right_stamp_ns is None else right_stamp_ns)
        if info:
            li, ri = rig.camera_info_fields()
            self.info_pub["left"].publish(camera_info_msg(li, hl))
            self.info_pub["right"].publish(camera_info_msg(ri, hr))
            # Deterministic tests: the node holds this stamp's camera_info before the images go out.
            stamps = (stamp_ns, stamp_ns if right_stamp_ns is None else right_stamp_ns)
            wait_for(lambda: self._holds_info(stamps), 10, "camera_info delivery")
        for side, img, hdr in (("left", left, hl), ("right", right, hr)):
            if self.compressed:
                fmt, data = encode_compressed(img, "png")
                self.pub[side].publish(compressed_msg(fmt, data, hdr))
            elif isinstance(img, dict):
                self.pub[side].publish(image_msg(img, hdr))
            else:
                self.pub[side].publish(image_msg(encode_image(img, "rgb8"), hdr))

    def count(self, name: str = "disparity") -> int:
        return len(self.received[name])

    def close(self) -> None:
        self.executor.shutdown()
        self.thread.join(5)
        self.node.destroy_node()
        self.probe.destroy_node()


def wait_for(pred: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def harness(ros_context):
    made: list[Harness] = []

    def make(engine=None, own_engine: bool = False, **kw) -> Harness:
        """``own_engine``: the node builds its engine from its parameters (checkpoint, profile, ...)."""
        h = Harness(ros_context, None if own_engine else (engine or FakeEngine()), **kw)
        made.append(h)
        return h
    yield make
    for h in made:
        h.close()


def _disp(msg: DisparityImage) -> np.ndarray:
    return decode_image(msg.image, to_rgb8=False)


# --- outputs and metadata ----------------------------------------------------------------------
def test_publishes_all_outputs_with_correct_metadata(harness):
    h = harness(listen=("disparity", "occlusion", "depth", "points2", "disparity_image"),
                params={"outputs.disparity_image": True})
    left, right = textured_pair()
    stamp = 12 * SEC + 345
    h.publish(stamp, left, right)
    wait_for(lambda: all(h.received[n] for n in h.received), 10, "all outputs")
    d = h.received["disparity"][0]
    assert (d.header.stamp.sec, d.header.stamp.nanosec) == (12, 345) and d.header.frame_id == "left_optical"
    assert d.f == pytest.approx(F) and d.t == pytest.approx(B)
    assert d.min_disparity == 0.0 and d.max_disparity == 48.0 and d.delta_d == pytest.approx(1 / 16)
    assert d.image.encoding == "32FC1" and (d.image.height, d.image.width) == (H, W)
    img = _disp(d)
    # Columns 0..5 would match outside the right image: invalid, strictly below min_disparity.
    assert np.all(img[:, :6] == -1.0) and np.all(img[:, 6:] == D_TRUE)
    vw = d.valid_window
    assert (vw.x_offset, vw.y_offset, vw.width, vw.height) == (6, 0, W - 6, H)
    depth = h.received["depth"][0]
    assert depth.encoding == "32FC1" and depth.header.stamp == d.header.stamp
    z = decode_image(depth, to_rgb8=False)
    assert np.all(np.isnan(z[:, :6])) and np.allclose(z[:, 6:], F * B / D_TRUE)
    pc = h.received["points2"][0]
    assert (pc.height, pc.width, pc.point_step) == (H, W, 16) and [f.name for f in pc.fields] == ["x", "y", "z", "rgb"]
    cloud = np.frombuffer(bytes(pc.data), np.float32).reshape(H, W, 4)
    assert np.allclose(cloud[:, 6:, 2], F * B / D_TRUE) and np.all(np.isnan(cloud[:, :6, 2]))
    occ = h.received["occlusion"][0]
    assert occ.encoding == "32FC1"
    o = decode_image(occ, to_rgb8=False)
    assert o.min() >= 0 and o.max() <= 1 and np.all(o[:, :8] == 1.0)
    assert h.received["disparity_image"][0].encoding == "rgb8"
    # The stand-in reports occlusion was asked for because someone listens to it.
    assert h.node.engine.calls[0]["occlusion"] is True


def test_lazy_computes_only_what_is_subscribed(harness):
    engine = FakeEngine()
    h = harness(engine, listen=("disparity",))
    h.publish(1 * SEC, *textured_pair())
    wait_for(lambda: h.count() == 1, 10, "disparity")
    assert engine.calls[-1]["occlusion"] is False  # no occlusion pass without a listener
    assert h.node.publishers_by_output["depth"].get_subscription_count() == 0
    # Nobody listening at all (disparity switched off at runtime): the model is not run.
    assert h.node.set_parameters([Parameter("outputs.disparity", value=False)])[0].successful
    h.publish(2 * SEC, *textured_pair())
    wait_for(lambda: h.node.statistics().get("idle", 0) == 1, 10, "the idle pair")
    assert len(engine.calls) == 1 and h.count() == 1


def test_qos_overrides_are_declared_and_honoured(harness):
    key = "qos_overrides./left/image_rect.subscription.reliability"
    h = harness(listen=("disparity",), params={key: "reliable"})
    assert h.node.get_parameter(key).value == "reliable"
    assert h.node.get_parameter("qos_overrides./right/image_rect.subscription.reliability").value == "best_effort"
    assert h.node.get_parameter("qos_overrides./disparity.publisher.reliability").value == "reliable"
    (info,) = h.probe.get_subscriptions_info_by_topic("/left/image_rect")
    assert info.qos_profile.reliability.name == "RELIABLE"
    (info,) = h.probe.get_subscriptions_info_by_topic("/right/image_rect")
    assert info.qos_profile.reliability.name == "BEST_EFFORT"


def test_inference_scale_sets_range_and_delta_d_in_input_pixels(harness):
    engine = FakeEngine()
    engine.scale = 0.5  # the network saw half-size images; the engine returns full-size disparity
    h = harness(engine, listen=("disparity",))
    h.publish(1 * SEC, *textured_pair())
    wait_for(lambda: h.count() == 1, 10, "disparity")
    d = h.received["disparity"][0]
    assert d.max_disparity == 96.0 and d.delta_d == pytest.approx(1 / 8) and d.f == pytest.approx(F)
    assert np.all(_disp(d)[:, 6:] == D_TRUE)


def test_mask_occlusion_format_set_at_runtime(harness):
    h = harness(listen=("disparity", "occlusion"))
    res = h.node.set_parameters([Parameter("occlusion.format", value="mask")])
    assert res[0].successful
    h.publish(1 * SEC, *textured_pair())
    wait_for(lambda: h.count("occlusion") == 1, 10, "occlusion")
    occ = h.received["occlusion"][0]
    assert occ.encoding == "mono8"
    m = decode_image(occ, to_rgb8=False)
    assert set(np.unique(m)) == {0, 255} and np.all(m[:, :8] == 255)


# --- parameters ------------------------------------------------------------------------------------
def test_invalid_parameters_rejected_with_reason(harness):
    h = harness(listen=("disparity",))
    bad = [("occlusion.format", "jet", "one of"), ("queue_size", 0, ""), ("occlusion.threshold", 2.0, ""),
           ("approximate_sync_tolerance_seconds", -1.0, ""), ("backend", "tensorrt", ""), ("scale", 0.5, "read-only"),
           ("warn_throttle_seconds", -1.0, "")]
    for name, value, words in bad:
        (res,) = h.node.set_parameters([Parameter(name, value=value)])
        assert not res.successful and res.reason, name
        assert words.lower() in res.reason.lower(), (name, res.reason)
    assert h.node.get_parameter("queue_size").value == 5
    described = h.node.describe_parameter("approximate_sync_tolerance_seconds")
    assert described.description and described.floating_point_range[0].to_value == 1.0


@pytest.mark.parametrize("name,value,words", [("backend", "tensorrt", "backend must be one of"),
                                              ("device", "gpu", "device must be cpu, cuda"),
                                              ("scale", 2.5, "scale"),
                                              ("precision", "int4", "precision must be one of")])
def test_bad_startup_parameter_is_one_clear_error(ros_context, name, value, words):
    with pytest.raises(NodeConfigError, match=words):
        DisparityNode(engine=FakeEngine(), context=ros_context, parameter_overrides=[Parameter(name, value=value)])


def test_unknown_startup_parameters_are_named(harness):
    h = harness(cli_args=["--ros-args", "-p", "scael:=0.5", "-p", "approximate_sync:=true",
                          "-p", "qos_overrides./left/image_rect.subscription.depth:=3"])
    assert h.node.unknown_overrides() == ["scael"]
    assert h.node.get_parameter("approximate_sync").value is True


def test_missing_checkpoint_is_one_clear_error(ros_context, tmp_path):
    pytest.importorskip("cot_stereo_ros.engine")
    with pytest.raises(NodeConfigError, match="cannot load the model: .*nope.pt"):
        DisparityNode(context=ros_context, parameter_overrides=[Parameter("checkpoint", value=str(tmp_path / "nope.pt"))])


def test_precision_parameter_reaches_the_engine(ros_context):
    torch = pytest.importorskip("torch")
    want = "bf16" if torch.ops.mkldnn._is_mkldnn_bf16_supported() else "fp32"
    node = DisparityNode(context=ros_context, parameter_overrides=[Parameter("precision", value=want)])
    try:
        assert node.engine.precision == want
        assert (want in node.engine.describe()) == (want == "bf16")  # describe() names a low precision
        assert f"precision {want}" in node.summary()  # the profile line names the one in use
    finally:
        node.destroy_node()


# --- synchronisation -------------------------------------------------------------------------------
def test_exact_sync_drops_strays_then_approximate_at_runtime(harness):
    h = harness(listen=("disparity",))
    left, right = textured_pair()
    h.publish(1 * SEC, left, right, right_stamp_ns=1 * SEC + 3_000_000)  # 3 ms apart: no exact match
    h.publish(2 * SEC, left, right)
    wait_for(lambda: h.count() == 1, 10, "the exact pair")
    assert h.received["disparity"][0].header.stamp.sec == 2
    stats = h.node.statistics()
    assert stats["sync_matched"] == 1 and stats["sync_dropped"] == 2
    assert h.node.set_parameters([Parameter("approximate_sync", value=True),
                                  Parameter("approximate_sync_tolerance_seconds", value=0.005)])[0].successful
    h.publish(3 * SEC, left, right, right_stamp_ns=3 * SEC + 3_000_000)  # within 5 ms
    wait_for(lambda: h.count() == 2, 10, "the approximate pair")
    h.publish(4 * SEC, left, right, right_stamp_ns=4 * SEC + 8_000_000)  # 8 ms: outside the tolerance
    h.publish(5 * SEC, left, right)
    wait_for(lambda: h.count() == 3, 10, "the next pair")
    assert [m.header.stamp.sec for m in h.received["disparity"]] == [2, 3, 5]


def test_lost_images_and_other_stamps_are_told_apart_in_the_log(harness):
    h = harness(listen=("disparity",), params={"warn_throttle_seconds": 0.0})
    logged: list[tuple[str, str]] = []
    h.node._warn = lambda kind, text, error=False: logged.append((kind, text))
    period = SEC // 30
    left, right = textured_pair()

    def send(side, stamp, img):  # paced: the node's best-effort queue (depth 5) must not overflow in a burst
        h.pub[side].publish(image_msg(encode_image(img, "rgb8"), make_header(stamp)))
        time.sleep(0.03)

    for i in range(12):  # every other right image is lost on the way
        send("left", 10 * SEC + i * period, left)
        if i % 2 == 0:
            send("right", 10 * SEC + i * period, right)
    wait_for(lambda: h.node.statistics()["sync_why_partner_missing"] >= 5, 10, "lost partners counted")
    missing = [t for k, t in logged if k == "partner_missing"]
    assert missing and "never arrived" in missing[-1] and "reliability:=reliable" in missing[-1]
    assert "fastdds_large_images.xml" in missing[-1] and not any(k == "stamp_mismatch" for k, _ in logged)
    for i in range(12):  # the right camera stamps 3 ms late: every partner arrives, with another stamp
        send("left", 20 * SEC + i * period, left)
        send("right", 20 * SEC + i * period + 3_000_000, right)
    wait_for(lambda: h.node.statistics()["sync_why_stamp_mismatch"] >= 10, 10, "stamp mismatches counted")
    mismatch = [t for k, t in logged if k == "stamp_mismatch"]
    assert mismatch and "approximate_sync:=true" in mismatch[-1] and "3.0 ms" in mismatch[-1]


def test_stamps_jumping_backwards_reset_sync(harness):
    h = harness(listen=("disparity",))
    for t in (10, 11):
        h.publish(t * SEC, *textured_pair())
        wait_for(lambda: h.count() == t - 9, 10, f"pair {t}")
    h.publish(1 * SEC, *textured_pair())  # the bag loops
    wait_for(lambda: h.count() == 3, 10, "a pair after the loop")
    assert h.received["disparity"][-1].header.stamp.sec == 1
    assert h.node.statistics()["sync_resets"] == 1


def test_a_looping_drive_keeps_its_calibration(harness):
    """camera_info and images both jump back at each loop: every frame keeps f, t and its depth."""
    h = harness(listen=("disparity", "depth"))
    stamps = [10, 11, 12, 1, 2, 3, 1, 2]  # two loops of a replayed bag
    for n, t in enumerate(stamps, 1):
        h.publish(t * SEC, *textured_pair())
        wait_for(lambda: h.count() == n and h.count("depth") == n, 10, f"frame {n} (stamp {t} s) with depth")
    for d in h.received["disparity"]:
        assert d.f == pytest.approx(F) and d.t == pytest.approx(B)
    stats = h.node.statistics()
    assert stats["sync_resets"] == 2 and stats.get("no_camera_info", 0) == 0


# --- latest wins ---------------------------------------------------------------------------------
def test_latest_wins_under_a_slow_model(harness):
    engine = FakeEngine(delay=0.15)
    h = harness(engine, listen=("disparity",))
    slot = h.node._slot
    put_number: dict[int, int] = {}  # marker -> the slot's put count when its pair became complete
    put = slot.put

    def counting_put(item):
        with slot._cond:  # the slot's lock is reentrant
            replaced = put(item)
            put_number[int(item.matched["left"].data[0])] = slot.put_count
        return replaced

    slot.put = counting_put
    get = slot.get
    behind: list[int] = []

    def counting_get(timeout=None):
        with slot._cond:  # taken and counted at one instant
            item = get(timeout=0) if slot.pending else None
            if item is not None:
                behind.append(slot.put_count - put_number[int(item.matched["left"].data[0])])
        if item is None:
            time.sleep(min(timeout or 0.01, 0.01))
        return item

    # When the worker takes a pair, how many newer complete pairs had the node taken in? A FIFO
    # would fall further behind with every frame; latest-wins always takes the newest (the node's
    # own counters, no clock).
    slot.get = counting_get
    n = 30
    for i in range(n):
        h.publish((100 + i) * SEC // 30, *textured_pair(marker=100 + i))  # markers 13, 14 mean failures
        time.sleep(1 / 30)
    wait_for(lambda: engine.calls and engine.calls[-1]["marker"] == 100 + n - 1 and h.count() == len(engine.calls),
             15, "the last frame of the burst")
    stamps = [m.header.stamp.sec * SEC + m.header.stamp.nanosec for m in h.received["disparity"]]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert len(engine.calls) < n  # older pending pairs were dropped...
    stats = h.node.statistics()
    assert stats["dropped_busy"] > 0 and stats["dropped_busy"] + len(engine.calls) == stats["pairs"]  # ...and counted
    assert behind and max(behind) == 0, behind


# --- robustness ----------------------------------------------------------------------------------
def test_every_bad_input_is_skipped_and_the_node_keeps_serving(harness):
    h = harness(listen=("disparity", "depth"))
    good = textured_pair()
    served = {"n": 0}

    def serve_next(t: int) -> None:
        h.publish(t * SEC, *good)
        served["n"] += 1
        wait_for(lambda: h.count() == served["n"], 10, f"a good pair after the bad input at {t - 1}")
        assert h.received["disparity"][-1].header.stamp.sec == t

    def refused(n: int) -> None:  # before the next pair: a pending pair is dropped when a newer one arrives
        wait_for(lambda: h.node.statistics().get("bad_input", 0) == n, 10, f"bad input {n} to be refused")

    serve_next(1)
    # 1. left/right size mismatch
    h.publish(2 * SEC, good[0], np.zeros((H, W + 8, 3), np.uint8))
    refused(1)
    serve_next(3)
    # 2. unsupported encoding (a float image is not a camera image)
    h.publish(4 * SEC, encode_image(np.zeros((H, W), np.float32), "32FC1"), good[1])
    refused(2)
    serve_next(5)
    # 3. garbage: data shorter than step * height says
    bad = encode_image(good[0], "rgb8")
    bad["data"] = bad["data"][:100]
    h.publish(6 * SEC, bad, good[1])
    refused(3)
    serve_next(7)
    # 4. the model raises on one frame
    h.publish(8 * SEC, *textured_pair(marker=13))
    # (before the next pair: a pair still pending when a newer one arrives is dropped, latest wins)
    wait_for(lambda: h.node.statistics().get("failed", 0) == 1, 10, "the failing frame to be processed")
    serve_next(9)
    # 5. NaN out of the model: published, every pixel invalid, depth all NaN
    h.publish(10 * SEC, *textured_pair(marker=14))
    wait_for(lambda: h.count() == served["n"] + 1, 10, "the NaN frame")
    served["n"] += 1
    nan_msg = h.received["disparity"][-1]
    assert np.all(_disp(nan_msg) < nan_msg.min_disparity) and nan_msg.valid_window.width == 0
    serve_next(11)
    # 6. camera_info wider than the images (not a scale of them): disparity only
    wide = StereoRig.synthetic(F, B, W + 10, H)
    h.publish(12 * SEC, *good, rig=wide)
    wait_for(lambda: h.count() == served["n"] + 1, 10, "disparity with unusable camera_info")
    served["n"] += 1
    assert h.received["disparity"][-1].f == 0.0
    serve_next(13)
    stats = h.node.statistics()
    assert stats["bad_input"] == 3 and stats["failed"] == 1
    assert h.received["depth"][-1].header.stamp.sec == 13


def test_frames_over_max_pixels_are_skipped_not_run(harness):
    engine = FakeEngine()
    h = harness(engine, listen=("disparity",), params={"max_pixels": H * W - 1})
    h.publish(1 * SEC, *textured_pair())
    wait_for(lambda: h.node.statistics().get("bad_input", 0) == 1, 10, "the oversized frame skipped")
    assert engine.calls == [] and h.count() == 0
    assert h.node.set_parameters([Parameter("max_pixels", value=0)])[0].successful  # 0 = no limit
    h.publish(2 * SEC, *textured_pair())
    wait_for(lambda: h.count() == 1, 10, "the frame once the limit is lifted")


def test_missing_camera_info_still_publishes_disparity(harness):
    h = harness(listen=("disparity", "depth", "points2"))
    h.publish(1 * SEC, *textured_pair(), info=False)
    wait_for(lambda: h.count() == 1, 10, "disparity")
    d = h.received["disparity"][0]
    assert d.f == 0.0 and d.t == 0.0 and d.max_disparity > d.min_disparity
    time.sleep(0.2)
    assert h.count("depth") == 0 and h.count("points2") == 0
    assert h.node.statistics()["no_camera_info"] == 1
    # camera_info arrives: depth and points follow.
    h.publish(2 * SEC, *textured_pair())
    wait_for(lambda: h.count("depth") == 1 and h.count("points2") == 1, 10, "depth once camera_info arrives")


def test_binned_images_scale_the_camera_info(harness):
    h = harness(listen=("disparity",))
    full = StereoRig.synthetic(2 * F, B, 2 * W, 2 * H)
    h.publish(1 * SEC, *textured_pair(), rig=full)
    wait_for(lambda: h.count() == 1, 10, "disparity")
    assert h.received["disparity"][0].f == pytest.approx(F) and h.received["disparity"][0].t == pytest.approx(B)


# --- transports, remapping, diagnostics -------------------------------------------------------------
def test_compressed_input_on_remapped_base_topic(harness):
    h = harness(listen=("disparity",), params={"image_transport": "compressed"}, compressed=True,
                cli_args=["--ros-args", "-r", "left/image_rect:=/cam/left", "-r", "right/image_rect:=/cam/right"],
                topics={"left": "/cam/left/compressed", "right": "/cam/right/compressed"})
    assert h.node.input_topics["left_image"] == "/cam/left/compressed"
    h.publish(1 * SEC, *textured_pair())
    wait_for(lambda: h.count() == 1, 10, "disparity from compressed input")
    assert np.all(_disp(h.received["disparity"][0])[:, 6:] == D_TRUE)


def test_diagnostics_report_rates_latency_and_drops(harness):
    h = harness(listen=("disparity",), params={"diagnostics_period": 0.2})
    for t in range(1, 4):
        h.publish(t * SEC, *textured_pair())
    wait_for(lambda: h.count() == 3 or h.node.statistics()["pairs"] == 3, 10, "pairs")
    wait_for(lambda: any(s.values for d in h.diagnostics for s in d.status), 10, "diagnostics")
    keys = {kv.key for d in h.diagnostics for s in d.status for kv in s.values}
    assert {"output rate (Hz)", "latency mean (ms)", "dropped busy, latest wins (total)",
            "dropped unmatched (total)", "left image rate (Hz)"} <= keys
    assert h.node.summary().startswith("disparity_node ready: model fake engine")
    assert not any("matches fused" in k for k in keys)  # no fusion, no such line


def test_diagnostics_report_the_share_of_fused_classical_matches(harness):
    engine = FakeEngine()
    engine.fused_matchers, engine.fused_share = "StereoBM", 0.31  # what StereoEngine(fuse_bm=True) reports
    h = harness(engine, listen=("disparity",), params={"diagnostics_period": 0.2})
    h.publish(1 * SEC, *textured_pair())
    wait_for(lambda: any(s.values for d in h.diagnostics for s in d.status), 10, "diagnostics")
    values = {kv.key: kv.value for d in h.diagnostics for s in d.status for kv in s.values}
    assert values["StereoBM matches fused (share of the last frame's pixels)"] == "0.31"


# --- the real engine, with a checkpoint trained here ---------------------------------------------
SCENE = {"rig": {"width": 128, "height": 64, "f": 80.0, "baseline": 0.54}, "max_disparity": 24.0}


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """A "fast" checkpoint overfit (supervised, both views) on one small synthetic scene, and the scene.

    200 steps at 64x128 take ~6-12 s on one core; the node tests need a model that predicts, not a
    good model.
    """
    torch = pytest.importorskip("torch")
    pytest.importorskip("cot_stereo_ros.engine")
    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.models import build_model, save_checkpoint

    sample = render_pair(3, SCENE)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # robust when the 2 cores are shared (no thread oversubscription)
    try:
        torch.manual_seed(0)
        model = build_model("fast", max_disp=32)

        def t(img):
            return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255

        # The left pass and the flipped/swapped pass (the right view, used by the occlusion maps).
        left = torch.stack([t(sample.left), t(sample.right[:, ::-1])])
        right = torch.stack([t(sample.right), t(sample.left[:, ::-1])])
        disp = torch.from_numpy(np.stack([sample.disp_left, sample.disp_right[:, ::-1]]).copy())[:, None]
        valid = disp > 0
        valid[0, 0] &= torch.from_numpy(~sample.occ_left)
        opt = torch.optim.Adam(model.parameters(), 5e-4)
        model.train()
        # Supervising every stage keeps the final ReLU from dying early on.
        stages = "all_stages" in inspect.signature(model.forward).parameters
        for _ in range(200):
            outs = model(left, right, all_stages=True) if stages else [model(left, right)]
            loss = sum(torch.nn.functional.smooth_l1_loss(o[valid], disp[valid]) for o in outs)
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        path = save_checkpoint(tmp_path_factory.mktemp("ckpt") / "fast_scene.pt", model,
                               provenance={"note": "test_node: 200 supervised steps on one synthetic scene"})
    finally:
        torch.set_num_threads(threads)
    return path, sample


def _publish_sample(h: Harness, stamp: int, sample) -> None:
    h.publish(stamp, sample.left, sample.right, rig=sample.rig)


@pytest.mark.slow
def test_values_with_a_trained_model(harness, trained):
    from cot_stereo_ros.engine import StereoEngine

    path, s = trained
    engine = StereoEngine(checkpoint=path, backend="torch", device="cpu", occlusion="range")
    h = harness(engine, listen=("disparity", "occlusion", "depth", "points2"))
    _publish_sample(h, 7 * SEC, s)
    wait_for(lambda: all(h.received[n] for n in h.received), 30, "outputs from the trained model")
    d = h.received["disparity"][0]
    assert d.f == pytest.approx(s.rig.f) and d.t == pytest.approx(s.rig.baseline)
    assert d.max_disparity == pytest.approx(engine.max_disp) and d.min_disparity == 0.0
    img = _disp(d)
    valid = img >= d.min_disparity
    truth = (s.disp_left > 0) & ~s.occ_left
    err = np.abs(img - s.disp_left)[valid & truth]
    assert valid.mean() > 0.7 and np.median(err) < 0.5, (valid.mean(), np.median(err))
    z = decode_image(h.received["depth"][0], to_rgb8=False)
    near = valid & truth & (s.disp_left > 2)
    z_true = s.rig.f * s.rig.baseline / s.disp_left[near]
    rel = np.abs(z[near] - z_true) / z_true
    assert np.median(rel) < 0.1
    pc = h.received["points2"][0]
    cloud = np.frombuffer(bytes(pc.data), np.float32).reshape(s.left.shape[0], s.left.shape[1], 4)
    np.testing.assert_allclose(cloud[..., 2][valid], z[valid], rtol=1e-6)
    occ = decode_image(h.received["occlusion"][0], to_rgb8=False)
    assert occ.min() >= 0 and occ.max() <= 1
    assert occ[s.occ_left].mean() > occ[~s.occ_left].mean()


@pytest.mark.slow
def test_executable_answers_over_dds(ros_context, trained, tmp_path):
    """``disparity_node`` as a separate process (same ROS_DOMAIN_ID) serves a pair and exits on SIGINT."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    path, s = trained
    exe = Path(sys.executable).parent / "disparity_node"
    log = open(tmp_path / "node.log", "w+")
    from cot_stereo_ros.config import config_path

    # The shipped YAML must parse as a ROS params file; -p flags after it win.
    proc = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(config_path("disparity_node.yaml")),
                             "-p", f"checkpoint:={path}", "-p", "threads:=1"], stdout=log,
                            stderr=subprocess.STDOUT, env=dict(os.environ))
    probe = rclpy.create_node("exe_probe", context=ros_context)
    got: list[DisparityImage] = []
    probe.create_subscription(DisparityImage, "disparity", got.append, RELIABLE)
    pubs = {side: probe.create_publisher(Image, f"{side}/image_rect", RELIABLE) for side in ("left", "right")}
    infos = {side: probe.create_publisher(CameraInfo, f"{side}/camera_info", RELIABLE) for side in ("left", "right")}
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(probe)
    try:
        deadline = time.monotonic() + 90
        stamp = 5 * SEC
        li, ri = s.rig.camera_info_fields()

        # A frame whose camera_info is late (a loaded machine) is published with f = 0 by design;
        # wait for one that had it.
        def served() -> list[DisparityImage]:
            return [m for m in got if m.f > 0]

        while not served() and time.monotonic() < deadline and proc.poll() is None:
            stamp += 1
            hdr = make_header(stamp)
            infos["left"].publish(camera_info_msg(li, hdr))
            infos["right"].publish(camera_info_msg(ri, hdr))
            pubs["left"].publish(image_msg(encode_image(s.left, "rgb8"), hdr))
            pubs["right"].publish(image_msg(encode_image(s.right, "rgb8"), hdr))
            end = time.monotonic() + 0.5
            while not served() and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)

        def node_log() -> str:
            log.seek(0)
            return f"the disparity_node process's log:\n{log.read()}"

        assert served(), f"no disparity with camera_info in 90 s (exit code {proc.poll()}); {node_log()}"
        first = served()[0]
        assert first.f == pytest.approx(s.rig.f) and first.image.width == s.left.shape[1], (first.f, node_log())
        from cot_stereo_ros.engine import LR_BLEND

        # the shipped defaults (fill_inconsistent: true, lr_blend = the engine's validated value) reached the engine
        assert f"left-right fill (blend {LR_BLEND:g})" in node_log(), node_log()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0, f"exit code {proc.returncode} on SIGINT; {node_log()}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        executor.shutdown()
        probe.destroy_node()
        log.close()


def test_help_is_fast_and_imports_neither_torch_nor_rclpy():
    import subprocess
    import sys

    code = ("import sys\nfrom cot_stereo_ros.ros.node_main import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            "print('torch' in sys.modules, 'rclpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert "disparity" in out and out.strip().endswith("False False")


def test_executable_rejects_a_bad_parameter_with_one_line(ros_context):
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "disparity_node"
    res = subprocess.run([str(exe), "--ros-args", "-p", "backend:=tensorrt"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    assert "backend must be one of torch, onnxruntime" in res.stderr and "Traceback" not in res.stderr


def test_realtime_profile_measures_its_scale_on_the_first_frame(harness, trained):
    path, s = trained
    h = harness(own_engine=True, params={"checkpoint": str(path), "profile": "realtime"}, listen=("disparity",))
    from cot_stereo_ros.profiles import REALTIME_SCALES

    assert h.node.engine.fill_inconsistent is False and h.node.engine.occlusion == "none"
    assert h.node._scale_pending
    _publish_sample(h, 3 * SEC, s)
    wait_for(lambda: h.count() == 1, 60, "the first frame after the scale measurement")
    assert not h.node._scale_pending and h.node.engine.scale in REALTIME_SCALES
    d = h.received["disparity"][0]
    assert d.delta_d == pytest.approx(1.0 / 16.0 / h.node.engine.scale)  # the published metadata follows the scale
