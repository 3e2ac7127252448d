"""Online adaptation: a background learner that adapts the node's network while it drives.

``OnlineLearner(engine, settings)`` runs in a thread of its own beside the node's inference
worker. The node offers it every ``every_n_frames``-th frame it publishes; the learner

1. **admits** the pair (after every ``step.steps_per_admission`` steps, the newest frame offered)
   into a :class:`~.reservoir.PairReservoir` (at the engine's inference
   scale; near-duplicates skipped; every few pairs held out), computing its SGBM proxy labels once;
   (the labelling runs outside the engine's lock: a second of SGBM at 1242x375 would otherwise hold
   a frame back that long; it counts against the share);
2. **steps**: one step of the adaptation recipe (``training.coteach.coteach_step``: one network on
   proxy labels by default, co-teaching of two networks if ``config/online.yaml`` says so) on a
   random crop of reservoir pairs, holding the engine's lock, so it never runs during an inference
   and the two never compete for the cores; before a step it waits (up to ``step.yield_s``) while a
   frame is being processed or waiting;
3. **checks** every ``check.every_steps`` steps: the candidate (the moving average of the learner's
   weights) and the weights in use are scored on the held-out pairs (:mod:`.check`: photometric
   error, left-right failures and, when the recipe uses proxy labels, the D1 against the held-out
   pairs' own labels). A candidate no worse is **handed over** (``engine.load_weights``,
   between two frames) and the weights version goes up; a worse one is refused, the learner goes
   back to the weights in use, and ``check.max_failures`` refusals in a row pause adaptation;
4. keeps to ``max_share`` of the wall-clock time: after each piece of work that took t seconds it
   rests ``t (1 - share) / share``.

The weights in use are saved (checkpoint format, with provenance: steps, frames, time) atomically
every ``save_every_s`` and at :meth:`stop`. Nothing here imports rclpy; the node owns the
parameters and diagnostics (``cot_stereo_ros.ros.node``).
"""
from __future__ import annotations

import collections
import copy
import dataclasses
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from cot_stereo_ros.adaptation.check import Score, score, verdict
from cot_stereo_ros.adaptation.recipe import online_settings
from cot_stereo_ros.adaptation.reservoir import PairReservoir

SHARE_WINDOW_S = 30.0  # the measured share of compute is over this window


class OnlineError(ValueError):
    """Online adaptation cannot run with this engine or these settings."""


@dataclasses.dataclass(frozen=True)
class OnlineSettings:
    """The node's ``adapt.*`` parameters the learner reads (changeable while it runs)."""

    max_share: float  # largest share of wall-clock time the learner may take, in (0, 1]
    lr: float  # Adam learning rate
    save_path: str = ""  # where the weights in use are saved ("" = not saved)
    save_every_s: float = 300.0

    def __post_init__(self) -> None:
        if not 0.0 < self.max_share <= 1.0:
            raise OnlineError(f"adapt.max_share must be in (0, 1], got {self.max_share!r}")
        if not self.lr > 0:
            raise OnlineError(f"adapt.lr must be > 0, got {self.lr!r}")
        if not self.save_every_s > 0:
            raise OnlineError(f"adapt.save_every_s must be > 0, got {self.save_every_s!r}")


class DutyCycle:
    """Keeps a worker to a share of wall-clock time: after work of t s, rest t (1 - share) / share."""

    def __init__(self, share: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.share, self._clock = share, clock
        self._next_start = 0.0
        self._work: collections.deque[tuple[float, float]] = collections.deque()
        self._since = clock()

    def rest_left(self) -> float:
        """Seconds to wait before the next piece of work may start (0: now)."""
        return max(0.0, self._next_start - self._clock())

    def add(self, start: float, end: float) -> None:
        """Record work from ``start`` to ``end`` (clock seconds)."""
        t = max(end - start, 0.0)
        self._next_start = max(self._next_start, end) + t * (1.0 - self.share) / self.share  # rests add up
        self._work.append((start, end))
        while self._work and self._work[0][1] < end - SHARE_WINDOW_S:
            self._work.popleft()

    def measured(self) -> float:
        """Share of the last ``SHARE_WINDOW_S`` seconds (or since start) spent working."""
        now = self._clock()
        lo = max(now - SHARE_WINDOW_S, self._since)
        busy = sum(max(0.0, min(e, now) - max(s, lo)) for s, e in self._work)
        return busy / max(now - lo, 1e-6)


def unavailable_reason(engine: Any) -> str | None:
    """Why online adaptation cannot run with ``engine``, or None (the node asks before enabling)."""
    from cot_stereo_ros.engine import StereoEngine

    if not isinstance(engine, StereoEngine) or engine.model is None or engine.backend != "torch":
        return ("online adaptation needs the torch backend (backend:=torch): the learner trains the network "
                "the engine serves")
    return None


class OnlineLearner:
    """The background learner; see the module doc. ``busy()`` says whether a frame is in progress
    or waiting (the learner yields to it); ``log(level, text)`` reports ('info' | 'warn')."""

    def __init__(self, engine: Any, settings: OnlineSettings, config: Mapping[str, Any] | None = None,
                 busy: Callable[[], bool] = lambda: False,
                 log: Callable[[str, str], None] = lambda level, text: None) -> None:
        from cot_stereo_ros.engine import StereoEngine
        from cot_stereo_ros.proxy import ProxyConfig
        from cot_stereo_ros.training.augment import AugmentConfig
        from cot_stereo_ros.training.coteach import CoTeachConfig

        reason = unavailable_reason(engine)
        if reason is not None:
            raise OnlineError(reason)
        self.engine, self.settings, self._busy, self._log = engine, settings, busy, log
        cfg = online_settings(config)
        self.cfg = cfg
        res, step, check, train = cfg["reservoir"], cfg["step"], cfg["check"], cfg["train"]
        self.ct = CoTeachConfig.from_dict(train["coteach"])
        if self.ct.mode == "supervised":
            raise OnlineError("online adaptation has no ground truth: train.coteach.mode must be coteach or single")
        self.acfg = AugmentConfig.from_dict(train.get("augment"))
        self.proxy_cfg = ProxyConfig.from_dict(train.get("proxy")) if self.ct.proxy > 0 else None
        self.reservoir = PairReservoir(int(res["capacity"]), float(res["recent_share"]), int(res["held_out"]),
                                       int(res["held_out_every"]), float(res["min_change"]), int(cfg["seed"]))
        self._min_pairs = max(int(res["min_train_pairs"]), int(step["batch_size"]))
        self._batch, self._crop = int(step["batch_size"]), tuple(int(x) for x in step["crop"])
        self._horizon, self._yield_s = int(step["threshold_steps"]), float(step["yield_s"])
        self._steps_per_admission = int(step["steps_per_admission"])
        self._check_every, self._max_failures = int(check["every_steps"]), int(check["max_failures"])
        self._tolerance = float(check["tolerance"])
        self._lr_tolerance = None if check.get("lr_failure_tolerance") is None else float(check["lr_failure_tolerance"])
        self._proxy_tolerance = None if check.get("proxy_tolerance") is None else float(check["proxy_tolerance"])
        self._schedule = train["schedule"]
        self._optim = train["optim"]
        self._noise = float(train["init"]["noise"])
        self._rng = np.random.default_rng(int(cfg["seed"]))

        self.device = engine.device
        self.start_weights = engine.weights()
        self._served = self.start_weights  # the weights the engine serves now
        self._start_meta = dict(engine.meta)
        self._build_learner(self.start_weights)
        scorer_model = copy.deepcopy(engine.model).eval()
        self._scorer = StereoEngine(scorer_model, device=str(self.device), occlusion="lrcheck")
        self._served_score: tuple[tuple[int, int], Score] | None = None  # (held-out version, weights version)
        self._start_score: tuple[int, Score] | None = None  # the starting weights' (held-out version)

        self._duty = DutyCycle(settings.max_share)
        self._inbox: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(maxlen=1)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._enabled = threading.Event()
        self._reset_requested = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # guards the counters below
        self.steps = 0  # steps since the start (or the last reset)
        self.total_steps = 0
        self.version = 0  # weights version in use: 0 = the starting weights, +1 per hand-over
        self.handovers = self.refused = self.failures_in_row = 0
        self.paused_reason = ""
        self.frames_offered = 0
        self.last_loss = float("nan")
        self.last_check = "none yet"
        self.last_save = ""
        self.time_s = 0.0  # compute time spent learning (steps, checks, labels)
        self._t_saved = time.monotonic()
        self._steps_since_admission = 0

    # -- control (any thread) -------------------------------------------------------------------
    def start(self) -> None:
        """Start the learner thread. Lowers the interpreter's thread switch interval to
        ``gil_switch_interval_s``: a training step is hundreds of short torch calls, each giving
        the GIL back, and with the default 5 ms the subscription callbacks' Python work stalls it
        (and the engine lock it holds) for seconds (docs/EXPERIMENTS.md, "Online adaptation")."""
        interval = self.cfg.get("gil_switch_interval_s")
        if interval and interval < sys.getswitchinterval():
            sys.setswitchinterval(float(interval))
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="online_adaptation", daemon=True)
            self._thread.start()

    def set_enabled(self, on: bool) -> None:
        """Start or stop stepping (frames are only admitted while enabled). Enabling clears a pause."""
        if on:
            self.paused_reason, self.failures_in_row = "", 0
            self._enabled.set()
        else:
            self._enabled.clear()
        self._wake.set()

    @property
    def enabled(self) -> bool:
        return self._enabled.is_set()

    def update(self, settings: OnlineSettings) -> None:
        """New ``adapt.*`` values (share, lr, saving) from the next step on."""
        self.settings = settings
        self._duty.share = settings.max_share

    def reset(self) -> None:
        """Return to the starting weights (engine and learner), between two frames."""
        self._reset_requested.set()
        self._wake.set()

    def offer(self, left: np.ndarray, right: np.ndarray) -> None:
        """A frame pair the node has just published (never blocks; an unadmitted older one is replaced)."""
        if not self.enabled:
            return
        self._inbox.append((np.array(left, copy=True), np.array(right, copy=True)))
        self.frames_offered += 1
        self._wake.set()

    def stop(self, timeout: float = 10.0) -> Path | None:
        """Stop the thread (after the step in progress) and save the weights in use (if save_path)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        return self.save()

    def status(self) -> dict[str, Any]:
        """Counters for diagnostics."""
        with self._lock:
            state = ("paused: " + self.paused_reason) if self.paused_reason else ("on" if self.enabled else "off")
            return {"state": state, "steps": self.total_steps, "version": self.version, "handovers": self.handovers,
                    "refused": self.refused, "share": self._duty.measured(), "last_loss": self.last_loss,
                    "last_check": self.last_check, "frames_offered": self.frames_offered,
                    "frames_admitted": self.reservoir.admitted, "train_pairs": len(self.reservoir),
                    "held_out_pairs": len(self.reservoir.held_out()), "last_save": self.last_save,
                    "time_s": self.time_s}

    def save(self, path: str | Path | None = None) -> Path | None:
        """Write the weights in use, with provenance, atomically to ``path`` (default: save_path)."""
        from cot_stereo_ros.models import save_checkpoint

        target = path or self.settings.save_path
        if not target:
            return None
        model = copy.deepcopy(self._scorer.model).cpu()
        model.load_state_dict(self._served)
        start_prov = dict(self._start_meta.get("provenance") or {})
        prov = {"source": "disparity_node online adaptation", "started_from": str(self._start_meta.get("path", "")),
                "online": {"version": self.version, "steps": self.total_steps, "handovers": self.handovers,
                           "refused": self.refused, "frames_offered": self.frames_offered,
                           "frames_admitted": self.reservoir.admitted, "compute_s": round(self.time_s, 1)},
                "start_provenance": start_prov}
        if "steps" in start_prov:
            prov["steps"] = start_prov["steps"]
        out = save_checkpoint(Path(target).expanduser(), model, provenance=prov)
        self.last_save = f"version {self.version} to {out}"
        self._t_saved = time.monotonic()
        return out

    # -- the learner thread ---------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception as exc:  # never take the node down: pause and say why
                self._pause(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:200])

    def _tick(self) -> None:
        if self._reset_requested.is_set():
            self._reset_requested.clear()
            self._do_reset()
        if self.settings.save_path and time.monotonic() - self._t_saved > self.settings.save_every_s:
            self.save()
        if not self.enabled or self.paused_reason:
            self._inbox.clear()
            self._wait(0.2)
            return
        rest = self._duty.rest_left()
        if rest > 0:
            self._wait(min(rest, 0.2))
            return
        ready = len(self.reservoir) >= self._min_pairs
        if self._inbox and (not ready or self._steps_since_admission >= self._steps_per_admission):
            self._yield_to_frames()
            self._timed(self._admit, *self._inbox.popleft())  # SGBM labels: OpenCV, outside the engine's lock
            self._steps_since_admission = 0
            return
        if not ready:
            self._wait(0.2)
            return
        self._yield_to_frames()
        with self.engine.exclusive():  # waiting for the frame in progress is neither work nor rest
            self._timed(self._step)
        self._steps_since_admission += 1
        if self.steps % self._check_every == 0:
            self._check_and_hand_over()

    def _wait(self, seconds: float) -> None:
        self._wake.wait(seconds)
        self._wake.clear()

    def _timed(self, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = time.monotonic()
        try:
            return fn(*args)
        finally:
            t1 = time.monotonic()
            self._duty.add(t0, t1)
            self.time_s += t1 - t0

    def _yield_to_frames(self) -> None:
        deadline = time.monotonic() + self._yield_s
        while self._busy() and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(0.005)

    def _admit(self, left: np.ndarray, right: np.ndarray) -> None:
        """Into the reservoir at the engine's inference scale, with proxy labels."""
        from cot_stereo_ros.engine import scale_images

        left, right = scale_images(np.stack([left, right]), float(getattr(self.engine, "scale", 1.0)))
        entries = self.reservoir.train_entries() or self.reservoir.held_out()
        if entries and entries[0].left.shape != left.shape:
            self._log("warn", f"online adaptation: frame size changed ({entries[0].left.shape[1]}x"
                      f"{entries[0].left.shape[0]} -> {left.shape[1]}x{left.shape[0]}): the pair memory starts over")
            self.reservoir.clear()
        self.reservoir.offer(left, right, (lambda: self._labels(left, right)) if self.proxy_cfg is not None else None)

    def _labels(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        """SGBM proxy labels of an admitted pair, in a disparity range the image can hold."""
        from cot_stereo_ros.confident import fit_to_width, proxy_labels

        d, ok = proxy_labels(left, right, fit_to_width(self.proxy_cfg, left.shape[1]))
        return {"proxy": d, "proxy_valid": ok}

    # -- the learning step ----------------------------------------------------------------------
    def _build_learner(self, weights: Mapping[str, torch.Tensor]) -> None:
        """Networks, optimisers, moving average and prior network, all from ``weights``."""
        from cot_stereo_ros.training.trainer import perturb_, prior_network, weight_averages

        nets = []
        for i in range(self.ct.num_networks):
            net = copy.deepcopy(self.engine.model)
            net.load_state_dict(weights)
            if i == 1:
                perturb_(net, self._noise, int(self.cfg["seed"]) + 1)
            nets.append(net.to(self.device).train())
        self.nets = nets
        self.opts = [torch.optim.Adam(n.parameters(), lr=self.settings.lr, betas=tuple(self._optim["betas"]),
                                      weight_decay=float(self._optim["weight_decay"])) for n in nets]
        self.emas = weight_averages(nets[:1], self._optim.get("ema"), None)
        self.prior = prior_network(nets[0], self.ct.l3, None)

    def _batch_of(self, entries: list) -> dict[str, torch.Tensor]:
        """A shared-size random crop of each entry, stacked, on the learner's device."""
        h, w = entries[0].left.shape[:2]
        ch, cw = min(self._crop[0], h), min(self._crop[1], w)
        from cot_stereo_ros.engine import image_tensor

        crops: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        for e in entries:
            y0, x0 = int(self._rng.integers(0, h - ch + 1)), int(self._rng.integers(0, w - cw + 1))
            win = (slice(y0, y0 + ch), slice(x0, x0 + cw))
            crops["left"].append(e.left[win])
            crops["right"].append(e.right[win])
            for key in ("proxy", "proxy_valid"):
                if key in e.extras:
                    crops[key].append(e.extras[key][win][None])
        return {k: (image_tensor(np.stack(v)) if k in ("left", "right") else torch.from_numpy(np.stack(v))).to(self.device)
                for k, v in crops.items()}

    def _step(self) -> dict[str, float]:
        """One step of the recipe (Algorithm 1, lines 4-8) on reservoir pairs."""
        from cot_stereo_ros.training.coteach import coteach_step
        from cot_stereo_ros.training.schedule import occlusion_threshold

        batch = self._batch_of(self.reservoir.sample(self._batch, self._rng))
        if self.prior is not None:
            with torch.no_grad():
                batch["prior"] = self.prior(batch["left"], batch["right"])
        for opt in self.opts:
            for group in opt.param_groups:
                group["lr"] = self.settings.lr
        R = occlusion_threshold(self.steps, self._horizon, float(self._schedule["tau"]),
                                float(self._schedule["tk_fraction"]))
        gen = torch.Generator(device=self.device).manual_seed(int(self.cfg["seed"]) * 1_000_003 + self.total_steps)
        logs = coteach_step(self.nets, self.opts, batch, R, self.ct, self.acfg, gen)
        for avg in self.emas:
            avg.update_parameters(self.nets[0])
        with self._lock:
            self.steps += 1
            self.total_steps += 1
            self.last_loss = float(logs["loss"])
        return logs

    # -- the check and the hand-over ------------------------------------------------------------
    def candidate(self) -> dict[str, torch.Tensor]:
        """The weights a hand-over would serve: the moving average of network A (or A itself)."""
        src = self.emas[0].module if self.emas else self.nets[0]
        return {k: v.detach().to("cpu", copy=True) for k, v in src.state_dict().items()}

    def _score(self, weights: Mapping[str, torch.Tensor], pairs: list, labels: list) -> Score:
        self._scorer.model.load_state_dict(weights)
        engine, scorer = self.engine, self._scorer

        class _Shared:  # each scoring inference holds the node engine's lock, one frame at a time
            def infer(self, left: np.ndarray, right: np.ndarray):
                with engine.exclusive():
                    return scorer.infer(left, right)

        return score(_Shared(), pairs, labels=labels)

    def _check_and_hand_over(self) -> None:
        """Score the candidate on the held-out pairs; hand it over unless it is worse.

        Worse: a photometric error above the weights in use by more than ``check.tolerance``
        (relative), a left-right failure fraction above the *starting* weights' by more than
        ``check.lr_failure_tolerance`` (absolute: many small hand-overs cannot add up past it), or a
        D1 against the held-out pairs' proxy labels above the weights in use or the starting
        weights by more than ``check.proxy_tolerance`` points.
        """
        held = self.reservoir.held_out()
        if not held:
            with self._lock:
                self.last_check = "waiting for held-out pairs"
            return
        pairs = [(e.left, e.right) for e in held]
        labels = [(e.extras["proxy"], e.extras["proxy_valid"]) if "proxy" in e.extras else None for e in held]
        version_now = self.reservoir.held_out_version
        cand_weights = self.candidate()
        start, served, cand = self._timed(self._scores, pairs, labels, version_now, cand_weights)
        tol, lr_tol, proxy_tol = self._tolerance, self._lr_tolerance, self._proxy_tolerance
        worse = (verdict(served, cand, tol, proxy_tolerance=proxy_tol) == "worse"
                 or verdict(start, cand, float("inf"), lr_tol, proxy_tol) == "worse")
        text = (f"photometric {served.l1_in_view:.3f} -> {cand.l1_in_view:.3f}, left-right failures "
                f"{served.lr_failures:.3f} -> {cand.lr_failures:.3f} (start {start.lr_failures:.3f})")
        if cand.proxy_d1 is not None and served.proxy_d1 is not None and start.proxy_d1 is not None:
            text += f", D1 against SGBM's confident matches {served.proxy_d1:.2f} -> {cand.proxy_d1:.2f} % " \
                    f"(start {start.proxy_d1:.2f})"
        text += f" on {cand.pairs} held-out pairs"
        if worse:
            self._refuse(f"refused ({text})")
            return
        self.engine.load_weights(cand_weights)
        with self._lock:
            self._served = cand_weights
            self.version += 1
            self.handovers += 1
            self.failures_in_row = 0
            self.last_check = f"handed over version {self.version} ({text})"
            self._served_score = ((version_now, self.version), cand)

    def _scores(self, pairs: list, labels: list, version_now: int,
                cand_weights: Mapping[str, torch.Tensor]) -> tuple[Score, ...]:
        """Scores of the starting weights, the weights in use (both kept while the held-out set and
        the version stay) and the candidate on the held-out pairs."""
        if self._start_score is None or self._start_score[0] != version_now:
            self._start_score = (version_now, self._score(self.start_weights, pairs, labels))
        if self._served_score is None or self._served_score[0] != (version_now, self.version):
            self._served_score = ((version_now, self.version), self._score(self._served, pairs, labels))
        return self._start_score[1], self._served_score[1], self._score(cand_weights, pairs, labels)

    def _refuse(self, text: str) -> None:
        with self._lock:
            self.refused += 1
            self.failures_in_row += 1
            self.last_check = text
            failures = self.failures_in_row
        self._build_learner(self._served)  # start again from the weights in use
        if failures >= self._max_failures:
            self._pause(f"{failures} candidates in a row scored worse than the weights in use on held-out pairs "
                        "(adapt.reset or re-enabling resumes)")

    def _pause(self, reason: str) -> None:
        with self._lock:
            self.paused_reason = reason
        self._log("warn", f"online adaptation paused: {reason}; the node keeps serving weights version {self.version}")

    def _do_reset(self) -> None:
        self.engine.load_weights(self.start_weights)
        self._build_learner(self.start_weights)
        with self._lock:
            self._served = self.start_weights
            self.version = 0
            self.steps = self.failures_in_row = 0
            self.paused_reason = ""
            self.last_check = "reset to the starting weights"
            self._served_score = None
        self._log("info", "online adaptation: back to the starting weights (adapt.reset)")
