"""The offline adaptation workflow behind ``train_from_bag``: pairs -> check -> train -> check.

:func:`adapt` takes the settings of ``config/train_from_bag.yaml`` (already merged with the
user's flags) and the inputs (bags or folders of rectified pairs), and returns an
:class:`Adaptation`: the pairs used, the trainer's result, the held-out check before and after,
and which weights were written as the output. The report (figures, markdown, JSON) is
:mod:`.report`; the command line is :mod:`cot_stereo_ros.train_from_bag`.

1. **pairs**: bags are extracted (topic discovery, stamp pairing, rectification, frame
   selection) into the pair cache, reused by later runs on the same bag and settings; folders are
   read in place. The last ``val_fraction`` of the pairs is held out;
2. **check before**: the starting weights on the held-out pairs (:mod:`.check`: photometric
   error, left-right failures, and D1 against the held-out pairs' own confident SGBM matches);
3. **train**: proxy labels computed once (when ``coteach.proxy`` > 0), the step count fitted to
   the time budget by a 5-step calibration, then ``training.trainer.train`` (resumed when the
   output folder holds an unfinished run);
4. **blend**: the output network is ``(1 - blend)`` x the starting weights + ``blend`` x the
   trained ones (a weight-space interpolation, WiSE-FT: Wortsman et al., CVPR 2022); at 0.5 it
   scored better on other scenes of the drive's camera than the trained weights themselves and lost
   less on other cameras (docs/BENCHMARKS.md, "Adaptation on real images"); 1.0 writes the trained
   weights as they are; from scratch there is nothing to blend with;
5. **check after**, and the safety rule: an output network that is worse on the held-out pairs
   is not written (the starting weights are, and the log says so) unless forced.
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

log = logging.getLogger(__name__)

CALIBRATION_STEPS = 5  # the budget planner's timed steps: the first is a warm-up, the median of the rest decides
UNDER_BUDGET = 0.5  # a run that finished in less than this share of its budget is reported (the calibration erred)
REPLAN_AT = 30  # with steps: auto, the run re-plans its length at this step (or half its plan) by its own speed


class AdaptError(ValueError):
    """A train_from_bag run that cannot go ahead (too few pairs, bad init, bad option)."""


@dataclasses.dataclass
class Adaptation:
    """What :func:`adapt` did (everything the report shows)."""

    inputs: list[Path]
    out: Path
    pairs: Any  # the pair source: bags.cache.PairCache or datasets.folder_pairs.FolderPairs
    cache_reused: bool
    train_idx: list[int]
    val_idx: list[int]
    eval_idx: list[int]  # the held-out pairs scored by the check
    init: Path | None  # None: scratch
    before: Any  # check.Score of the starting weights (None without held-out pairs)
    after: Any  # check.Score of the adapted weights
    result: Any  # training.trainer.TrainResult
    verdict: str  # check.VERDICTS
    tolerance: float
    proxy_tolerance: float | None  # points of D1 against the held-out proxy labels (None: not judged)
    kept_start: bool  # the output holds the starting weights (adapted ones worse)
    blend: float  # the trained weights' share of the adapted network (1.0: no blend)
    candidate: Path  # the adapted network the check judged: the blend, or the trained network itself
    checkpoint: Path  # the output: OUT/adapted.pt
    resumed: bool
    times: dict[str, float]  # extract, train, total (s)


def fmt_time(s: float) -> str:
    """Seconds as the log shows them (``42 s``, ``3.5 min``)."""
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


# ------------------------------------------------------------------------------------- settings
def extract_options(cfg: dict[str, Any]):
    """The bag extraction options (:class:`~cot_stereo_ros.bags.reader.ExtractOptions`) of the settings."""
    from cot_stereo_ros.bags.reader import ExtractOptions

    t, s, sel = cfg["topics"], cfg["sync"], cfg["select"]
    return ExtractOptions(
        left=t["left"], right=t["right"], left_info=t["left_info"], right_info=t["right_info"],
        sync=s["mode"], tolerance_s=float(s["tolerance_s"]), queue_size=int(s["queue_size"]),
        rectify=cfg["rectify"], start_s=sel["start_s"], end_s=sel["end_s"], rate_hz=sel["rate_hz"],
        min_change=float(sel["min_change"]), max_pairs=sel["max_pairs"], spread=bool(sel["spread"]),
        scale=float(cfg["scale"]),
    )


def trainer_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The trainer's config: the ``train`` section (complete: ``recipe.offline_settings``)."""
    return copy.deepcopy(cfg["train"])


def resolve_init(spec: str | None) -> Path | None:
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


def pair_folders(inputs: Sequence[str | Path]) -> list[Path] | None:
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


# ------------------------------------------------------------------------------------- steps
def input_paths(inputs: Sequence[str | Path], cfg: dict[str, Any]) -> tuple[list[Path], bool]:
    """(paths, True for folders of pairs / False for bags), checked: missing paths, non-bags and bad
    extraction options fail here, before anything long."""
    from cot_stereo_ros.bags.reader import resolve_bag_paths

    folders = pair_folders(inputs)
    paths = folders or resolve_bag_paths([str(p) for p in inputs])
    extract_options(cfg).validate()
    return list(paths), bool(folders)


def open_pairs(paths: list[Path], folders: bool, cfg: dict[str, Any], progress: bool, rebuild_cache: bool):
    """(pair source, cache reused, extraction seconds): folders' pairs as they are, bags' through
    the pair cache (extracted now unless a complete cache of the same bag and settings exists)."""
    if folders:
        from cot_stereo_ros.datasets.folder_pairs import FolderPairs

        return FolderPairs(paths), False, 0.0
    from cot_stereo_ros.bags.cache import build_cache

    t0 = time.monotonic()
    cache, reused = build_cache(paths, extract_options(cfg), cfg["cache"], log=log.info, progress=progress,
                                rebuild=rebuild_cache)
    return cache, reused, time.monotonic() - t0


def evaluate(checkpoint: Path, pairs, indices: Sequence[int], figure_pairs: int, device: str = "cpu",
             labels: Sequence[Any] | None = None):
    """The held-out check (:mod:`.check`) of a checkpoint, through the engine (the one way to
    infer), keeping the maps of the figure pairs; ``labels``: the pairs' proxy labels."""
    from cot_stereo_ros.adaptation.check import score, score_pairs_of
    from cot_stereo_ros.engine import StereoEngine

    engine = StereoEngine(checkpoint=str(checkpoint), device=device if device != "auto" else "cpu", occlusion="lrcheck")
    return score(engine, score_pairs_of(pairs, indices), keep_maps=figure_pairs, labels=labels)


def held_out_labels(pairs, indices: Sequence[int], proxy: dict[str, Any] | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """SGBM's confident matches on the held-out pairs (the proxy labels' tests, ``proxy`` of the
    trainer's config, without the network agreement test), for the check's D1 against them."""
    from cot_stereo_ros.confident import ProxyConfig, fit_to_width, proxy_labels

    cfg = dataclasses.replace(ProxyConfig.from_dict(proxy), agree_network=None)
    labels = []
    for i in indices:
        left, right = pairs.load(i)
        labels.append(proxy_labels(left, right, fit_to_width(cfg, left.shape[1])))
    return labels


def starting_checkpoint(init: Path | None, tcfg: dict[str, Any], out: Path) -> Path:
    """The checkpoint of the "before": ``init``, or for a scratch run network A as the trainer will
    build it (written to ``OUT/init_scratch.pt``)."""
    if init is not None:
        return init
    import torch

    from cot_stereo_ros.models import build_model, save_checkpoint

    torch.manual_seed(int(tcfg.get("seed", 0)))
    model = build_model(tcfg["model"]["name"], **(tcfg["model"].get("options") or {}))
    path = out / "init_scratch.pt"
    save_checkpoint(path, model, provenance={"source": "train_from_bag --init scratch"})
    return path


def fit_crop(tcfg: dict[str, Any], pairs, indices: Sequence[int]) -> None:
    """A folder's pairs may differ in size: shrink the training crop to the smallest of them (a
    multiple of 16), so every batch has one size."""
    crop = tcfg["data"]["crop"]
    if not crop or not indices:
        return
    sizes = [pairs.load(i)[0].shape[:2] for i in indices]
    h, w = min(s[0] for s in sizes), min(s[1] for s in sizes)
    fit = [max(16, min(int(crop[0]), h) // 16 * 16), max(16, min(int(crop[1]), w) // 16 * 16)]
    if fit != [int(crop[0]), int(crop[1])]:
        log.info(f"crop: {fit[0]}x{fit[1]} instead of {crop[0]}x{crop[1]}: the smallest pair of the folder is {w}x{h}")
        tcfg["data"]["crop"] = fit


def proxy_dataset(train_set, tcfg: dict[str, Any], init: Path | None, progress: bool):
    """``train_set`` with its SGBM proxy labels computed now (``coteach.proxy``); the agreement test,
    when on, compares with the starting network."""
    from cot_stereo_ros.proxy import labelled

    ds = labelled(train_set, tcfg.get("proxy"), init)
    info = ds.precompute(progress)
    log.info(f"proxy labels: {info['pairs']} pairs, {100 * info['labelled_fraction']:.0f} % of pixels labelled by "
             f"confident SGBM matches ({fmt_time(info['seconds'])})")
    return ds


def step_cap(cfg: dict[str, Any], n_pairs: int, batch: int) -> int:
    """The most steps ``--steps auto`` may plan: ``max_steps``, and at most ``max_passes`` passes over each
    of the ``n_pairs`` training pairs (a short recording stops paying long before the budget ends)."""
    cap = int(cfg["max_steps"])
    passes = cfg.get("max_passes")
    if passes is None:
        return cap
    if float(passes) <= 0:
        raise AdaptError(f"max_passes must be > 0 or null, got {passes!r}")
    by_pairs = max(1, math.ceil(float(passes) * n_pairs / batch))
    if by_pairs < cap:
        log.info(f"step cap: {by_pairs} steps ({passes} passes over {n_pairs} training pairs, max_passes)")
    return min(cap, by_pairs)


def plan_steps(cfg: dict[str, Any], tcfg: dict[str, Any], train_set, init: Path | None, out: Path,
               budget: float | None) -> tuple[int, float | None]:
    """The number of optimiser steps: given, or (``auto``) what fits in the time budget; and the
    calibrated seconds per step (None when the steps were given).

    ``auto`` runs the real co-teaching step ``CALIBRATION_STEPS`` times (a throw-away run in
    ``OUT/calibration``), takes the median time of the steps after the first (warm-up), and fits
    the rest of the budget.
    """
    from cot_stereo_ros.training.schedule import measured_step_seconds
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
        return steps, None
    if budget is None:
        raise AdaptError("steps: auto needs a time budget (--time-budget SECONDS), or give --steps N")
    c = copy.deepcopy(tcfg)
    c["schedule"]["steps"] = CALIBRATION_STEPS
    c["budget"] = {"time_s": None, "steps": CALIBRATION_STEPS}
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
    per_step = measured_step_seconds(times) if times else spent / CALIBRATION_STEPS
    left = max(budget - spent, 0.0)
    fit = math.floor(0.95 * left / max(per_step, 1e-6))
    steps = int(min(max(fit, lo), hi))
    fits = (f"{fit} steps would fit in the {fmt_time(budget)} budget, the cap allows {steps}" if fit > hi
            else f"{steps} steps fit in the {fmt_time(budget)} budget")
    log.info(f"calibration: {per_step:.2f} s per step on this machine ({fmt_time(spent)} for {CALIBRATION_STEPS} "
             f"steps): {fits}, about {fmt_time(steps * per_step)} of training")
    return steps, per_step


def interrupted_run(train_dir: Path, resume: bool, restart: bool) -> int | None:
    """The total steps of an unfinished run in ``train_dir`` to resume (killed, Ctrl-C, budget), or
    None to start fresh: a finished run, no run, or ``restart``. ``resume`` insists on one."""
    from cot_stereo_ros.training.trainer import load_state

    path = train_dir / "state.pt"
    if restart or not path.is_file():
        if resume:
            raise AdaptError(f"--resume: {path}: no earlier run to resume")
        return None
    saved = load_state(path)
    step, total = int(saved["step"]), int(saved["total_steps"])
    if step >= total:
        if resume:
            raise AdaptError(f"--resume: the run in {train_dir} is complete ({step} of {total} steps)")
        return None
    log.info(f"resuming the unfinished run in {train_dir} at step {step} of {total} (--restart to start over)")
    return total


def output_blend(cfg: dict[str, Any], init: Path | None) -> float:
    """The trained weights' share of the output (config ``blend``, in [0, 1]); 1.0 from scratch,
    where the starting weights are random."""
    value = cfg.get("blend", 1.0)
    try:
        blend = float(1.0 if value is None else value)
    except (TypeError, ValueError):
        blend = math.nan
    if not 0.0 <= blend <= 1.0:
        raise AdaptError(f"blend must be a number in [0, 1] (the trained weights' share of the output), got {value!r}")
    if init is None and blend < 1.0:
        log.info("blend: training from scratch, so the trained weights are the output (nothing to blend with)")
        return 1.0
    return blend


def blended(start: Path, trained: Path, blend: float, path: Path) -> Path:
    """``trained`` itself at ``blend`` 1, else the weight average ``(1 - blend) x start + blend x
    trained`` written to ``path`` (:mod:`cot_stereo_ros.models.soup`)."""
    from cot_stereo_ros.models.soup import soup_checkpoint

    if blend >= 1.0:
        return trained
    log.info(f"blend: the output is {1 - blend:g} x the starting weights + {blend:g} x the trained ones")
    return soup_checkpoint([start, trained], path, weights=[1.0 - blend, blend],
                           provenance={"note": f"train_from_bag output: blend {blend:g} of {trained} with {start}"})


def write_output(adapted: Path, start: Path, candidate: Path, verdict: str, keep_worse: bool) -> bool:
    """The safety rule: ``adapted`` gets the judged network (the blend, or the trained weights),
    or the starting ones when the check found it worse (unless ``keep_worse``); True when the
    starting weights were kept."""
    from cot_stereo_ros.fileio import atomic_write

    keep_start = verdict == "worse" and not keep_worse
    with atomic_write(adapted) as f:
        f.write(Path(start if keep_start else candidate).read_bytes())
    return keep_start


# ------------------------------------------------------------------------------------- the workflow
def adapt(inputs: Sequence[str | Path], cfg: dict[str, Any], out: str | Path | None = None, *,
          resume: bool = False, restart: bool = False, keep_worse: bool = False, rebuild_cache: bool = False,
          progress: bool = False) -> Adaptation:
    """Adapt the network to the pairs of ``inputs`` with the settings ``cfg``; see the module docstring."""
    from cot_stereo_ros.adaptation.check import verdict as check_verdict
    from cot_stereo_ros.bags.dataset import BagPairDataset, split_indices
    from cot_stereo_ros.fileio import remove_stale_temporaries
    from cot_stereo_ros.training.trainer import train

    t_start = time.monotonic()
    paths, folders = input_paths(inputs, cfg)
    tcfg = trainer_config(cfg)
    init = resolve_init(cfg["init"])
    blend = output_blend(cfg, init)
    out = Path(out) if out else Path("runs") / "train_from_bag" / paths[0].stem
    log.info(f"train_from_bag: {', '.join(map(str, paths))} -> {out}")
    log.info(f"init: {init if init else 'scratch (random weights)'}")
    pairs, reused, t_extract = open_pairs(paths, folders, cfg, progress, rebuild_cache)
    train_idx, val_idx = split_indices(len(pairs), float(cfg["val_fraction"]))
    batch = int(tcfg["data"]["batch_size"])
    if len(train_idx) < batch:
        raise AdaptError(f"only {len(train_idx)} training pairs after selection (batch size {batch}): record a longer "
                         "drive, or lower --rate / --min-change / --batch-size")
    log.info(f"pairs: {len(pairs)} ({len(train_idx)} for training, {len(val_idx)} held out: "
             f"{'the last pairs of the folder' if folders else 'the end of the drive'}); "
             f"size {pairs.info.get('image_size')}; extraction {'reused' if reused else fmt_time(t_extract)}")
    if cfg.get("steps", "auto") in (None, "auto"):  # the cap bounds the planned length, not a given --steps
        cfg = {**cfg, "max_steps": step_cap(cfg, len(train_idx), batch)}

    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    start = starting_checkpoint(init, tcfg, out)
    rep = cfg["report"]
    eval_idx = val_idx[: int(rep["eval_pairs"])]
    device = str(tcfg.get("device", "auto"))
    safety = cfg.get("safety") or {}
    tolerance = float(safety.get("tolerance", 0.0))
    proxy_tolerance = None if safety.get("proxy_tolerance") is None else float(safety["proxy_tolerance"])
    labels = held_out_labels(pairs, eval_idx, tcfg.get("proxy")) if eval_idx and proxy_tolerance is not None else None
    before = evaluate(start, pairs, eval_idx, int(rep["figure_pairs"]), device, labels) if eval_idx else None

    if folders:
        fit_crop(tcfg, pairs, train_idx)
    train_set = BagPairDataset(pairs, train_idx)
    if float(tcfg["coteach"].get("proxy") or 0) > 0:  # label once, before the step timing and the run
        train_set = proxy_dataset(train_set, tcfg, init, progress)
    budget = float(cfg["time_budget_s"]) if cfg.get("time_budget_s") else None
    resumed = interrupted_run(out / "train", resume, restart)
    t_plan = time.monotonic()
    steps, per_step = (resumed, None) if resumed else plan_steps(cfg, tcfg, train_set, init, out, budget)
    tcfg["schedule"]["steps"] = steps
    tcfg["budget"]["time_s"] = max(budget - (time.monotonic() - t_plan), 1.0) if budget else None  # calibration included
    if per_step:  # planned by the calibration: checked against the run's own steps once they are timed
        tcfg["budget"].update(replan_at=max(2, min(REPLAN_AT, steps // 2)), max_steps=int(cfg["max_steps"]))
    crop = tcfg["data"]["crop"]
    log.info(f"training: {steps} steps of {batch} pairs{f' (crop {crop[0]}x{crop[1]})' if crop else ''}, "
             f"{tcfg['model']['name']} backbone, at most {fmt_time(budget) if budget else 'unlimited time'} (--time-budget)")
    t1 = time.monotonic()
    try:
        result = train(tcfg, train_set, None, init=init, out_dir=out / "train", resume=bool(resumed))
    except ValueError as exc:
        if resumed:
            raise AdaptError(f"cannot resume the run in {out / 'train'}: {exc} (--restart to start over)") from None
        raise
    t_train = time.monotonic() - t1
    replans = [h for h in result.history if "replanned_to" in h]
    for h in replans:
        log.info(f"re-planned at step {h['step']}: the run's steps take {h['measured_step_s']:.2f} s (the calibration: "
                 f"{per_step:.2f} s), so {h['replanned_to']} steps instead of {h['replanned_from']} fill the budget")
    steps = result.total_steps
    if per_step and budget and steps < int(cfg["max_steps"]) and t_train < UNDER_BUDGET * budget:
        log.warning(f"note: training took {fmt_time(t_train)} of the {fmt_time(budget)} budget: the calibration "
                    f"measured {per_step:.2f} s per step, the run {t_train / steps:.2f} s (a busy machine during "
                    f"the calibration?); --steps {int(0.95 * budget * steps / t_train)} would fill the budget")
    candidate = blended(start, result.checkpoint, blend, out / "train" / "blended.pt")
    after = evaluate(candidate, pairs, eval_idx, int(rep["figure_pairs"]), device, labels) if eval_idx else None

    verdict = check_verdict(before, after, tolerance, proxy_tolerance=proxy_tolerance)
    adapted = out / "adapted.pt"
    kept_start = write_output(adapted, start, candidate, verdict, keep_worse)
    if verdict == "worse":
        kept = (f"{adapted} holds the adapted weights anyway (--keep-worse)" if keep_worse else
                f"{adapted} holds the STARTING weights; the adapted ones stay in {candidate} "
                "(--keep-worse to write them)")
        figures = f"photometric error {before.l1_in_view:.3f} -> {after.l1_in_view:.3f} (tolerance {100 * tolerance:g} %)"
        if before.proxy_d1 is not None and after.proxy_d1 is not None:
            figures += (f", D1 against SGBM's confident matches {before.proxy_d1:.2f} -> {after.proxy_d1:.2f} % "
                        f"(tolerance {proxy_tolerance:g} points)")
        log.warning(f"WARNING: the adapted network is worse on the held-out pairs ({figures}): {kept}")
    elif verdict == "unchecked":
        log.info("note: no held-out pairs, so the adapted network was not checked against the starting weights")
    times = {"extract": t_extract, "train": t_train, "total": time.monotonic() - t_start}
    return Adaptation(paths, out, pairs, reused, list(train_idx), list(val_idx), list(eval_idx), init, before,
                      after, result, verdict, tolerance, proxy_tolerance, kept_start, blend, candidate, adapted,
                      bool(resumed), times)
