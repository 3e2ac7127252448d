"""Time synchronisation of stereo inputs, and the latest-wins hand-off to the inference worker.

Why our own: ``message_filters`` has no PyPI wheel for Jazzy, and its Python synchronisers have
faults that matter on a robot: the user callback runs inside the subscription callback (a slow
model blocks every other callback), drops are never reported, and its ``Subscriber`` defaults to
reliable QoS, which silently never connects to best-effort camera drivers.

This module is pure Python (no rclpy), so its logic is unit-tested without a ROS graph.

- :class:`StereoSynchronizer` groups one message per channel (e.g. ``left``, ``right``) by header
  stamp: **exact** (identical stamps, the default) or **approximate** (all stamps within
  ``tolerance`` seconds). Each message is used at most once; sets never cross (once a set with
  stamp ``t`` is emitted, anything older still queued is dropped as unmatched, and later arrivals
  older than ``t`` are dropped as stale). Each channel queue holds at most ``queue_size``
  messages (the oldest is dropped on overflow). A stamp earlier than the newest one already seen
  on the same channel (a bag looping, a simulator restart) resets all state.
- Every message given up (overflow, unmatched, stale) is also classified by what the other
  channel received near its stamp (:attr:`SyncStats.why`): ``partner_missing`` (nothing within
  half a frame period: the partner was lost before it reached us, e.g. in transport),
  ``stamp_mismatch`` (a partner within half a period but outside the tolerance: the stamps
  differ, use approximate sync) or ``partner_late`` (the partner had been given up already).
- :class:`LatestSlot` is a one-element mailbox between the executor thread and the inference
  worker: ``put`` never blocks and replaces a pending, not yet started item (counted as dropped),
  so latency never grows under load.
"""
from __future__ import annotations

import collections
import threading
from dataclasses import dataclass, field
from typing import Any, Generic, Hashable, Sequence, TypeVar

T = TypeVar("T")

MODES = ("exact", "approximate")
WHY = ("partner_missing", "stamp_mismatch", "partner_late")
HISTORY = 64  # stamps remembered per channel, for telling why a message found no partner


class SyncConfigError(ValueError):
    """An invalid synchroniser setting (mode, tolerance or queue size)."""


@dataclass
class SyncStats:
    """Counters since start-up (never reset, not even on a stamp jump)."""

    received: dict[Hashable, int] = field(default_factory=dict)
    matched: int = 0
    dropped_overflow: int = 0  # evicted because a channel queue was full
    dropped_unmatched: int = 0  # older than an emitted set, never matched
    dropped_stale: int = 0  # arrived older than the last emitted set
    dropped_duplicate: int = 0  # a second message with a stamp already queued on that channel
    resets: int = 0  # stamp jumped backwards
    why: collections.Counter = field(default_factory=collections.Counter)  # reason -> messages (module doc)
    worst_offset_ns: int = 0  # largest stamp offset of a stamp_mismatch

    @property
    def dropped(self) -> int:
        """All messages that will never be part of a set."""
        return self.dropped_overflow + self.dropped_unmatched + self.dropped_stale + self.dropped_duplicate

    def as_dict(self) -> dict[str, int]:
        out = {f"received_{k}": v for k, v in self.received.items()}
        out.update(matched=self.matched, dropped=self.dropped, dropped_overflow=self.dropped_overflow,
                   dropped_unmatched=self.dropped_unmatched, dropped_stale=self.dropped_stale,
                   dropped_duplicate=self.dropped_duplicate, resets=self.resets)
        out.update({f"why_{k}": self.why[k] for k in WHY})
        return out


@dataclass(frozen=True)
class MatchedSet:
    """One synchronised set: ``messages[channel]`` and the set's reference stamp (nanoseconds).

    The reference stamp is that of the first channel (``left``), whose header the outputs carry.
    """

    stamp_ns: int
    messages: dict[Hashable, Any]
    stamps_ns: dict[Hashable, int]

    def __getitem__(self, channel: Hashable) -> Any:
        return self.messages[channel]


def validate_sync_params(mode: str, tolerance: float, queue_size: int) -> None:
    """Raise :class:`SyncConfigError` naming the bad setting."""
    if mode not in MODES:
        raise SyncConfigError(f"sync mode {mode!r} is not one of {', '.join(MODES)}")
    if not (tolerance >= 0.0) or tolerance > 10.0:
        raise SyncConfigError(f"sync tolerance {tolerance!r} s must be in [0, 10]")
    if int(queue_size) != queue_size or queue_size < 1:
        raise SyncConfigError(f"sync queue size {queue_size!r} must be an integer >= 1")


class StereoSynchronizer:
    """Match messages from several channels by stamp (exact or approximate), thread-safe.

    ``add(channel, stamp_ns, msg)`` returns the list of sets completed by that message (zero or
    one). Stamps are integer nanoseconds (``sec * 10**9 + nanosec``).
    """

    def __init__(self, channels: Sequence[Hashable] = ("left", "right"), mode: str = "exact",
                 tolerance: float = 0.0, queue_size: int = 5) -> None:
        if len(channels) < 2 or len(set(channels)) != len(channels):
            raise SyncConfigError(f"need at least two distinct channels, got {list(channels)!r}")
        validate_sync_params(mode, tolerance, queue_size)
        self.channels = tuple(channels)
        self.mode = mode
        self.tolerance = float(tolerance)
        self.queue_size = int(queue_size)
        self.stats = SyncStats(received={c: 0 for c in self.channels})
        self._lock = threading.Lock()
        self._queues: dict[Hashable, dict[int, Any]] = {c: {} for c in self.channels}
        self._newest: dict[Hashable, int | None] = {c: None for c in self.channels}
        self._last_emitted: int | None = None
        self._seen: dict[Hashable, collections.deque] = {c: collections.deque(maxlen=HISTORY) for c in self.channels}

    # -- configuration -------------------------------------------------------------------------
    def configure(self, mode: str | None = None, tolerance: float | None = None,
                  queue_size: int | None = None) -> None:
        """Change settings at runtime (validated first; nothing changes on error)."""
        mode = self.mode if mode is None else mode
        tolerance = self.tolerance if tolerance is None else float(tolerance)
        queue_size = self.queue_size if queue_size is None else queue_size
        validate_sync_params(mode, tolerance, queue_size)
        with self._lock:
            self.mode, self.tolerance, self.queue_size = mode, tolerance, int(queue_size)
            for c in self.channels:
                self._trim(c)

    @property
    def tolerance_ns(self) -> int:
        return 0 if self.mode == "exact" else int(round(self.tolerance * 1e9))

    def reset(self) -> None:
        """Forget every queued message and stamp history (counters are kept)."""
        with self._lock:
            self._reset_locked()

    def pending(self) -> dict[Hashable, int]:
        """Number of queued messages per channel."""
        with self._lock:
            return {c: len(q) for c, q in self._queues.items()}

    # -- core ----------------------------------------------------------------------------------
    def add(self, channel: Hashable, stamp_ns: int, msg: Any) -> list[MatchedSet]:
        """Offer one message; return the sets it completes (empty list or one set)."""
        if channel not in self._queues:
            raise KeyError(f"unknown channel {channel!r} (known: {self.channels})")
        stamp_ns = int(stamp_ns)
        with self._lock:
            self.stats.received[channel] += 1
            newest = self._newest[channel]
            if newest is not None and stamp_ns < newest:
                self._reset_locked()
                self.stats.resets += 1
            self._seen[channel].append(stamp_ns)
            if self._last_emitted is not None and stamp_ns <= self._last_emitted:
                # Not newer than a set already emitted: sets never cross, so it can never match.
                self.stats.dropped_stale += 1
                self._classify(channel, stamp_ns)
                self._newest[channel] = stamp_ns if newest is None else max(newest, stamp_ns)
                return []
            queue = self._queues[channel]
            if stamp_ns in queue:
                self.stats.dropped_duplicate += 1
                return []
            queue[stamp_ns] = msg
            self._newest[channel] = stamp_ns
            self._trim(channel)
            found = self._match(channel, stamp_ns)
            return [found] if found is not None else []

    def _reset_locked(self) -> None:
        for c in self.channels:
            self._queues[c].clear()
            self._newest[c] = None
            self._seen[c].clear()
        self._last_emitted = None

    def _period_ns(self, channel: Hashable) -> int | None:
        seen = sorted(set(self._seen[channel]))
        steps = [b - a for a, b in zip(seen, seen[1:]) if b > a]
        return sorted(steps)[len(steps) // 2] if steps else None

    def _classify(self, channel: Hashable, stamp_ns: int) -> None:
        """Count why the message ``(channel, stamp_ns)`` is given up (see the module doc)."""
        periods = [p for p in (self._period_ns(c) for c in self.channels) if p]
        half = min(periods) // 2 if periods else None
        tol = self.tolerance_ns
        reason = "partner_missing"
        for other in self.channels:
            if other == channel or not self._seen[other]:
                continue
            offset = min(abs(s - stamp_ns) for s in self._seen[other])
            if offset <= tol:
                reason = "partner_late"
            elif half is not None and offset < half:
                reason = "stamp_mismatch"
                self.stats.worst_offset_ns = max(self.stats.worst_offset_ns, offset)
            else:
                reason = "partner_missing"
                break
        self.stats.why[reason] += 1

    def _trim(self, channel: Hashable) -> None:
        queue = self._queues[channel]
        while len(queue) > self.queue_size:
            oldest = min(queue)
            del queue[oldest]
            self.stats.dropped_overflow += 1
            self._classify(channel, oldest)

    def _match(self, channel: Hashable, stamp_ns: int) -> MatchedSet | None:
        tol = self.tolerance_ns
        chosen: dict[Hashable, int] = {channel: stamp_ns}
        for other in self.channels:
            if other == channel:
                continue
            queue = self._queues[other]
            if tol == 0:
                if stamp_ns not in queue:
                    return None
                chosen[other] = stamp_ns
                continue
            best = min(queue, key=lambda s: (abs(s - stamp_ns), -s), default=None)
            if best is None or abs(best - stamp_ns) > tol:
                return None
            chosen[other] = best
        if max(chosen.values()) - min(chosen.values()) > tol:
            return None
        messages = {c: self._queues[c].pop(s) for c, s in chosen.items()}
        newest_in_set = max(chosen.values())
        # Sets never cross: anything not newer than this set can no longer be matched.
        for c in self.channels:
            queue = self._queues[c]
            for s in [s for s in queue if s <= newest_in_set]:
                del queue[s]
                self.stats.dropped_unmatched += 1
                self._classify(c, s)
        self._last_emitted = newest_in_set
        self.stats.matched += 1
        ref = self.channels[0]
        return MatchedSet(stamp_ns=chosen[ref], messages={c: messages[c] for c in self.channels},
                          stamps_ns={c: chosen[c] for c in self.channels})


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (rclpy or rosbags) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class LatestSlot(Generic[T]):
    """A one-item mailbox: the newest item wins, an unstarted older one is dropped and counted.

    The producer (a subscription callback) calls :meth:`put`, which never blocks on the consumer;
    the consumer (the inference worker thread) calls :meth:`get`, which waits for an item or until
    :meth:`close`.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has_item = False
        self._closed = False
        self.put_count = 0
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Store ``item``; return True if it replaced a pending item (which is dropped)."""
        with self._cond:
            replaced = self._has_item
            if replaced:
                self.dropped += 1
            self._item, self._has_item = item, True
            self.put_count += 1
            self._cond.notify()
            return replaced

    def get(self, timeout: float | None = None) -> T | None:
        """Take the pending item, waiting up to ``timeout`` s; None on timeout or when closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._has_item or self._closed, timeout=timeout):
                return None
            if not self._has_item:
                return None
            item, self._item, self._has_item = self._item, None, False
            return item

    def clear(self) -> bool:
        """Discard a pending item (not counted as dropped); True if there was one."""
        with self._cond:
            had, self._item, self._has_item = self._has_item, None, False
            return had

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def pending(self) -> bool:
        """Whether an item waits to be taken."""
        return self._has_item
