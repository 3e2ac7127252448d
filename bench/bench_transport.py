"""Full-size stereo pairs across processes: how many images arrive, with and without the Fast DDS profile.

A publisher process plays the camera driver: rgb8 left/right images (default 1242x375) with
identical stamps at ``--hz`` for ``--seconds``; a subscriber process (the node's side) counts what
arrives per topic. Each configuration is one QoS (reliable / best effort, as SensorData) and one
DDS setting: the default transports, or ``config/fastdds_large_images.xml`` (shared memory for
same-host peers, large UDP buffers) via FASTRTPS_DEFAULT_PROFILES_FILE. Every configuration runs
on its own ROS domain. Transport only: no model runs (the node's own rate is bench_node.py's).

Usage: .venv/bin/python bench/bench_transport.py [--seconds 10] [--hz 30] [--size 1242x375] [--repeat 1]
Prints a markdown table (docs/BENCHMARKS.md, "Transport of full-size images").
"""
from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "config" / "fastdds_large_images.xml"


def _qos(reliable: bool):
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data

    return QoSProfile(depth=5, history=qos_profile_sensor_data.history,
                      reliability=QoSReliabilityPolicy.RELIABLE if reliable else QoSReliabilityPolicy.BEST_EFFORT)


def subscriber(reliable: bool, seconds: float) -> None:
    """Count left/right arrivals until no image came for 2 s after the first (or ``seconds`` + 10)."""
    import rclpy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("transport_sink")
    counts = {"left": 0, "right": 0}
    last = [time.monotonic()]
    for side in counts:
        def cb(msg, side=side):
            counts[side] += 1
            last[0] = time.monotonic()
        node.create_subscription(Image, f"{side}/image_rect", cb, _qos(reliable))
    print("ready", flush=True)
    start = time.monotonic()
    while time.monotonic() - start < seconds + 10:
        rclpy.spin_once(node, timeout_sec=0.05)
        if sum(counts.values()) and time.monotonic() - last[0] > 2.0:
            break
    print(json.dumps(counts), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def publisher(reliable: bool, seconds: float, hz: float, width: int, height: int) -> None:
    import numpy as np
    import rclpy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("transport_source")
    pubs = {s: node.create_publisher(Image, f"{s}/image_rect", _qos(reliable)) for s in ("left", "right")}
    deadline = time.monotonic() + 10
    while any(p.get_subscription_count() == 0 for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # let discovery settle on both sides
    data = np.random.default_rng(0).integers(0, 255, (height, width, 3), np.uint8).tobytes()
    sent = 0
    t0 = time.monotonic()
    n = int(seconds * hz)
    for i in range(n):
        stamp = node.get_clock().now().to_msg()
        for side, pub in pubs.items():
            msg = Image(height=height, width=width, encoding="rgb8", step=3 * width, data=data)
            msg.header.stamp, msg.header.frame_id = stamp, f"{side}_optical"
            pub.publish(msg)
        sent += 1
        time.sleep(max(0.0, t0 + (i + 1) / hz - time.monotonic()))
    print(json.dumps({"sent": sent, "s": time.monotonic() - t0}), flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()


def run_one(reliable: bool, profile: bool, args: argparse.Namespace) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 200)), RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if profile:
        env.update(FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE), RMW_FASTRTPS_USE_QOS_FROM_XML="0")
    common = [sys.executable, __file__, "--reliable" if reliable else "--best-effort", "--seconds", str(args.seconds)]
    sink = subprocess.Popen(common + ["--role", "sub"], env=env, stdout=subprocess.PIPE, text=True)
    assert sink.stdout.readline().strip() == "ready"
    src = subprocess.run(common + ["--role", "pub", "--hz", str(args.hz), "--size", args.size], env=env,
                         capture_output=True, text=True, timeout=args.seconds + 60)
    out, _ = sink.communicate(timeout=args.seconds + 30)
    got = json.loads(out.strip().splitlines()[-1])
    sent = json.loads(src.stdout.strip().splitlines()[-1])["sent"]
    return {"qos": "reliable" if reliable else "best effort", "profile": profile, "sent": sent, **got}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--role", choices=("run", "pub", "sub"), default="run")
    p.add_argument("--reliable", action="store_true")
    p.add_argument("--best-effort", action="store_true")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--hz", type=float, default=30.0)
    p.add_argument("--size", default="1242x375", help="WIDTHxHEIGHT of the rgb8 images")
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    if args.role == "sub":
        subscriber(args.reliable, args.seconds)
        return 0
    if args.role == "pub":
        publisher(args.reliable, args.seconds, args.hz, width, height)
        return 0
    print(f"{args.size} rgb8 pairs at {args.hz:g} Hz for {args.seconds:g} s, publisher and subscriber in two "
          f"processes on this host ({os.cpu_count()} CPUs)\n")
    print("| QoS | DDS transport | pairs sent | left arrived | right arrived | fewer side arrived / sent |")
    print("|---|---|---|---|---|---|")
    for _ in range(args.repeat):
        for reliable in (True, False):
            for profile in (False, True):
                r = run_one(reliable, profile, args)
                frac = min(r["left"], r["right"]) / max(r["sent"], 1)
                print(f"| {r['qos']} | {'fastdds_large_images.xml (SHM)' if profile else 'default (UDP + SHM)'} | "
                      f"{r['sent']} | {r['left']} | {r['right']} | {100 * frac:.0f} % |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
