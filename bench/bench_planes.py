"""The plane completion of the SGBM fusion (``config/fusion.yaml``, ``planes``): the node end to end, off and per setting.

Scores profile accurate (``profiles.resolve_profile``), D1 pooled per group, on the
scenes the settings are chosen on: synthetic street and objects scenes through the camera model
(``bench_select.camera_scenes``) and, with ``--clean DIR``, a folder of clean synthetic scenes
(the held-out regression set); with ``--data``, the real development groups of ``bench_real.py``
are scored too (reported, not chosen on). Each setting is a JSON mapping over the shipped
``planes`` section; the first row is the fusion without the planes.

Usage:
    .venv/bin/python bench/bench_planes.py [--pairs 40] [--clean runs/synth_test] [--data ../shared/data]
        [--settings '{"min_inliers": 0.5}' ...] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from bench_select import camera_scenes, print_table, real_pairs


def rows_for(profile: str, settings: list[dict], scenes: dict[str, list[tuple]]) -> list[tuple[str, dict[str, float]]]:
    """Pooled D1 per group of ``profile`` with the planes off, then with each of ``settings``."""
    from tqdm import tqdm

    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.metrics import combine, disparity_metrics
    from cot_stereo_ros.profiles import resolve_profile

    rows = []
    for planes in [{"enabled": False}, *settings]:
        engine = StereoEngine(None, planes=planes, **resolve_profile(profile).settings)
        res: dict[str, float] = {}
        t0 = time.perf_counter()
        for g, items in scenes.items():
            stats = [disparity_metrics(engine.infer(left, right).disparity, truth, valid=valid)
                     for left, right, truth, valid in tqdm(items, desc=f"{profile} {g}", file=sys.stderr, leave=False)]
            res[g] = combine(stats)["d1_all"]
        label = "off" if planes == {"enabled": False} else (json.dumps(planes) if planes else "shipped")
        rows.append((f"{profile}, {label}", res))
        print(f"{profile}, {label}: " + ", ".join(f"{g} {v:.2f}" for g, v in res.items()) +
              f" ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=40, help="synthetic scenes through the camera model")
    p.add_argument("--clean", type=Path, help="a folder of clean synthetic scenes, scored too")
    p.add_argument("--data", type=Path, help="the shared data folder: also score the real development groups")
    p.add_argument("--settings", nargs="*", type=json.loads, default=[{}],
                   help="JSON mappings over the shipped planes section, one row each ({}: the shipped settings)")
    p.add_argument("--json", type=Path, help="write every figure here")
    args = p.parse_args(argv)
    from cot_stereo_ros.datasets.readers import open_folder

    scenes: dict[str, list[tuple]] = {"synthetic+camera": list(camera_scenes(args.pairs))}
    if args.clean:
        reader = open_folder(args.clean)
        scenes["clean"] = [(q.left, q.right, q.disp, q.valid) for q in (reader[i] for i in range(len(reader)))]
    with tempfile.TemporaryDirectory() as scratch:
        if args.data:
            for g, pair in real_pairs(args.data, Path(scratch)):
                scenes.setdefault(g, []).append(pair)
    rows = rows_for("accurate", args.settings, scenes)
    print_table("node, planes", rows, list(scenes))
    if args.json:
        args.json.write_text(json.dumps({label: res for label, res in rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
