"""The online learner's memory of pairs: recent and older ones, and a held-out part.

A robot sees long runs of near-identical frames (stopped at a light) and slow changes of
scenery, so the newest frames alone are a poor training set. ``PairReservoir`` keeps

- ``recent``: the newest admitted pairs (first in, first out);
- ``older``: a uniform sample of all pairs that left ``recent`` (reservoir sampling, Vitter's
  Algorithm R), so the training set spans the whole drive in bounded memory;
- ``held_out``: every ``held_out_every``-th admitted pair, never trained on, on which a candidate
  network is checked before it replaces the one in use (a first in, first out set of its own).

A pair closer than ``min_change`` grey levels (mean difference of small grey thumbnails,
:func:`cot_stereo_ros.bags.selection.thumbnail`) to the last admitted one is not admitted.
Each entry may carry extras computed once on admission (the proxy labels).
"""
from __future__ import annotations

import collections
import dataclasses
import threading
from typing import Any, Callable, Mapping

import numpy as np

from cot_stereo_ros.bags.selection import thumbnail


class ReservoirError(ValueError):
    """Reservoir sizes that cannot work."""


@dataclasses.dataclass
class Entry:
    left: np.ndarray
    right: np.ndarray
    extras: dict[str, Any]
    serial: int  # admission number (0, 1, ...)


class PairReservoir:
    """Bounded, thread-safe memory of stereo pairs; see the module doc."""

    def __init__(self, capacity: int, recent_share: float, held_out: int, held_out_every: int, min_change: float,
                 seed: int = 0) -> None:
        if capacity < 1 or held_out < 0 or held_out_every < 2 or not 0.0 < recent_share <= 1.0 or min_change < 0:
            raise ReservoirError(f"reservoir needs capacity >= 1, held_out >= 0, held_out_every >= 2, recent_share in "
                                 f"(0, 1], min_change >= 0; got {capacity}, {held_out}, {held_out_every}, "
                                 f"{recent_share}, {min_change}")
        self.capacity, self.min_change, self.held_out_every = capacity, float(min_change), held_out_every
        self._n_recent = max(1, round(capacity * recent_share))
        self._n_older = capacity - self._n_recent
        self._recent: collections.deque[Entry] = collections.deque()
        self._older: list[Entry] = []
        self._left_recent = 0  # how many entries have left `recent` (Algorithm R's stream position)
        self._held: collections.deque[Entry] = collections.deque(maxlen=held_out) if held_out else collections.deque(maxlen=0)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._last_thumb: np.ndarray | None = None
        self.admitted = 0
        self.skipped_similar = 0
        self.held_out_version = 0  # changes whenever the held-out set does (scores of it go stale)

    def offer(self, left: np.ndarray, right: np.ndarray,
              extras: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None) -> str:
        """Admit a pair unless it is a near-duplicate; returns 'train', 'held_out' or 'similar'.
        ``extras`` (or, when callable, what it returns: computed only for an admitted pair) is kept
        with the pair."""
        thumb = thumbnail(left) if self.min_change > 0 else None
        with self._lock:
            last = self._last_thumb
            if (thumb is not None and last is not None and thumb.shape == last.shape
                    and float(np.abs(thumb - last).mean()) < self.min_change):
                self.skipped_similar += 1
                return "similar"
            self._last_thumb = thumb
            serial = self.admitted
            self.admitted += 1
        entry = Entry(left, right, dict((extras() if callable(extras) else extras) or {}), serial)
        with self._lock:
            if self._held.maxlen and serial % self.held_out_every == self.held_out_every - 1:
                self._held.append(entry)
                self.held_out_version += 1
                return "held_out"
            self._recent.append(entry)
            if len(self._recent) > self._n_recent:
                self._retire(self._recent.popleft())
            return "train"

    def _retire(self, entry: Entry) -> None:
        """Algorithm R over the entries leaving ``recent``."""
        self._left_recent += 1
        if self._n_older == 0:
            return
        if len(self._older) < self._n_older:
            self._older.append(entry)
            return
        j = int(self._rng.integers(0, self._left_recent))
        if j < self._n_older:
            self._older[j] = entry

    def train_entries(self) -> list[Entry]:
        with self._lock:
            return list(self._recent) + list(self._older)

    def held_out(self) -> list[Entry]:
        with self._lock:
            return list(self._held)

    def sample(self, k: int, rng: np.random.Generator) -> list[Entry]:
        """``k`` training entries drawn uniformly without replacement (fewer if fewer are held)."""
        entries = self.train_entries()
        if not entries:
            return []
        idx = rng.choice(len(entries), size=min(k, len(entries)), replace=False)
        return [entries[int(i)] for i in idx]

    def __len__(self) -> int:
        with self._lock:
            return len(self._recent) + len(self._older)

    def clear(self) -> None:
        with self._lock:
            self._recent.clear()
            self._older.clear()
            self._held.clear()
            self._left_recent = 0
            self._last_thumb = None
            self.held_out_version += 1
