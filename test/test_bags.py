"""Bag ingestion: bags written here (ROS 1, ROS 2 sqlite3, ROS 2 mcap; raw and compressed;
rectified and unrectified; jittered stamps) read back through discovery, pairing, rectification,
selection and the pair cache; every bad input gives one clear BagError / CacheError."""
from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cot_stereo_ros.codec import encode_image
from cot_stereo_ros.bags import cache as cache_mod
from cot_stereo_ros.bags.dataset import BagPairDataset, split_indices
from cot_stereo_ros.bags.reader import BagError, BagSource, ExtractOptions, discover_topics, extract_pairs
from cot_stereo_ros.bags.writer import IMAGE, BagWriter, header, write_drive
from cot_stereo_ros.bags.cache import MARKER, CacheError, PairCache, build_cache
from cot_stereo_ros.geometry import StereoRig

W, H = 64, 48
RIG = StereoRig.synthetic(60.0, 0.2, W, H)
QUIET = dict(log=lambda m: None)


def smooth_texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (H // 6, W // 6, 3), dtype=np.uint8)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)


FRAMES = [(smooth_texture(2 * i), smooth_texture(2 * i + 1)) for i in range(4)]


def bag_path(tmp: Path, name: str, fmt: str) -> Path:
    return tmp / (f"{name}.bag" if fmt == "ros1" else name)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """One drive per (format, transport) plus unrectified and jittered variants, written once."""
    tmp = tmp_path_factory.mktemp("bags")
    out = {}
    for fmt in ("ros1", "sqlite3", "mcap"):
        for comp in (False, True):
            p = bag_path(tmp, f"{fmt}_{'jpeg' if comp else 'raw'}", fmt)
            write_drive(p, FRAMES, RIG, fmt=fmt, compressed=comp)
            out[fmt, comp] = p
    out["unrect_ros1"] = tmp / "unrect.bag"
    write_drive(out["unrect_ros1"], FRAMES, RIG, fmt="ros1", unrectified=True)
    out["unrect_mcap_png"] = tmp / "unrect_png"
    write_drive(out["unrect_mcap_png"], FRAMES, RIG, fmt="mcap", unrectified=True, compressed=True, compression="png")
    out["jitter"] = tmp / "jitter"
    write_drive(out["jitter"], FRAMES, RIG, fmt="sqlite3", jitter_ms=4.0, seed=3)
    out["tmp"] = tmp
    return out


@pytest.mark.parametrize("fmt", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("compressed", [False, True])
def test_pairs_match_sources(bags, fmt, compressed):
    pairs, rep = extract_pairs([bags[fmt, compressed]], ExtractOptions(sync="exact", min_change=0), **QUIET)
    assert len(pairs) == len(FRAMES)
    assert rep.topics.left.startswith("/stereo/left/image_rect")
    assert rep.topics.left_info == "/stereo/left/camera_info"
    assert rep.rig is not None and rep.rig.baseline == pytest.approx(0.2) and not rep.rectified_by_us
    for p, (l, r) in zip(pairs, FRAMES):
        if compressed:
            assert np.abs(p.left.astype(int) - l).mean() < 4 and np.abs(p.right.astype(int) - r).mean() < 4
        else:
            np.testing.assert_array_equal(p.left, l)
            np.testing.assert_array_equal(p.right, r)
    assert [p.stamp_ns for p in pairs] == sorted(p.stamp_ns for p in pairs)


@pytest.mark.parametrize("key", ["unrect_ros1", "unrect_mcap_png"])
def test_unrectified_bags_are_rectified(bags, key):
    pairs, rep = extract_pairs([bags[key]], ExtractOptions(min_change=0), **QUIET)
    assert rep.topics.left == "/stereo/left/image_raw" + ("/compressed" if "png" in key else "")
    assert rep.rectified_by_us and not rep.rig.is_rectified
    for p, (l, r) in zip(pairs, FRAMES):
        for got, want in ((p.left, l), (p.right, r)):
            err = np.abs(got.astype(int) - want)[5:-5, 5:-5]
            assert err.mean() < 3.0, err.mean()
    raw, _ = extract_pairs([bags[key]], ExtractOptions(min_change=0, rectify="never"), **QUIET)
    assert np.abs(raw[0].left.astype(int) - FRAMES[0][0])[5:-5, 5:-5].mean() > 4  # really raw


def test_rectify_always_forces_remap_and_needs_camera_info(bags):
    pairs, rep = extract_pairs([bags["ros1", False]], ExtractOptions(min_change=0, rectify="always"), **QUIET)
    assert rep.rectified_by_us
    np.testing.assert_array_equal(pairs[0].left, FRAMES[0][0])  # identity maps on a rectified rig
    p = bags["tmp"] / "noinfo.bag"
    with BagWriter(p, "ros1") as w:
        for i, (l, r) in enumerate(FRAMES[:2]):
            for side, img in (("left", l), ("right", r)):
                w.write(f"/cam/{side}/image", i * 10**8, IMAGE, {"header": header(i * 10**8, side), **encode_image(img, "rgb8")})
    with pytest.raises(BagError, match="--rectify always needs camera_info"):
        extract_pairs([p], ExtractOptions(min_change=0, rectify="always"), **QUIET)
    pairs, rep = extract_pairs([p], ExtractOptions(min_change=0), **QUIET)
    assert len(pairs) == 2 and rep.topics.left_info is None


def test_jittered_stamps_need_approximate_sync(bags):
    with pytest.raises(BagError, match="no stereo pairs after synchronisation .*--sync approximate"):
        extract_pairs([bags["jitter"]], ExtractOptions(sync="exact", min_change=0), **QUIET)
    pairs, rep = extract_pairs([bags["jitter"]], ExtractOptions(sync="approximate", tolerance_s=0.005, min_change=0), **QUIET)
    assert len(pairs) == 4 and rep.pairing.pairs == 4 and rep.pairing.dropped == 0
    assert 0 < rep.pairing.max_offset_ms <= 4.0
    np.testing.assert_array_equal(pairs[2].right, FRAMES[2][1])
    with pytest.raises(BagError, match="no stereo pairs"):
        extract_pairs([bags["jitter"]], ExtractOptions(tolerance_s=0.0001, min_change=0), **QUIET)


def test_single_storage_files_and_several_bags(bags):
    db3 = next(bags["sqlite3", False].glob("*.db3"))
    mcap = next(bags["mcap", True].glob("*.mcap"))
    for f in (db3, mcap):
        pairs, _ = extract_pairs([f], ExtractOptions(min_change=0), **QUIET)
        assert len(pairs) == 4
    # a drive split in two ROS 1 bags, and two ROS 2 bags, read as one
    a, b = bags["tmp"] / "split_0.bag", bags["tmp"] / "split_1.bag"
    write_drive(a, FRAMES[:2], RIG, fmt="ros1")
    write_drive(b, FRAMES[2:], RIG, fmt="ros1", start_ns=1_700_000_001_000_000_000)
    pairs, _ = extract_pairs([a, b], ExtractOptions(min_change=0), **QUIET)
    assert len(pairs) == 4
    np.testing.assert_array_equal(pairs[3].left, FRAMES[3][0])
    folder = bags["tmp"] / "splitdir"
    folder.mkdir()
    for x in (a, b):
        (folder / x.name).write_bytes(x.read_bytes())
    assert len(extract_pairs([folder], ExtractOptions(min_change=0), **QUIET)[0]) == 4
    m1, m2 = bags["tmp"] / "m1", bags["tmp"] / "m2"
    write_drive(m1, FRAMES[:2], RIG, fmt="mcap")
    write_drive(m2, FRAMES[2:], RIG, fmt="mcap", start_ns=1_700_000_001_000_000_000)
    assert len(extract_pairs([m1, m2], ExtractOptions(min_change=0), **QUIET)[0]) == 4


def test_other_encodings_through_a_bag(tmp_path):
    for enc in ("bayer_rggb8", "bgr8", "mono16"):
        p = tmp_path / f"{enc}.bag"
        with BagWriter(p, "ros1") as w:
            for i, (l, r) in enumerate(FRAMES[:2]):
                for side, img in (("left", l), ("right", r)):
                    w.write(f"/s/{side}/image_raw", i * 10**8, IMAGE,
                            {"header": header(i * 10**8, side), **encode_image(img, enc, row_padding=3)})
        pairs, _ = extract_pairs([p], ExtractOptions(min_change=0), **QUIET)
        want = FRAMES[1][0]
        got = pairs[1].left.astype(int)
        if enc == "bgr8":
            np.testing.assert_array_equal(pairs[1].left, want)
        elif enc == "bayer_rggb8":
            assert np.abs(got - want)[2:-2, 2:-2].mean() < 6
        else:  # mono: grey replicated
            assert np.all(pairs[1].left[..., 0] == pairs[1].left[..., 2])


# ------------------------------------------------------------------ discovery
def table(*names, typ=IMAGE, n=5, info=()):
    t = {name: (typ, n) for name in names}
    t.update({name: ("sensor_msgs/msg/CameraInfo", n) for name in info})
    t["/imu"] = ("sensor_msgs/msg/Imu", 100)
    return t


@pytest.mark.parametrize("left, right", [
    ("/kitti/image_2", "/kitti/image_3"),
    ("/cam0/image_raw", "/cam1/image_raw"),
    ("/zed/zed_node/left/image_rect_color", "/zed/zed_node/right/image_rect_color"),
    ("/camera/infra1/image_rect_raw", "/camera/infra2/image_rect_raw"),
    ("/stereo_left/image", "/stereo_right/image"),
])
def test_discovery_common_names(left, right):
    t = discover_topics(table(left, right, "/front/depth/left_depth"))
    assert (t.left, t.right) == (left, right) and t.reasons


def test_discovery_prefers_rectified_then_lossless_and_finds_camera_info():
    names = ["/s/left/image_raw", "/s/right/image_raw", "/s/left/image_rect", "/s/right/image_rect",
             "/s/left/image_rect/compressed", "/s/right/image_rect/compressed"]
    tab = table(*names[:4], info=("/s/left/camera_info", "/s/right/camera_info"))
    tab.update({n: ("sensor_msgs/msg/CompressedImage", 5) for n in names[4:]})
    t = discover_topics(tab)
    assert (t.left, t.right, t.left_info, t.right_info) == (
        "/s/left/image_rect", "/s/right/image_rect", "/s/left/camera_info", "/s/right/camera_info")
    assert any("preferred over" in r for r in t.reasons)
    del tab["/s/left/image_rect"], tab["/s/right/image_rect"]
    t = discover_topics(tab)
    assert t.left == "/s/left/image_rect/compressed"  # rectified first, even compressed
    assert t.msgtype.endswith("CompressedImage")
    t = discover_topics({k: v for k, v in tab.items() if "rect" not in k})
    assert t.left == "/s/left/image_raw"
    assert t.left_info == "/s/left/camera_info"


def test_discovery_ambiguous_lists_candidates_and_flags():
    tab = table("/front/left/image_raw", "/front/right/image_raw", "/rear/left/image_raw", "/rear/right/image_raw")
    with pytest.raises(BagError) as info:
        discover_topics(tab)
    msg = str(info.value)
    assert "ambiguous" in msg and "/front/left/image_raw + /front/right/image_raw" in msg
    assert "/rear/left/image_raw" in msg and "--left TOPIC --right TOPIC" in msg and "\n" not in msg
    t = discover_topics(tab, left="/rear/left/image_raw")
    assert t.right == "/rear/right/image_raw"
    t = discover_topics(tab, left="/front/left/image_raw", right="/rear/right/image_raw")
    assert t.right == "/rear/right/image_raw"


def test_discovery_errors():
    with pytest.raises(BagError, match="no image topics"):
        discover_topics({"/imu": ("sensor_msgs/msg/Imu", 3)})
    with pytest.raises(BagError, match="only one camera: image topic.* /cam/image_raw"):
        discover_topics(table("/cam/image_raw"))
    with pytest.raises(BagError, match="only one camera"):
        discover_topics(table("/s/left/image_raw"))
    with pytest.raises(BagError, match="--left /nope: no such topic"):
        discover_topics(table("/a/left/image", "/a/right/image"), left="/nope")
    with pytest.raises(BagError, match="--right /imu: is sensor_msgs/msg/Imu"):
        discover_topics(table("/a/left/image", "/a/right/image"), left="/a/left/image", right="/imu")
    with pytest.raises(BagError, match="no image topics"):
        discover_topics(table("/a/left/image", "/a/right/image", n=0))


def test_discovery_in_a_bag_with_distractors(tmp_path):
    depth = encode_image(np.zeros((H, W), np.float32), "32FC1")
    extra = [("/stereo/depth/left_depth", IMAGE, {"header": header(0, "l"), **depth}),
             ("/stereo/right/disparity_image", IMAGE, {"header": header(0, "l"), **depth}),
             ("/front/image_raw", IMAGE, {"header": header(0, "f"), **encode_image(FRAMES[0][0], "rgb8")}),
             ("/rosout", "std_msgs/msg/String", {"data": "hello"})]
    p = tmp_path / "busy"
    write_drive(p, FRAMES[:2], RIG, fmt="mcap", ns="/rig/stereo", extra=extra)
    logs = []
    pairs, rep = extract_pairs([p], ExtractOptions(min_change=0), log=logs.append)
    t = rep.topics
    assert (t.left, t.right) == ("/rig/stereo/left/image_rect", "/rig/stereo/right/image_rect")
    assert (t.left_info, t.right_info) == ("/rig/stereo/left/camera_info", "/rig/stereo/right/camera_info")
    assert len(pairs) == 2 and any("named as a stereo pair" in line for line in logs)


def test_uncalibrated_camera_info(tmp_path):
    p = tmp_path / "uncal.bag"
    with BagWriter(p, "ros1") as w:
        for side, img in (("left", FRAMES[0][0]), ("right", FRAMES[0][1])):
            w.write(f"/s/{side}/camera_info", 0, "sensor_msgs/msg/CameraInfo",
                    {"header": header(0, side), "width": W, "height": H})
            w.write(f"/s/{side}/image_raw", 1, IMAGE, {"header": header(0, side), **encode_image(img, "rgb8")})
    with pytest.raises(BagError, match="not calibrated .*--rectify never"):
        extract_pairs([p], **QUIET)
    pairs, rep = extract_pairs([p], ExtractOptions(rectify="never"), **QUIET)
    assert len(pairs) == 1 and rep.rig is None


def test_missing_one_camera_info_is_reported():
    t = discover_topics(table("/a/left/image", "/a/right/image", info=("/a/left/camera_info",)))
    assert t.left_info is None and any("no right camera_info" in r for r in t.reasons)


# ------------------------------------------------------------------ bad input
def test_missing_and_not_a_bag(tmp_path):
    with pytest.raises(BagError, match="no such file or directory"):
        BagSource([tmp_path / "nope.bag"], **QUIET)
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(BagError, match="not a bag"):
        BagSource([txt], **QUIET)
    fake = tmp_path / "fake.bag"
    fake.write_text("this is not a bag")
    with pytest.raises(BagError, match="fake.bag: not a bag .*ROS 1 bag"):
        BagSource([fake], **QUIET)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="it is empty"):
        BagSource([tmp_path / "empty.mcap"], **QUIET)
    d = tmp_path / "emptydir"
    d.mkdir()
    with pytest.raises(BagError, match="not a bag folder"):
        BagSource([d], **QUIET)


def test_mixing_ros1_and_ros2(bags):
    with pytest.raises(BagError, match="cannot read ROS 1 and ROS 2 bags in one run"):
        BagSource([bags["ros1", False], bags["mcap", False]], **QUIET)


@pytest.mark.parametrize("fmt", ["ros1", "sqlite3", "mcap"])
def test_truncated_bag_is_one_line_error(bags, tmp_path, fmt):
    src = bags[fmt, False]
    f = src if fmt == "ros1" else next(src.glob("*.mcap" if fmt == "mcap" else "*.db3"))
    data = f.read_bytes()
    cut = tmp_path / f"cut{f.suffix}"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="cannot open bag \\(corrupted or truncated\\?\\)") as info:
        extract_pairs([cut], **QUIET)
    assert "\n" not in str(info.value)
    if fmt == "ros1":
        return
    folder = tmp_path / "cut_folder"  # the same cut storage file inside its ROS 2 bag folder
    shutil.copytree(src, folder)
    next(folder.glob(f"*{f.suffix}")).write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError) as info:
        extract_pairs([folder], **QUIET)
    assert ("`mcap recover`" if fmt == "mcap" else "sqlite3's `.recover`") in str(info.value)


def test_cut_off_mcap_reads_the_complete_messages_before_the_cut(tmp_path):
    w, h = 480, 360  # raw pairs of about 1 MB: rosbags closes an MCAP chunk after each
    rig = StereoRig.synthetic(300.0, 0.2, w, h)
    rng = np.random.default_rng(0)
    frames = [tuple(cv2.resize(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8), (w, h)) for _ in "lr")
              for _ in range(6)]
    src = tmp_path / "drive"
    write_drive(src, frames, rig, fmt="mcap")
    f = next(src.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])  # the recorder killed: no summary, no footer
    for given in (src, f):  # the bag folder (metadata.yaml intact) and the file alone
        logs = []
        pairs, rep = extract_pairs([given], ExtractOptions(sync="exact", min_change=0), log=logs.append)
        assert 0 < len(pairs) < len(frames)
        for p, (left, right) in zip(pairs, frames):
            np.testing.assert_array_equal(p.left, left)
            np.testing.assert_array_equal(p.right, right)
        assert any("complete messages of" in line for line in rep.summary_lines())
        assert any("`mcap recover`" in line for line in logs)
    whole = tmp_path / "whole"  # a complete file beside a broken metadata.yaml: read all of it
    shutil.copytree(src, whole)
    next(whole.glob("*.mcap")).write_bytes(data)
    (whole / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    pairs, rep = extract_pairs([whole], ExtractOptions(sync="exact", min_change=0), **QUIET)
    assert len(pairs) == len(frames) and any("the file itself is complete" in line for line in rep.summary_lines())
    # a split recording killed in its second file: no metadata.yaml (rosbag2 writes it at the end)
    split = tmp_path / "split"
    split.mkdir()
    later = tmp_path / "later"
    write_drive(later, frames, rig, fmt="mcap", start_ns=1_700_000_010_000_000_000)
    shutil.copy(next(later.glob("*.mcap")), split / "drive_1.mcap")
    (split / "drive_0.mcap").write_bytes(data)  # the complete first split
    (split / "drive_1.mcap").write_bytes((split / "drive_1.mcap").read_bytes()[: int(len(data) * 0.6)])
    pairs, rep = extract_pairs([split], ExtractOptions(sync="exact", min_change=0), **QUIET)
    assert len(frames) < len(pairs) < 2 * len(frames)
    assert [p.stamp_ns for p in pairs] == sorted(p.stamp_ns for p in pairs)  # the first split first
    np.testing.assert_array_equal(pairs[len(frames)].left, frames[0][0])
    assert any("drive_1.mcap breaks off" in line for line in rep.summary_lines())


def test_damaged_chunk_reads_the_rest(tmp_path):
    frames = [(smooth_texture(i), smooth_texture(i + 50)) for i in range(12)]
    p = tmp_path / "long.bag"
    write_drive(p, frames, RIG, fmt="ros1", chunk_bytes=30_000)
    data = bytearray(p.read_bytes())
    mid = len(data) // 2
    data[mid: mid + 3000] = b"\xff" * 3000
    bad = tmp_path / "damaged.bag"
    bad.write_bytes(bytes(data))
    logs = []
    pairs, rep = extract_pairs([bad], ExtractOptions(min_change=0), log=logs.append)
    assert 0 < len(pairs) < 12
    assert pairs[-1].stamp_ns > pairs[len(pairs) // 2].stamp_ns
    later = [i for i, (l, _) in enumerate(frames) if np.array_equal(l, pairs[-1].left)]
    assert later and later[0] >= 8  # reading went on after the damaged chunk
    assert any("damaged" in line for line in logs) and any("unreadable" in line for line in rep.summary_lines())


def test_size_mismatch_and_unsupported_encoding(tmp_path):
    p = tmp_path / "mismatch.bag"
    with BagWriter(p, "ros1") as w:
        w.write("/s/left/image", 0, IMAGE, {"header": header(0, "l"), **encode_image(FRAMES[0][0], "rgb8")})
        w.write("/s/right/image", 0, IMAGE, {"header": header(0, "r"), **encode_image(FRAMES[0][1][:, :40], "rgb8")})
    with pytest.raises(BagError, match="left/right size mismatch: /s/left/image is 64x48 but /s/right/image is 40x48"):
        extract_pairs([p], **QUIET)
    q = tmp_path / "yuv.bag"
    with BagWriter(q, "ros1") as w:
        for side in ("left", "right"):
            w.write(f"/s/{side}/image", 0, IMAGE, {"header": header(0, side), "height": 2, "width": 2,
                                                   "encoding": "yuv422", "step": 4, "data": np.zeros(8, np.uint8)})
    with pytest.raises(BagError, match="/s/left/image: unsupported image encoding 'yuv422'"):
        extract_pairs([q], **QUIET)


def test_camera_info_size_must_match_images(tmp_path):
    small = StereoRig.synthetic(60.0, 0.2, 32, 24, distortion=(0.1, 0, 0, 0, 0))
    p = tmp_path / "infosize.bag"
    with BagWriter(p, "ros1") as w:
        li, ri = small.camera_info_fields()
        for side, img, info in (("left", FRAMES[0][0], li), ("right", FRAMES[0][1], ri)):
            w.write(f"/s/{side}/camera_info", 0, "sensor_msgs/msg/CameraInfo", {"header": header(0, side), **info})
            w.write(f"/s/{side}/image_raw", 1, IMAGE, {"header": header(0, side), **encode_image(img, "rgb8")})
    with pytest.raises(BagError, match="left image is 64x48 but its camera_info says 32x24"):
        extract_pairs([p], **QUIET)


# ------------------------------------------------------------------ selection
def test_frame_selection(tmp_path):
    frames = [FRAMES[0]] * 3 + [FRAMES[1]] + [FRAMES[2]] * 2 + [FRAMES[3]]
    p = tmp_path / "stop.bag"
    write_drive(p, frames, RIG, fmt="ros1", rate_hz=10.0)
    pairs, rep = extract_pairs([p], ExtractOptions(min_change=1.0), **QUIET)
    assert len(pairs) == 4 and rep.selection.near_duplicate == 3
    pairs, rep = extract_pairs([p], ExtractOptions(min_change=0, rate_hz=4.0), **QUIET)
    assert [p_.index for p_ in pairs] == [0, 1, 2] and rep.selection.rate == 4  # 0, 0.3, 0.6 s kept
    pairs, _ = extract_pairs([p], ExtractOptions(min_change=0, start_s=0.25, end_s=0.45), **QUIET)
    assert len(pairs) == 2
    pairs, _ = extract_pairs([p], ExtractOptions(min_change=0, max_pairs=2), **QUIET)
    assert len(pairs) == 2
    assert [p_.index for p_ in pairs] == [0, 1]
    with pytest.raises(BagError, match="no image messages in the chosen time range .*the bag lasts 0.6 s"):
        extract_pairs([p], ExtractOptions(min_change=0, start_s=100.0), **QUIET)
    with pytest.raises(BagError, match="rectify must be one of"):
        ExtractOptions(rectify="sometimes").validate()


def test_max_pairs_spread_over_the_whole_drive(tmp_path):
    p = tmp_path / "long.bag"
    write_drive(p, [FRAMES[i % len(FRAMES)] for i in range(20)], RIG, fmt="ros1", rate_hz=10.0)  # 1.9 s
    first, _ = extract_pairs([p], ExtractOptions(min_change=0, max_pairs=4), **QUIET)
    said = []
    spread, _ = extract_pairs([p], ExtractOptions(min_change=0, max_pairs=4, spread=True), log=said.append)
    stamps = [q.stamp_ns for q in spread]
    assert len(spread) == 4 and (stamps[-1] - stamps[0]) / 1e9 > 1.2  # over the drive, not its first 0.3 s
    assert ([q.stamp_ns for q in first][-1] - first[0].stamp_ns) / 1e9 < 0.35
    assert any("so that they span the whole time range" in m for m in said)
    few, _ = extract_pairs([p], ExtractOptions(min_change=0, max_pairs=40, spread=True, rate_hz=4.0), **QUIET)
    plain, _ = extract_pairs([p], ExtractOptions(min_change=0, max_pairs=40, rate_hz=4.0), **QUIET)
    assert [q.stamp_ns for q in few] == [q.stamp_ns for q in plain] and len(few) == 7  # 4 Hz fits: it stands


# ------------------------------------------------------------------ cache
def test_cache_built_reused_and_keyed(bags, tmp_path):
    opts = ExtractOptions(min_change=0)
    cache, reused = build_cache([bags["unrect_ros1"]], opts, root=tmp_path, **QUIET)
    assert not reused and len(cache) == 4 and (cache.path / MARKER).is_file()
    assert cache.rig is not None and cache.rig.is_rectified and cache.rig.baseline == pytest.approx(0.2)
    l0, _ = cache.load(0)
    pairs, _ = extract_pairs([bags["unrect_ros1"]], opts, **QUIET)
    np.testing.assert_array_equal(l0, pairs[0].left)  # lossless
    again, reused = build_cache([bags["unrect_ros1"]], opts, root=tmp_path, **QUIET)
    assert reused and again.path == cache.path
    other, reused = build_cache([bags["unrect_ros1"]], ExtractOptions(min_change=0, scale=0.5), root=tmp_path, **QUIET)
    assert not reused and other.path != cache.path and other.load(0)[0].shape == (24, 32, 3)
    assert other.rig.width == 32 and other.rig.fx == pytest.approx(30.0)
    ds = BagPairDataset(cache, split_indices(len(cache), 0.25)[0])
    s = ds[0]
    assert s["left"].shape == (3, H, W) and s["left"].dtype.is_floating_point and 0 <= float(s["left"].min())
    assert float(s["right"].max()) <= 1.0 and len(ds) == 3
    assert json.loads((cache.path / "index.json").read_text())["info"]["rectified_by_us"] is True


def test_interrupted_cache_is_never_used(bags, tmp_path, monkeypatch):
    opts = ExtractOptions(min_change=0)
    real = cache_mod.atomic_write
    calls = {"n": 0}

    def flaky(path, mode="wb"):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(path, mode)

    monkeypatch.setattr(cache_mod, "atomic_write", flaky)
    with pytest.raises(KeyboardInterrupt):
        build_cache([bags["mcap", False]], opts, root=tmp_path, **QUIET)
    assert not any(tmp_path.iterdir())  # the partial cache was removed
    # a stale directory without the marker (a killed run) is rebuilt, not used
    key = cache_mod.cache_key([bags["mcap", False]], opts)
    (tmp_path / key).mkdir()
    (tmp_path / key / "000000_left.png").write_bytes(b"partial")
    monkeypatch.setattr(cache_mod, "atomic_write", real)
    logs = []
    cache, reused = build_cache([bags["mcap", False]], opts, root=tmp_path, log=logs.append)
    assert not reused and len(cache) == 4 and any("incomplete" in line for line in logs)
    with pytest.raises(CacheError, match="not a complete pair cache"):
        PairCache.open(tmp_path)


def test_out_of_disk_while_caching(bags, tmp_path, monkeypatch):
    real = cache_mod.atomic_write
    calls = {"n": 0}

    def full(path, mode="wb"):
        calls["n"] += 1
        if calls["n"] >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, mode)

    monkeypatch.setattr(cache_mod, "atomic_write", full)
    with pytest.raises(CacheError, match="out of disk space writing the pair cache .* after 1 pairs") as info:
        build_cache([bags["ros1", False]], ExtractOptions(min_change=0), root=tmp_path, **QUIET)
    assert "\n" not in str(info.value)
    assert not any(tmp_path.iterdir())
