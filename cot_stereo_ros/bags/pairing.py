"""Pairing left/right messages of a recorded drive by header stamp, with a report.

The matching itself is the node's synchroniser (:class:`cot_stereo_ros.sync.StereoSynchronizer`,
pure Python, no rclpy): one implementation, so a bag pairs exactly as the live node would.
This module runs it over a stream and reports what was found and dropped.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from cot_stereo_ros.sync import StereoSynchronizer, SyncConfigError, validate_sync_params

__all__ = ["PairingReport", "Pairer", "SyncConfigError", "validate_sync_params"]


@dataclasses.dataclass
class PairingReport:
    """What pairing did: messages seen per side, pairs found, messages dropped (and why)."""

    mode: str
    tolerance_s: float
    left: int = 0
    right: int = 0
    pairs: int = 0
    dropped: int = 0
    dropped_detail: dict[str, int] = dataclasses.field(default_factory=dict)
    resets: int = 0
    max_offset_ms: float = 0.0

    def summary(self) -> str:
        how = "exact stamps" if self.mode == "exact" else f"stamps within {self.tolerance_s * 1e3:g} ms"
        detail = ", ".join(f"{k} {v}" for k, v in self.dropped_detail.items() if v)
        text = (f"pairing ({how}): {self.left} left + {self.right} right messages -> {self.pairs} pairs, "
                f"{self.dropped} messages dropped" + (f" ({detail})" if detail else ""))
        if self.mode != "exact" and self.pairs:
            text += f", largest left/right offset {self.max_offset_ms:.1f} ms"
        if self.resets:
            text += f", {self.resets} stamp jumps backwards (state reset)"
        return text


class Pairer:
    """Feed ``(side, stamp_ns, item)``; get ``(stamp_left_ns, left_item, stamp_right_ns, right_item)``."""

    def __init__(self, mode: str = "exact", tolerance_s: float = 0.0, queue_size: int = 10) -> None:
        self.sync = StereoSynchronizer(("left", "right"), mode=mode, tolerance=tolerance_s, queue_size=queue_size)
        self.report = PairingReport(mode, float(tolerance_s) if mode != "exact" else 0.0)

    def push(self, side: str, stamp_ns: int, item: Any) -> list[tuple[int, Any, int, Any]]:
        if side == "left":
            self.report.left += 1
        else:
            self.report.right += 1
        out = []
        for s in self.sync.add(side, stamp_ns, item):
            tl, tr = s.stamps_ns["left"], s.stamps_ns["right"]
            self.report.max_offset_ms = max(self.report.max_offset_ms, abs(tl - tr) / 1e6)
            out.append((tl, s["left"], tr, s["right"]))
        self._update()
        return out

    def finish(self) -> PairingReport:
        """Messages still queued at the end of the stream never matched: count them as dropped."""
        self._update()
        pending = sum(self.sync.pending().values())
        if pending:
            self.report.dropped += pending
            self.report.dropped_detail["unmatched at end"] = pending
        return self.report

    def _update(self) -> None:
        st = self.sync.stats
        self.report.pairs = st.matched
        self.report.resets = st.resets
        self.report.dropped = st.dropped
        self.report.dropped_detail = {
            "unmatched": st.dropped_unmatched, "queue overflow": st.dropped_overflow,
            "stale": st.dropped_stale, "duplicate stamp": st.dropped_duplicate,
        }
