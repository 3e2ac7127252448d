"""The plane completion's graph segmentation: ``cot_stereo_ros.segmentation`` against scikit-image's.

Times both on the same images in the same process, in alternating rounds (the host's speed
drifts), at the shipped settings (config/fusion.yaml, ``planes``), and checks that their labels
are identical. Images: the left views of the real development groups (``--data``) and a synthetic
street scene at 1242x375 and 640x480. Prints the median time of each and their ratio per image size.

Usage:
    .venv/bin/python bench/bench_segmentation.py [--data ../shared/data] [--rounds 7] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, help="the shared data folder: also its real left views (equality and time)")
    p.add_argument("--rounds", type=int, default=7, help="alternating rounds per image size")
    p.add_argument("--json", type=Path, help="write every figure here")
    args = p.parse_args(argv)
    import cv2
    from skimage.segmentation import felzenszwalb as reference

    from cot_stereo_ros.planes import PlaneConfig
    from cot_stereo_ros.segmentation import felzenszwalb
    from cot_stereo_ros.synthetic.scenes import render_pair

    cfg = PlaneConfig.from_dict()
    ours = lambda im: felzenszwalb(im, cfg.scale, cfg.sigma, cfg.min_size)  # noqa: E731
    theirs = lambda im: reference(im, scale=cfg.scale, sigma=cfg.sigma, min_size=cfg.min_size)  # noqa: E731
    street = render_pair(100000).left  # config/synthetic.yaml: 1242x375
    images = {"1242x375": street, "640x480": cv2.resize(street, (640, 480), interpolation=cv2.INTER_AREA)}
    if args.data:
        from bench_select import real_pairs

        with tempfile.TemporaryDirectory() as scratch:
            for group, (left, *_rest) in real_pairs(args.data, Path(scratch)):
                images[f"{group} {left.shape[1]}x{left.shape[0]} #{sum(k.startswith(group) for k in images)}"] = left
    t0 = time.perf_counter()
    ours(street)
    compile_s = time.perf_counter() - t0
    identical = {name: bool(np.array_equal(ours(im), theirs(im))) for name, im in images.items()}
    rows = {}
    for name in ("1242x375", "640x480"):
        im = images[name]
        times = [(_timed(lambda: ours(im)), _timed(lambda: theirs(im))) for _ in range(args.rounds)]
        mine, ref = statistics.median(t for t, _ in times), statistics.median(t for _, t in times)
        ratios = sorted(t / r for t, r in times)
        rows[name] = {"ours_ms": 1e3 * mine, "skimage_ms": 1e3 * ref, "ratio": statistics.median(ratios),
                      "ratio_range": [ratios[0], ratios[-1]]}
    print(f"CPU: {platform.processor() or platform.machine()}; first call (compile or cache load) {compile_s:.2f} s")
    print(f"identical labels: {sum(identical.values())} of {len(identical)} images"
          + ("" if all(identical.values()) else f" (differ: {[k for k, v in identical.items() if not v]})"))
    print("| image | ours ms | scikit-image ms | ours / scikit-image |")
    print("|---|---|---|---|")
    for name, r in rows.items():
        lo, hi = r["ratio_range"]
        print(f"| {name} | {r['ours_ms']:.0f} | {r['skimage_ms']:.0f} | {r['ratio']:.2f} ({lo:.2f}-{hi:.2f}) |")
    if args.json:
        args.json.write_text(json.dumps({"identical": identical, "compile_s": compile_s, "times": rows}, indent=2))
    return 0 if all(identical.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
