"""Writers of stereo drives to ROS 1 bags and ROS 2 bags (sqlite3, mcap) with rosbags.

Used by the tests (bags with known content), ``make_drive`` (demo drives) and ``infer_bag``.
The layer here is small: :func:`open_bag_writer` gives one writer API for the three formats,
:func:`build_msg` fills a rosbags message class from plain field dicts (ROS 1 or ROS 2 field
names, missing fields defaulted), and :func:`write_drive` writes left/right images (raw Image or
CompressedImage) with their camera_info, optionally unrectified with a known distortion and with
jittered (not hardware-synchronised) stamps.

A bag appears whole or not at all: it is written under a temporary name beside the target and
renamed when complete.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from cot_stereo_ros.codec import encode_compressed, encode_image
from cot_stereo_ros.geometry import CameraModel, StereoRig

FORMATS = ("ros1", "sqlite3", "mcap")
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DISPARITY = "stereo_msgs/msg/DisparityImage"

# A plausible lens: mild barrel distortion and a small rectifying rotation.
DEFAULT_DISTORTION = (-0.12, 0.03, 0.0008, -0.0005, 0.0)
DEFAULT_ROTATION_DEG = 0.6


class BagWriteError(ValueError):
    """A bag that cannot be written as asked (format, path, inputs)."""


def typestore_for(fmt: str):
    """The rosbags typestore matching a bag format (Noetic for ROS 1, Jazzy for ROS 2)."""
    from rosbags.typesys import Stores, get_typestore

    if fmt not in FORMATS:
        raise BagWriteError(f"unknown bag format {fmt!r} (use one of {', '.join(FORMATS)})")
    return get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_JAZZY)


_BASE_DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
    "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
    "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64,
}


def _lookup(fields: Mapping[str, Any], name: str) -> tuple[bool, Any]:
    if name in fields:
        return True, fields[name]
    low = {k.lower(): v for k, v in fields.items()}
    if name.lower() in low:
        return True, low[name.lower()]
    return False, None


def build_msg(typestore: Any, msgtype: str, fields: Mapping[str, Any] | None = None) -> Any:
    """A rosbags message of ``msgtype`` from a (nested) dict of fields.

    Field names match case-insensitively (``p`` fills ROS 1's ``P``, ``t`` fills ``T``); missing
    fields get zero defaults (ROS 1's ``header.seq`` included); numeric sequences become numpy
    arrays of the field's type, nested messages may be dicts.
    """
    fields = dict(fields or {})
    _consts, defs = typestore.fielddefs[msgtype]
    values = {}
    for name, (kind, spec) in defs:
        found, value = _lookup(fields, name)
        kind = int(kind)
        if kind == 2:  # NAME: a nested message
            if not found or isinstance(value, Mapping):
                value = build_msg(typestore, spec, value or {})
        elif kind == 1:  # BASE
            base = spec[0]
            if not found:
                value = "" if base == "string" else (False if base == "bool" else 0)
            elif base in _BASE_DTYPES and base != "bool":
                value = _BASE_DTYPES[base](value).item() if not isinstance(value, (int, float)) else value
        else:  # ARRAY (3) or SEQUENCE (4)
            (sub_kind, sub_spec), length = spec
            if int(sub_kind) == 1 and sub_spec[0] in _BASE_DTYPES:
                dtype = _BASE_DTYPES[sub_spec[0]]
                value = np.zeros(length if kind == 3 else 0, dtype) if not found else np.asarray(value, dtype=dtype).reshape(-1)
            elif not found:
                n = length if kind == 3 else 0
                value = [build_msg(typestore, sub_spec, {}) for _ in range(n)] if int(sub_kind) == 2 else []
            else:
                value = [build_msg(typestore, sub_spec, v) if isinstance(v, Mapping) else v for v in value]
        values[name] = value
    return typestore.types[msgtype](**values)


def header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)}, "frame_id": frame_id}


class BagWriter:
    """One writer API over rosbags' ROS 1 and ROS 2 writers; the bag is renamed into place on close.

    ``with BagWriter(path, "mcap") as w: w.write("/topic", t_ns, IMAGE, {...fields})``.
    """

    def __init__(self, path: str | Path, fmt: str, chunk_bytes: int | None = None) -> None:
        self.path = Path(path)
        self.chunk_bytes = chunk_bytes  # ROS 1 chunk size (small chunks: tests of damaged bags)
        self.fmt = fmt
        self.typestore = typestore_for(fmt)
        if self.path.exists():
            raise BagWriteError(f"{self.path}: already exists (choose another output path)")
        self._tmp = self.path.with_name(f".{self.path.name}.partial")
        if self._tmp.exists():
            shutil.rmtree(self._tmp) if self._tmp.is_dir() else self._tmp.unlink()
        self._tmp.parent.mkdir(parents=True, exist_ok=True)
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self.count = 0

    def __enter__(self) -> "BagWriter":
        if self.fmt == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            self._writer = Writer1(self._tmp)
            if self.chunk_bytes:
                self._writer.chunk_threshold = int(self.chunk_bytes)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self._tmp, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def connection(self, topic: str, msgtype: str) -> Any:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._conns[topic] = conn
        return conn

    def write(self, topic: str, t_ns: int, msgtype: str, fields: Mapping[str, Any] | Any) -> None:
        """Write one message (a field dict or an already built message) at bag time ``t_ns``."""
        msg = build_msg(self.typestore, msgtype, fields) if isinstance(fields, Mapping) else fields
        conn = self.connection(topic, msgtype)
        if self.fmt == "ros1":
            raw = self.typestore.serialize_ros1(msg, msgtype)
        else:
            raw = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(conn, int(t_ns), raw)
        self.count += 1

    def write_raw(self, topic: str, t_ns: int, msgtype: str, raw: bytes | memoryview) -> None:
        """Copy an already serialised message (same serialisation: ROS 1 -> ROS 1, CDR -> CDR)."""
        self._writer.write(self.connection(topic, msgtype), int(t_ns), raw)
        self.count += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self._writer.close()
        except BaseException:
            self._discard()
            if exc_type is None:
                raise
            return
        if exc_type is not None:
            self._discard()
            return
        final = self._tmp
        if self.fmt != "ros1":
            # rosbag2 names its storage file after the folder: rename it to the final name too
            for f in list(final.iterdir()):
                if f.name.startswith(final.name):
                    f.rename(final / (self.path.name + f.name[len(final.name):]))
            meta = final / "metadata.yaml"
            meta.write_text(meta.read_text().replace(final.name, self.path.name))
        os.replace(final, self.path)

    def _discard(self) -> None:
        with contextlib.suppress(OSError):
            shutil.rmtree(self._tmp) if self._tmp.is_dir() else self._tmp.unlink()


@dataclasses.dataclass
class DriveTopics:
    """Topic names of a written drive."""

    left_image: str
    right_image: str
    left_info: str
    right_info: str
    msgtype: str


def default_topics(ns: str = "/stereo", raw: bool = False, compressed: bool = False) -> DriveTopics:
    img = "image_raw" if raw else "image_rect"
    suffix = "/compressed" if compressed else ""
    return DriveTopics(
        f"{ns}/left/{img}{suffix}", f"{ns}/right/{img}{suffix}", f"{ns}/left/camera_info", f"{ns}/right/camera_info",
        COMPRESSED if compressed else IMAGE,
    )


def raw_rig(rig: StereoRig, distortion: tuple[float, ...] = DEFAULT_DISTORTION,
            rotation_deg: float = DEFAULT_ROTATION_DEG) -> StereoRig:
    """The same rectified geometry (P matrices) seen through lenses with ``distortion`` and a small
    rectifying rotation: images written with it are raw and ``rig.rectify`` recovers them."""
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    cams = []
    for cam, sign in ((rig.left, 1.0), (rig.right, -1.0)):
        import cv2

        R = cv2.Rodrigues(axis * np.deg2rad(rotation_deg) * sign)[0]
        K = cam.P[:, :3].copy()
        K[0, 0] *= 1.01
        K[1, 1] *= 0.99
        K[0, 2] += 1.5 * sign
        K[1, 2] -= 1.0
        cams.append(CameraModel(cam.width, cam.height, K, np.asarray(distortion, np.float64), R, cam.P.copy()))
    return StereoRig(cams[0], cams[1])


def image_fields(img: np.ndarray, stamp_ns: int, frame_id: str, compressed: bool, encoding: str = "rgb8",
                 compression: str = "jpeg", quality: int = 95) -> tuple[str, dict[str, Any]]:
    """(msgtype, fields) of one camera image, raw Image or CompressedImage."""
    if compressed:
        fmt, data = encode_compressed(img, compression, quality=quality)
        return COMPRESSED, {"header": header(stamp_ns, frame_id), "format": fmt, "data": np.frombuffer(data, np.uint8)}
    return IMAGE, {"header": header(stamp_ns, frame_id), **encode_image(img, encoding)}


def write_drive(
    path: str | Path,
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    rig: StereoRig,
    fmt: str = "ros1",
    compressed: bool = False,
    compression: str = "jpeg",
    encoding: str = "rgb8",
    unrectified: bool = False,
    distortion: tuple[float, ...] = DEFAULT_DISTORTION,
    rate_hz: float = 10.0,
    jitter_ms: float = 0.0,
    start_ns: int = 1_700_000_000_000_000_000,
    ns: str = "/stereo",
    seed: int = 0,
    extra: Iterable[tuple[str, str, Mapping[str, Any]]] = (),
    chunk_bytes: int | None = None,
) -> DriveTopics:
    """Write rectified (left, right) uint8 RGB frames as a stereo drive bag; returns its topics.

    ``unrectified``: the images are distorted with :func:`raw_rig` (camera_info says so) so that
    rectification recovers the given frames. ``jitter_ms``: the right camera's stamps are offset
    by up to that much (uniform, seeded), as with cameras that are not hardware-synchronised.
    ``extra``: (topic, msgtype, fields) messages written once at the start (distractor topics).
    """
    rng = np.random.default_rng(seed)
    written_rig = raw_rig(rig, distortion) if unrectified else rig
    topics = default_topics(ns, raw=unrectified, compressed=compressed)
    li, ri = written_rig.camera_info_fields()
    period = int(round(1e9 / rate_hz))
    n = 0
    with BagWriter(path, fmt, chunk_bytes=chunk_bytes) as w:
        for topic, msgtype, fields in extra:
            w.write(topic, start_ns, msgtype, fields)
        for i, (left, right) in enumerate(frames):
            if left.shape != right.shape:
                raise BagWriteError(f"frame {i}: left {left.shape} and right {right.shape} differ")
            if left.shape[:2] != (rig.height, rig.width):
                raise BagWriteError(f"frame {i} is {left.shape[1]}x{left.shape[0]}, the rig {rig.width}x{rig.height}")
            if unrectified:
                left, right = written_rig.unrectify(left, right)
            t_l = start_ns + i * period
            t_r = t_l + (int(rng.uniform(-jitter_ms, jitter_ms) * 1e6) if jitter_ms else 0)
            for side, img, t, info in (("left", left, t_l, li), ("right", right, t_r, ri)):
                frame_id = f"{ns.strip('/') or 'stereo'}_{side}_optical"
                msgtype, fields = image_fields(img, t, frame_id, compressed, encoding, compression)
                # bag receive time a little after the exposure stamp, as a recorder sees it
                w.write(getattr(topics, f"{side}_image"), t + 2_000_000, msgtype, fields)
                w.write(getattr(topics, f"{side}_info"), t + 2_000_000, CAMERA_INFO, {"header": header(t, frame_id), **info})
            n += 1
    if n == 0:
        with contextlib.suppress(OSError):
            shutil.rmtree(path) if Path(path).is_dir() else Path(path).unlink()
        raise BagWriteError("no frames to write")
    return topics


def drive_frames(n_frames: int, seed: int = 0,
                 cfg: Mapping[str, Any] | None = None) -> Iterator[tuple[np.ndarray, np.ndarray, StereoRig]]:
    """(left, right, rig) of a synthetic drive from ``synthetic.scenes.render_drive``."""
    from cot_stereo_ros.synthetic.scenes import render_drive

    for sample in render_drive(n_frames, seed, dict(cfg or {})):
        yield sample.left, sample.right, sample.rig
