"""Reading stereo pairs from recorded drives: ROS 1 .bag, ROS 2 bag folders, .db3 / .mcap files.

Pipeline (streaming: memory stays bounded whatever the bag size):
``open_bags`` (rosbags AnyReader, inputs checked) -> ``discover_topics`` (left/right image pair and
their camera_info, with the reason for each choice) -> messages in time order -> ``Pairer`` (header
stamps, exact or approximate) -> ``FrameSelector`` (time range, rate, near-duplicates) -> codec
(decode) -> ``StereoRig`` (rectify when camera_info says the images are raw) -> pairs.

Every user error (missing path, not a bag, no image topics, one camera, ambiguity, size mismatch,
unsupported encoding, no pairs) is a :class:`BagError` with a one-line message.
"""
from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import cv2
import numpy as np

from cot_stereo_ros.codec import CodecError, decode_any
from cot_stereo_ros.bags.pairing import Pairer, PairingReport, SyncConfigError
from cot_stereo_ros.bags.selection import FrameSelector, SelectionReport
from cot_stereo_ros.geometry import GeometryError, StereoRig

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)
RECTIFY_MODES = ("auto", "always", "never")

Log = Callable[[str], None]


class BagError(ValueError):
    """A bag (or a choice of topics in it) that cannot give stereo pairs; the message is one line."""


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


# --------------------------------------------------------------------------------------------
# Opening
# --------------------------------------------------------------------------------------------
_MAGIC = {".bag": b"#ROSBAG V2.0", ".mcap": b"\x89MCAP0\r\n", ".db3": b"SQLite format 3\x00"}


def _check_magic(path: Path) -> None:
    magic = _MAGIC[path.suffix]
    try:
        with open(path, "rb") as f:
            head = f.read(len(magic))
    except OSError as exc:
        raise BagError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head != magic:
        kind = {".bag": "ROS 1 bag", ".mcap": "MCAP file", ".db3": "SQLite (.db3) file"}[path.suffix]
        raise BagError(f"{path}: not a bag (does not start like a {kind}{', it is empty' if not head else ''})")


def resolve_bag_paths(paths: Sequence[str | Path]) -> list[Path]:
    """Check the inputs and expand folders; returns the paths to hand to AnyReader.

    Accepted: ROS 1 ``.bag`` files (several = one drive), a folder of them, ROS 2 bag folders
    (``metadata.yaml``; split bags are one folder) and single ``.db3`` / ``.mcap`` files.
    """
    if not paths:
        raise BagError("no bag given")
    out: list[Path] = []
    for raw in paths:
        p = Path(raw).expanduser()
        if not p.exists():
            raise BagError(f"{p}: no such file or directory")
        if p.is_dir():
            if (p / "metadata.yaml").is_file():
                out.append(p)
                continue
            found = sorted(p.glob("*.bag")) or sorted(p.glob("*.mcap")) or sorted(p.glob("*.db3"))
            if not found:
                raise BagError(f"{p}: not a bag folder (no metadata.yaml and no .bag/.mcap/.db3 files in it)")
            for f in found:
                _check_magic(f)
            out.extend(found)
            continue
        if p.suffix not in _MAGIC:
            raise BagError(f"{p}: not a bag (expected a ROS 1 .bag, a ROS 2 bag folder, or a .db3/.mcap file)")
        _check_magic(p)
        out.append(p)
    kinds = {("ros1" if x.suffix == ".bag" else "ros2") for x in out}
    if len(kinds) > 1:
        raise BagError("cannot read ROS 1 and ROS 2 bags in one run: give bags of one kind")
    return out


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(a) for a in exc.args) if exc.args else type(exc).__name__
    return text.strip().splitlines()[0] if text.strip() else type(exc).__name__


def _storage_kinds(path: Path) -> set[str]:
    """The storage suffixes of one input: its own, or those of the files in a ROS 2 bag folder
    (".dir" where the folder holds none: only its metadata.yaml can help)."""
    if path.is_file():
        return {path.suffix}
    return {f.suffix for f in path.iterdir() if f.suffix in (".mcap", ".db3")} or {".dir"}


def _read_cut_mcap(bag_paths: Sequence[Path], kinds: set[str], why: str, log: Log):
    """A ``bags.recover.CutMcapReader`` over the inputs' MCAP files where rosbags cannot open them
    (a recording cut off, a broken metadata.yaml) but complete messages precede the damage; else None.
    ``kinds``: the inputs' storage kinds (``_storage_kinds``): MCAP only, or nothing is tried."""
    from rosbags.typesys import Stores, get_typestore

    from .recover import CutMcapReader

    if kinds != {".mcap"}:
        return None
    files = [f for p in bag_paths for f in ([p] if p.is_file() else sorted(p.glob("*.mcap")))]
    reader = CutMcapReader(files, get_typestore(Stores.ROS2_JAZZY))
    if not reader.message_count:
        return None
    cut = "; ".join(f"{p.name} breaks off ({why_cut})" for p, why_cut in reader.cuts.items())
    end = (f"{cut}; `mcap recover` rebuilds {'it' if len(reader.cuts) == 1 else 'them'} for other tools" if cut
           else "the file itself is complete" if len(files) == 1 else "the files themselves are complete")
    what = files[0] if len(files) == 1 else f"{len(files)} MCAP files"
    reader.note = (f"warning: {', '.join(str(p) for p in bag_paths)}: rosbags cannot open it ({why}); reading the "
                   f"{reader.message_count} complete messages of {what} from the start instead: {end}")
    log(reader.note)
    return reader


def open_bags(paths: Sequence[str | Path], log: Log = _stderr):
    """An opened rosbags AnyReader over the inputs (use as a context manager's result; close it).
    An MCAP file rosbags refuses is read from its start where it can be (``_read_cut_mcap``)."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    bag_paths = resolve_bag_paths(paths)
    names = ", ".join(str(p) for p in bag_paths)
    kinds = set().union(*(_storage_kinds(p) for p in bag_paths))
    hint = {".bag": "`rosbag reindex` repairs a ROS 1 bag whose recording was cut off",
            ".mcap": "`mcap recover` repairs a cut-off MCAP file",
            ".db3": "sqlite3's `.recover` salvages a damaged .db3"}
    fix = "; ".join(hint[k] for k in sorted(kinds) if k in hint) or "`ros2 bag reindex` rebuilds a lost metadata.yaml"
    try:
        reader = AnyReader(bag_paths, default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as exc:  # AnyReaderError, or the storage backends' own (sqlite3, struct, yaml...)
        known = isinstance(exc, (AnyReaderError, FileNotFoundError))
        what = _one_line(exc) if known else f"{type(exc).__name__}: {_one_line(exc)}"
        cut = _read_cut_mcap(bag_paths, kinds, what.rstrip("."), log)
        if cut is not None:
            return cut
        raise BagError(f"{names}: cannot open bag (corrupted or truncated?): {what.rstrip('.')}; {fix}") from None
    return reader


def topic_table(reader: Any) -> dict[str, tuple[str, int]]:
    """Map each topic to (msgtype, message count) over all connections."""
    out: dict[str, tuple[str, int]] = {}
    for c in reader.connections:
        typ, n = out.get(c.topic, (c.msgtype, 0))
        out[c.topic] = (typ, n + int(c.msgcount))
    return out


# --------------------------------------------------------------------------------------------
# Topic discovery
# --------------------------------------------------------------------------------------------
_RULES = [  # (what, left pattern, right replacement)
    ("left -> right", r"(?<![A-Za-z])left(?![A-Za-z])", "right"),
    ("Left -> Right", r"(?<![A-Za-z])Left(?![A-Za-z])", "Right"),
    ("image_2 -> image_3 (KITTI colour)", r"(?<![A-Za-z0-9])image_2(?![0-9])", "image_3"),
    ("image_0 -> image_1 (KITTI grey)", r"(?<![A-Za-z0-9])image_0(?![0-9])", "image_1"),
    ("cam0 -> cam1", r"(?<![A-Za-z0-9])cam0(?![0-9])", "cam1"),
    ("camera0 -> camera1", r"(?<![A-Za-z0-9])camera0(?![0-9])", "camera1"),
    ("cam_0 -> cam_1", r"(?<![A-Za-z0-9])cam_0(?![0-9])", "cam_1"),
    ("infra1 -> infra2 (RealSense)", r"(?<![A-Za-z0-9])infra1(?![0-9])", "infra2"),
]
_NOT_CAMERA = re.compile(r"disparity|depth|occlusion|confidence|segment|semantic|mask|flow|overlay", re.I)
_TRANSPORT = re.compile(r"/(compressed|compressedDepth|theora|zstd)$")
_VARIANT = re.compile(r"^image(_rect_color|_rect|_color|_raw|_mono|_rect_mono)?$")
_VARIANT_RANK = {"image_rect_color": 0, "image_rect": 1, "image_color": 2, "image_raw": 3, "image": 4,
                 "image_rect_mono": 5, "image_mono": 6}


@dataclasses.dataclass
class StereoTopics:
    """The chosen topics (camera_info may be None), their message type, and why they were chosen."""

    left: str
    right: str
    left_info: str | None
    right_info: str | None
    msgtype: str
    reasons: list[str] = dataclasses.field(default_factory=list)


def _right_of(topic: str) -> list[tuple[str, str]]:
    out = []
    for what, pat, repl in _RULES:
        if re.search(pat, topic):
            out.append((what, re.sub(pat, repl, topic)))
    return out


def _variant_key(topic: str) -> tuple[str, str, bool]:
    """(base, variant, compressed): '/a/left/image_rect/compressed' -> ('/a/left', 'image_rect', True)."""
    compressed = bool(_TRANSPORT.search(topic))
    stem = _TRANSPORT.sub("", topic)
    parent, _, last = stem.rpartition("/")
    if _VARIANT.match(last):
        return parent, last, compressed
    return stem, "", compressed


def _find_info(image_topic: str, infos: set[str]) -> str | None:
    stem = _TRANSPORT.sub("", image_topic)
    parts = stem.split("/")
    for cut in range(len(parts) - 1, 0, -1):  # siblings first, then up the tree
        cand = "/".join(parts[:cut]) + "/camera_info"
        if cand in infos:
            return cand
    return None


def discover_topics(table: dict[str, tuple[str, int]], left: str | None = None, right: str | None = None,
                    left_info: str | None = None, right_info: str | None = None) -> StereoTopics:
    """Choose the left/right image topics and their camera_info, explaining each choice.

    Explicit names win; otherwise a left/right pair is found by name (left/right, image_2/image_3,
    cam0/cam1, ...). Several pairs of one camera (image_rect and image_raw, raw and compressed)
    resolve by preference (rectified, then lossless); pairs from different cameras are ambiguous
    and raise, naming the candidates and the flags that choose.
    """
    images = {t: (typ, n) for t, (typ, n) in table.items() if typ in IMAGE_TYPES and n > 0}
    infos = {t for t, (typ, n) in table.items() if typ == CAMERA_INFO and n > 0}
    reasons: list[str] = []
    if not images:
        listing = ", ".join(f"{t} ({typ})" for t, (typ, _) in sorted(table.items())[:8]) or "none"
        raise BagError(f"no image topics (sensor_msgs/Image or CompressedImage with messages) in the bag; topics: {listing}")

    def check(topic: str, flag: str, types: tuple[str, ...]) -> None:
        if topic not in table:
            raise BagError(f"{flag} {topic}: no such topic in the bag (image topics: {', '.join(sorted(images))})")
        if table[topic][0] not in types:
            raise BagError(f"{flag} {topic}: is {table[topic][0]}, not {' or '.join(types)}")
        if table[topic][1] == 0:
            raise BagError(f"{flag} {topic}: has no messages")

    if left or right:
        if left:
            check(left, "--left", IMAGE_TYPES)
        if right:
            check(right, "--right", IMAGE_TYPES)
        if left and not right:
            cands = [(w, r) for w, r in _right_of(left) if r in images]
            if not cands:
                raise BagError(f"only one camera: no right image topic matches --left {left}; give --right TOPIC")
            right = cands[0][1]
            reasons.append(f"right {right}: counterpart of --left by name ({cands[0][0]})")
        elif right and not left:
            cands = [t for t in images if right in [r for _, r in _right_of(t)]]
            if not cands:
                raise BagError(f"only one camera: no left image topic matches --right {right}; give --left TOPIC")
            left = cands[0]
            reasons.append(f"left {left}: counterpart of --right by name")
        else:
            reasons.append(f"left {left}, right {right}: given on the command line")
        assert left and right
        if table[left][0] != table[right][0]:
            raise BagError(f"left {left} is {table[left][0]} but right {right} is {table[right][0]}: use topics of one type")
    else:
        pairs = []
        for t in sorted(images):
            if _NOT_CAMERA.search(t):
                continue
            for what, r in _right_of(t):
                if r in images and r != t and images[r][0] == images[t][0]:
                    pairs.append((t, r, what))
        if not pairs:
            cams = [t for t in sorted(images) if not _NOT_CAMERA.search(t)] or sorted(images)
            raise BagError(
                f"only one camera: image topic(s) {', '.join(cams)} but no left/right pair; "
                "name the two cameras with --left TOPIC --right TOPIC"
            )
        bases = {(_variant_key(lt)[0], what) for lt, _, what in pairs}
        if len(bases) > 1:
            listing = "; ".join(f"{lt} + {rt}" for lt, rt, _ in pairs)
            raise BagError(
                f"ambiguous stereo topics: {len(pairs)} left/right pairs ({listing}); choose one with --left TOPIC --right TOPIC"
            )

        def rank(p: tuple[str, str, str]) -> tuple:
            _, variant, comp = _variant_key(p[0])
            return (_VARIANT_RANK.get(variant, 4), comp, -min(images[p[0]][1], images[p[1]][1]), p[0])

        pairs.sort(key=rank)
        left, right, what = pairs[0]
        reasons.append(f"left {left}, right {right}: image topics named as a stereo pair ({what}), "
                       f"{images[left][1]} + {images[right][1]} messages")
        if len(pairs) > 1:
            others = ", ".join(p[0] for p in pairs[1:])
            reasons.append(
                f"preferred over the same camera's {others} (rectified first, then lossless Image over CompressedImage)")
    msgtype = table[left][0]

    if left_info:
        check(left_info, "--left-info", (CAMERA_INFO,))
    if right_info:
        check(right_info, "--right-info", (CAMERA_INFO,))
    if left_info or right_info:
        reasons.append(f"camera_info {left_info or '-'} / {right_info or '-'}: given on the command line")
    if not left_info:
        left_info = _find_info(left, infos)
        if left_info:
            reasons.append(f"left camera_info {left_info}: beside {left}")
    if not right_info:
        right_info = _find_info(right, infos)
        if right_info is None and left_info:
            right_info = next((r for _, r in _right_of(left_info) if r in infos), None)
        if right_info:
            reasons.append(f"right camera_info {right_info}: beside {right}")
    if (left_info is None) != (right_info is None):
        missing = "right" if right_info is None else "left"
        reasons.append(f"no {missing} camera_info found (give --{missing}-info TOPIC): images used as they are, no rectification")
        left_info = right_info = None
    elif left_info is None:
        reasons.append("no camera_info topics: images used as they are (taken as rectified)")
    return StereoTopics(left, right, left_info, right_info, msgtype, reasons)


# --------------------------------------------------------------------------------------------
# Extraction
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class ExtractOptions:
    """Everything that decides which pairs come out of a bag (part of the cache key)."""

    left: str | None = None
    right: str | None = None
    left_info: str | None = None
    right_info: str | None = None
    sync: str = "approximate"
    tolerance_s: float = 0.01
    queue_size: int = 10
    rectify: str = "auto"
    start_s: float | None = None  # seconds from the start of the bag
    end_s: float | None = None
    rate_hz: float | None = None
    min_change: float = 1.0  # near-duplicate threshold, grey levels (0 keeps all)
    max_pairs: int | None = None
    spread: bool = False  # with max_pairs: lower the rate so that the pairs span the whole time range
    scale: float = 1.0  # resize the (rectified) pairs, e.g. 0.5 for faster training

    def validate(self) -> None:
        if self.rectify not in RECTIFY_MODES:
            raise BagError(f"rectify must be one of {', '.join(RECTIFY_MODES)}, got {self.rectify!r}")
        if not (0 < self.scale <= 4):
            raise BagError(f"scale must be in (0, 4], got {self.scale}")
        if self.start_s is not None and self.start_s < 0:
            raise BagError(f"start time must be >= 0 s, got {self.start_s}")
        try:
            from cot_stereo_ros.bags.pairing import validate_sync_params

            validate_sync_params(self.sync, self.tolerance_s, self.queue_size)
        except SyncConfigError as exc:
            raise BagError(str(exc)) from None

    def key_fields(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class BagPair:
    """One synchronised, rectified pair read from a bag (a dataset folder's pairs are ``datasets.readers.StereoPair``)."""

    index: int
    stamp_ns: int
    left: np.ndarray  # HxWx3 uint8 RGB, rectified
    right: np.ndarray
    frame_id: str = ""  # the left image's header frame_id


@dataclasses.dataclass
class ExtractReport:
    topics: StereoTopics | None = None
    pairing: PairingReport | None = None
    selection: SelectionReport | None = None
    rig: StereoRig | None = None
    rectified_by_us: bool = False
    messages_read: int = 0
    messages_total: int = 0
    outside_time_range: int = 0
    duration_s: float = 0.0
    undecodable: int = 0
    corrupted: list[str] = dataclasses.field(default_factory=list)
    image_size: tuple[int, int] | None = None  # (width, height) of the pairs written

    def summary_lines(self) -> list[str]:
        lines = []
        if self.pairing:
            lines.append(self.pairing.summary())
        if self.selection:
            lines.append(self.selection.summary())
        if self.undecodable:
            lines.append(f"skipped {self.undecodable} messages that could not be decoded")
        lines.extend(self.corrupted)
        if self.corrupted and self.messages_total > self.messages_read:
            lines.append(
                f"{self.messages_total - self.messages_read} of {self.messages_total} messages of the chosen topics "
                "were unreadable")
        return lines


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


class BagSource:
    """Stream stereo pairs out of one drive (one or several bag files).

    ``with BagSource(paths, opts) as src: for pair in src.pairs(): ...``; ``src.topics`` and
    ``src.report`` describe what was chosen and done. The CLI prints ``log`` lines.
    """

    def __init__(self, paths: Sequence[str | Path], opts: ExtractOptions | None = None, log: Log = _stderr,
                 progress: bool = False) -> None:
        self.opts = opts or ExtractOptions()
        self.opts.validate()
        self.log = log
        self.progress = progress
        self.reader = open_bags(paths, log)
        self.paths = list(self.reader.paths)
        try:
            self.table = topic_table(self.reader)
            o = self.opts
            self.topics = discover_topics(self.table, o.left, o.right, o.left_info, o.right_info)
        except BaseException:
            self.close()
            raise
        self.report = ExtractReport(topics=self.topics)
        if getattr(self.reader, "note", ""):  # an MCAP file read from its start (bags.recover)
            self.report.corrupted.append(self.reader.note)
        for r in self.topics.reasons:
            self.log(f"topics: {r}")

    def __enter__(self) -> "BagSource":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        if self.reader is not None:
            try:
                self.reader.close()
            except Exception:
                pass
            self.reader = None

    # -- helpers ----------------------------------------------------------------------------------
    def _conns(self, topic: str | None) -> list[Any]:
        return [c for c in self.reader.connections if c.topic == topic] if topic else []

    def _time_window(self) -> tuple[int | None, int | None]:
        o = self.opts
        t0 = int(self.reader.start_time)
        start = t0 + int(o.start_s * 1e9) if o.start_s is not None else None
        end = t0 + int(o.end_s * 1e9) if o.end_s is not None else None
        if start is not None and end is not None and end <= start:
            raise BagError(f"empty time range: --end {o.end_s} s is not after --start {o.start_s} s")
        return start, end

    def _selection_rate(self, start: int | None, end: int | None) -> float | None:
        """The selector's rate: ``rate_hz``, or with ``spread`` lower where the time range at that
        rate (or at the camera's, without one) would give more than ``max_pairs``: the pairs kept
        then span the whole drive instead of its first minutes."""
        o = self.opts
        t0, t1 = int(self.reader.start_time), int(self.reader.end_time)
        window_s = ((end if end is not None else t1) - (start if start is not None else t0)) / 1e9
        if not (o.spread and o.max_pairs and window_s > 0):
            return o.rate_hz
        camera_hz = sum(int(c.msgcount) for c in self._conns(self.topics.left)) / max((t1 - t0) / 1e9, 1e-9)
        rate = min(o.rate_hz, camera_hz) if o.rate_hz else camera_hz
        if rate * window_s <= o.max_pairs:
            return o.rate_hz
        spread = o.max_pairs / window_s
        self.log(f"frame selection: {window_s:.0f} s at {rate:.3g} Hz would give about {rate * window_s:.0f} pairs, "
                 f"more than max_pairs {o.max_pairs}: keeping at most {spread:.3g} Hz so that they span the whole "
                 "time range (select.spread)")
        return spread

    def _decode(self, msg: Any, topic: str) -> np.ndarray | None:
        try:
            return decode_any(msg)
        except CodecError as exc:
            text = str(exc)
            if text.startswith("unsupported"):
                raise BagError(f"{topic}: {text}") from None
            self.report.undecodable += 1
            if self.report.undecodable <= 3:
                self.log(f"warning: {topic}: skipped a message that cannot be decoded: {text}")
            return None

    def _robust_messages(self, conns: list[Any], total: int) -> Iterator[tuple[Any, int, bytes]]:
        """``reader.messages`` that survives damaged chunks: on a read error it restarts after the
        last good message, stepping forward in bag time (1 ms, doubling) until reading works again,
        and reports it."""
        rep = self.report
        last_t: int | None = None
        step = 1_000_000  # 1 ms, doubling per failed try
        restart: int | None = None
        for _ in range(48):
            try:
                for conn, t_ns, raw in self.reader.messages(connections=conns, start=restart):
                    last_t = t_ns
                    step = 1_000_000
                    yield conn, t_ns, raw
                return
            except Exception as exc:  # rosbags' storage backends raise their own types
                if restart is None or last_t is None or last_t >= restart:
                    where = f"after {rep.messages_read} of {total} messages"
                    note = (f"warning: the bag is damaged {where} ({type(exc).__name__}: {_one_line(exc)}); "
                            "skipping the damaged part")
                    rep.corrupted.append(note)
                    self.log(note)
                base = last_t if last_t is not None else int(self.reader.start_time)
                restart = base + step
                step *= 2
                if restart > int(self.reader.end_time):
                    break
        rep.corrupted.append(
            f"warning: read {rep.messages_read} of {total} messages; the rest of the bag is unreadable and was skipped")
        self.log(rep.corrupted[-1])

    def _first_infos(self) -> dict[str, Any]:
        """The first camera_info of each side, read before the images (drivers publish it after)."""
        out: dict[str, Any] = {}
        for side, topic in (("left", self.topics.left_info), ("right", self.topics.right_info)):
            conns = self._conns(topic)
            if not conns:
                continue
            try:
                for conn, _t, raw in self.reader.messages(connections=conns):
                    out[side] = self.reader.deserialize(raw, conn.msgtype)
                    break
            except Exception as exc:
                self.log(f"warning: {topic}: cannot read camera_info ({_one_line(exc)})")
        return out

    def _rig(self, infos: dict[str, Any]) -> StereoRig | None:
        if "left" not in infos or "right" not in infos:
            return None
        try:
            rig = StereoRig.from_camera_info(infos["left"], infos["right"])
        except GeometryError as exc:
            raise BagError(f"camera_info {self.topics.left_info} / {self.topics.right_info}: {exc} "
                           "(--rectify never takes the images as they are)") from None
        return rig

    # -- the stream -------------------------------------------------------------------------------
    def pairs(self, tap: Callable[[Any, int, bytes], None] | None = None) -> Iterator[BagPair]:
        """Decoded, rectified, selected pairs in stamp order.

        ``tap(connection, bag_time_ns, raw)`` sees every message of the chosen topics as read
        (``infer_bag`` copies the originals through it in the same pass).
        """
        o, t, rep = self.opts, self.topics, self.report
        side_of = {}
        for topic, side in ((t.left, "left"), (t.right, "right"), (t.left_info, "left_info"), (t.right_info, "right_info")):
            for c in self._conns(topic):
                side_of[id(c)] = side
        conns = [c for c in self.reader.connections if id(c) in side_of]
        start, end = self._time_window()
        selector = FrameSelector(self._selection_rate(start, end), o.min_change, max_pairs=o.max_pairs)
        pairer = Pairer(o.sync, o.tolerance_s, o.queue_size)
        rep.pairing, rep.selection = pairer.report, selector.report
        infos = self._first_infos()
        info_key: tuple | None = None
        rig: StereoRig | None = None
        total = sum(int(c.msgcount) for c in conns)
        rep.messages_total = total
        rep.duration_s = (int(self.reader.end_time) - int(self.reader.start_time)) / 1e9
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=total, desc="reading bag", unit="msg", file=sys.stderr, dynamic_ncols=True)
        index = 0
        messages = self._robust_messages(conns, total)
        try:
            for item in messages:
                conn, _t_ns, raw = item
                rep.messages_read += 1
                if tap is not None:
                    tap(conn, _t_ns, raw)
                if bar is not None:
                    bar.update(1)
                side = side_of[id(conn)]
                if not side.endswith("_info") and ((start is not None and _t_ns < start) or (end is not None and _t_ns >= end)):
                    rep.outside_time_range += 1  # bag time, before any decoding
                    continue
                try:
                    msg = self.reader.deserialize(raw, conn.msgtype)
                except Exception as exc:
                    rep.undecodable += 1
                    if rep.undecodable <= 3:
                        self.log(f"warning: {conn.topic}: skipped a message that cannot be deserialised: {_one_line(exc)}")
                    continue
                if side.endswith("_info"):
                    infos[side[:-5]] = msg
                    continue
                stamp = _stamp_ns(msg)
                for tl, ml, _tr, mr in pairer.push(side, stamp, msg):
                    if selector.full:
                        return
                    if not selector.precheck(tl):
                        continue
                    left = self._decode(ml, t.left)
                    right = self._decode(mr, t.right)
                    if left is None or right is None:
                        continue
                    if left.shape != right.shape:
                        raise BagError(
                            f"left/right size mismatch: {t.left} is {left.shape[1]}x{left.shape[0]} but "
                            f"{t.right} is {right.shape[1]}x{right.shape[0]}"
                        )
                    key = tuple(id(infos.get(s)) for s in ("left", "right"))
                    if key != info_key and o.rectify != "never":
                        info_key = key
                        new_rig = self._rig(infos)
                        if new_rig is not None and (rig is None or new_rig.camera_info_fields() != rig.camera_info_fields()):
                            rig = new_rig
                            self._announce_rig(rig)
                    left, right = self._rectify(rig, left, right)
                    if not selector.accept(tl, left):
                        continue
                    if o.scale != 1.0:
                        size = (int(round(left.shape[1] * o.scale)), int(round(left.shape[0] * o.scale)))
                        left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
                        right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
                    rep.image_size = (left.shape[1], left.shape[0])
                    rep.rig = rig
                    yield BagPair(index, tl, left, right, str(getattr(ml.header, "frame_id", "")))
                    index += 1
        finally:
            if bar is not None:
                bar.close()
            pairer.finish()

    def _announce_rig(self, rig: StereoRig) -> None:
        mode = self.opts.rectify
        action = ("rectified here (distortion or R != I)" if not rig.is_rectified else "already rectified")
        if mode == "always":
            action = "rectified here (--rectify always)"
        self.log(f"camera: {rig.width}x{rig.height}, fx {rig.fx:.1f} px, baseline {rig.baseline:.4f} m, "
                 f"cx offset {rig.cx_offset:.1f} px; images {action}")

    def _rectify(self, rig: StereoRig | None, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mode = self.opts.rectify
        if mode == "never":
            return left, right
        if rig is None:
            if mode == "always":
                raise BagError("--rectify always needs camera_info for both cameras (none found; give --left-info/--right-info)")
            return left, right
        try:
            out = rig.rectify(left, right, force=mode == "always")
        except GeometryError as exc:
            raise BagError(str(exc)) from None
        if out[0] is not left:
            self.report.rectified_by_us = True
        return out


def extract_pairs(paths: Sequence[str | Path], opts: ExtractOptions | None = None, log: Log = _stderr,
                  progress: bool = False) -> tuple[list[BagPair], ExtractReport]:
    """All selected pairs in memory (small bags, tests); large drives go through the cache."""
    with BagSource(paths, opts, log, progress) as src:
        pairs = list(src.pairs())
        report = src.report
    if not pairs:
        raise BagError(no_pairs_message(report))
    return pairs, report


def no_pairs_message(report: ExtractReport) -> str:
    p = report.pairing
    if report.corrupted and (p is None or p.pairs == 0):
        return f"no stereo pairs: the bag is damaged and nothing usable could be read ({report.corrupted[0][9:]})"
    if p is not None and p.left + p.right == 0 and report.outside_time_range:
        return (f"no image messages in the chosen time range ({report.outside_time_range} outside it; "
                f"the bag lasts {report.duration_s:.1f} s): check --start/--end")
    if p is None or p.pairs == 0:
        hint = ("stamps never equal: try --sync approximate --tolerance 0.01" if p and p.mode == "exact"
                else "no left/right stamps within the tolerance: raise --tolerance")
        seen = f"{p.left} left, {p.right} right messages" if p else "no messages"
        return f"no stereo pairs after synchronisation ({seen}; {hint})"
    s = report.selection
    return f"no stereo pairs left after frame selection ({s.summary() if s else ''}): widen the time range or lower --min-change"
