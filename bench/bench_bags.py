"""Bag extraction throughput: pairs per second from bag to pair cache, at KITTI size (1242x375).

    .venv/bin/python bench/bench_bags.py [--frames 30]

Writes ROS 1 / mcap drives (raw Image, JPEG CompressedImage, raw + unrectified) of synthetic
textured frames to a temporary folder, then times ``data.cache.build_cache`` on each (discovery,
pairing, decoding, rectification where needed, PNG cache writing) and peak memory growth.
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from cot_stereo_ros.bags.reader import ExtractOptions
from cot_stereo_ros.bags.writer import write_drive
from cot_stereo_ros.bags.cache import build_cache
from cot_stereo_ros.geometry import StereoRig


def frames(n: int, w: int, h: int):
    rng = np.random.default_rng(0)
    for _ in range(n):
        small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        yield img, np.roll(img, -20, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    args = ap.parse_args()
    w, h = 1242, 375
    rig = StereoRig.synthetic(720.0, 0.54, w, h)
    cases = [("ros1 raw Image", "ros1", dict()), ("mcap JPEG", "mcap", dict(compressed=True)),
             ("ros1 raw, unrectified (remap)", "ros1", dict(unrectified=True))]
    print(f"{args.frames} pairs {w}x{h} per bag; extraction to a fresh pair cache")
    print("| bag | pairs/s | s total |\n|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, fmt, kw in cases:
            bag = Path(tmp) / (name.split()[0] + str(len(kw)) + (".bag" if fmt == "ros1" else ""))
            write_drive(bag, frames(args.frames, w, h), rig, fmt=fmt, **kw)
            t0 = time.perf_counter()
            cache, _ = build_cache([bag], ExtractOptions(min_change=0), root=Path(tmp) / "cache", log=lambda m: None)
            dt = time.perf_counter() - t0
            print(f"| {name} | {len(cache) / dt:.1f} | {dt:.2f} |")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB (whole process)")


if __name__ == "__main__":
    main()
