"""The synchroniser and the latest-wins slot (pure Python, no ROS graph)."""
from __future__ import annotations

import threading
import time

import pytest

from cot_stereo_ros.sync import LatestSlot, StereoSynchronizer, SyncConfigError, stamp_to_ns

MS = 1_000_000


def test_exact_pairs_matched_and_strays_dropped_and_counted():
    sync = StereoSynchronizer(mode="exact", queue_size=5)
    out = []
    out += sync.add("left", 100 * MS, "L100")
    out += sync.add("left", 133 * MS, "L133")  # its right partner never comes
    out += sync.add("right", 100 * MS, "R100")
    assert [(m["left"], m["right"], m.stamp_ns) for m in out] == [("L100", "R100", 100 * MS)]
    out += sync.add("right", 166 * MS, "R166")
    out += sync.add("left", 166 * MS, "L166")
    assert [m["left"] for m in out] == ["L100", "L166"]
    # L133 was older than the emitted set 166: dropped as unmatched, never used.
    assert sync.stats.matched == 2 and sync.stats.dropped_unmatched == 1
    assert sync.stats.dropped == 1
    assert sync.pending() == {"left": 0, "right": 0}
    assert sync.stats.received == {"left": 3, "right": 2}


def test_message_older_than_emitted_set_is_stale_sets_never_cross():
    sync = StereoSynchronizer(mode="approximate", tolerance=0.005)
    sync.add("left", 100 * MS, "L100")
    assert len(sync.add("right", 103 * MS, "R103")) == 1
    assert sync.add("left", 102 * MS, "L102") == []  # newer than L100 but older than the set
    assert sync.stats.dropped_stale == 1 and sync.stats.resets == 0


def test_exact_mode_ignores_close_but_unequal_stamps():
    sync = StereoSynchronizer(mode="exact")
    assert sync.add("left", 100 * MS, "L") == []
    assert sync.add("right", 100 * MS + 1, "R") == []
    assert sync.stats.matched == 0


def test_each_message_used_once():
    sync = StereoSynchronizer(mode="approximate", tolerance=0.010)
    assert len(sync.add("left", 100 * MS, "L1")) == 0
    assert len(sync.add("right", 101 * MS, "R1")) == 1
    # A second left near the same time must not reuse R1.
    assert sync.add("left", 102 * MS, "L2") == []
    assert sync.pending() == {"left": 1, "right": 0}


def test_approximate_tolerance_honoured():
    sync = StereoSynchronizer(mode="approximate", tolerance=0.005, queue_size=5)
    assert sync.add("left", 100 * MS, "L100") == []
    assert sync.add("right", 106 * MS, "R106") == []  # 6 ms apart > 5 ms: no match
    m = sync.add("left", 133 * MS, "L133") + sync.add("right", 137 * MS, "R137")  # 4 ms: match
    assert [(x["left"], x["right"]) for x in m] == [("L133", "R137")]
    assert m[0].stamp_ns == 133 * MS and m[0].stamps_ns["right"] == 137 * MS
    # The two older strays are dropped and counted once the later set is emitted.
    assert sync.stats.dropped_unmatched == 2


def test_approximate_picks_the_closest_candidate():
    sync = StereoSynchronizer(mode="approximate", tolerance=0.020, queue_size=5)
    sync.add("right", 90 * MS, "R90")
    sync.add("right", 99 * MS, "R99")
    (m,) = sync.add("left", 100 * MS, "L100")
    assert m["right"] == "R99"


def test_queue_overflow_drops_oldest():
    sync = StereoSynchronizer(mode="exact", queue_size=2)
    for t in (1, 2, 3):
        sync.add("left", t * MS, f"L{t}")
    assert sync.stats.dropped_overflow == 1
    assert sync.add("right", 1 * MS, "R1") == []  # L1 is gone
    assert len(sync.add("right", 2 * MS, "R2")) == 1


def test_stamp_jump_backwards_resets_and_matches_again():
    sync = StereoSynchronizer(mode="exact")
    for t in (100, 133, 166):
        assert len(sync.add("left", t * MS, t) + sync.add("right", t * MS, t)) == 1
    # The bag loops: both channels jump back to 100 ms; pairs must keep flowing.
    assert sync.add("left", 100 * MS, "L") == []
    assert sync.stats.resets == 1
    (m,) = sync.add("right", 100 * MS, "R")
    assert (m["left"], m["right"]) == ("L", "R")
    assert sync.stats.resets == 1 and sync.stats.matched == 4


def test_duplicate_stamp_is_dropped():
    sync = StereoSynchronizer()
    sync.add("left", 5 * MS, "a")
    sync.add("left", 5 * MS, "b")
    assert sync.stats.dropped_duplicate == 1
    (m,) = sync.add("right", 5 * MS, "r")
    assert m["left"] == "a"


def test_more_than_two_channels():
    sync = StereoSynchronizer(channels=("left", "right", "info"), mode="exact")
    assert sync.add("left", 1, "L") == [] and sync.add("info", 1, "I") == []
    (m,) = sync.add("right", 1, "R")
    assert m.messages == {"left": "L", "right": "R", "info": "I"}


@pytest.mark.parametrize("kwargs", [dict(mode="nearest"), dict(tolerance=-1.0), dict(queue_size=0),
                                    dict(tolerance=float("nan")), dict(channels=("left",))])
def test_bad_settings_rejected_with_reason(kwargs):
    with pytest.raises(SyncConfigError, match="mode|tolerance|queue|channels"):
        StereoSynchronizer(**kwargs)


def test_configure_at_runtime_validates_first():
    sync = StereoSynchronizer()
    with pytest.raises(SyncConfigError):
        sync.configure(mode="bogus")
    assert sync.mode == "exact"
    sync.configure(mode="approximate", tolerance=0.01)
    assert sync.tolerance_ns == 10 * MS


def test_stamp_to_ns():
    class T:
        sec, nanosec = 3, 25
    assert stamp_to_ns(T) == 3_000_000_025


def test_latest_slot_newest_wins_and_counts_drops():
    slot: LatestSlot[int] = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True
    assert slot.get(timeout=0) == 2
    assert slot.dropped == 1 and slot.put_count == 2
    assert slot.get(timeout=0.01) is None


def test_latest_slot_put_never_blocks_and_close_wakes_consumer():
    slot: LatestSlot[int] = LatestSlot()
    got = []
    consumer = threading.Thread(target=lambda: got.append(slot.get(timeout=30)))
    consumer.start()
    time.sleep(0.05)
    slot.close()
    consumer.join(timeout=5)
    assert not consumer.is_alive() and got == [None]


def test_unmatched_images_say_why():
    """Lost partners (transport) and partners with other stamps are told apart (30 Hz, exact sync)."""
    period = 33_333_333
    lost = StereoSynchronizer(("left", "right"), "exact", 0.0, 3)
    for i in range(40):
        lost.add("left", i * period, i)
        if i % 2 == 0:  # half the right images never arrive
            lost.add("right", i * period, i)
    assert lost.stats.matched == 20
    assert lost.stats.why["partner_missing"] >= 18 and lost.stats.why["stamp_mismatch"] == 0
    offset = StereoSynchronizer(("left", "right"), "exact", 0.0, 3)
    for i in range(40):
        offset.add("left", i * period, i)
        offset.add("right", i * period + 5_000_000, i)  # the right camera stamps 5 ms later
    assert offset.stats.matched == 0
    assert offset.stats.why["stamp_mismatch"] >= 70 and offset.stats.why["partner_missing"] <= 2
    assert offset.stats.worst_offset_ns == 5_000_000
    assert offset.stats.as_dict()["why_stamp_mismatch"] == offset.stats.why["stamp_mismatch"]
