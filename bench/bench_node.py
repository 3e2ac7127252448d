"""disparity_node end to end: latency (image in -> DisparityImage out) and maximum sustained rate.

Each engine runs inside the real node (sync, decode, inference, outputs, message building) in
this process; a separate process plays camera driver and consumer, as on a robot: it publishes
full-size rgb8 pairs + camera_info over DDS and subscribes to ``disparity``. OpenCV StereoSGBM
(what stereo_image_proc runs: 3-way, 128 disparities, block 5) is an engine measured in the same run.

- latency: one pair at a time (the node idle between pairs): publish -> DisparityImage received
  (both ends in the probe process, one clock);
- sustained rate: pairs published at ``--input-hz`` for a window of at least ``--seconds`` (and 3
  latencies); the output rate the node keeps up (latest wins: the rest are dropped and counted).

Usage: .venv/bin/python bench/bench_node.py [--backbones fast leastereo] [--backends torch onnxruntime]
       [--profiles accurate balanced realtime]
Prints a markdown table (pasted into docs/BENCHMARKS.md, "## Node"). Backbones use random weights
(speed does not depend on them) and the engine settings given here; each of ``--profiles`` is the
node as a user starts it (``-p profile:=NAME``: the shipped weights, the node's own engine, every
setting the profile implies; realtime measures its scale on the first pair).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2  # noqa: E402
import numpy as np  # noqa: E402


class SGBMEngine:
    """OpenCV StereoSGBM as a node engine (stereo_image_proc's matcher and its usual settings)."""

    model_name = "opencv-sgbm"
    max_disp = 128
    scale = 1.0

    def __init__(self) -> None:
        self.sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 3 * 25,
                                          P2=32 * 3 * 25, uniquenessRatio=10, speckleWindowSize=100,
                                          speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def describe(self) -> str:
        return "OpenCV StereoSGBM 3-way, 128 disparities, block 5"

    def infer(self, left: np.ndarray, right: np.ndarray, occlusion: bool = False) -> SimpleNamespace:
        gl, gr = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        d = self.sgbm.compute(gl, gr).astype(np.float32) / 16.0
        d[d < 0] = np.nan
        return SimpleNamespace(disparity=d, occlusion=None)


def _engines(args: argparse.Namespace, tmp: Path):
    """(label, backend, factory, profile) for SGBM, every backbone x backend asked for and every
    profile (factory None: the node builds its engine from ``profile``)."""
    yield "OpenCV SGBM (stereo_image_proc's matcher)", "-", SGBMEngine, None
    for profile in args.profiles:
        yield f"profile {profile} (shipped weights)", "node's choice", None, profile
    if not args.backbones:
        return
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.models import build_model, save_checkpoint
    for backbone in args.backbones:
        ckpt = tmp / f"{backbone}.pt"
        save_checkpoint(ckpt, build_model(backbone), provenance={"note": "bench: random weights (speed only)"})
        for backend in args.backends:
            yield backbone, backend, (lambda c=ckpt, b=backend: StereoEngine(
                checkpoint=c, backend=b, device="cpu", threads=args.threads or None, scale=args.scale,
                occlusion="none", precision=args.precision if b == "torch" else "auto")), None


def _sample(args: argparse.Namespace):
    from cot_stereo_ros.synthetic.scenes import render_pair
    return render_pair(0, {"rig": {"width": args.width, "height": args.height}})


# --- the probe process: camera driver + consumer ------------------------------------------------
def probe(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from stereo_msgs.msg import DisparityImage

    from cot_stereo_ros.codec import encode_image
    from cot_stereo_ros.ros.messages import camera_info_msg, image_msg, make_header

    sample = _sample(args)
    rclpy.init()
    node = rclpy.create_node("bench_probe")
    qos = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
    pubs = {s: node.create_publisher(Image, f"{s}/image_rect", qos) for s in ("left", "right")}
    info = {s: node.create_publisher(CameraInfo, f"{s}/camera_info", qos) for s in ("left", "right")}
    got: dict[int, float] = {}
    cond = threading.Condition()

    def on_disp(msg: DisparityImage) -> None:
        with cond:
            got[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = time.monotonic()
            cond.notify_all()
    sub = node.create_subscription(DisparityImage, "disparity", on_disp, qos)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (all(p.get_subscription_count() for p in [*pubs.values(), *info.values()])
                                               and node.count_publishers(sub.topic_name)):
        time.sleep(0.05)
    print(f"probe: discovery done ({time.monotonic() - deadline + 60:.1f} s)", file=sys.stderr, flush=True)
    time.sleep(1.0)  # let the node see our subscription too (lazy outputs)
    li, ri = sample.rig.camera_info_fields()
    fl, fr = encode_image(sample.left, "rgb8"), encode_image(sample.right, "rgb8")

    def publish(stamp: int) -> None:
        h = make_header(stamp, "left_optical")
        info["left"].publish(camera_info_msg(li, h))
        info["right"].publish(camera_info_msg(ri, h))
        pubs["left"].publish(image_msg(fl, h))
        pubs["right"].publish(image_msg(fr, h))

    stamp = 1_000_000_000
    lat = []
    t_lat = time.monotonic()
    for i in range(args.warmup + args.frames):
        if i > args.warmup and time.monotonic() - t_lat > args.latency_budget:
            break  # slow engines: fewer samples (at least one)
        stamp += 1_000_000
        t0 = time.monotonic()
        publish(stamp)
        with cond:
            ok = cond.wait_for(lambda: stamp in got, timeout=900)
        if ok and i >= args.warmup:
            lat.append(got[stamp] - t0)
        time.sleep(0.05)
    window = max(args.seconds, 3.0 * (statistics.median(lat) if lat else 0.0))
    first = stamp + 1
    t_start = time.monotonic()
    k = 0
    while time.monotonic() - t_start < window:
        stamp += 1_000_000
        publish(stamp)
        k += 1
        time.sleep(max(0.0, t_start + k / args.input_hz - time.monotonic()))
    t_end = time.monotonic()
    with cond:
        cond.wait_for(lambda: stamp in got, timeout=max(60.0, 3 * window))
        outs = [t for s, t in got.items() if s >= first and t <= t_end]
    print(json.dumps({"latency_ms": [x * 1e3 for x in lat], "rate_hz": len(outs) / (t_end - t_start),
                      "input_hz": k / (t_end - t_start), "window_s": t_end - t_start}), flush=True)
    os._exit(0)  # skip DDS teardown races at interpreter exit: the result is out


# --- the node side ----------------------------------------------------------------------------------
def _measure(engine, args: argparse.Namespace, profile: str | None = None) -> dict:
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode, node_executor

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    overrides = [Parameter("warn_throttle_seconds", value=60.0)]
    if profile is not None:
        overrides.append(Parameter("profile", value=profile))
        overrides += [Parameter(name, value=value) for name, value in args.node_param]
    if args.reliable:  # best effort loses fragments of large images over UDP (Fast DDS, no shared memory)
        overrides += [Parameter(f"qos_overrides./{s}/image_rect.subscription.reliability", value="reliable")
                      for s in ("left", "right")]
    node = DisparityNode(engine=engine, context=ctx, parameter_overrides=overrides)
    ex = node_executor(ctx) if args.executor == "node" else MultiThreadedExecutor(num_threads=2, context=ctx)
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    cmd = [sys.executable, __file__, "--probe", "--frames", str(args.frames), "--warmup", str(args.warmup),
           "--seconds", str(args.seconds), "--input-hz", str(args.input_hz), "--latency-budget",
           str(args.latency_budget), "--width", str(args.width), "--height", str(args.height)]
    res = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None, text=True, env=dict(os.environ),
                         timeout=args.probe_timeout)
    timings = node.recent_timings()
    stats = node.statistics()
    ex.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"probe failed (exit {res.returncode}, no result)")
    out = json.loads(lines[-1])
    n = len(out["latency_ms"])
    out["infer_ms"] = [t[1] * 1e3 for t in timings[args.warmup:args.warmup + n]]
    out["dropped_busy"] = stats["dropped_busy"]
    out["no_camera_info"] = stats.get("no_camera_info", 0)
    return out


def _node_param(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of ``--node-param`` (a ROS parameter name, dots and all; the value as ``--set`` reads it)."""
    from cot_stereo_ros.config import parse_value

    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name, parse_value(value)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbones", nargs="*", default=["fast", "leastereo"])
    ap.add_argument("--backends", nargs="+", default=["torch", "onnxruntime"])
    ap.add_argument("--profiles", nargs="*", default=[], help="also the node as started with -p profile:=NAME")
    ap.add_argument("--frames", type=int, default=5, help="latency samples per engine (at most)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=10.0, help="sustained-rate window (at least 3 latencies)")
    ap.add_argument("--latency-budget", type=float, default=60.0, help="stop taking latency samples after this")
    ap.add_argument("--input-hz", type=float, default=30.0)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                    help="StereoEngine precision of the torch engines (bf16: CPUs with AVX512-BF16/AMX)")
    ap.add_argument("--omp-wait-policy", default="PASSIVE", choices=["PASSIVE", "ACTIVE", "default"],
                    help="idle OpenMP threads sleep (PASSIVE, the default here: the probe process publishing "
                         "at 30 Hz shares the cores, and spinning threads steal them), spin (ACTIVE), or "
                         "spin briefly then sleep (default: the variable unset, what a user gets)")
    ap.add_argument("--width", type=int, default=1242)
    ap.add_argument("--height", type=int, default=375)
    ap.add_argument("--probe-timeout", type=float, default=3600.0)
    ap.add_argument("--reliable", action="store_true", help="reliable image subscriptions (qos_overrides)")
    ap.add_argument("--dds-profile", default="shipped",
                    help="FASTRTPS_DEFAULT_PROFILES_FILE of both processes: 'shipped' (config/fastdds_large_images.xml, "
                         "shared memory: what the README tells users), 'none' (Fast DDS defaults, UDP) or a path")
    ap.add_argument("--executor", default="node", choices=["node", "multi"],
                    help="what spins the node: 'node', the executor disparity_node spins (ros.node.node_executor, "
                         "single-threaded); 'multi', rclpy's MultiThreadedExecutor with 2 threads (for comparison)")
    ap.add_argument("--node-param", action="append", default=[], type=_node_param, metavar="NAME=VALUE",
                    help="a parameter of the profiles' nodes (repeatable; the value read as YAML), e.g. precision=fp32")
    ap.add_argument("--probe", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        return probe(args)
    if args.omp_wait_policy == "default":  # read when torch loads its OpenMP runtime, i.e. later
        os.environ.pop("OMP_WAIT_POLICY", None)
    else:
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(150, 230)))
    if args.dds_profile == "shipped":
        from cot_stereo_ros.config import config_path

        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(config_path("fastdds_large_images.xml"))
    elif args.dds_profile != "none":
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(Path(args.dds_profile).resolve())
    load0 = os.getloadavg()[0]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, backend, factory, profile in _engines(args, Path(tmp)):
            try:
                r = _measure(factory() if factory else None, args, profile)
            except Exception as exc:  # report and go on with the others
                print(f"{label} {backend}: failed: {exc}", file=sys.stderr, flush=True)
                rows.append((label, backend, None))
                continue
            rows.append((label, backend, r))
            print(f"{label:45s} {backend:12s} latency median {statistics.median(r['latency_ms']):8.1f} ms  "
                  f"sustained {r['rate_hz']:6.2f} Hz (input {r['input_hz']:.1f} Hz over {r['window_s']:.0f} s, "
                  f"dropped {r['dropped_busy']}, frames without camera_info {r['no_camera_info']})",
                  file=sys.stderr, flush=True)
    print(f"\n{args.width}x{args.height} rgb8 pairs, {platform.machine()}, {os.cpu_count()} CPUs, scale {args.scale:g}, "
          f"up to {args.frames} latency samples, sustained window >= {args.seconds:g} s at {args.input_hz:g} Hz "
          f"input; precision {args.precision}; DDS profile {args.dds_profile}; executor {args.executor}; "
          f"profiles' node parameters {dict(args.node_param) or 'none'}; "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; "
          f"load average {load0:.1f} at start, "
          f"{os.getloadavg()[0]:.1f} at end\n")
    print("| engine | backend | latency median (ms) | latency max (ms) | of which inference (ms) | samples | "
          "sustained rate (Hz) |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for label, backend, r in rows:
        if r is None:
            print(f"| {label} | {backend} | failed | | | | |")
            continue
        inf = f"{statistics.median(r['infer_ms']):.0f}" if r["infer_ms"] else "n/a"
        print(f"| {label} | {backend} | {statistics.median(r['latency_ms']):.0f} | {max(r['latency_ms']):.0f} | "
              f"{inf} | {len(r['latency_ms'])} | {r['rate_hz']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
