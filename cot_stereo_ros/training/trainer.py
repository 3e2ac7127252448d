"""The training loop around ``coteach_step``: data, schedule, logging, validation, checkpoints, DDP.

``train(cfg, train_set, val_set, init, out_dir)`` is the API (the CLI ``python -m
cot_stereo_ros.train`` and the bag trainer call it). ``cfg`` is the mapping of
``config/train.yaml`` (``load_config("train.yaml", user_file, overrides)``).

Files written to ``out_dir`` (rank 0 only, each atomically):

- ``network_a.pt``: the deliverable, network A in the one checkpoint format (models/checkpoint.py),
  written with every state checkpoint and at the end;
- ``state.pt``: the full training state (both networks, both optimisers, step, config, history,
  elapsed time), every ``checkpoint.every`` steps, at the end, and on Ctrl-C / SIGTERM;
- ``metrics.csv`` and ``tb/`` (TensorBoard): one row every ``log.every`` steps, plus validation.

Exact resume: everything random is a pure function of ``(seed, step, rank)`` (the sample order of
an epoch, each sample's crop, each step's augmentation), R(T) and the lr are functions of the step,
and the optimiser moments are restored, so ``resume=True`` continues with the same step, R(T), lr
and data as the uninterrupted run would have had.

Distributed: under ``torchrun`` (``WORLD_SIZE > 1``) the process group is initialised here (gloo on
CPU, nccl on CUDA), both networks are wrapped in DistributedDataParallel, each rank reads its own
shard of every epoch's permutation, and only rank 0 logs and writes. The stop decision (budget,
Ctrl-C) is all-reduced every step, so all ranks stop at the same step.
"""
from __future__ import annotations

import copy
import csv
import io
import math
import os
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from ..fileio import atomic_write, remove_stale_temporaries
from . import augment as aug
from .coteach import CoTeachConfig, coteach_step
from .camera import CameraConfig, apply_camera
from .schedule import learning_rate, measured_step_seconds, occlusion_threshold, replanned_steps
from .zoom import ZoomError, check_zoom, draw_zoom, zoom_sample

STATE_FORMAT = "cot_stereo_ros.train_state"
STATE_VERSION = 1
#: config entries a resumed run may change (everything else must match the saved run)
RESUME_MUTABLE = ("budget", "checkpoint", "log", "device", "data.workers")


class TrainError(ValueError):
    """A training setup that cannot run (bad config, too small a dataset, unusable state file)."""


@dataclass
class TrainResult:
    checkpoint: Path  # network A (the deliverable)
    state: Path  # full training state (for --resume)
    step: int
    total_steps: int
    interrupted: bool  # stopped by Ctrl-C / SIGTERM (state saved)
    history: list[dict[str, float]] = field(default_factory=list)
    validation: dict[str, float] | None = None  # the last validation of network A
    networks: list[torch.nn.Module] = field(default_factory=list, repr=False)  # [A] or [A, B], trained


# ----------------------------------------------------------------------------- data


class CropDataset(Dataset):
    """A shared random zoom (``training.zoom``, optional) and crop (same window in both views,
    targets and masks) of a stereo dataset.

    Indexed by ``(index, seed)`` so the zoom and the crop are reproducible from the sampler alone.
    """

    KEYS = ("left", "right", "disp", "valid", "occ", "proxy", "proxy_valid")

    def __init__(self, base: Dataset, crop: tuple[int, int] | None, zoom: tuple[float, float] | None = None,
                 zoom_stretch: float = 0.0) -> None:
        self.base, self.crop, self.zoom, self.zoom_stretch = base, crop, zoom, zoom_stretch

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, torch.Tensor]:
        index, seed = key
        sample = {k: v for k, v in self.base[index].items() if k in self.KEYS}
        rng = np.random.default_rng(seed)
        if self.zoom is not None:
            h, w = sample["left"].shape[-2:]
            sx, sy = draw_zoom(rng, self.zoom, self.zoom_stretch, (h, w), self.crop)
            sample = zoom_sample(sample, sx, sy, min_size=self.crop or (1, 1))
        if self.crop is None:
            return sample
        h, w = sample["left"].shape[-2:]
        ch, cw = min(self.crop[0], h), min(self.crop[1], w)
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        return {k: v[..., y0 : y0 + ch, x0 : x0 + cw] for k, v in sample.items()}


def collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples; pairs of different sizes are one clear TrainError (crop them smaller)."""
    shapes = {tuple(s["left"].shape) for s in samples}
    if len(shapes) > 1:
        raise TrainError(f"pairs in one batch differ in size {sorted(shapes)}: set data.crop no larger than the smallest image")
    keys = [k for k in samples[0] if all(k in s for s in samples)]
    return {k: torch.stack([s[k] for s in samples]) for k in keys}


class EpochBatchSampler:
    """Batches of ``(index, crop_seed)`` from ``start_step`` on, for one rank of ``world``.

    Epoch ``e`` is the permutation drawn from ``(seed, e)``; its first ``steps_per_epoch * batch *
    world`` entries are dealt out rank-interleaved (a distributed sampler that can start mid-epoch,
    which torch's DistributedSampler cannot).
    """

    def __init__(self, n: int, batch: int, steps_per_epoch: int, total_steps: int, start_step: int,
                 seed: int, rank: int = 0, world: int = 1) -> None:
        self.n, self.batch, self.spe, self.total = n, batch, steps_per_epoch, total_steps
        self.start, self.seed, self.rank, self.world = start_step, seed, rank, world

    def __len__(self) -> int:
        return max(self.total - self.start, 0)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        perm, perm_epoch = None, -1
        for step in range(self.start, self.total):
            epoch, k = divmod(step, self.spe)
            if epoch != perm_epoch:
                perm = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 100003 + epoch)).tolist()
                perm_epoch = epoch
            span = perm[k * self.batch * self.world : (k + 1) * self.batch * self.world]
            idx = span[self.rank :: self.world]
            yield [(i, (self.seed * 1_000_003 + step * 7919 + j * 104729 + self.rank) % 2**32) for j, i in enumerate(idx)]


# ----------------------------------------------------------------------------- setup helpers


def _device(spec: str) -> torch.device:
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    try:
        dev = torch.device(spec)
    except RuntimeError:
        raise TrainError(f"device {spec!r} is not a torch device (auto, cpu, cuda, cuda:N)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"device {spec!r} asked for but CUDA is not available")
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return dev


@contextmanager
def _distributed(device: torch.device) -> Iterator[tuple[int, int]]:
    """Initialise the process group under torchrun (``WORLD_SIZE > 1``); yields ``(rank, world)``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        yield 0, 1
        return
    created = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        created = True
    if device.type == "cuda":
        torch.cuda.set_device(device)
    try:
        yield dist.get_rank(), dist.get_world_size()
    finally:
        if created:
            dist.destroy_process_group()


def _build_networks(cfg: Mapping[str, Any], n: int, init: str | Path | None, seed: int) -> list[torch.nn.Module]:
    """Network A (and B): from ``init`` (B = A + small noise) or fresh with seeds ``seed``, ``seed + 1``.

    The paper needs two different initialisations. From one pretrained checkpoint we keep both
    networks near the pretrained optimum and make B differ by Gaussian noise of ``init.noise``
    times each tensor's standard deviation (a fresh random head for B would throw away the
    pretraining that makes its occlusion maps worth swapping).
    """
    from ..models import build_model
    from ..models.checkpoint import model_from_checkpoint_dict, read_checkpoint

    if init is not None:
        data = read_checkpoint(init)
        nets = [model_from_checkpoint_dict(data, init) for _ in range(n)]
        if n > 1:
            perturb_(nets[1], float(cfg["init"]["noise"]), seed + 1)
        return nets
    nets = []
    for i in range(n):
        torch.manual_seed(seed + i)
        try:
            nets.append(build_model(cfg["model"]["name"], **(cfg["model"].get("options") or {})))
        except ValueError as exc:
            raise TrainError(f"model: {exc}") from None
    return nets


def perturb_(net: torch.nn.Module, noise: float, seed: int) -> torch.nn.Module:
    """Network B's initialisation from A's weights: Gaussian noise of ``noise`` times each tensor's
    standard deviation, added in place (tensors of one element and integer buffers stay)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            if p.numel() > 1 and p.is_floating_point():
                p.add_(noise * p.std() * torch.randn(p.shape, generator=g).to(p.device))
    return net


def _check_config(cfg: Mapping[str, Any]) -> None:
    for key in ("model", "coteach", "schedule", "optim", "augment", "data", "budget", "checkpoint", "log", "init"):
        if not isinstance(cfg.get(key), Mapping):
            raise TrainError(f"config section {key!r} is missing (start from config/train.yaml)")
    crop = cfg["data"]["crop"]
    if crop is not None and not (isinstance(crop, (list, tuple)) and len(crop) == 2 and all(int(c) > 0 for c in crop)):
        raise TrainError(f"data.crop must be [H, W] (positive) or null, got {crop!r}")
    try:
        check_zoom(cfg["data"].get("zoom"), float(cfg["data"].get("zoom_stretch", 0.0)))
    except ZoomError as e:
        raise TrainError(str(e)) from None
    if int(cfg["data"]["batch_size"]) < 1:
        raise TrainError(f"data.batch_size must be >= 1, got {cfg['data']['batch_size']}")
    if cfg["schedule"]["threshold_unit"] not in ("epoch", "step"):
        raise TrainError(f"schedule.threshold_unit must be 'epoch' or 'step', got {cfg['schedule']['threshold_unit']!r}")
    for key in ("every", "val_every"):
        if int(cfg["log"][key]) < 1:
            raise TrainError(f"log.{key} must be >= 1")
    if int(cfg["checkpoint"]["every"]) < 1:
        raise TrainError("checkpoint.every must be >= 1")
    ema = cfg["optim"].get("ema")
    if ema is not None and not (isinstance(ema, (int, float)) and 0.0 < float(ema) < 1.0):
        raise TrainError(f"optim.ema must be a decay in (0, 1) or null, got {ema!r}")


def _differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two nested config mappings differ."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += _differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return [] if a == b else [prefix[:-1]]


def _resumed_config(saved: Mapping[str, Any], given: Mapping[str, Any], replanned: bool = False) -> dict[str, Any]:
    """The saved run's config with the ``RESUME_MUTABLE`` entries of ``given``; other changes are an error.
    A run that re-planned its length (``budget.replan_at``) keeps the saved ``schedule.steps``."""
    if replanned:
        given = copy.deepcopy(dict(given))
        given["schedule"] = {**given["schedule"], "steps": saved["schedule"]["steps"]}
    changed = [k for k in _differences(saved, given)
               if not any(k == m or k.startswith(m + ".") for m in RESUME_MUTABLE)]
    if changed:
        raise TrainError(f"--resume continues the saved run exactly and cannot change {', '.join(changed)} "
                         f"(only {', '.join(RESUME_MUTABLE)}); start a new run (or --init from its network_a.pt)")
    return copy.deepcopy(dict(given))


# ----------------------------------------------------------------------------- state files


def _save_state(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    with atomic_write(path) as f:
        f.write(buf.getvalue())


def load_state(path: str | Path) -> dict[str, Any]:
    """Read a ``state.pt`` written by ``train``; TrainError names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise TrainError(f"{path}: no training state to resume from (expected state.pt of an earlier run)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise TrainError(f"{path}: unreadable training state: {str(exc).splitlines()[0][:200]}") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT or state.get("version") != STATE_VERSION:
        raise TrainError(f"{path}: not a cot_stereo_ros training state (format {STATE_FORMAT} v{STATE_VERSION})")
    return state


class _StopFlag:
    """Ctrl-C / SIGTERM set a flag (the loop saves and exits); a second Ctrl-C interrupts at once."""

    def __init__(self) -> None:
        self.set = False
        self._old: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.set and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.set = True

    def __enter__(self) -> "_StopFlag":
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        except ValueError:  # not the main thread: no signal handling, the caller owns it
            self._old.clear()
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


# ----------------------------------------------------------------------------- validation


def validate(net: torch.nn.Module, val_set: Dataset, device: torch.device,
             max_pairs: int | None = None) -> dict[str, float] | None:
    """EPE and D1 (%) of ``net`` over the pairs of ``val_set`` that carry ground truth (None: none do).

    Scored by ``metrics.disparity_metrics`` per pair and pooled by ``metrics.combine`` (pixel
    weighted); ``val_epe_noc`` / ``val_d1_noc`` where the set knows the true occlusion.
    """
    from .. import metrics

    net.eval()
    results = []
    with torch.no_grad():
        for i in range(len(val_set) if max_pairs is None else min(max_pairs, len(val_set))):
            s = val_set[i]
            if "disp" not in s:
                continue
            pred = net(s["left"][None].to(device), s["right"][None].to(device))[0, 0].cpu().numpy()
            valid = s["valid"][0].numpy() if "valid" in s else None
            occ = s["occ"][0].numpy() if "occ" in s else None
            results.append(metrics.disparity_metrics(pred, s["disp"][0].numpy(), valid, occ))
    net.train()
    if not results:
        return None
    pooled = metrics.combine(results)
    keys = {"epe_all": "val_epe", "d1_all": "val_d1", "epe_noc": "val_epe_noc", "d1_noc": "val_d1_noc"}
    return {name: float(pooled[k]) for k, name in keys.items() if k in pooled}


# ----------------------------------------------------------------------------- the loop


def train(
    cfg: Mapping[str, Any],
    train_set: Dataset,
    val_set: Dataset | None = None,
    init: str | Path | None = None,
    out_dir: str | Path = "runs/train",
    resume: bool = False,
) -> TrainResult:
    """Train network A (and B) by co-teaching on ``train_set``; see the module docstring.

    ``init``: a checkpoint (models format) loaded into both networks (B then perturbed).
    ``resume``: continue the run saved in ``out_dir/state.pt`` exactly; ``cfg`` must equal the
    saved config except for the entries in ``RESUME_MUTABLE`` (budget, logging, checkpoints, ...).
    """
    out_dir = Path(out_dir)
    remove_stale_temporaries(out_dir)  # left by a run killed mid-write (kill -9)
    state = load_state(out_dir / "state.pt") if resume else None
    cfg = copy.deepcopy(dict(_resumed_config(state["config"], cfg, bool(state.get("replanned"))) if state else cfg))
    _check_config(cfg)
    device = _device(str(cfg.get("device", "auto")))
    with _distributed(device) as (rank, world), _StopFlag() as stop:
        run = _Run(cfg, train_set, val_set, init, out_dir, state, device, rank, world)
        run.validate_at_start()
        try:
            for batch in run.batches():
                logs = run.step(batch)
                run.log(logs)
                if run.replan_due():
                    run.replan()
                if run.checkpoint_due():
                    run.save()
                if _agree_stop(stop.set or run.out_of_time(), world, device):
                    run.interrupted = stop.set
                    break
        except KeyboardInterrupt:  # a second Ctrl-C: still leave a consistent state behind
            run.interrupted = True
        finally:
            run.close_progress()
        run.finish()
    return run.result()


class _Run:
    """The moving parts of one training run (built from the config and an optional saved state)
    and the loop's named steps: ``step`` (one co-teaching update), ``log`` (metrics, validation,
    progress), ``save`` (state.pt and network_a.pt), ``finish``."""

    def __init__(self, cfg: dict[str, Any], train_set: Dataset, val_set: Dataset | None, init: str | Path | None,
                 out_dir: Path, state: Mapping[str, Any] | None, device: torch.device, rank: int, world: int) -> None:
        try:
            self.ct = CoTeachConfig.from_dict(cfg["coteach"])
            self.acfg = aug.AugmentConfig.from_dict(cfg["augment"])
            self.camera = CameraConfig.from_dict(cfg.get("camera"))
        except ValueError as exc:
            raise TrainError(str(exc)) from None
        self.cfg, self.val_set, self.out_dir, self.device = cfg, val_set, out_dir, device
        self.rank, self.world, self.is_main = rank, world, rank == 0
        self.seed = int(cfg.get("seed", 0))
        self._plan_length(len(train_set))
        self._set_up_networks(init, state)
        self.train_set, self.start_net = train_set, None  # start_net: A's starting weights, for the proxy agreement test
        if self.ct.proxy > 0 and self.ct.mode != "supervised":
            self.train_set, self.start_net = _with_proxy_labels(train_set, cfg.get("proxy"), self.models[0], state)
        self.prior = prior_network(self.models[0], self.ct.l3 if self.ct.mode != "supervised" else 0.0, state)  # no L_ph there
        self.emas = weight_averages(self.models, cfg["optim"].get("ema"), state)
        self.saved = [e.module for e in self.emas] if self.emas else self.models  # what is validated and written out
        self.nets = self.models
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.nets = [DDP(m, device_ids=[device.index] if device.type == "cuda" else None) for m in self.models]
        self.writer = _Logger(out_dir, bool(cfg["log"]["tensorboard"]), self.step_no) if self.is_main else None
        self.bar = None
        if self.is_main and cfg["log"]["progress"]:
            from tqdm import tqdm

            self.bar = tqdm(total=self.budget_steps, initial=self.step_no, unit="step", dynamic_ncols=True,
                            desc=self.ct.mode)
        self.last_val: dict[str, float] | None = None
        self.rate: float | None = None
        self.step_seconds: list[float] = []  # this invocation's steps, for the re-planning
        self.replanned = bool(state.get("replanned")) if state else False
        self.interrupted = False
        self.t0 = self.t_last = time.monotonic()

    # --- set-up
    def _plan_length(self, n: int) -> None:
        """Steps per epoch, T_max and the step / time budgets."""
        cfg = self.cfg
        self.n, self.batch = n, int(cfg["data"]["batch_size"])
        self.spe = n // (self.batch * self.world)
        if self.spe < 1:
            raise TrainError(f"the training set has {n} pairs, fewer than one step needs "
                             f"(batch_size {self.batch} x {self.world} process(es))")
        sch = cfg["schedule"]
        self.total = int(sch["steps"]) if sch.get("steps") else int(sch["epochs"]) * self.spe
        if self.total < 1:
            raise TrainError("schedule: T_max must be at least one step (set schedule.steps or schedule.epochs)")
        self.budget_steps = self._step_budget()
        self.time_budget = float(cfg["budget"]["time_s"]) if cfg["budget"].get("time_s") else math.inf

    def _step_budget(self) -> int:
        """The step the run stops at: T_max, or ``budget.steps`` if that is sooner."""
        steps = self.cfg["budget"].get("steps")
        return min(self.total, int(steps)) if steps else self.total

    def _set_up_networks(self, init: str | Path | None, state: Mapping[str, Any] | None) -> None:
        """Networks and optimisers, fresh or from the saved state (step, history and elapsed time too)."""
        models = _build_networks(self.cfg, self.ct.num_networks, None if state else init, self.seed)
        if self.acfg.max_disp is None:
            self.acfg.max_disp = float(models[0].max_disp)
        self.step_no, self.history, self.elapsed0 = 0, [], 0.0
        if state is not None:
            for m, sd in zip(models, state["nets"]):
                m.load_state_dict(sd)
            self.step_no, self.history, self.elapsed0 = int(state["step"]), list(state["history"]), float(state["elapsed"])
        self.models = [m.to(self.device).train() for m in models]
        o = self.cfg["optim"]
        self.opts = [torch.optim.Adam(m.parameters(), lr=float(o["lr"]), betas=tuple(o["betas"]),
                                      weight_decay=float(o["weight_decay"])) for m in self.models]
        if state is not None:
            for opt, sd in zip(self.opts, state["opts"]):
                opt.load_state_dict(sd)

    # --- schedules
    def R_at(self, s: int) -> float:
        """R(T) of step ``s`` (T in epochs or steps, ``schedule.threshold_unit``)."""
        sch = self.cfg["schedule"]
        if sch["threshold_unit"] == "epoch":
            return occlusion_threshold(s // self.spe, self.total / self.spe, float(sch["tau"]), float(sch["tk_fraction"]))
        return occlusion_threshold(s, self.total, float(sch["tau"]), float(sch["tk_fraction"]))

    def lr_at(self, s: int) -> float:
        o = self.cfg["optim"]
        return learning_rate(s, self.total, float(o["lr"]), float(o["lr_final_ratio"]))

    # --- the loop's steps
    def batches(self) -> Iterator[dict[str, torch.Tensor]]:
        """This rank's batches from the current step to the step budget (a new loader when
        :meth:`replan` changes the budget: the sampler and the schedules follow the run's length)."""
        while self.step_no < self.budget_steps:
            planned = self.budget_steps
            for batch in self._loader():
                yield batch
                if self.budget_steps != planned:
                    break
            else:
                return

    def _loader(self) -> DataLoader:
        d = self.cfg["data"]
        crop = tuple(int(c) for c in d["crop"]) if d["crop"] is not None else None
        workers = int(d["workers"])
        stretch = float(d.get("zoom_stretch", 0.0))
        return DataLoader(
            CropDataset(self.train_set, crop, check_zoom(d.get("zoom"), stretch), stretch),
            batch_sampler=EpochBatchSampler(self.n, self.batch, self.spe, self.budget_steps, self.step_no, self.seed,
                                            self.rank, self.world),
            num_workers=workers, collate_fn=collate, pin_memory=self.device.type == "cuda",
            persistent_workers=False, prefetch_factor=2 if workers > 0 else None,
        )

    def step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One update: the step's lr, the prior's and the camera model's inputs, ``coteach_step``, the averages."""
        step, seed, rank = self.step_no, self.seed, self.rank
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        for opt in self.opts:
            for group in opt.param_groups:
                group["lr"] = self.lr_at(step)
        if self.prior is not None:
            with torch.no_grad():
                batch["prior"] = self.prior(batch["left"], batch["right"])
        if self.camera.enabled and self.ct.mode == "supervised":
            cam_gen = torch.Generator().manual_seed(seed * 1_000_033 + step * 17 + rank)
            batch["left"], batch["right"] = apply_camera(self.camera, batch["left"], batch["right"], cam_gen)
        gen = torch.Generator(device=self.device).manual_seed(seed * 1_000_003 + step * 31 + rank)
        logs = coteach_step(self.nets, self.opts, batch, self.R_at(step), self.ct, self.acfg, gen)
        for avg, model in zip(self.emas, self.models):
            avg.update_parameters(model)
        self.step_no += 1
        return logs

    def log(self, logs: dict[str, float]) -> None:
        """The step's timing, a metrics row every ``log.every`` steps, validation every ``log.val_every``."""
        now = time.monotonic()
        step_s = now - self.t_last  # this step, data wait included
        self.step_seconds.append(step_s)
        inst = self.batch * self.world / max(step_s, 1e-9)
        self.rate = inst if self.rate is None else 0.9 * self.rate + 0.1 * inst
        self.t_last = now
        if not self.is_main:
            return
        step, last = self.step_no, self.step_no == self.budget_steps
        logs.update({"step": step, "epoch": (step - 1) // self.spe, "lr": self.lr_at(step - 1),
                     "pairs_per_s": self.rate, "step_s": step_s})
        if step % int(self.cfg["log"]["every"]) == 0 or last:
            self.history.append(logs)
            self.writer.row(logs)
        if self.val_set is not None and (step % int(self.cfg["log"]["val_every"]) == 0 or last):
            self.validate()
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{logs['loss']:.4f}", R=f"{logs.get('R', 1.0):.2f}", pairs_s=f"{self.rate:.2f}")

    def validate(self) -> None:
        self.last_val = validate(self.saved[0], self.val_set, self.device)
        if self.last_val:
            row = {"step": self.step_no, **self.last_val}
            self.history.append(row)
            self.writer.row(row)

    def validate_at_start(self) -> None:
        if self.is_main and self.val_set is not None and self.cfg["log"]["val_at_start"] and self.step_no == 0:
            self.validate()
        self.t_last = time.monotonic()

    def checkpoint_due(self) -> bool:
        return self.step_no % int(self.cfg["checkpoint"]["every"]) == 0 and self.step_no < self.budget_steps

    def replan_due(self) -> bool:
        """At step ``budget.replan_at`` of a fresh run with a time budget (once)."""
        at = self.cfg["budget"].get("replan_at")
        return (bool(at) and self.step_no == int(at) and len(self.step_seconds) == self.step_no
                and math.isfinite(self.time_budget) and not self.replanned)

    def replan(self) -> None:
        """Re-plan the run's length to fill the time budget at the speed its own steps have run
        (:func:`.schedule.replanned_steps`; rank 0 decides for all): a plan from a calibration
        measured on a busy machine would otherwise end far short of the budget, or be cut by it."""
        b = self.cfg["budget"]
        new = replanned_steps(self.step_no, self.total, self.step_seconds, self.time_budget - (time.monotonic() - self.t0),
                              float(b.get("replan_tolerance") or 0.0), b.get("max_steps"))
        if self.world > 1:
            value = torch.tensor([float(new or 0)], device=self.device)
            dist.broadcast(value, 0)
            new = int(value.item()) or None
        self.replanned = True
        if new is None:
            return
        row = {"step": self.step_no, "replanned_from": self.total, "replanned_to": new,
               "measured_step_s": measured_step_seconds(self.step_seconds)}
        self.history.append(row)
        self.total = new
        self.cfg["schedule"]["steps"] = new
        self.budget_steps = self._step_budget()
        if self.bar is not None:
            self.bar.total = self.budget_steps
            self.bar.refresh()

    def out_of_time(self) -> bool:
        return time.monotonic() - self.t0 > self.time_budget

    def save(self) -> None:
        """state.pt (everything resume needs) and network_a.pt, atomically; rank 0 only."""
        if not self.is_main:
            return
        step = self.step_no
        extra = {"step": step, "total_steps": self.total, "R": self.R_at(step), "lr": self.lr_at(step), "mode": self.ct.mode}
        _save_state(self.out_dir / "state.pt", {
            "format": STATE_FORMAT, "version": STATE_VERSION, "step": step, "total_steps": self.total,
            "config": self.cfg, "nets": [m.state_dict() for m in self.models], "opts": [o.state_dict() for o in self.opts],
            "emas": [e.state_dict() for e in self.emas] if self.emas else None,
            "prior": self.prior.state_dict() if self.prior is not None else None,
            "start_net": self.start_net,
            "history": self.history, "elapsed": self.elapsed0 + time.monotonic() - self.t0,
            "replanned": self.replanned,
        })
        _save_network_a(self.out_dir / "network_a.pt", self.saved[0], self.cfg, self.train_set, step, extra)

    def close_progress(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def finish(self) -> None:
        """The last save, the logs closed, and every rank past the end together."""
        self.save()
        if self.writer is not None:
            self.writer.close()
        if self.world > 1:
            dist.barrier()

    def result(self) -> TrainResult:
        return TrainResult(self.out_dir / "network_a.pt", self.out_dir / "state.pt", self.step_no, self.total,
                           self.interrupted, self.history, self.last_val, self.saved)


def _with_proxy_labels(train_set: Dataset, proxy_cfg: Mapping[str, Any] | None, model: torch.nn.Module,
                       state: Mapping[str, Any] | None) -> tuple[Dataset, dict | None]:
    """``train_set`` with SGBM proxy labels (``coteach.proxy``), and the state dict of the network the
    ``agree_network`` test compares with (None when off): network A as the run starts (on resume, the
    saved one, so the labels stay the same)."""
    from cot_stereo_ros.proxy import ProxyConfig, ProxyLabelDataset, labelled

    if isinstance(train_set, ProxyLabelDataset) and not train_set.as_truth:  # labelled by the caller already
        return train_set, None
    try:
        pcfg = ProxyConfig.from_dict(proxy_cfg)
        start = None
        if pcfg.agree_network is not None:
            start = copy.deepcopy(model)
            if state is not None and state.get("start_net") is not None:
                start.load_state_dict(state["start_net"])
        return labelled(train_set, pcfg, start), (start.state_dict() if start is not None else None)
    except ValueError as exc:
        raise TrainError(str(exc)) from None


def weight_averages(models: Sequence[torch.nn.Module], decay: Any, state: Mapping[str, Any] | None) -> list[Any]:
    """``optim.ema``: an exponential moving average of each network's weights (and buffers),
    ``torch.optim.swa_utils.AveragedModel``; empty when off. Averaging damps the step-to-step noise
    of small-batch adaptation; the average is what gets validated and saved."""
    if decay is None:
        return []
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    emas = [AveragedModel(m, multi_avg_fn=get_ema_multi_avg_fn(float(decay)), use_buffers=True) for m in models]
    if state is not None and state.get("emas"):
        for e, sd in zip(emas, state["emas"]):
            e.load_state_dict(sd)
    return emas


def prior_network(model: torch.nn.Module, weight: float, state: Mapping[str, Any] | None) -> torch.nn.Module | None:
    """``coteach.l3``: a frozen copy of network A as it starts (the init checkpoint), whose disparity
    the occluded-pixel prior holds the dropped pixels near; kept in ``state.pt`` for resume. None when off."""
    if weight <= 0:
        return None
    prior = copy.deepcopy(model).eval()
    if state is not None and state.get("prior") is not None:
        prior.load_state_dict(state["prior"])
    for p in prior.parameters():
        p.requires_grad_(False)
    return prior


def _agree_stop(local: bool, world: int, device: torch.device) -> bool:
    if world <= 1:
        return local
    flag = torch.tensor([1.0 if local else 0.0], device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item() > 0)


def describe_dataset(ds: Dataset) -> str:
    """Provenance text of a training set (its own ``describe()``; subsets and concatenations of them)."""
    from torch.utils.data import ConcatDataset, Subset

    if isinstance(ds, ConcatDataset):
        return " + ".join(describe_dataset(d) for d in ds.datasets)
    if isinstance(ds, Subset):
        return f"{describe_dataset(ds.dataset)}, {len(ds)} of them"
    describe = getattr(ds, "describe", None)
    return describe() if callable(describe) else f"{type(ds).__name__} ({len(ds)} pairs)"


def _save_network_a(path: Path, model: torch.nn.Module, cfg: Mapping[str, Any], train_set: Dataset, step: int,
                    extra: dict[str, Any]) -> None:
    from ..models.checkpoint import save_checkpoint

    data = describe_dataset(train_set)
    recipe = {"mode": cfg["coteach"]["mode"], "coteach": dict(cfg["coteach"]), "schedule": dict(cfg["schedule"]),
              "optim": dict(cfg["optim"]), "batch_size": cfg["data"]["batch_size"], "crop": cfg["data"]["crop"],
              "seed": cfg.get("seed", 0)}
    if cfg["data"].get("zoom") is not None:
        recipe["zoom"], recipe["zoom_stretch"] = cfg["data"]["zoom"], cfg["data"].get("zoom_stretch", 0.0)
    for section in ("camera", "proxy"):  # the data-side settings, where a run used them
        if (section == "camera" and (cfg.get("camera") or {}).get("enabled")) or \
                (section == "proxy" and (cfg["coteach"].get("proxy") or cfg.get("dataset", {}).get("proxy_sources"))):
            recipe[section] = dict(cfg.get(section) or {})
    # "torch" given as a plain str: torch.__version__ is a TorchVersion, which weights_only loading refuses
    prov = {"data": data, "steps": step, "recipe": recipe, "torch": str(torch.__version__)}
    save_checkpoint(path, model, provenance=prov, extra=extra)


class _Logger:
    """metrics.csv (one column per key ever seen; rewritten atomically) and TensorBoard scalars."""

    def __init__(self, out_dir: Path, tensorboard: bool, start_step: int) -> None:
        self.path = out_dir / "metrics.csv"
        self.rows: list[dict[str, Any]] = []
        if start_step > 0 and self.path.is_file():  # resumed: keep the rows up to the saved step
            with open(self.path, newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if int(float(r.get("step") or 0)) <= start_step]
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out_dir / "tb"))

    def row(self, values: Mapping[str, Any]) -> None:
        self.rows.append(dict(values))
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        with atomic_write(self.path, "w") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(self.rows)
        if self.tb is not None:
            step = int(values["step"])
            for k, v in values.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
