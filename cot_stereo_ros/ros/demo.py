"""The README demo: a short synthetic drive replayed over ROS 2 topics through the real node.

``python -m cot_stereo_ros.demo [--frames N] [--checkpoint PATH] [--out DIR]``: renders a drive with
exact ground truth, starts ``disparity_node`` (shipped weights unless given) in-process, publishes
each stereo pair with its camera_info, collects disparity and occlusion, scores them against the
truth next to OpenCV SGBM on the same frames, and writes ``DIR/demo.png`` (left | disparity |
occlusion | SGBM per frame) and ``DIR/metrics.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from cot_stereo_ros.baselines import sgbm_disparity
from cot_stereo_ros.codec import decode_image
from cot_stereo_ros.synthetic.scenes import render_drive
from cot_stereo_ros.evaluate import format_table, label_image
from cot_stereo_ros.fileio import atomic_write
from cot_stereo_ros.metrics import combine, disparity_metrics, occlusion_metrics
from cot_stereo_ros.outputs import colorize_disparity

DEMO_SEED = 20211  # held out: training scenes use seeds 0..799 and evaluation 100000+


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cot_stereo_ros.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=4, help="frames of the drive (default 4)")
    p.add_argument("--checkpoint", default="", help="model checkpoint (default: the shipped weights)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="drive seed")
    p.add_argument("--panel-frames", type=int, default=3, help="frames shown in demo.png (default 3)")
    return p


def _panel_row(left: np.ndarray, disp: np.ndarray, occ: np.ndarray, sgbm: np.ndarray, vmax: float) -> np.ndarray:
    ok = np.isfinite(disp) & (disp >= 0)
    occ_rgb = np.repeat((np.clip(occ, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=2)
    sgbm_ok = np.isfinite(sgbm)
    return np.concatenate([
        label_image(left, "left"),
        label_image(colorize_disparity(disp, ok, 0.0, vmax), "cot_stereo_ros disparity"),
        label_image(occ_rgb, "occlusion probability"),
        label_image(colorize_disparity(np.nan_to_num(sgbm), sgbm_ok, 0.0, vmax), "OpenCV SGBM"),
    ], axis=1)


def run(frames: int, checkpoint: str, out: Path, seed: int, panel_frames: int,
        synthetic: dict | None = None) -> dict:
    """Replay the drive through the node; return {'methods': {...}, 'latency_s': [...]}.

    ``synthetic``: overrides of config/synthetic.yaml (e.g. ``{"render_scale": 0.25}`` in tests).
    """
    import rclpy
    from rclpy.parameter import Parameter

    from cot_stereo_ros.ros.node import DisparityNode
    from cot_stereo_ros.ros.replay import StereoReplay

    samples = list(render_drive(frames, seed, synthetic))
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random().randint(100, 200)))
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = replay = None
    try:
        params = [Parameter("checkpoint", value=checkpoint)] if checkpoint else []
        node = DisparityNode(context=ctx, parameter_overrides=params)
        replay = StereoReplay(ctx, [node], outputs=("disparity", "occlusion"))
        replay.wait_connected()
        scores: dict[str, list] = {"cot_stereo_ros (node)": [], "OpenCV SGBM": []}
        occ_scores, latency, rows = [], [], []
        for i, s in enumerate(samples):
            t0 = time.monotonic()
            got = replay.send((1 + i) * 100_000_000, s.left, s.right, s.rig)
            latency.append(time.monotonic() - t0)
            msg = got["disparity"]
            disp = decode_image(msg.image, to_rgb8=False).astype(np.float32)
            disp[disp < msg.min_disparity] = np.nan  # the node's invalid marker
            occ = decode_image(got["occlusion"], to_rgb8=False).astype(np.float32)
            sgbm = sgbm_disparity(s.left, s.right)
            scores["cot_stereo_ros (node)"].append(disparity_metrics(disp, s.disp_left, s.valid, s.occ_left))
            scores["OpenCV SGBM"].append(disparity_metrics(sgbm, s.disp_left, s.valid, s.occ_left))
            occ_scores.append(occlusion_metrics(occ, s.occ_left))
            print(f"frame {i + 1}/{len(samples)}: {latency[-1]:.2f} s in the node", flush=True)
            if i < panel_frames:
                rows.append(_panel_row(s.left, disp, occ, sgbm, float(node.engine.max_disp) * 0.6))
    finally:
        if replay is not None:
            replay.close()
        if node is not None:
            node.destroy_node()
        rclpy.shutdown(context=ctx)
    result = {"methods": {k: combine(v) for k, v in scores.items()}, "occlusion": combine(occ_scores),
              "latency_s": latency, "frames": len(samples), "seed": seed,
              "image_size": list(samples[0].left.shape[:2])}
    out.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    with atomic_write(out / "demo.png") as f:
        f.write(png.tobytes())
    with atomic_write(out / "metrics.json", "w") as f:
        json.dump(result, f, indent=2)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.frames < 1:
        print("demo: --frames must be >= 1", file=sys.stderr)
        return 2
    try:
        result = run(args.frames, args.checkpoint, Path(args.out), args.seed, args.panel_frames)
    except (ValueError, OSError, TimeoutError) as exc:
        print(f"demo: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 1
    print()
    print(format_table(result["methods"]))
    occ = result["occlusion"]
    print(f"\nocclusion vs truth: F1 {occ.get('occ_f1', float('nan')):.3f}, IoU {occ.get('occ_iou', float('nan')):.3f}")
    print(f"median node latency {np.median(result['latency_s']):.2f} s per pair "
          f"({result['image_size'][1]}x{result['image_size'][0]})")
    print(f"wrote {Path(args.out) / 'demo.png'} and {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
