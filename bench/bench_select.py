"""The census-cost choice of the SGBM fusion (``config/fusion.yaml``, ``sgbm_select``), over a grid.

Scores the node's defaults (profile accurate) with the choice off and with each ``window`` x
``ratio`` of the grid, D1 pooled per group. The scenes it is chosen on: synthetic street and
objects scenes (alternating; seeds 700000 on) passed through ``training.camera`` (grey, noise,
exposure, blur, JPEG), as real cameras would deliver them; with ``--data``, the real development
groups of ``bench_real.py`` are scored too (reported, not chosen on).

With ``--fill-orders``, a second table: the node as the engine runs it (profiles accurate and
balanced) with the left-right fill before and after the fusion (``StereoEngine(fill_order=...)``),
on the same scenes and, with ``--clean DIR``, on a folder of clean synthetic scenes (the held-out
regression set).

Usage:
    .venv/bin/python bench/bench_select.py [--pairs 40] [--data ../shared/data] [--json out.json]
        [--fill-orders [--clean runs/synth_test]]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Iterator

import numpy as np

from bench_real import GROUPS, group_folder

WINDOWS = (5, 9, 13)
RATIOS = (0.5, 0.6, 0.7, 0.85)


def camera_scenes(n: int, seed: int = 700_000) -> Iterator[tuple]:
    """(left, right, truth, valid) of ``n`` synthetic scenes as a camera delivers them (deterministic)."""
    import torch

    from cot_stereo_ros.synthetic.scenes import render_pair
    from cot_stereo_ros.training.camera import CameraConfig, camera_copy

    realism = CameraConfig.from_dict({"enabled": True})
    generator = torch.Generator().manual_seed(5)
    for i in range(n):
        s = render_pair(seed + i, {"family": "objects"} if i % 2 else None)
        yield (*camera_copy(realism, s.left, s.right, generator), s.disp_left, s.disp_left > 0)


def real_pairs(data: Path, scratch: Path) -> Iterator[tuple[str, tuple]]:
    from cot_stereo_ros.datasets.readers import open_folder

    for g in GROUPS:
        reader = open_folder(group_folder(data, g, scratch))
        for i in range(len(reader)):
            p = reader[i]
            if p.disp is not None:
                yield g, (p.left, p.right, p.disp, p.valid)


def score(groups: dict[str, list[tuple]], select: dict | None) -> dict[str, float]:
    """Pooled D1 per group of the fused output with the choice ``select`` (None: off)."""
    from cot_stereo_ros.confident import ProxyConfig, SelectConfig, select_by_cost
    from cot_stereo_ros.metrics import combine, disparity_metrics

    proxy = ProxyConfig.from_dict()
    out = {}
    for g, items in groups.items():
        stats = []
        for left, right, truth, valid, network, matched, confident in items:
            fused = np.where(confident, matched, network)
            if select is not None:
                match, chosen = select_by_cost(network, confident, left, right, proxy,
                                               replace(SelectConfig.from_dict(), enabled=True, **select))
                fused = np.where(chosen, match, fused)
            stats.append(disparity_metrics(fused, truth, valid=valid))
        out[g] = combine(stats)["d1_all"]
    return out


def fill_order_rows(scenes: dict[str, list[tuple]]) -> list[tuple[str, dict[str, float]]]:
    """Pooled D1 per group of profiles accurate and balanced with each fill order (end to end)."""
    from cot_stereo_ros.choices import FILL_ORDERS
    from cot_stereo_ros.engine import StereoEngine
    from cot_stereo_ros.metrics import combine, disparity_metrics
    from cot_stereo_ros.profiles import resolve_profile

    rows = []
    for profile in ("accurate", "balanced"):  # the profiles' own settings (profiles.resolve_profile)
        for order in FILL_ORDERS:
            engine = StereoEngine(None, fill_order=order, **resolve_profile(profile).settings)
            res = {}
            for g, items in scenes.items():
                stats = [disparity_metrics(engine.infer(left, right).disparity, truth, valid=valid)
                         for left, right, truth, valid in items]
                res[g] = combine(stats)["d1_all"]
            rows.append((f"{profile}, fill {order} the fusion", res))
    return rows


def print_table(first: str, rows: list[tuple[str, dict[str, float]]], names: list[str]) -> None:
    print(f"| {first} | " + " | ".join(f"{g} D1 %" for g in names) + " |")
    print("|---|" + "---|" * len(names))
    for label, res in rows:
        print(f"| {label} | " + " | ".join(f"{res[g]:.2f}" if g in res else "" for g in names) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=40, help="synthetic scenes through the camera model")
    p.add_argument("--data", type=Path, help="the shared data folder: also score the real development groups")
    p.add_argument("--json", type=Path, help="write every figure here")
    p.add_argument("--grid", action=argparse.BooleanOptionalAction, default=True,
                   help="the census-cost choice's grid (--no-grid: only the fill orders)")
    p.add_argument("--fill-orders", action="store_true", help="also the node end to end with each fill order")
    p.add_argument("--clean", type=Path, help="with --fill-orders: a folder of clean synthetic scenes, scored too")
    args = p.parse_args(argv)
    from tqdm import tqdm

    from cot_stereo_ros.confident import proxy_labels
    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(None, fill_inconsistent=True)  # the node's defaults without the fusion

    def prepared(left, right, truth, valid):
        matched, confident = proxy_labels(left, right)
        return left, right, truth, valid, np.asarray(engine.infer(left, right).disparity), matched, confident

    groups: dict[str, list[tuple]] = {"synthetic+camera": [prepared(*s) for s in tqdm(
        camera_scenes(args.pairs), total=args.pairs, desc="synthetic", file=sys.stderr)]}
    with tempfile.TemporaryDirectory() as scratch:
        if args.data:
            for g, pair in tqdm(real_pairs(args.data, Path(scratch)), desc="real", file=sys.stderr):
                groups.setdefault(g, []).append(prepared(*pair))
    rows = [("off", score(groups, None))] if args.grid else []
    for window in WINDOWS if args.grid else ():
        for ratio in RATIOS:
            rows.append((f"window {window}, ratio {ratio}", score(groups, {"window": window, "ratio": ratio})))
    names = list(groups)
    if rows:
        print_table("choice", rows, names)
    figures = {label: res for label, res in rows}
    if args.fill_orders:
        scenes = {g: [item[:4] for item in items] for g, items in groups.items()}
        if args.clean:
            from cot_stereo_ros.datasets.readers import open_folder

            reader = open_folder(args.clean)
            scenes["clean"] = [(p.left, p.right, p.disp, p.valid) for p in (reader[i] for i in range(len(reader)))]
        order_rows = fill_order_rows(scenes)
        print()
        print_table("node", order_rows, list(scenes))
        figures.update({label: res for label, res in order_rows})
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
