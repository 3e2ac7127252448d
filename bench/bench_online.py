"""Online adaptation on the real drive: the node with ``adapt.enabled`` on vs off.

The drive (``DATA/kitti_raw_0001_drive``: KITTI raw, 58 pairs at 10 Hz) is split as
train_from_bag splits it: the last 10 % (6 pairs) are held out and never sent; the rest is played
by a camera process of its own **in a loop** at the drive's rate (both processes with the shipped
Fast DDS profile) to a ``disparity_node`` (its shipped defaults, own engine, every output computed)
in this process, for ``--minutes`` with adaptation on, then the same
with it off. Every ``--segment`` seconds the weights in use are copied; afterwards each copy is
scored on the held-out pairs (:mod:`cot_stereo_ros.adaptation.check`: mean ``|L - warp(R, d)|``,
fraction failing the left-right check). Reported per segment: output rate, inference latency
(median, 90th percentile), learner steps, share of compute, weights version. The final weights
of the adaptation run are also scored with ground truth on ``DATA/real_dev/kitti2012`` (D1 with
the node's defaults, bench_real's runner), against the starting weights and SGBM.

Usage: .venv/bin/python bench/bench_online.py ../shared/data [--minutes 10] [--segment 60]
       [--off-minutes 3] [--out runs/online/bench] [--cache runs/cache]
Prints a markdown table (docs/BENCHMARKS.md, "Online adaptation").
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def drive_pairs(data: Path, cache_root: str | None) -> tuple[list, list]:
    """(replayed pairs, held-out pairs) of the real drive, as (left, right) uint8 RGB."""
    from cot_stereo_ros.bags.dataset import split_indices
    from cot_stereo_ros.bags.reader import resolve_bag_paths
    from cot_stereo_ros.bags.cache import build_cache
    from cot_stereo_ros.adaptation.offline import extract_options
    from cot_stereo_ros.adaptation.recipe import offline_settings

    cfg = offline_settings()
    cfg["select"].update({"rate_hz": None, "min_change": 0.0, "max_pairs": None})
    cache, _ = build_cache(resolve_bag_paths([str(data / "kitti_raw_0001_drive")]), extract_options(cfg), cache_root,
                           log=lambda s: None)
    train, held = split_indices(len(cache), float(cfg["val_fraction"]))
    return [cache.load(i) for i in train], [cache.load(i) for i in held]


def camera_main(data: Path, cache: str, rate_hz: float, seconds: float) -> int:
    """The camera: a process of its own publishing the replayed pairs in a loop at ``rate_hz``."""
    import rclpy

    from cot_stereo_ros.codec import encode_image
    from cot_stereo_ros.ros.messages import image_msg, make_header

    pairs, _ = drive_pairs(data, cache)
    rclpy.init()
    node = rclpy.create_node("bench_camera")
    pubs = {s: node.create_publisher(type(image_msg(encode_image(pairs[0][0], "rgb8"), make_header(0))),
                                     f"{s}/image_rect", 5) for s in ("left", "right")}
    msgs = [(image_msg(encode_image(left, "rgb8"), make_header(0)), image_msg(encode_image(right, "rgb8"), make_header(0)))
            for left, right in pairs]
    t_end = time.monotonic() + seconds
    k, t_next = 0, time.monotonic()
    try:
        while time.monotonic() < t_end:
            stamp = 1_000_000_000 + k * int(1e9 / rate_hz)
            for side, m in zip(("left", "right"), msgs[k % len(msgs)]):
                m.header = make_header(stamp, "left_camera_optical_frame")
                pubs[side].publish(m)
            k += 1
            t_next += 1.0 / rate_hz
            time.sleep(max(0.0, t_next - time.monotonic()))
    except Exception:  # terminated: rclpy shut the context down under the loop
        return 0
    node.destroy_node()
    rclpy.shutdown()
    return 0


def _dds_env() -> dict[str, str]:
    """Both processes use the shipped Fast DDS profile (shared memory, large buffers; README)."""
    from cot_stereo_ros.config import config_path

    env = dict(os.environ)
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(config_path("fastdds_large_images.xml"))
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    return env


def run_node(data: Path, cache: str, adapt: bool, minutes: float, segment_s: float, rate_hz: float,
             save: Path | None) -> dict:
    """A node in this process, the camera in another, for ``minutes``; per-segment figures and weight copies."""
    import subprocess

    import rclpy
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode, node_executor

    os.environ.update(_dds_env())
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    params = [Parameter("adapt.enabled", value=adapt), Parameter("lazy", value=False)]
    if save is not None:
        params.append(Parameter("adapt.save_path", value=str(save)))
    node = DisparityNode(context=ctx, parameter_overrides=params)
    executor = node_executor(ctx)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    camera = subprocess.Popen([sys.executable, __file__, str(data), "--camera", "--cache", cache, "--rate",
                               str(rate_hz), "--seconds", str(minutes * 60 + 60)], env=_dds_env())
    t_wait = time.monotonic()
    while node.statistics().get("published", 0) == 0 and time.monotonic() - t_wait < 120:
        time.sleep(0.1)
    snapshots = [(0.0, node.engine.weights(), {})]
    rows = []
    t0 = time.monotonic()
    last = node.statistics()
    for _ in range(max(1, int(round(minutes * 60 / segment_s)))):
        time.sleep(segment_s)
        stats = node.statistics()
        timings = node.recent_timings()
        inf = [t for _, t in timings]
        lat = [t for t, _ in timings]
        status = node.learner.status() if node.learner is not None else {}
        row = {"t_s": round(time.monotonic() - t0, 1),
               "output_hz": (stats.get("published", 0) - last.get("published", 0)) / segment_s,
               "input_pairs_hz": (stats["pairs"] - last["pairs"]) / segment_s,
               "inference_ms_median": 1e3 * float(np.median(inf)) if inf else None,
               "latency_ms_median": 1e3 * float(np.median(lat)) if lat else None,
               "latency_ms_p90": 1e3 * float(np.percentile(lat, 90)) if lat else None,
               "steps": status.get("steps", 0), "share": status.get("share", 0.0),
               "version": status.get("version", 0), "refused": status.get("refused", 0),
               "last_check": status.get("last_check", "")}
        rows.append(row)
        snapshots.append((row["t_s"], node.engine.weights(), row))
        last = stats
        print(json.dumps(row), flush=True)
    camera.terminate()
    camera.wait(10)
    saved = node.stop_learner()
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return {"rows": rows, "snapshots": snapshots, "saved": str(saved) if saved else None}


def score_snapshots(snapshots: list, held: list, kitti: Path | None) -> list[dict]:
    """Held-out photometric error and left-right failures of each weight copy, and (with ``kitti``,
    a folder with ground truth) its D1 there with the node's defaults."""
    from cot_stereo_ros.adaptation.check import score
    from cot_stereo_ros.datasets.readers import open_folder
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.metrics import combine, disparity_metrics

    engine = StereoEngine(occlusion="lrcheck")
    node = StereoEngine(fill_inconsistent=True)
    reader = open_folder(kitti) if kitti else []
    truth = [p for p in (reader[i] for i in range(len(reader))) if p.disp is not None]
    out = []
    for t, weights, _ in snapshots:
        engine.load_weights(weights)
        s = score(engine, held)
        row = {"t_s": t, "photometric": s.l1_in_view, "lr_failures": s.lr_failures}
        if truth:
            node.load_weights(weights)
            row["kitti2012_d1"] = combine([disparity_metrics(node.infer(p.left, p.right).disparity, p.disp, valid=p.valid)
                                           for p in truth])["d1_all"]
        out.append(row)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path, help="the shared data folder (kitti_raw_0001_drive/, real_dev/)")
    p.add_argument("--minutes", type=float, default=10.0, help="replay with adaptation on for this long")
    p.add_argument("--off-minutes", type=float, default=3.0, help="then with adaptation off for this long (0: skip)")
    p.add_argument("--segment", type=float, default=60.0, help="seconds between weight copies and figures")
    p.add_argument("--rate", type=float, default=10.0, help="camera rate (Hz); the KITTI drive is 10 Hz")
    p.add_argument("--cache", default="runs/cache", help="pair cache folder")
    p.add_argument("--out", type=Path, default=Path("runs/online/bench"))
    p.add_argument("--camera", action="store_true", help=argparse.SUPPRESS)  # the camera process
    p.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.camera:
        return camera_main(args.data, args.cache, args.rate, args.seconds)
    import torch

    args.out.mkdir(parents=True, exist_ok=True)
    pairs, held = drive_pairs(args.data, args.cache)
    print(f"drive: {len(pairs)} pairs replayed in a loop at {args.rate:g} Hz, {len(held)} held out; "
          f"torch {torch.__version__}, {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}", flush=True)
    on = run_node(args.data, args.cache, True, args.minutes, args.segment, args.rate, args.out / "adapted.pt")
    off = (run_node(args.data, args.cache, False, args.off_minutes, args.segment, args.rate, None)
           if args.off_minutes > 0 else None)
    kitti = args.data / "real_dev" / "kitti2012"
    scores = score_snapshots(on["snapshots"], held, kitti if kitti.is_dir() else None)
    result = {"on": on["rows"], "off": off["rows"] if off else None, "held_out_scores": scores, "saved": on["saved"]}
    if on["saved"] and kitti.is_dir():
        from bench_real import run_folders

        real = run_folders({"kitti2012": kitti}, ["node", "sgbm"], {"start": None, "online": on["saved"]},
                           log=lambda s: None)
        result["kitti2012"] = {k: v["d1_all"] for k, v in real["groups"]["kitti2012"].items() if isinstance(v, dict)}
    (args.out / "result.json").write_text(json.dumps(result, indent=1, default=float))

    print("\n| t (s) | output Hz (on) | inference ms (on) | latency ms median / p90 (on) | learner steps | share | "
          "weights version | held-out photometric | held-out LR failures | KITTI 2012 D1 % |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    kd = lambda s: f"{s['kitti2012_d1']:.2f}" if "kitti2012_d1" in s else "n/a"  # noqa: E731
    print(f"| 0 | | | | 0 | | 0 | {scores[0]['photometric']:.3f} | {scores[0]['lr_failures']:.3f} | {kd(scores[0])} |")
    for r, s in zip(on["rows"], scores[1:]):
        print(f"| {r['t_s']:.0f} | {r['output_hz']:.2f} | {r['inference_ms_median']:.0f} | {r['latency_ms_median']:.0f} / "
              f"{r['latency_ms_p90']:.0f} | {r['steps']} | {r['share']:.2f} | {r['version']} | {s['photometric']:.3f} | "
              f"{s['lr_failures']:.3f} | {kd(s)} |")
    if off:
        hz = np.mean([r["output_hz"] for r in off["rows"]])
        inf = np.median([r["inference_ms_median"] for r in off["rows"]])
        lat = np.median([r["latency_ms_median"] for r in off["rows"]])
        print(f"\nadaptation off: output {hz:.2f} Hz, inference {inf:.0f} ms, latency {lat:.0f} ms (medians of segments)")
    if "kitti2012" in result:
        print(f"KITTI 2012 D1 (node defaults): {result['kitti2012']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
