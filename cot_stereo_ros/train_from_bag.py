"""``python -m cot_stereo_ros.train_from_bag BAG [BAG ...]``: adapt the network to your rig.

The command line of the offline adaptation: parse the flags over ``config/train_from_bag.yaml``
(its ``train`` section overrides ``config/train.yaml``), run the workflow
(:func:`cot_stereo_ros.adaptation.offline.adapt`: extract pairs, check the starting weights,
co-teaching adaptation, check again, write ``OUT/adapted.pt``), then write the report
(:mod:`cot_stereo_ros.adaptation.report`: ``OUT/report.md`` / ``report.json``,
``OUT/loss_curve.png``, ``OUT/before_after.png``).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Sequence

from cot_stereo_ros.adaptation.offline import adapt
from cot_stereo_ros.adaptation.recipe import offline_settings
from cot_stereo_ros.adaptation.report import log_summary, write_report
from cot_stereo_ros.cli_common import run_cli


# ------------------------------------------------------------------------------------- options
def _config_defaults() -> dict[str, Any]:
    """Flat ``{"select.rate_hz": 2.0, ...}`` of the shipped config, shown in --help."""
    flat: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        flat[prefix.rstrip(".")] = "none" if node is None else node

    try:
        walk(offline_settings(), "")
    except Exception:  # a broken config file is reported when the command runs, not by --help
        pass
    return flat


def build_parser() -> argparse.ArgumentParser:
    D = _config_defaults()
    p = argparse.ArgumentParser(
        prog="python -m cot_stereo_ros.train_from_bag",
        description="Adapt the stereo network to your rig from a recorded drive (no ground truth): extract "
                    "stereo pairs, co-teaching adaptation from the shipped weights, then a before/after report. "
                    "Defaults come from config/train_from_bag.yaml; every flag overrides it.",
    )
    p.add_argument("bags", nargs="+", metavar="BAG",
                   help="ROS 1 .bag file(s) (several = one drive), a ROS 2 bag folder, .db3/.mcap file(s), or "
                        "folder(s) of rectified pairs (left/ + right/ images, or a layout evaluate reads)")
    p.add_argument("--out", default=None, help="output folder (default: runs/train_from_bag/<first bag name>)")
    p.add_argument("--init", default=None,
                   help="starting weights: 'default' (the shipped weights), 'scratch', or a checkpoint path "
                        f"(default: {D['init']}; config init)")
    g = p.add_argument_group("topics (default: discovered, and the choice is printed)")
    g.add_argument("--left", default=None, help="left image topic (Image or CompressedImage)")
    g.add_argument("--right", default=None, help="right image topic")
    g.add_argument("--left-info", default=None, help="left camera_info topic")
    g.add_argument("--right-info", default=None, help="right camera_info topic")
    g = p.add_argument_group("pairing and rectification")
    g.add_argument("--sync", choices=("exact", "approximate"), default=None,
                   help=f"pair by identical header stamps, or stamps within --tolerance (default: {D['sync.mode']}; "
                        "config sync.mode)")
    g.add_argument("--tolerance", type=float, default=None,
                   help=f"approximate sync tolerance in seconds (default: {D['sync.tolerance_s']}; config sync.tolerance_s)")
    g.add_argument("--rectify", choices=("auto", "always", "never"), default=None,
                   help=f"auto: rectify when camera_info has distortion or R != I (default: {D['rectify']}; config rectify)")
    g = p.add_argument_group("frame selection")
    g.add_argument("--start", type=float, default=None,
                   help=f"skip the first START seconds of the bag (default: {D['select.start_s']}; config select.start_s)")
    g.add_argument("--end", type=float, default=None,
                   help=f"stop at END seconds from the start of the bag (default: {D['select.end_s']}; config select.end_s)")
    g.add_argument("--rate", type=float, default=None,
                   help=f"keep at most RATE pairs per second (default: {D['select.rate_hz']}; config select.rate_hz)")
    g.add_argument("--min-change", type=float, default=None,
                   help=f"skip near-duplicate pairs (vehicle stopped): mean grey-level change below this "
                        f"(default: {D['select.min_change']}; config select.min_change)")
    g.add_argument("--max-pairs", type=int, default=None,
                   help=f"extract at most this many pairs, spread over the whole drive (default: {D['select.max_pairs']}; "
                        "config select.max_pairs, select.spread)")
    g.add_argument("--scale", type=float, default=None,
                   help=f"resize pairs by this factor before training (default: {D['scale']}; config scale)")
    g = p.add_argument_group("cache")
    g.add_argument("--cache", default=None,
                   help="pair cache folder (default: $COT_STEREO_CACHE or ~/.cache/cot_stereo_ros/pairs; config cache)")
    g.add_argument("--rebuild-cache", action="store_true", help="extract again even if a complete cache exists")
    g = p.add_argument_group("training budget (the rest: --set train.<config/train.yaml key>=VALUE)")
    g.add_argument("--steps", default=None,
                   help=f"optimiser steps, or 'auto': as many as fit in --time-budget at the speed measured by a "
                        f"5-step calibration run, between min_steps and max_steps ({D['min_steps']}-{D['max_steps']}) "
                        f"and at most max_passes ({D['max_passes']}) passes over each training pair "
                        f"(default: {D['steps']}; config steps)")
    g.add_argument("--time-budget", type=float, default=None,
                   help=f"training time budget in seconds (default: {D['time_budget_s']}; config time_budget_s)")
    g.add_argument("--batch-size", type=int, default=None,
                   help=f"pairs per step (default: {D['train.data.batch_size']}; config train.data.batch_size)")
    g.add_argument("--crop", type=int, nargs=2, metavar=("H", "W"), default=None,
                   help=f"random training crop (default: {D['train.data.crop']}; config train.data.crop)")
    g.add_argument("--device", default=None,
                   help=f"auto | cpu | cuda | cuda:N (default: {D['train.device']}; config train.device)")
    g.add_argument("--val-fraction", type=float, default=None,
                   help=f"fraction of the drive (its end) held out for the report (default: {D['val_fraction']}; "
                        "config val_fraction)")
    g.add_argument("--blend", type=float, default=None,
                   help=f"the trained weights' share of the output network, the rest the starting weights' (default: "
                        f"{D['blend']}; 1 = the trained weights as they are; config blend)")
    g = p.add_argument_group("configuration")
    g.add_argument("--config", default=None, help="a YAML file overriding config/train_from_bag.yaml")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set train.optim.lr=1e-4 --set select.rate_hz=5")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")
    g.add_argument("--resume", action="store_true",
                   help="continue the unfinished run in OUT (killed, interrupted, out of budget) exactly; this is "
                        "also what happens by default when OUT holds one")
    g.add_argument("--restart", action="store_true", help="start over even if OUT holds an unfinished run")
    g.add_argument("--keep-worse", action="store_true",
                   help="write the adapted weights even when the held-out check finds them worse than the starting "
                        "weights (default: keep the starting weights and say so)")
    return p


def load_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The shipped settings (:func:`~cot_stereo_ros.adaptation.recipe.offline_settings`), then
    --config, then --set, then the explicit flags."""
    from cot_stereo_ros.config import load_yaml, merge, parse_overrides

    cfg = offline_settings()
    if args.config:
        cfg = merge(cfg, load_yaml(args.config))
    cfg = merge(cfg, parse_overrides(args.set))
    flags = {
        ("topics", "left"): args.left, ("topics", "right"): args.right,
        ("topics", "left_info"): args.left_info, ("topics", "right_info"): args.right_info,
        ("sync", "mode"): args.sync, ("sync", "tolerance_s"): args.tolerance, ("rectify",): args.rectify,
        ("select", "start_s"): args.start, ("select", "end_s"): args.end, ("select", "rate_hz"): args.rate,
        ("select", "min_change"): args.min_change, ("select", "max_pairs"): args.max_pairs,
        ("scale",): args.scale, ("cache",): args.cache, ("init",): args.init, ("val_fraction",): args.val_fraction,
        ("blend",): args.blend,
        ("steps",): args.steps, ("time_budget_s",): args.time_budget,
        ("train", "data", "batch_size"): args.batch_size, ("train", "data", "crop"): list(args.crop) if args.crop else None,
        ("train", "device"): args.device,
    }
    for keys, value in flags.items():
        if value is None:
            continue
        node = cfg
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    if args.no_progress:
        cfg.setdefault("train", {}).setdefault("log", {})["progress"] = False
    return cfg


# ------------------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> int:
    """Parse -> adapt -> report."""
    args = build_parser().parse_args(argv)
    cfg = load_settings(args)
    run = adapt(args.bags, cfg, args.out, resume=args.resume, restart=args.restart, keep_worse=args.keep_worse,
                rebuild_cache=args.rebuild_cache, progress=not args.no_progress and sys.stderr.isatty())
    write_report(run)
    log_summary(run)
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    return run_cli(main, argv)


if __name__ == "__main__":
    sys.exit(cli())
