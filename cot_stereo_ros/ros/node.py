"""``disparity_node``: learned stereo disparity, occlusion, REP-118 depth and point clouds.

A drop-in for stereo_image_proc's disparity node (same topics, same sync parameter names) that
fixes what users trip over with it and with DNN wrappers:

- inputs ``left/image_rect``, ``right/image_rect`` (Image, or CompressedImage on
  ``<topic>/compressed`` with ``image_transport:=compressed``, named after the remapped base topic
  as image_transport does), ``left/camera_info``, ``right/camera_info``: each remappable on its own;
  camera_info is cached, not part of the sync, so a missing one never stalls the images;
- SensorData QoS subscriptions, reliable publishers, all overridable with ``qos_overrides.*``;
- our own synchroniser (:mod:`cot_stereo_ros.sync`): subscription callbacks only match
  stamps and hand the newest pair to **one inference worker thread** (latest wins: an older
  pending pair is dropped and counted), so callbacks never block on the model and latency does
  not grow under load;
- outputs ``disparity`` (stereo_msgs/DisparityImage), ``occlusion``, ``depth``, ``points2``,
  ``disparity_image`` (see :mod:`cot_stereo_ros.outputs` for the conventions); with ``lazy`` only
  outputs with subscribers are computed (no occlusion pass when nobody listens to it);
- diagnostics on ``/diagnostics`` (rates, latency, drops), throttled warnings; a bad frame (size
  mismatch, unsupported encoding, garbage, an exception in the model) is logged and skipped;
- online adaptation (``adapt.*``, off by default): :class:`cot_stereo_ros.adaptation.online.OnlineLearner`
  trains a copy of the served network on the frames it publishes, within ``adapt.max_share`` of the
  time, and hands checked weights to the engine between two frames.

The engine may be injected (``DisparityNode(engine=...)``, tests and benchmarks): any object with
``infer(left, right) -> obj`` with ``.disparity`` (HxW float32) and ``.occlusion`` (HxW or None),
and ``max_disp``; optional ``scale``, ``model_name``, ``describe()``, and ``infer(...,
occlusion=False)`` to skip the occlusion pass.
"""
from __future__ import annotations

import collections
import dataclasses
import inspect
import threading
import time
import traceback
from typing import Any, Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from cot_stereo_ros.codec import CodecError, decode_any
from cot_stereo_ros.config import load_yaml
from cot_stereo_ros.geometry import GeometryError, StereoRig
from cot_stereo_ros.outputs import OUTPUTS, OutputError, OutputOptions, compute_outputs
from cot_stereo_ros.profiles import Resolved, resolve_profile
from cot_stereo_ros.ros.messages import to_messages
from cot_stereo_ros.ros.parameters import (NODE_NAME, PARAMS, NodeConfigError, descriptor, shipped_defaults,
                                           validate_parameter)
from cot_stereo_ros.sync import LatestSlot, MatchedSet, StereoSynchronizer, stamp_to_ns

CAMERA_INFO_GRACE_S = 0.1  # how long the worker waits for the camera_info of a pair's stamp
FASTDDS_PROFILE = "fastdds_large_images.xml"  # shipped in config/: shared memory + large buffers


@dataclasses.dataclass(frozen=True)
class Settings:
    """The runtime parameters the worker reads (an immutable snapshot, swapped atomically)."""

    outputs: frozenset[str]
    lazy: bool
    options: OutputOptions
    throttle: float


@dataclasses.dataclass
class _Pending:
    matched: MatchedSet
    t_complete: float  # time.monotonic() when the pair became complete


class _Stats:
    """Counters and windows for diagnostics (all access under one lock)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count = collections.Counter()
        self.latency: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=200)
        self.last_snapshot: tuple[float, collections.Counter] = (time.monotonic(), collections.Counter())
        self.last_error = ""
        self.last_valid_fraction = float("nan")

    def add(self, key: str, n: int = 1) -> None:
        with self.lock:
            self.count[key] += n


class DisparityNode(Node):
    """The node; see the module docstring. ``engine`` injects an inference engine (tests, benches)."""

    def __init__(self, *, engine: Any | None = None, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        try:
            self._setup(engine)
        except BaseException:
            self.destroy_node()  # never leave a half-built node in the graph
            raise

    def _setup(self, engine: Any | None) -> None:
        self._stats = _Stats()
        self._slot: LatestSlot[_Pending] = LatestSlot()
        self._info: dict[str, collections.deque] = {s: collections.deque(maxlen=16) for s in ("left", "right")}
        self._info_lock = threading.Lock()
        self._rig_cache: tuple[Any, StereoRig | None] | None = None
        self._sync: StereoSynchronizer | None = None
        self._settings: Settings | None = None
        self._worker: threading.Thread | None = None
        self._last_warn: dict[str, float] = {}
        self._info_misses = 0  # consecutive pairs without a camera_info of the same stamp
        self._why_reported: dict[str, int] = {}  # unmatched-image reasons already warned about
        self._learner: Any = None
        self._processing = False  # the worker is inside a frame (the learner yields to it)

        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        for name, default in shipped_defaults().items():
            try:
                self.declare_parameter(name, default, descriptor(name, PARAMS[name], default))
            except Exception as exc:  # InvalidParameterValueException, type mismatch of an override
                raise NodeConfigError(f"parameter {name}: {exc}".splitlines()[0]) from None
        self._warn_unknown_overrides()
        self._profile = self._resolve_profile()
        self._scale_pending = self._profile.settings["scale"] == "auto" and engine is None
        p = self._param
        self._sync = StereoSynchronizer(("left", "right"), "approximate" if p("approximate_sync") else "exact",
                                        p("approximate_sync_tolerance_seconds"), p("queue_size"))
        self.engine = engine if engine is not None else self._build_engine()
        self._engine_takes_occlusion = _accepts_kwarg(self.engine.infer, "occlusion")
        self._settings = self._read_settings()
        if p("adapt.enabled"):
            try:
                self._set_adaptation(True)
            except ValueError as exc:
                raise NodeConfigError(f"adapt.enabled: {exc}") from None

        # --- topics ------------------------------------------------------------------------
        qos_override = QoSOverridingOptions.with_default_policies()
        self._compressed = p("image_transport") == "compressed"
        img_type = CompressedImage if self._compressed else Image
        self._subs = []
        self.input_topics: dict[str, str] = {}
        for side in ("left", "right"):
            topic = f"{side}/image_rect"
            if self._compressed:  # image_transport: <remapped base topic>/compressed
                topic = self.resolve_topic_name(topic) + "/compressed"
            # A fresh profile per entity: rclpy writes qos_overrides into the profile object it is given.
            self._subs.append(self.create_subscription(img_type, topic, self._image_cb(side), _sensor_qos(),
                                                       qos_overriding_options=qos_override))
            self._subs.append(self.create_subscription(CameraInfo, f"{side}/camera_info", self._info_cb(side),
                                                       _sensor_qos(), qos_overriding_options=qos_override))
            self.input_topics[f"{side}_image"] = self._subs[-2].topic_name
            self.input_topics[f"{side}_camera_info"] = self._subs[-1].topic_name
        types = {"disparity": DisparityImage, "occlusion": Image, "depth": Image, "points2": PointCloud2,
                 "disparity_image": Image}
        self.publishers_by_output = {
            name: self.create_publisher(types[name], name, _output_qos(), qos_overriding_options=qos_override)
            for name in OUTPUTS}
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_timer = self.create_timer(p("diagnostics_period"), self._publish_diagnostics)

        self._worker = threading.Thread(target=self._worker_loop, name="disparity_inference", daemon=True)
        self._worker.start()
        self.get_logger().info(self.summary())

    # --- parameters ----------------------------------------------------------------------------
    def unknown_overrides(self) -> list[str]:
        """Start-up overrides (``-p name:=value``, a params file) that name no parameter of this node."""
        known = set(PARAMS) | {"use_sim_time", "start_type_description_service"}
        return sorted(n for n in self._parameter_overrides if n not in known and not n.startswith("qos_overrides."))

    def _warn_unknown_overrides(self) -> None:
        unknown = self.unknown_overrides()
        if unknown:
            self.get_logger().warning(f"ignoring unknown parameter(s) {', '.join(unknown)}: disparity_node has no such "
                                      "parameter (typo? `ros2 param list /disparity_node` shows them all)")

    def _resolve_profile(self) -> Resolved:
        """``profile`` with the start-up overrides of the settings it sets (profiles.KEYS) on top."""
        p = self._param
        names = {"scale": "scale", "precision": "precision", "fill_inconsistent": "fill_inconsistent",
                 "occlusion": "occlusion.method", "fuse_sgbm": "fuse_sgbm", "fuse_bm": "fuse_bm",
                 "fuse_sgbm_config": "fuse_sgbm_config"}
        explicit = {k: p(n) for k, n in names.items() if n in self._parameter_overrides}
        return resolve_profile(p("profile"), explicit, device=p("device"))

    def _param(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _validate_parameters(self, params: list) -> SetParametersResult:
        for prm in params:
            reason = validate_parameter(prm.name, prm.value)
            if reason is None and prm.name == "adapt.enabled" and prm.value and self._sync is not None:
                reason = self._adaptation_unavailable()
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    # --- online adaptation -----------------------------------------------------------------------
    def _adaptation_unavailable(self) -> str | None:
        """Why this node's engine cannot adapt online, or None."""
        from cot_stereo_ros.adaptation.online import unavailable_reason

        reason = unavailable_reason(self.engine)
        return None if reason is None else f"adapt.enabled: {reason}"

    def _online_settings(self) -> Any:
        from cot_stereo_ros.adaptation.online import OnlineSettings

        p = self._param
        return OnlineSettings(max_share=p("adapt.max_share"), lr=p("adapt.lr"), save_path=p("adapt.save_path"),
                              save_every_s=p("adapt.save_every_s"))

    def _set_adaptation(self, on: bool) -> None:
        """Start (creating the learner on first use) or stop online adaptation."""
        if on and self._learner is None:  # OnlineError (a ValueError) names an engine that cannot learn
            from cot_stereo_ros.adaptation.online import OnlineLearner

            def log(level: str, text: str) -> None:
                (self.get_logger().info if level == "info" else self.get_logger().warning)(text)

            path = self._param("adapt.config")
            self._learner = OnlineLearner(self.engine, self._online_settings(), load_yaml(path) if path else None,
                                          busy=lambda: self._slot.pending or self._processing, log=log)
            self._learner.start()
        if self._learner is not None:
            self._learner.set_enabled(on)

    @property
    def learner(self) -> Any:
        """The online learner, or None until adaptation was first enabled."""
        return self._learner

    def _reset_adaptation(self) -> None:
        if self._learner is not None:
            self._learner.reset()

        def flip_back() -> None:
            self.destroy_timer(timer)
            self.set_parameters([Parameter("adapt.reset", value=False)])

        timer = self.create_timer(0.01, flip_back)

    def _apply_parameters(self, params: list) -> None:
        if self._sync is None:  # still declaring
            return
        names = {prm.name for prm in params}
        if "adapt.enabled" in names:
            try:
                self._set_adaptation(self._param("adapt.enabled"))
            except ValueError as exc:  # a bad adapt.config file: the node keeps serving without adaptation
                self.get_logger().error(f"online adaptation not started: {str(exc).splitlines()[0]}")
        if names & {"adapt.max_share", "adapt.lr", "adapt.save_every_s"} and self._learner is not None:
            self._learner.update(self._online_settings())
        if "adapt.reset" in names and self._param("adapt.reset"):
            self._reset_adaptation()
        if names & {"approximate_sync", "approximate_sync_tolerance_seconds", "queue_size"}:
            p = self._param
            self._sync.configure("approximate" if p("approximate_sync") else "exact",
                                 p("approximate_sync_tolerance_seconds"), p("queue_size"))
        self._settings = self._read_settings()

    def _read_settings(self) -> Settings:
        p = self._param
        options = OutputOptions.for_engine(
            self.engine,
            occlusion_format=p("occlusion.format"),
            occlusion_threshold=p("occlusion.threshold"),
            mask_occluded=p("occlusion.mask_disparity"),
            point_cloud_rgb=p("point_cloud.rgb"),
        )
        outputs = frozenset(n for n in OUTPUTS if p(f"outputs.{n}"))
        if self._profile.settings["occlusion"] == "none":
            outputs -= {"occlusion"}
        return Settings(outputs=outputs, lazy=p("lazy"), options=options, throttle=p("warn_throttle_seconds"))

    def _build_engine(self) -> Any:
        from cot_stereo_ros.engine import StereoEngine  # torch is imported only now

        p = self._param
        s = self._profile.settings
        options: dict = {}
        if s["fuse_sgbm_config"]:  # the user's file, or the profile's (balanced, realtime); checked even if unused
            from cot_stereo_ros.confident import fusion_file

            try:
                options = fusion_file(s["fuse_sgbm_config"])
            except (ValueError, OSError) as exc:
                raise NodeConfigError(f"fuse_sgbm_config {s['fuse_sgbm_config']}: {str(exc).splitlines()[0]}") from None
        try:
            return StereoEngine(checkpoint=p("checkpoint") or None, backend=p("backend"), device=p("device"),
                                threads=p("threads") or None, scale=1.0 if s["scale"] == "auto" else s["scale"],
                                occlusion=s["occlusion"], onnx_path=p("onnx_path") or None,
                                fill_inconsistent=s["fill_inconsistent"], lr_blend=p("lr_blend"),
                                precision=s["precision"], fuse_sgbm=s["fuse_sgbm"], fuse_bm=s["fuse_bm"],
                                fusion=options.get("fusion") if s["fuse_sgbm"] else None,
                                sgbm_select=options.get("sgbm_select") if s["fuse_sgbm"] else None,
                                planes=options.get("planes") if s["fuse_sgbm"] else None)
        except (ValueError, RuntimeError, ImportError, OSError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise NodeConfigError(f"cannot load the model: {first}") from None

    def summary(self) -> str:
        """The start-up summary: model, device, topics, sync."""
        describe = getattr(self.engine, "describe", None)
        model = describe() if callable(describe) else type(self.engine).__name__
        sync = self._sync
        sync_txt = f"{sync.mode}" + (f" (tolerance {sync.tolerance:g} s)" if sync.mode == "approximate" else "")
        outs = ", ".join(self.publishers_by_output[n].topic_name for n in OUTPUTS if n in self._settings.outputs)
        return (f"disparity_node ready: model {model}; {self._profile.summary()}; "
                f"disparity range {self._settings.options.disparity_range:g} px; "
                f"inputs {self.input_topics['left_image']}, {self.input_topics['right_image']} "
                f"({'CompressedImage' if self._compressed else 'Image'}), {self.input_topics['left_camera_info']}, "
                f"{self.input_topics['right_camera_info']}; sync {sync_txt}, queue {sync.queue_size}; "
                f"outputs {outs}{' (lazy)' if self._settings.lazy else ''}; diagnostics /diagnostics; online adaptation "
                + (f"on (at most {self._param('adapt.max_share'):g} of the time)" if self._learner is not None
                   and self._learner.enabled else "off"))

    # --- callbacks (executor thread: never touch the model here) -------------------------------
    def _image_cb(self, side: str) -> Callable[[Any], None]:
        def cb(msg: Any) -> None:
            resets = self._sync.stats.resets
            done = self._sync.add(side, stamp_to_ns(msg.header.stamp), msg)
            if self._sync.stats.resets != resets:
                # camera_info keeps its cache: its own callback drops stamps that went backwards, and
                # the new loop's info has usually arrived already (clearing it lost the calibration)
                self._rig_cache = None
                self._warn("stamp_jump", f"{side} image stamp jumped backwards (bag loop?): synchroniser reset")
            for matched in done:
                if self._slot.put(_Pending(matched, time.monotonic())):
                    pass  # the older pending pair was dropped (counted in the slot)
            self._explain_unmatched()
        return cb

    def _explain_unmatched(self) -> None:
        """A throttled warning when images were given up unmatched, saying why and what to do."""
        stats = self._sync.stats
        why = dict(stats.why)
        new = {k: why.get(k, 0) - self._why_reported.get(k, 0) for k in why}
        if not any(v > 0 for v in new.values()):
            return
        self._why_reported = why
        received = f"received so far: left {stats.received['left']}, right {stats.received['right']}"
        if new.get("partner_missing", 0) > 0:
            fewer = min(("left", "right"), key=lambda s: stats.received[s])
            self._warn("partner_missing", f"{why['partner_missing']} images were dropped because their "
                       f"{'right' if fewer == 'right' else 'left'}-side partner never arrived ({received}): "
                       "the images were lost before reaching this node, typically large images in transport. "
                       f"Fix: reliable QoS (-p qos_overrides.{self.input_topics[fewer + '_image']}.subscription."
                       "reliability:=reliable, and the same for the other image), the shared-memory Fast DDS profile "
                       f"(export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/cot_stereo_ros/config/{FASTDDS_PROFILE}), "
                       "or larger socket buffers (sysctl net.core.rmem_max)")
        if new.get("stamp_mismatch", 0) > 0:
            ms = stats.worst_offset_ns / 1e6
            self._warn("stamp_mismatch", f"{why['stamp_mismatch']} images were dropped because their partner has "
                       f"another stamp (up to {ms:.1f} ms apart; {received}): the cameras are not stamped together. "
                       f"Fix: -p approximate_sync:=true -p approximate_sync_tolerance_seconds:={max(ms * 1.5, 1) / 1e3:.3f}")
        if new.get("partner_late", 0) > 0:
            self._warn("partner_late", f"{why['partner_late']} images arrived after their partner had been given up "
                       f"({received}): one input lags the other. Fix: a larger queue_size "
                       f"(now {self._sync.queue_size})")

    def _info_cb(self, side: str) -> Callable[[CameraInfo], None]:
        def cb(msg: CameraInfo) -> None:
            stamp = stamp_to_ns(msg.header.stamp)
            with self._info_lock:
                q = self._info[side]
                if q and stamp < q[-1][0]:
                    q.clear()
                q.append((stamp, msg))
            self._stats.add(f"{side}_camera_info")
        return cb

    # --- the worker thread -----------------------------------------------------------------------
    def _worker_loop(self) -> None:
        while not self._slot.closed:
            item = self._slot.get(timeout=0.2)
            if item is None:
                continue
            self._processing = True
            try:
                self._process(item)
            except Exception as exc:  # one bad frame must never stop the node
                with self._stats.lock:
                    self._stats.count["failed"] += 1
                    self._stats.last_error = f"{type(exc).__name__}: {exc}"
                try:
                    where = traceback.extract_tb(exc.__traceback__)[-1]
                    self._error("frame_failed", f"frame at {item.matched.stamp_ns / 1e9:.3f} s skipped: "
                                f"{type(exc).__name__}: {exc} ({where.filename}:{where.lineno})")
                except Exception:  # logging itself failed (shutdown): never kill the worker
                    pass
            finally:
                self._processing = False

    def _wanted(self, settings: Settings) -> set[str]:
        if not settings.lazy:
            return set(settings.outputs)
        return {n for n in settings.outputs if self.publishers_by_output[n].get_subscription_count() > 0}

    def _process(self, item: _Pending) -> None:
        settings = self._settings
        wanted = self._wanted(settings)
        if not wanted:
            self._stats.add("idle")
            return
        left_msg, right_msg = item.matched["left"], item.matched["right"]
        limit = self._param("max_pixels")
        for msg in (left_msg, right_msg):  # raw images say their size before decoding; compressed ones below
            w, h = int(getattr(msg, "width", 0) or 0), int(getattr(msg, "height", 0) or 0)
            if limit and w * h > limit:
                self._bad_input(f"image of {w}x{h} = {w * h / 1e6:.1f} MP exceeds max_pixels ({limit / 1e6:.1f} MP): "
                                "resize it upstream (image_proc resize) or raise -p max_pixels")
                return
        try:
            left, right = decode_any(left_msg), decode_any(right_msg)
        except CodecError as exc:
            self._bad_input(f"cannot use the image pair: {exc}")
            return
        if limit and left.shape[0] * left.shape[1] > limit:
            h, w = left.shape[:2]
            self._bad_input(f"image of {w}x{h} = {w * h / 1e6:.1f} MP exceeds max_pixels ({limit / 1e6:.1f} MP): "
                            "resize it upstream (image_proc resize) or raise -p max_pixels")
            return
        if left.shape != right.shape:
            self._bad_input(f"left image is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}")
            return
        rig = self._rig_for(item, left.shape[:2], settings)
        if rig is None:
            wanted -= {"depth", "points2"}
            if not wanted:
                self._stats.add("idle")
                return
        if self._scale_pending:  # profile realtime: the scale that meets SGBM's time on this frame size
            self._scale_pending = False
            scale, timing = self.engine.calibrate_scale(left, right)
            self._settings = self._read_settings()  # disparity range and delta_d follow the scale
            settings = self._settings
            self.get_logger().info(
                f"profile realtime: scale {scale:g} on {left.shape[1]}x{left.shape[0]} frames (one view "
                f"{1e3 * timing['network_s'][scale]:.0f} ms vs SGBM {1e3 * timing['sgbm_s']:.0f} ms, ratio "
                f"{timing['ratio'][scale]:.2f}: medians of alternating blocks on this CPU)" +
                ("; the classical matches' fusion switched off: with it even the smallest scale took longer "
                 "than SGBM" if timing.get("fusion_dropped") else ""))
        need_occ = "occlusion" in wanted or settings.options.mask_occluded
        t0 = time.monotonic()
        if self._engine_takes_occlusion:
            result = self.engine.infer(left, right, occlusion=need_occ)
        else:
            result = self.engine.infer(left, right)
        t_infer = time.monotonic() - t0
        disparity = np.asarray(result.disparity, dtype=np.float32)
        if disparity.ndim == 3 and disparity.shape[0] == 1:
            disparity = disparity[0]
        if disparity.shape != left.shape[:2]:
            raise OutputError(f"engine returned disparity {disparity.shape} for a {left.shape[:2]} image")
        occlusion = getattr(result, "occlusion", None) if need_occ else None
        if "occlusion" in wanted and occlusion is None:
            wanted.discard("occlusion")
        out = compute_outputs(disparity, rig, settings.options, left_rgb=left, occlusion=occlusion, want=wanted)
        for name, msg in to_messages(out, left_msg.header).items():
            self.publishers_by_output[name].publish(msg)
        now = time.monotonic()
        with self._stats.lock:
            self._stats.count["published"] += 1
            published = self._stats.count["published"]
            self._stats.latency.append((now, now - item.t_complete, t_infer))
            self._stats.last_valid_fraction = out.valid_fraction
        learner = self._learner
        if learner is not None and learner.enabled and published % self._param("adapt.every_n_frames") == 0:
            learner.offer(left, right)

    def _infos_for(self, matched: MatchedSet) -> list[Any]:
        with self._info_lock:
            infos = []
            for side in ("left", "right"):
                q = self._info[side]
                exact = [m for s, m in q if s == matched.stamps_ns[side]]
                infos.append((exact[-1], True) if exact else ((q[-1][1], False) if q else (None, False)))
        return infos

    def _rig_for(self, item: _Pending, shape: tuple[int, int], settings: Settings) -> StereoRig | None:
        # camera_info travels on its own topics and may land just after its image: give it a
        # moment (this is the worker thread, no callback waits), then fall back to the latest.
        found = self._infos_for(item.matched)
        # Wait only while camera_info has been arriving with its image's stamp: a driver that
        # stamps it differently (or publishes it rarely) must not add the grace to every frame.
        ever = all(info is not None for info, _ in found) or self._stats.count["published"] == 0
        wait = ever and self._info_misses < 3
        while wait and not all(exact for _, exact in found) and time.monotonic() - item.t_complete < CAMERA_INFO_GRACE_S:
            time.sleep(0.002)
            found = self._infos_for(item.matched)
        self._info_misses = 0 if all(exact for _, exact in found) else self._info_misses + 1
        infos = [info for info, _ in found]
        if infos[0] is None or infos[1] is None:
            missing = [self.input_topics[f"{s}_camera_info"] for s, i in zip(("left", "right"), infos) if i is None]
            self._warn("no_camera_info", f"no camera_info on {', '.join(missing)}: publishing disparity with "
                       "f = t = 0 and no depth or points2")
            self._stats.add("no_camera_info")
            return None
        key = (shape, *(tuple(getattr(i, f)) for i in infos for f in ("p", "k", "d", "r")),
               *((int(i.width), int(i.height)) for i in infos))
        cached = self._rig_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        rig: StereoRig | None = None
        try:
            rig = StereoRig.from_camera_info(infos[0], infos[1])
            h, w = shape
            if (rig.width, rig.height) != (w, h):
                sx, sy = w / rig.width, h / rig.height
                if abs(sx - sy) > 0.01 * max(sx, sy):
                    raise GeometryError(f"camera_info is {rig.width}x{rig.height} but the images are {w}x{h}")
                rig = rig.scaled(sx)  # binned / resized images: intrinsics scale with them
                if (rig.width, rig.height) != (w, h):
                    raise GeometryError(f"camera_info {rig.width}x{rig.height} does not scale to the {w}x{h} images")
        except GeometryError as exc:
            self._warn("bad_camera_info", f"camera_info unusable ({exc}): publishing disparity with f = t = 0 "
                       "and no depth or points2")
            rig = None
        self._rig_cache = (key, rig)
        return rig

    # --- reporting -------------------------------------------------------------------------------
    def _bad_input(self, text: str) -> None:
        self._stats.add("bad_input")
        self._warn("bad_input", text + " (frame skipped)")

    def _warn(self, kind: str, text: str, error: bool = False) -> None:
        """Log at most one message of each ``kind`` per ``warn_throttle_seconds``."""
        settings = self._settings
        throttle = settings.throttle if settings is not None else 5.0
        now = time.monotonic()
        with self._stats.lock:
            last = self._last_warn.get(kind)
            if last is not None and now - last < throttle:
                return
            self._last_warn[kind] = now
        # rclpy fixes one severity per call site, hence two calls.
        if error:
            self.get_logger().error(text)
        else:
            self.get_logger().warning(text)

    def _error(self, kind: str, text: str) -> None:
        self._warn(kind, text, error=True)

    def statistics(self) -> dict[str, Any]:
        """Counters since start-up (tests, diagnostics)."""
        with self._stats.lock:
            counts = dict(self._stats.count)
            lat = [x[1] for x in self._stats.latency]
        counts.update({f"sync_{k}": v for k, v in self._sync.stats.as_dict().items()})
        counts["dropped_busy"] = self._slot.dropped
        counts["pairs"] = self._slot.put_count
        counts["latency_max_s"] = max(lat) if lat else float("nan")
        return counts

    def recent_timings(self) -> list[tuple[float, float]]:
        """(latency s: pair complete -> published, inference s) of the last published frames."""
        with self._stats.lock:
            return [(lat, inf) for _, lat, inf in self._stats.latency]

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        sync = self._sync.stats
        with self._stats.lock:
            t_prev, prev = self._stats.last_snapshot
            cur = collections.Counter(self._stats.count)
            cur.update({"left": sync.received["left"], "right": sync.received["right"], "pairs": self._slot.put_count,
                        "dropped_sync": sync.dropped, "dropped_busy": self._slot.dropped, "resets": sync.resets,
                        **{f"why_{k}": v for k, v in sync.why.items()}})
            self._stats.last_snapshot = (now, cur)
            window = [x for x in self._stats.latency if x[0] > t_prev]
            last_error = self._stats.last_error
        dt = max(now - t_prev, 1e-6)
        delta = {k: cur[k] - prev.get(k, 0) for k in cur}
        lat = [x[1] * 1e3 for x in window]
        inf = [x[2] * 1e3 for x in window]
        values = {
            "left image rate (Hz)": f"{delta.get('left', 0) / dt:.2f}",
            "right image rate (Hz)": f"{delta.get('right', 0) / dt:.2f}",
            "pair rate (Hz)": f"{delta.get('pairs', 0) / dt:.2f}",
            "output rate (Hz)": f"{delta.get('published', 0) / dt:.2f}",
            "latency mean (ms)": f"{np.mean(lat):.1f}" if lat else "n/a",
            "latency max (ms)": f"{np.max(lat):.1f}" if lat else "n/a",
            "inference mean (ms)": f"{np.mean(inf):.1f}" if inf else "n/a",
            "left images received (total)": str(cur["left"]),
            "right images received (total)": str(cur["right"]),
            "dropped unmatched (total)": str(cur["dropped_sync"]),
            "unmatched: partner never arrived (total)": str(cur["why_partner_missing"]),
            "unmatched: partner with another stamp (total)": str(cur["why_stamp_mismatch"]),
            "unmatched: partner arrived too late (total)": str(cur["why_partner_late"]),
            "dropped busy, latest wins (total)": str(cur["dropped_busy"]),
            "bad inputs (total)": str(cur["bad_input"]),
            "failed frames (total)": str(cur["failed"]),
            "sync resets (total)": str(cur["resets"]),
            "frames without camera_info (total)": str(cur["no_camera_info"]),
            "model": str(getattr(self.engine, "model_name", type(self.engine).__name__)),
        }
        matchers = getattr(self.engine, "fused_matchers", "")
        if matchers:
            share = getattr(self.engine, "fused_share", None)
            values[f"{matchers} matches fused (share of the last frame's pixels)"] = (
                f"{share:.2f}" if share is not None else "n/a")
        learner = self._learner
        if learner is not None:
            st = learner.status()
            values.update({
                "adaptation": st["state"],
                "adaptation steps (total)": str(st["steps"]),
                "adaptation share of compute": f"{st['share']:.2f}",
                "adaptation last loss": f"{st['last_loss']:.4f}",
                "adaptation last check": st["last_check"],
                "weights version in use": str(st["version"]),
                "adaptation pairs (train / held out)": f"{st['train_pairs']} / {st['held_out_pairs']}",
            })
        else:
            values["adaptation"] = "off"
        level, message = DiagnosticStatus.OK, "ok"
        if delta.get("failed", 0):
            level, message = DiagnosticStatus.ERROR, f"frames failing: {last_error}"
        elif delta.get("bad_input", 0) or delta.get("no_camera_info", 0):
            level, message = DiagnosticStatus.WARN, "bad inputs or missing camera_info"
        elif delta.get("why_partner_missing", 0):
            level, message = DiagnosticStatus.WARN, ("images lost before reaching the node (one side's partner never "
                                                     "arrived): use reliable QoS or the shared-memory DDS profile")
        elif delta.get("why_stamp_mismatch", 0):
            level, message = DiagnosticStatus.WARN, "left/right stamps differ: use approximate_sync"
        elif delta.get("dropped_sync", 0):
            level, message = DiagnosticStatus.WARN, "unmatched left/right images (one input lags: raise queue_size)"
        elif delta.get("left", 0) == 0 and delta.get("right", 0) == 0:
            level, message = DiagnosticStatus.WARN, "no input images"
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: stereo disparity", message=message,
                                  hardware_id=str(getattr(self.engine, "model_name", "")),
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    # --- shutdown --------------------------------------------------------------------------------
    def stop_worker(self, timeout: float = 5.0) -> None:
        """Stop the inference thread (waits for a frame in progress up to ``timeout`` s)."""
        if not hasattr(self, "_slot"):
            return
        self._slot.close()
        worker = getattr(self, "_worker", None)
        if worker is not None and worker.is_alive() and worker is not threading.current_thread():
            worker.join(timeout)

    def stop_learner(self) -> Any:
        """Stop online adaptation and save its weights (adapt.save_path); returns the path or None."""
        learner, self._learner = getattr(self, "_learner", None), None
        if learner is None:
            return None
        try:
            return learner.stop()
        except Exception as exc:  # shutdown must go on: say what was not saved
            self.get_logger().error(f"online adaptation: the adapted weights were not saved: {exc}")
            return None

    def destroy_node(self) -> None:
        self.stop_worker()
        self.stop_learner()
        super().destroy_node()


def node_executor(context: Any | None = None) -> SingleThreadedExecutor:
    """The executor ``disparity_node`` spins (and everything that hosts the node in a process: the
    replay, the benchmarks, the tests). Single-threaded: the callbacks only match stamps and cache
    camera_info, and inference runs on the node's worker thread. rclpy's MultiThreadedExecutor is
    avoided on purpose: with it, full-size images reach the callbacks hundreds of milliseconds late
    (rclpy 7.1, a known problem of that executor, ros2/rclpy#1452; docs/BENCHMARKS.md, "Node")."""
    return SingleThreadedExecutor(context=context)


def _sensor_qos() -> QoSProfile:
    """SensorData QoS (best effort, keep last 5), a new object each call."""
    return QoSProfile(history=qos_profile_sensor_data.history, depth=qos_profile_sensor_data.depth,
                      reliability=qos_profile_sensor_data.reliability, durability=qos_profile_sensor_data.durability)


def _output_qos() -> QoSProfile:
    """Reliable, volatile, keep last 5 (system-default-like), a new object each call."""
    return QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE, durability=QoSDurabilityPolicy.VOLATILE,
                      history=QoSHistoryPolicy.KEEP_LAST)


def _accepts_kwarg(fn: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


__all__ = ["DisparityNode", "NodeConfigError", "Settings"]
