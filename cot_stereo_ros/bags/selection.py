"""Frame selection for a diverse training set: time range, rate cap, near-duplicate skip.

A vehicle waiting at a light records hundreds of almost identical pairs; training on them wastes
time and biases the network. The selector keeps a pair only if it is inside the time range, at
least ``1/rate_hz`` after the last kept pair, and visibly different from it (mean absolute
difference of small grey thumbnails above ``min_change`` grey levels).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np


class SelectionError(ValueError):
    """Selection settings that make no sense (negative rate, empty time range...)."""


@dataclasses.dataclass
class SelectionReport:
    seen: int = 0
    kept: int = 0
    outside_time_range: int = 0
    rate: int = 0
    near_duplicate: int = 0
    over_max: int = 0

    def summary(self) -> str:
        parts = [f"{v} {k.replace('_', ' ')}" for k, v in
                 (("outside_time_range", self.outside_time_range), ("rate", self.rate),
                  ("near_duplicate", self.near_duplicate), ("over_max", self.over_max)) if v]
        skipped = ", ".join(parts) if parts else "none"
        return f"frame selection: kept {self.kept} of {self.seen} pairs (skipped: {skipped})"


def thumbnail(img: np.ndarray, width: int = 32) -> np.ndarray:
    """Small float grey image used to compare frames (insensitive to pixel noise)."""
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    h = max(1, int(round(grey.shape[0] * width / grey.shape[1])))
    return cv2.resize(grey, (width, h), interpolation=cv2.INTER_AREA).astype(np.float32)


class FrameSelector:
    """Stateful keep/skip decision per pair, in stamp order."""

    def __init__(self, rate_hz: float | None = None, min_change: float = 0.0, start_ns: int | None = None,
                 end_ns: int | None = None, max_pairs: int | None = None) -> None:
        if rate_hz is not None and not rate_hz > 0:
            raise SelectionError(f"rate must be > 0 Hz, got {rate_hz}")
        if min_change < 0:
            raise SelectionError(f"near-duplicate threshold must be >= 0, got {min_change}")
        if start_ns is not None and end_ns is not None and end_ns <= start_ns:
            raise SelectionError("the time range is empty (end before start)")
        if max_pairs is not None and max_pairs < 1:
            raise SelectionError(f"max pairs must be >= 1, got {max_pairs}")
        self.min_period_ns = int(1e9 / rate_hz) if rate_hz else 0
        self.min_change = float(min_change)
        self.start_ns, self.end_ns, self.max_pairs = start_ns, end_ns, max_pairs
        self.report = SelectionReport()
        self._last_ns: int | None = None
        self._last_thumb: np.ndarray | None = None

    def in_range(self, stamp_ns: int) -> bool:
        return (self.start_ns is None or stamp_ns >= self.start_ns) and (self.end_ns is None or stamp_ns < self.end_ns)

    @property
    def full(self) -> bool:
        return self.max_pairs is not None and self.report.kept >= self.max_pairs

    def precheck(self, stamp_ns: int) -> bool:
        """Time range, pair budget and rate: decided before the images are decoded (cheap)."""
        r = self.report
        r.seen += 1
        if not self.in_range(stamp_ns):
            r.outside_time_range += 1
            return False
        if self.full:
            r.over_max += 1
            return False
        if self._last_ns is not None and self.min_period_ns and stamp_ns - self._last_ns < self.min_period_ns:
            r.rate += 1
            return False
        return True

    def accept(self, stamp_ns: int, left: np.ndarray) -> bool:
        """After ``precheck``: skip a near-duplicate of the last kept pair, else keep it."""
        thumb = thumbnail(left) if self.min_change > 0 else None
        if thumb is not None and self._last_thumb is not None and thumb.shape == self._last_thumb.shape:
            if float(np.abs(thumb - self._last_thumb).mean()) < self.min_change:
                self.report.near_duplicate += 1
                return False
        self._last_ns, self._last_thumb = stamp_ns, thumb
        self.report.kept += 1
        return True

    def select(self, stamp_ns: int, left: np.ndarray) -> bool:
        """``precheck`` and ``accept`` in one call."""
        return self.precheck(stamp_ns) and self.accept(stamp_ns, left)
