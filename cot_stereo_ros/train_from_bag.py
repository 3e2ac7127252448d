"""``python -m cot_stereo_ros.train_from_bag BAG [BAG ...]``: adapt the network to your rig.

1. **extract** stereo pairs from the drive (topic discovery, stamp pairing, rectification, frame
   selection) into the pair cache (reused by later runs on the same bag and settings);
2. **adapt** by CoT-Stereo co-teaching (``training.trainer.train``), starting from the shipped
   weights (``--init scratch|PATH`` otherwise), on the drive minus its held-out end;
3. **report**: the adapted checkpoint (``OUT/adapted.pt``), ``OUT/report.md`` / ``report.json``
   (pairs used, time, photometric error before/after on the held-out split), ``OUT/loss_curve.png``
   and ``OUT/before_after.png`` (disparity and occlusion of a few held-out pairs, before/after).

Defaults: ``config/train_from_bag.yaml`` (its ``train`` section overrides ``config/train.yaml``).
"""
from __future__ import annotations

import argparse
import copy
import io
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cot_stereo_ros.cli_common import run_cli


class AdaptError(ValueError):
    """A train_from_bag run that cannot go ahead (too few pairs, bad init, bad option)."""


# ------------------------------------------------------------------------------------- options
def shipped_settings() -> dict[str, Any]:
    """The shipped settings (:func:`cot_stereo_ros.adaptation.recipe.offline_settings`)."""
    from cot_stereo_ros.adaptation.recipe import offline_settings

    return offline_settings()


def _config_defaults() -> dict[str, Any]:
    """Flat ``{"select.rate_hz": 2.0, ...}`` of the shipped config, shown in --help."""
    flat: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        flat[prefix.rstrip(".")] = "none" if node is None else node

    try:
        walk(shipped_settings(), "")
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
                   help=f"extract at most this many pairs (default: {D['select.max_pairs']}; config select.max_pairs)")
    g.add_argument("--scale", type=float, default=None,
                   help=f"resize pairs by this factor before training (default: {D['scale']}; config scale)")
    g = p.add_argument_group("cache")
    g.add_argument("--cache", default=None,
                   help="pair cache folder (default: $COT_STEREO_CACHE or ~/.cache/cot_stereo_ros/pairs; config cache)")
    g.add_argument("--rebuild-cache", action="store_true", help="extract again even if a complete cache exists")
    g = p.add_argument_group("training budget (the rest: --set train.<config/train.yaml key>=VALUE)")
    g.add_argument("--steps", default=None,
                   help=f"optimiser steps, or 'auto': as many as fit in --time-budget at the speed measured by a "
                        f"3-step calibration run, between min_steps and max_steps ({D['min_steps']}-{D['max_steps']}) "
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
    """:func:`shipped_settings`, then --config, then --set, then the explicit flags."""
    from cot_stereo_ros.config import load_yaml, merge, parse_overrides

    cfg = shipped_settings()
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


def extract_options(cfg: dict[str, Any]):
    from cot_stereo_ros.bags.reader import ExtractOptions

    t, s, sel = cfg["topics"], cfg["sync"], cfg["select"]
    return ExtractOptions(
        left=t["left"], right=t["right"], left_info=t["left_info"], right_info=t["right_info"],
        sync=s["mode"], tolerance_s=float(s["tolerance_s"]), queue_size=int(s["queue_size"]),
        rectify=cfg["rectify"], start_s=sel["start_s"], end_s=sel["end_s"], rate_hz=sel["rate_hz"],
        min_change=float(sel["min_change"]), max_pairs=sel["max_pairs"], scale=float(cfg["scale"]),
    )


def trainer_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The trainer's config: the ``train`` section, complete since :func:`shipped_settings`."""
    return copy.deepcopy(cfg["train"])


def resolve_init(spec: str) -> Path | None:
    """'default' -> the shipped weights, 'scratch' -> None, else an existing, loadable checkpoint."""
    from cot_stereo_ros.models.checkpoint import CheckpointError, default_checkpoint_path, read_checkpoint

    if spec == "scratch":
        return None
    if spec in (None, "default"):
        try:
            return default_checkpoint_path()
        except CheckpointError as exc:
            raise AdaptError(f"{exc} (or start from --init scratch / --init PATH)") from None
    path = Path(spec).expanduser()
    if not path.is_file():
        raise AdaptError(f"--init {spec}: no such checkpoint file (use 'default', 'scratch' or a path)")
    read_checkpoint(path)  # CheckpointError names the problem before any long extraction
    return path


# ------------------------------------------------------------------------------------- evaluation
def evaluate(checkpoint: Path, cache, indices: Sequence[int], figure_pairs: int, device: str = "cpu"):
    """The held-out photometric check (:mod:`cot_stereo_ros.adaptation.check`) of a checkpoint,
    through the engine (the one way to infer), keeping the maps of the figure pairs."""
    from cot_stereo_ros.adaptation.check import score, score_pairs_of
    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(checkpoint=str(checkpoint), device=device if device != "auto" else "cpu", occlusion="lrcheck")
    return score(engine, score_pairs_of(cache, indices), keep_maps=figure_pairs)


# ------------------------------------------------------------------------------------- report
def _png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


def loss_curve_png(history: list[dict[str, float]]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [h for h in history if "loss" in h and "step" in h]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if rows:
        steps = [r["step"] for r in rows]
        named = [("loss_A", "network A"), ("loss_B", "network B"), ("ph_A", "photometric (A)")]
        plotted = False
        for key, label in named:
            if all(key in r for r in rows):
                ax.plot(steps, [r[key] for r in rows], label=label, alpha=1.0 if key == "loss_A" else 0.6)
                plotted = True
        if not plotted:
            ax.plot(steps, [r["loss"] for r in rows], label="loss")
        if min(r["loss"] for r in rows) > 0:
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no logged steps", ha="center", va="center")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("co-teaching adaptation")
    ax.grid(alpha=0.3)
    data = _png_bytes(fig)
    plt.close(fig)
    return data


def before_after_png(cache, indices: Sequence[int], before, after) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(len(before.maps), len(after.maps))
    h, w = before.maps[0][0].shape if n else (1, 2)
    panel_w = 3.4
    fig, axes = plt.subplots(max(n, 1), 5, figsize=(5 * panel_w, max(n, 1) * (panel_w * h / w + 0.35) + 0.5),
                             squeeze=False)
    for r in range(n):
        left, _ = cache.load(indices[r])
        db, ob = before.maps[r]
        da, oa = after.maps[r]
        vmax = float(np.nanpercentile(np.concatenate([db.ravel(), da.ravel()]), 99)) or 1.0
        panels = [(left, None, "left"), (db, "magma", "disparity before"), (da, "magma", "disparity after"),
                  (ob, "gray", "left-right failures before"), (oa, "gray", "left-right failures after")]
        for c, (img, cmap, title) in enumerate(panels):
            ax = axes[r, c]
            if cmap is None:
                ax.imshow(img)
            else:
                ax.imshow(img, cmap=cmap, vmin=0, vmax=vmax if "disparity" in title else 1.0)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    if n == 0:
        axes[0, 0].text(0.5, 0.5, "no held-out pairs", ha="center", va="center")
    fig.suptitle(f"held-out pairs: photometric L1 {before.l1_in_view:.2f} -> {after.l1_in_view:.2f} grey levels")
    data = _png_bytes(fig)
    plt.close(fig)
    return data


def plan_steps(cfg: dict[str, Any], tcfg: dict[str, Any], train_set, init: Path | None, out: Path,
               budget: float | None, say) -> int:
    """The number of optimiser steps: given, or (``auto``) what fits in the time budget.

    ``auto`` runs the real co-teaching step 3 times (a throw-away run in ``OUT/calibration``),
    takes the time of the steps after the first (warm-up), and fits the rest of the budget.
    """
    import copy
    import shutil

    from cot_stereo_ros.training.trainer import train

    lo, hi = int(cfg["min_steps"]), int(cfg["max_steps"])  # config/train_from_bag.yaml always supplies both
    spec = cfg.get("steps", "auto")
    if spec not in (None, "auto"):
        try:
            steps = int(spec)
        except (TypeError, ValueError):
            raise AdaptError(f"steps must be a positive integer or 'auto', got {spec!r}") from None
        if steps < 1:
            raise AdaptError(f"steps must be >= 1, got {steps}")
        return steps
    if budget is None:
        raise AdaptError("steps: auto needs a time budget (--time-budget SECONDS), or give --steps N")
    c = copy.deepcopy(tcfg)
    c["schedule"]["steps"] = 3
    c["budget"] = {"time_s": None, "steps": 3}
    c["log"].update({"every": 1, "progress": False, "tensorboard": False, "val_at_start": False})
    c["checkpoint"]["every"] = 10**9
    t0 = time.monotonic()
    calib = out / "calibration"
    try:
        res = train(c, train_set, None, init=init, out_dir=calib)
    finally:
        shutil.rmtree(calib, ignore_errors=True)
    spent = time.monotonic() - t0
    times = [float(h["step_s"]) for h in res.history if "step_s" in h]
    per_step = float(np.median(times[1:] if len(times) > 1 else times)) if times else spent / 3
    left = max(budget - spent, 0.0)
    steps = int(min(max(math.floor(0.95 * left / max(per_step, 1e-6)), lo), hi))
    say(f"calibration: {per_step:.2f} s per step on this machine ({_fmt_time(spent)} for 3 steps): "
        f"{steps} steps fit in the {_fmt_time(budget)} budget, about {_fmt_time(steps * per_step)} of training")
    return steps


def _fmt_time(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def pair_folders(inputs: Sequence[str]) -> list[Path] | None:
    """The inputs as folders of rectified pairs, or None when they are bags (checked by the bag reader).
    A mix, or a folder that is neither, is an AdaptError."""
    from cot_stereo_ros.datasets.folder_pairs import has_bag_files, is_pair_folder

    paths = [Path(p).expanduser() for p in inputs]
    kinds = [is_pair_folder(p) for p in paths]
    if not any(kinds):
        for p in paths:
            if p.is_dir() and not (p / "metadata.yaml").is_file() and not has_bag_files(p):
                raise AdaptError(f"{p}: neither a bag folder (metadata.yaml, .bag/.mcap/.db3 files) nor a folder of "
                                 "rectified pairs (left/ + right/ images, or a KITTI/Middlebury/ETH3D layout)")
        return None
    if not all(kinds):
        raise AdaptError("give either bags or folders of rectified pairs, not both")
    return paths


def fit_crop(tcfg: dict[str, Any], cache, indices: Sequence[int], say) -> None:
    """A folder's pairs may differ in size: shrink the training crop to the smallest of them (a
    multiple of 16), so every batch has one size."""
    crop = tcfg["data"]["crop"]
    if not crop or not indices:
        return
    sizes = [cache.load(i)[0].shape[:2] for i in indices]
    h, w = min(s[0] for s in sizes), min(s[1] for s in sizes)
    fit = [max(16, min(int(crop[0]), h) // 16 * 16), max(16, min(int(crop[1]), w) // 16 * 16)]
    if fit != [int(crop[0]), int(crop[1])]:
        say(f"crop: {fit[0]}x{fit[1]} instead of {crop[0]}x{crop[1]}: the smallest pair of the folder is {w}x{h}")
        tcfg["data"]["crop"] = fit


def proxy_dataset(train_set, tcfg: dict[str, Any], init: Path | None, say, progress: bool):
    """``train_set`` with its SGBM proxy labels computed now (``coteach.proxy``); the agreement test,
    when on, compares with the starting network."""
    from cot_stereo_ros.proxy import labelled

    ds = labelled(train_set, tcfg.get("proxy"), init)
    info = ds.precompute(progress)
    say(f"proxy labels: {info['pairs']} pairs, {100 * info['labelled_fraction']:.0f} % of pixels labelled by "
        f"confident SGBM matches ({_fmt_time(info['seconds'])})")
    return ds


def interrupted_run(train_dir: Path, args: argparse.Namespace, say) -> int | None:
    """The total steps of an unfinished run in ``train_dir`` to resume (killed, Ctrl-C, budget), or
    None to start fresh: a finished run, no run, or ``--restart``. ``--resume`` insists on one."""
    from cot_stereo_ros.training.trainer import load_state

    path = train_dir / "state.pt"
    if args.restart or not path.is_file():
        if args.resume:
            raise AdaptError(f"--resume: {path}: no earlier run to resume")
        return None
    saved = load_state(path)
    step, total = int(saved["step"]), int(saved["total_steps"])
    if step >= total:
        if args.resume:
            raise AdaptError(f"--resume: the run in {train_dir} is complete ({step} of {total} steps)")
        return None
    say(f"resuming the unfinished run in {train_dir} at step {step} of {total} (--restart to start over)")
    return total


# ------------------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t_start = time.monotonic()
    from cot_stereo_ros.adaptation.check import verdict as check_verdict
    from cot_stereo_ros.bags.dataset import BagPairDataset, split_indices
    from cot_stereo_ros.bags.reader import resolve_bag_paths
    from cot_stereo_ros.bags.cache import build_cache
    from cot_stereo_ros.fileio import atomic_write, remove_stale_temporaries

    cfg = load_settings(args)
    folders = pair_folders(args.bags)
    bag_paths = folders or resolve_bag_paths(args.bags)  # missing path / not a bag: before anything else
    opts = extract_options(cfg)
    opts.validate()
    tcfg = trainer_config(cfg)
    init = resolve_init(cfg["init"])
    tolerance = float((cfg.get("safety") or {}).get("tolerance", 0.0))
    out = Path(args.out) if args.out else Path("runs") / "train_from_bag" / bag_paths[0].stem
    progress = not args.no_progress and sys.stderr.isatty()
    log = logging.getLogger(__name__)
    say = log.info

    say(f"train_from_bag: {', '.join(map(str, bag_paths))} -> {out}")
    say(f"init: {init if init else 'scratch (random weights)'}")
    t0 = time.monotonic()
    if folders:
        from cot_stereo_ros.datasets.folder_pairs import FolderPairs

        cache, reused = FolderPairs(folders), False
    else:
        cache, reused = build_cache(bag_paths, opts, cfg["cache"], log=say, progress=progress, rebuild=args.rebuild_cache)
    t_extract = time.monotonic() - t0
    n = len(cache)
    train_idx, val_idx = split_indices(n, float(cfg["val_fraction"]))
    batch = int(tcfg["data"]["batch_size"])
    if len(train_idx) < batch:
        raise AdaptError(f"only {len(train_idx)} training pairs after selection (batch size {batch}): record a longer "
                         "drive, or lower --rate / --min-change / --batch-size")
    say(f"pairs: {n} ({len(train_idx)} for training, {len(val_idx)} held out: "
        f"{'the last pairs of the folder' if folders else 'the end of the drive'}); "
        f"size {cache.info.get('image_size')}; extraction {'reused' if reused else _fmt_time(t_extract)}")

    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    init_ckpt = init
    if init_ckpt is None:  # the "before" of a scratch run: network A as the trainer will build it
        import torch

        from cot_stereo_ros.models import build_model, save_checkpoint

        torch.manual_seed(int(tcfg.get("seed", 0)))
        model = build_model(tcfg["model"]["name"], **(tcfg["model"].get("options") or {}))
        init_ckpt = out / "init_scratch.pt"
        save_checkpoint(init_ckpt, model, provenance={"source": "train_from_bag --init scratch"})
    rep_cfg = cfg["report"]
    eval_idx = val_idx[: int(rep_cfg["eval_pairs"])]
    device = str(tcfg.get("device", "auto"))
    before = evaluate(init_ckpt, cache, eval_idx, int(rep_cfg["figure_pairs"]), device) if eval_idx else None

    from cot_stereo_ros.training.trainer import train

    if folders:
        fit_crop(tcfg, cache, train_idx, say)
    train_set = BagPairDataset(cache, train_idx)
    if float(tcfg["coteach"].get("proxy") or 0) > 0:  # label once, before the step timing and the run
        train_set = proxy_dataset(train_set, tcfg, init, say, progress)
    budget = float(cfg["time_budget_s"]) if cfg.get("time_budget_s") else None
    resume = interrupted_run(out / "train", args, say)
    steps = resume if resume else plan_steps(cfg, tcfg, train_set, init, out, budget, say)
    tcfg["schedule"]["steps"] = steps
    tcfg["budget"]["time_s"] = budget
    crop = tcfg["data"]["crop"]
    say(f"training: {steps} steps of {batch} pairs{f' (crop {crop[0]}x{crop[1]})' if crop else ''}, "
        f"{tcfg['model']['name']} backbone, at most {_fmt_time(budget) if budget else 'unlimited time'} (--time-budget)")
    t1 = time.monotonic()
    try:
        result = train(tcfg, train_set, None, init=init, out_dir=out / "train", resume=bool(resume))
    except ValueError as exc:
        if resume:
            raise AdaptError(f"cannot resume the run in {out / 'train'}: {exc} (--restart to start over)") from None
        raise
    t_train = time.monotonic() - t1
    after = evaluate(result.checkpoint, cache, eval_idx, int(rep_cfg["figure_pairs"]), device) if eval_idx else None

    verdict = check_verdict(before, after, tolerance)
    keep_start = verdict == "worse" and not args.keep_worse
    adapted = out / "adapted.pt"
    with atomic_write(adapted) as f:
        f.write(Path(init_ckpt if keep_start else result.checkpoint).read_bytes())
    if verdict == "worse":
        kept = (f"{adapted} holds the adapted weights anyway (--keep-worse)" if args.keep_worse else
                f"{adapted} holds the STARTING weights; the adapted ones stay in {result.checkpoint} "
                "(--keep-worse to write them)")
        log.warning(f"WARNING: the adapted network is worse on the held-out pairs (photometric error "
                    f"{before.l1_in_view:.3f} -> {after.l1_in_view:.3f}, tolerance {100 * tolerance:g} %): {kept}")
    elif verdict == "unchecked":
        say("note: no held-out pairs, so the adapted network was not checked against the starting weights")
    with atomic_write(out / "loss_curve.png") as f:
        f.write(loss_curve_png(result.history))
    if before is not None and after is not None:
        with atomic_write(out / "before_after.png") as f:
            f.write(before_after_png(cache, eval_idx, before, after))
    total = time.monotonic() - t_start
    report = {
        "bags": [str(p) for p in bag_paths],
        "topics": cache.info.get("topics"),
        "extraction": cache.info.get("summary"),
        "cache": str(cache.path), "cache_reused": reused,
        "pairs": {"total": n, "train": len(train_idx), "held_out": len(val_idx), "evaluated": len(eval_idx)},
        "image_size": cache.info.get("image_size"),
        "init": str(init) if init else "scratch",
        "steps": result.step, "total_steps": result.total_steps, "interrupted": result.interrupted,
        "resumed": bool(resume),
        "time_s": {"extract": round(t_extract, 2), "train": round(t_train, 2), "total": round(total, 2)},
        "before": before.as_dict() if before else None,
        "after": after.as_dict() if after else None,
        "checkpoint": str(adapted),
        "check": {"verdict": verdict, "tolerance": tolerance, "kept_starting_weights": keep_start,
                  "adapted_weights": str(result.checkpoint)},
        "loss": [{"step": h["step"], "loss": h["loss"]} for h in result.history if "loss" in h],
    }
    with atomic_write(out / "report.json", "w") as f:
        json.dump(report, f, indent=2)
    with atomic_write(out / "report.md", "w") as f:
        f.write(report_markdown(report))
    if before and after:
        say(f"held-out pixels failing the left-right check: {before.lr_failures:.3f} before -> "
            f"{after.lr_failures:.3f} after")
        say(f"held-out photometric error (mean |L - warp(R, d)|, grey levels, {len(eval_idx)} pairs): "
            f"{before.l1_in_view:.2f} before -> {after.l1_in_view:.2f} after")
    why = ", interrupted" if result.interrupted else (", time budget reached" if result.step < result.total_steps else "")
    say(f"wrote {adapted} ({result.step} of {result.total_steps} steps{why}), report {out / 'report.md'}; "
        f"took {_fmt_time(total)} (extraction {_fmt_time(t_extract)}, training {_fmt_time(t_train)})")
    return 0


def _num(v: float | None) -> str:
    return "no pixel scored" if v is None else f"{v:.3f}"


def report_markdown(r: dict[str, Any]) -> str:
    lines = ["# train_from_bag report", "", f"- bags: {', '.join(r['bags'])}"]
    t = r.get("topics") or {}
    lines.append(f"- topics: {t.get('left')} / {t.get('right')} (camera_info {t.get('left_info')} / {t.get('right_info')})")
    p = r["pairs"]
    lines.append(f"- pairs: {p['total']} extracted, {p['train']} for training, {p['held_out']} held out "
                 f"(the end of the drive), image size {r.get('image_size')}")
    why = " (interrupted)" if r["interrupted"] else (" (time budget reached)" if r["steps"] < r["total_steps"] else "")
    lines.append(f"- init: {r['init']}; {r['steps']} of {r['total_steps']} steps{why}")
    ts = r["time_s"]
    lines.append(f"- time: extraction {ts['extract']} s{' (cache reused)' if r['cache_reused'] else ''}, "
                 f"training {ts['train']} s, total {ts['total']} s")
    lines.append(f"- adapted checkpoint: {r['checkpoint']}")
    c = r.get("check") or {}
    if c.get("verdict") == "worse":
        lines.append("- **check: the adapted network is worse on the held-out pairs**; "
                     + ("the output holds the starting weights (the adapted ones: "
                        f"{c['adapted_weights']})" if c.get("kept_starting_weights") else "written anyway (--keep-worse)"))
    elif c.get("verdict"):
        lines.append(f"- check on the held-out pairs: {c['verdict']}")
    lines += ["", "## Extraction", ""] + [f"- {s}" for s in (r.get("extraction") or [])]
    if r.get("before") and r.get("after"):
        b, a = r["before"], r["after"]
        lines += ["", f"## Held-out photometric error ({b['pairs']} pairs)", "",
                  "| | before | after |", "|---|---|---|",
                  f"| mean abs(L - warp(R, d)), in view, grey levels | {_num(b['photometric_l1_in_view'])} | "
                  f"{_num(a['photometric_l1_in_view'])} |",
                  f"| same, pixels passing the left-right check | {_num(b['photometric_l1_non_occluded'])} | "
                  f"{_num(a['photometric_l1_non_occluded'])} |",
                  f"| fraction failing the left-right check | {b['occluded_fraction']:.3f} | {a['occluded_fraction']:.3f} |",
                  "", "![before/after](before_after.png)"]
    lines += ["", "## Loss", "", "![loss](loss_curve.png)", ""]
    return "\n".join(lines)


def cli(argv: Sequence[str] | None = None) -> int:
    return run_cli(main, argv)


if __name__ == "__main__":
    sys.exit(cli())
