"""How right are the proxy labels? Coverage and precision of the confidence tests against ground truth.

For each setting of ``cot_stereo_ros.proxy`` (SGBM's uniqueness ratio, the left-right check
tolerance, optionally agreement with the shipped network), on real pairs with truth
(``DATA/real_dev``: KITTI 2012, ETH3D, Middlebury 2014 Q) and on synthetic street scenes: the share
of pixels with truth that get a label (coverage), the D1 of the kept labels (error > 3 px and
> 5 %) and the share within 1 px. Synthetic scenes are rendered here (seeds 11-15, full size).

Usage: .venv/bin/python bench/bench_proxy.py ../shared/data   (prints a markdown table)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

SETTINGS = [
    ("OpenCV's checks only (uniqueness 10, lr 0)", {"uniqueness": 10, "lr_tolerance": 0}),
    ("uniqueness 10, mirrored LR check 1 px", {"uniqueness": 10, "lr_tolerance": 1.0}),
    ("uniqueness 15, LR 1 px, edge_margin 2 (shipped default)", {}),
    ("shipped default without edge_margin (0: the near side of depth edges kept)", {"edge_margin": 0}),
    ("shipped default + the planes of image segments", {"planes": True}),
    ("shipped default with edge_margin 3", {"edge_margin": 3}),
    ("uniqueness 25, LR 0.5 px", {"uniqueness": 25, "lr_tolerance": 0.5}),
    ("default + network agrees within 2 px", {"agree_network": 2.0}),
    ("uniqueness 25, LR 0.5 px + network within 1 px", {"uniqueness": 25, "lr_tolerance": 0.5, "agree_network": 1.0}),
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path)
    args = p.parse_args(argv)
    from cot_stereo_ros.datasets.readers import open_folder
    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.proxy import ProxyConfig, proxy_labels

    engine = StereoEngine(occlusion="none")
    groups: dict[str, list[tuple]] = {}
    for g in ("kitti2012", "eth3d", "middlebury2014Q"):
        r = open_folder(args.data / "real_dev" / g)
        groups[g] = [(q.left, q.right, q.disp, q.valid) for q in (r[i] for i in range(len(r)))]
    groups["synthetic"] = [(s.left, s.right, s.disp_left, s.valid & ~s.occ_left)
                           for s in (render_pair(seed) for seed in range(11, 16))]
    reference: dict[tuple[str, int], np.ndarray] = {}
    print("| confidence tests | " + " | ".join(f"{g}: coverage / D1 / within 1 px" for g in groups) + " |")
    print("|---|" + "---|" * len(groups))
    for label, setting in SETTINGS:
        cfg = ProxyConfig.from_dict(setting)
        cells = []
        for g, pairs in groups.items():
            kept = n = bad = good = 0
            for k, (left, right, gt, valid) in enumerate(pairs):
                def ref(a, b, key=(g, k)):
                    if key not in reference:
                        reference[key] = engine.infer(a, b).disparity
                    return reference[key]
                d, ok = proxy_labels(left, right, cfg, ref)
                m = ok & valid
                e = np.abs(d - gt)[m]
                kept += int(m.sum())
                n += int(valid.sum())
                bad += int(((e > 3) & (e > 0.05 * gt[m])).sum())
                good += int((e <= 1).sum())
            cells.append(f"{100 * kept / n:.0f} % / {100 * bad / kept:.2f} % / {100 * good / kept:.1f} %")
        print(f"| {label} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
