"""Inference profiles: one switch for the settings that trade accuracy for speed (torch-free).

``profile`` sets seven engine options together; any of them given explicitly (a ROS parameter
passed at start-up, a CLI flag) overrides the profile's value:

| profile | scale | precision | fill_inconsistent | occlusion | fuse_sgbm | fuse_bm | fuse_sgbm_config |
|---|---|---|---|---|---|---|---|
| ``accurate`` (the defaults) | 1.0 | auto | true | range | true | false | (the shipped fusion) |
| ``balanced`` | 0.8 | fastest | true | range | true | false | ``config/fusion_balanced.yaml`` |
| ``realtime`` | auto | fastest | false | none | true | false | ``config/fusion_realtime.yaml`` |

- *fastest* precision: fp16 on CUDA, bf16 on a CPU with native bfloat16 (AVX512-BF16 / AMX:
  1.1-1.3x faster at the same accuracy, docs/EXPERIMENTS.md), fp32 otherwise.
- *auto* scale (realtime): the largest of :data:`REALTIME_SCALES` at which one view of the network
  and the profile's fusion together take at most :data:`REALTIME_BUDGET` (0.9) of OpenCV SGBM's
  time on the same frame (grey), measured once on the first frame in alternating blocks
  (:func:`pick_realtime_scale`); 0.5 if none does, and where even 0.5 with the fusion takes longer
  than SGBM (:data:`REALTIME_LIMIT`), the fusion is switched off and the scale measured again
  (:func:`pick_realtime_setting`). A fixed ``scale`` skips the measurement.
- ``fuse_sgbm`` (accurate): OpenCV SGBM's confident matches replace the network's disparity where
  they pass the proxy labels' tests, and its unfiltered match elsewhere where its census cost is
  clearly lower, then the planes of image segments (``StereoEngine(fuse_sgbm=True)``; three SGBM
  runs and a segmentation per pair).
- ``fuse_sgbm`` in realtime, with :data:`REALTIME_FUSION`: one SGBM run on the grey views at half
  resolution (a fifth to a third of full SGBM's time), its confident matches (OpenCV's own checks and
  the proxy tests but the mirrored left-right check) in the network's place; no census choice,
  no planes. At the lower network scale it leaves, the fused output is better on every real group
  and worse on the synthetic scenes (docs/EXPERIMENTS.md, "SGBM at half resolution in realtime").
- ``fuse_sgbm`` in balanced, with :data:`BALANCED_FUSION`: SGBM on the colour views at half
  resolution and on the mirrored pair (the left-right check), its confident matches in the
  network's place, then the fill; no census choice, no planes (docs/EXPERIMENTS.md, "SGBM at half
  resolution in balanced"; OpenCV StereoBM's matches, ``fuse_bm``, before).
- ``fuse_bm``: the same with OpenCV StereoBM's (one run, about a third of SGBM's time).

The CPU capability check is injectable (``bf16=``) so tests cover machines with and without it.
"""
from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

PROFILES = ("accurate", "balanced", "realtime")
KEYS = ("scale", "precision", "fill_inconsistent", "occlusion", "fuse_sgbm", "fuse_bm", "fuse_sgbm_config")
REALTIME_FUSION = "fusion_realtime.yaml"  # the realtime profile's fuse_sgbm_config, shipped in config/
BALANCED_FUSION = "fusion_balanced.yaml"  # the balanced profile's
REALTIME_SCALES = (1.0, 0.9, 0.8, 0.75, 0.7, 0.6, 0.5)
# The one-view pass may take this share of SGBM's time at start-up: a margin for the host's noise, which
# moved the start-up ratio by 10-25 % against bench_latency's multi-round figure (docs/BENCHMARKS.md, "Node").
REALTIME_BUDGET = 0.9
# With its fusion, realtime may end at its smallest scale above that budget; above SGBM's time itself it
# drops the fusion instead (the profile's promise before its accuracy): pick_realtime_setting.
REALTIME_LIMIT = 1.0
_TABLE: dict[str, dict[str, Any]] = {
    "accurate": {"scale": 1.0, "precision": "auto", "fill_inconsistent": True, "occlusion": "range", "fuse_sgbm": True,
                 "fuse_bm": False, "fuse_sgbm_config": None},
    "balanced": {"scale": 0.8, "precision": "fastest", "fill_inconsistent": True, "occlusion": "range",
                 "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": BALANCED_FUSION},
    "realtime": {"scale": "auto", "precision": "fastest", "fill_inconsistent": False, "occlusion": "none",
                 "fuse_sgbm": True, "fuse_bm": False, "fuse_sgbm_config": REALTIME_FUSION},
}


class ProfileError(ValueError):
    """An unknown profile."""


def cpu_flags(path: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags (Linux /proc/cpuinfo; empty where unreadable)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_has_bf16(flags: Iterable[str] | None = None) -> bool:
    """Native bfloat16 arithmetic (AVX512-BF16 or AMX-BF16)."""
    f = cpu_flags() if flags is None else set(flags)
    return bool(f & {"avx512_bf16", "amx_bf16"})


def fastest_precision(device: str = "cpu", bf16: bool | None = None) -> tuple[str, str]:
    """(precision, why) of the fastest arithmetic this device has at the network's accuracy."""
    if str(device).startswith("cuda"):
        return "fp16", "CUDA: fp16 autocast"
    if cpu_has_bf16() if bf16 is None else bf16:
        return "bf16", "the CPU has native bfloat16 (AVX512-BF16/AMX)"
    return "fp32", "the CPU has no native bfloat16 (AVX512-BF16/AMX), so float32"


@dataclass
class Resolved:
    """A profile's engine settings (``scale`` may be "auto": measure on the first frame) and why."""

    profile: str
    settings: dict[str, Any]
    reasons: list[str] = field(default_factory=list)

    def summary(self) -> str:
        s = self.settings
        return (f"profile {self.profile}: scale {s['scale']}, precision {s['precision']}, fill_inconsistent "
                f"{str(s['fill_inconsistent']).lower()}, occlusion {s['occlusion']}, fuse_sgbm "
                f"{str(s['fuse_sgbm']).lower()}, fuse_bm {str(s['fuse_bm']).lower()}" +
                (f", fuse_sgbm_config {s['fuse_sgbm_config']}" if s["fuse_sgbm"] and s.get("fuse_sgbm_config") else "") +
                (f" ({'; '.join(self.reasons)})" if self.reasons else ""))


def resolve_profile(profile: str, explicit: Mapping[str, Any] | None = None, device: str = "cpu",
                    bf16: bool | None = None) -> Resolved:
    """The settings of ``profile`` with the explicitly given ones (keys of :data:`KEYS`) on top."""
    if profile not in PROFILES:
        raise ProfileError(f"profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    settings = dict(_TABLE[profile])
    reasons: list[str] = []
    given = {k: v for k, v in (explicit or {}).items() if k in KEYS and v is not None and v != ""}
    if settings["precision"] == "fastest" and "precision" not in given:
        settings["precision"], why = fastest_precision(device, bf16)
        reasons.append(f"precision {settings['precision']}: {why}")
    if settings["scale"] == "auto" and "scale" not in given:
        reasons.append("scale: the largest at which one view (with the fusion, if on) takes no longer than SGBM, "
                       "measured on the first frame")
    for k, v in given.items():
        if settings.get(k) != v:
            reasons.append(f"{k} {v} given explicitly")
        settings[k] = v
    for on, other in (("fuse_sgbm", "fuse_bm"), ("fuse_bm", "fuse_sgbm")):  # an explicit matcher replaces the profile's
        if given.get(on) is True and other not in given and settings[other]:
            settings[other] = False
            reasons.append(f"{other} false: {on} given")
    if settings["precision"] == "fastest":  # only when given as such
        settings["precision"] = fastest_precision(device, bf16)[0]
    if settings["fuse_sgbm_config"] in (REALTIME_FUSION, BALANCED_FUSION) and "fuse_sgbm_config" not in given:
        from .config import config_path  # a shipped file: its path in this installation

        settings["fuse_sgbm_config"] = str(config_path(settings["fuse_sgbm_config"]))
    return Resolved(profile, settings, reasons)


def _median_time(fn: Callable[[], Any], runs: int, timer: Callable[[], float]) -> float:
    times = []
    for _ in range(runs):
        t0 = timer()
        fn()
        times.append(timer() - t0)
    return statistics.median(times)


def pick_realtime_scale(run_network: Callable[[float], Any], run_sgbm: Callable[[], Any], runs: int = 3,
                        scales: Iterable[float] = REALTIME_SCALES,
                        timer: Callable[[], float] = time.perf_counter, rounds: int = 3,
                        budget: float = REALTIME_BUDGET) -> tuple[float, dict[str, Any]]:
    """The largest scale whose one-view pass (``run_network(scale)``) takes at most ``budget``
    times SGBM's time (``run_sgbm()``); the smallest scale if none does. Per scale, after one
    warm-up of each, ``rounds`` rounds of ``runs`` SGBM runs then ``runs`` network runs; the verdict is the median
    over rounds of the two blocks' ratio, so that the host's drift between rounds cancels (the
    protocol of ``bench/bench_latency.py``). Returns (scale, {"sgbm_s": median SGBM time,
    "network_s": {scale: median time}, "ratio": {scale: median ratio}})."""
    scales = sorted(scales, reverse=True)
    if not scales:
        raise ValueError("pick_realtime_scale needs at least one scale")
    run_sgbm()
    sgbm_times: list[float] = []
    timings: dict[float, float] = {}
    ratios: dict[float, float] = {}
    for s in scales:
        run_network(s)
        blocks = []
        for _ in range(max(1, rounds)):
            sgbm = _median_time(run_sgbm, runs, timer)
            network = _median_time(lambda: run_network(s), runs, timer)
            sgbm_times.append(sgbm)
            blocks.append((network, network / sgbm if sgbm > 0 else float("inf")))
        timings[s] = statistics.median(t for t, _ in blocks)
        ratios[s] = statistics.median(r for _, r in blocks)
        if ratios[s] <= budget:
            break
    chosen = s if ratios[s] <= budget else scales[-1]
    return chosen, {"sgbm_s": statistics.median(sgbm_times), "network_s": timings, "ratio": ratios}


def pick_realtime_setting(run: Callable[[float, bool], Any], run_sgbm: Callable[[], Any], fused: bool,
                          limit: float = REALTIME_LIMIT, **kwargs: Any) -> tuple[float, bool, dict[str, Any]]:
    """:func:`pick_realtime_scale` of ``run(scale, fused)`` (``fused``: with the profile's fusion of
    classical matches); where even the smallest scale with the fusion takes more than ``limit``
    times SGBM's time, the same without it. Returns (scale, fused, timings; with the fusion dropped,
    the timings with it under "fused")."""
    scale, timing = pick_realtime_scale(lambda s: run(s, fused), run_sgbm, **kwargs)
    if not fused or timing["ratio"][scale] <= limit:
        return scale, fused, timing
    plain_scale, plain = pick_realtime_scale(lambda s: run(s, False), run_sgbm, **kwargs)
    return plain_scale, False, {**plain, "fused": timing}
