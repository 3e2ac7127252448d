"""The held-out check: is a network better or worse on pairs it did not train on?

With no ground truth, a disparity map is judged by how well it explains the images: the mean
``|L - warp(R, d)|`` (grey levels) over left pixels whose match lies inside the right image, the
same over pixels that pass the left-right consistency check, and the fraction failing that check
(occlusions and mismatches). Where the pairs carry proxy labels (OpenCV SGBM's confident matches,
:mod:`cot_stereo_ros.confident`), also the D1 of the network against them: the photometric figures
alone can pass a network that diverged on a hazy, low-contrast camera (its warp error barely moves
while its disparities do), and SGBM's confident matches are rarely wrong (docs/BENCHMARKS.md,
"Proxy labels"). ``train_from_bag`` scores its starting and adapted weights this way; the online
learner scores each candidate against the weights in use before it hands them over.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterable, Sequence

import numpy as np
import torch

from cot_stereo_ros.warp import warp_right_to_left

VERDICTS = ("better", "worse", "unchecked")


@dataclasses.dataclass
class Score:
    """A network's photometric figures on held-out pairs (lower is better for all three)."""

    l1_in_view: float  # mean |L - warp(R, d)| in grey levels over pixels whose match is in the right image
    l1_visible: float  # the same over pixels that pass the left-right check
    lr_failures: float  # fraction of pixels failing the left-right check (occluded or inconsistent)
    pairs: int
    maps: list[tuple[np.ndarray, np.ndarray]] = dataclasses.field(default_factory=list, repr=False)
    proxy_d1: float | None = None  # D1 % against the proxy labels (None: the pairs carry none)

    def as_dict(self) -> dict[str, float | None]:
        """JSON-ready figures (None where a network left no pixel to score: NaN output, all out of view)."""
        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {"photometric_l1_in_view": num(self.l1_in_view), "photometric_l1_non_occluded": num(self.l1_visible),
                "occluded_fraction": self.lr_failures, "lr_failure_fraction": self.lr_failures,
                "proxy_d1_percent": None if self.proxy_d1 is None else num(self.proxy_d1), "pairs": self.pairs}


def photometric_sums(left: np.ndarray, right: np.ndarray, disparity: np.ndarray,
                     occlusion: np.ndarray) -> tuple[float, int, float, int, float]:
    """(error sum in view, pixels in view, error sum on consistent pixels, their count, LR-failure
    fraction) of one pair; ``occlusion`` >= 0.5 marks the pixels failing the left-right check."""
    disp = np.asarray(disparity, np.float32)
    occ = np.asarray(occlusion, np.float32)
    r = torch.from_numpy(np.ascontiguousarray(right)).permute(2, 0, 1).float()[None]
    warped = warp_right_to_left(r, torch.from_numpy(np.nan_to_num(disp, nan=0.0))[None, None])[0].permute(1, 2, 0).numpy()
    err = np.abs(warped - left.astype(np.float32)).mean(axis=2)
    xs = np.arange(disp.shape[1], dtype=np.float32)[None, :]
    in_view = np.isfinite(disp) & (xs - disp >= 0) & (xs - disp <= disp.shape[1] - 1)
    visible = in_view & (occ < 0.5)
    return (float(err[in_view].sum()), int(in_view.sum()), float(err[visible].sum()), int(visible.sum()),
            float((occ >= 0.5).mean()))


Label = tuple[np.ndarray, np.ndarray]  # (proxy disparity, confident mask) of a pair


def proxy_disagreement(disparity: np.ndarray, label: Label) -> tuple[float, int]:
    """(pixels where ``disparity`` misses the confident matches by the D1 rule, confident pixels)."""
    from cot_stereo_ros.metrics import disparity_metrics

    proxy, ok = label
    n = int(np.count_nonzero(ok))
    if n == 0:
        return 0.0, 0
    d = np.nan_to_num(np.asarray(disparity, np.float32), nan=-1.0, posinf=-1.0, neginf=-1.0)
    return disparity_metrics(d, proxy, valid=ok)["d1_all"] * n / 100.0, n


def score(engine: Any, pairs: Iterable[tuple[np.ndarray, np.ndarray]], keep_maps: int = 0,
          labels: Sequence[Label | None] | None = None) -> Score:
    """Score ``engine`` (a :class:`~cot_stereo_ros.engine.StereoEngine` with left-right occlusion)
    on (left, right) uint8 RGB pairs; the first ``keep_maps`` (disparity, occlusion) maps are kept.
    ``labels``: each pair's proxy labels (in the order of ``pairs``), for :attr:`Score.proxy_d1`."""
    sums = np.zeros(3)
    counts = np.zeros(2)
    missed = np.zeros(2)  # proxy disagreements, confident pixels
    maps: list[tuple[np.ndarray, np.ndarray]] = []
    n = 0
    for left, right in pairs:
        out = engine.infer(left, right)
        disp = np.asarray(out.disparity, np.float32)
        occ = np.asarray(out.occlusion, np.float32) if out.occlusion is not None else np.zeros_like(disp)
        e_in, n_in, e_vis, n_vis, fail = photometric_sums(left, right, disp, occ)
        sums += [e_in, e_vis, fail]
        counts += [n_in, n_vis]
        if labels is not None and labels[n] is not None:
            missed += proxy_disagreement(disp, labels[n])
        if n < keep_maps:
            maps.append((disp, occ))
        n += 1
    # no pixel to score (non-finite output, every match out of view) is the worst result, not a zero error
    l1 = [float(sums[j] / counts[j]) if counts[j] else math.inf for j in (0, 1)]
    proxy_d1 = float(100.0 * missed[0] / missed[1]) if missed[1] else None
    return Score(l1[0], l1[1], float(sums[2] / max(n, 1)), n, maps, proxy_d1)


def verdict(before: Score | None, after: Score | None, tolerance: float,
            lr_failure_tolerance: float | None = None, proxy_tolerance: float | None = None) -> str:
    """'worse' when the photometric error rises by more than ``tolerance`` (relative), the
    LR-failure fraction by more than ``lr_failure_tolerance`` (absolute), or the D1 against the
    proxy labels by more than ``proxy_tolerance`` points (None: not judged; nor where either score
    has no proxy figure); 'better' otherwise; 'unchecked' without held-out pairs."""
    if before is None or after is None or before.pairs == 0 or after.pairs == 0:
        return "unchecked"
    if not math.isfinite(after.l1_in_view):
        return "worse"
    if after.l1_in_view > before.l1_in_view * (1.0 + tolerance):
        return "worse"
    if lr_failure_tolerance is not None and after.lr_failures > before.lr_failures + lr_failure_tolerance:
        return "worse"
    if (proxy_tolerance is not None and before.proxy_d1 is not None and after.proxy_d1 is not None
            and after.proxy_d1 > before.proxy_d1 + proxy_tolerance):
        return "worse"
    return "better"


def score_pairs_of(cache: Any, indices: Sequence[int]) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """The (left, right) pairs ``indices`` of a pair cache or folder, loaded one at a time."""
    for i in indices:
        yield cache.load(i)
