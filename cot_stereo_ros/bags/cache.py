"""The pair cache: stereo pairs extracted from a drive, on disk, reused by later runs.

Written while streaming (one pair at a time, memory bounded whatever the bag size), each file
through :func:`cot_stereo_ros.fileio.atomic_write`. A cache directory is named by a key over the
bag files (path, size, mtime) and every extraction setting, so a later run on the same bag with
the same settings reuses it, and any change builds a new one. The ``COMPLETE`` marker is written
last: a directory without it (an interrupted run) is never used and is rebuilt. On any failure
while building (out of disk, Ctrl-C, a bad bag) the partial directory is removed.

Layout: ``<root>/<key>/{000000_left.png, 000000_right.png, ..., index.json, COMPLETE}``; images
are lossless PNG (RGB), ``index.json`` holds stamps, the rectified rig and the extraction report.
"""
from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np

from cot_stereo_ros.bags.reader import BagError, BagSource, ExtractOptions, ExtractReport, no_pairs_message, resolve_bag_paths
from cot_stereo_ros.fileio import atomic_write
from cot_stereo_ros.geometry import CameraModel, StereoRig

CACHE_VERSION = 1
MARKER = "COMPLETE"


class CacheError(ValueError):
    """The pair cache cannot be written or read (disk full, permissions, damaged cache)."""


def default_cache_root() -> Path:
    """``$COT_STEREO_CACHE``, else ``$XDG_CACHE_HOME/cot_stereo_ros/pairs`` (``~/.cache/...``)."""
    env = os.environ.get("COT_STEREO_CACHE")
    if env:
        return Path(env).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "cot_stereo_ros" / "pairs"


def _bag_files(paths: Sequence[Path]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        files.extend(sorted(x for x in p.rglob("*") if x.is_file()) if p.is_dir() else [p])
    return files


def cache_key(paths: Sequence[str | Path], opts: ExtractOptions) -> str:
    """Key over the bag files (resolved path, size, mtime) and every extraction setting."""
    files = _bag_files(resolve_bag_paths(paths))
    ident = [(str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns) for f in files]
    blob = json.dumps({"version": CACHE_VERSION, "files": ident, "options": opts.key_fields()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise CacheError(f"cannot encode a {img.shape} image as PNG")
    return buf.tobytes()


def _rig_to_json(rig: StereoRig | None) -> Any:
    return None if rig is None else [rig.left.fields(), rig.right.fields()]


def _rig_from_json(data: Any) -> StereoRig | None:
    if not data:
        return None
    cams = []
    for f in data:
        cams.append(CameraModel(f["width"], f["height"], np.array(f["k"]).reshape(3, 3), np.array(f["d"]),
                                np.array(f["r"]).reshape(3, 3), np.array(f["p"]).reshape(3, 4), f["distortion_model"]))
    return StereoRig(cams[0], cams[1])


def _is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


@dataclasses.dataclass
class PairCache:
    """A complete cache directory: ``len(cache)``, ``cache.load(i) -> (left, right)`` uint8 RGB."""

    path: Path
    stamps_ns: list[int]
    rig: StereoRig | None
    info: dict[str, Any]

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @classmethod
    def open(cls, path: str | Path) -> "PairCache":
        path = Path(path)
        if not (path / MARKER).is_file():
            raise CacheError(f"{path}: not a complete pair cache (no {MARKER} marker)")
        try:
            index = json.loads((path / "index.json").read_text())
        except (OSError, ValueError) as exc:
            raise CacheError(f"{path}: damaged pair cache index ({exc})") from None
        if index.get("version") != CACHE_VERSION:
            raise CacheError(f"{path}: pair cache version {index.get('version')} is not {CACHE_VERSION}")
        return cls(path, [int(s) for s in index["stamps_ns"]], _rig_from_json(index.get("rig")), index.get("info", {}))

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        out = []
        for side in ("left", "right"):
            f = self.path / f"{i:06d}_{side}.png"
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise CacheError(f"{f}: missing or damaged cached image (delete {self.path} to rebuild)")
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        return out[0], out[1]


Log = Callable[[str], None]


def build_cache(paths: Sequence[str | Path], opts: ExtractOptions, root: str | Path | None = None,
                log: Log = print, progress: bool = False, rebuild: bool = False) -> tuple[PairCache, bool]:
    """The complete cache for this bag and these settings: reused if present, else built.

    Returns ``(cache, reused)``. Raises BagError (bad input) or CacheError (disk); on any failure
    the partial directory is removed, so an incomplete cache never remains.
    """
    root = Path(root) if root is not None else default_cache_root()
    key = cache_key(paths, opts)
    final = root / key
    if (final / MARKER).is_file() and not rebuild:
        try:
            cache = PairCache.open(final)
            log(f"cache: reusing {len(cache)} pairs in {final} (same bag and settings)")
            return cache, True
        except CacheError as exc:
            log(f"cache: {exc}; rebuilding")
    if final.exists():
        log(f"cache: removing incomplete cache {final} (an earlier run was interrupted)")
        shutil.rmtree(final, ignore_errors=True)
    count = 0
    stamps: list[int] = []
    try:
        with BagSource(paths, opts, log=log, progress=progress) as src:
            try:
                final.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CacheError(f"cannot create the pair cache {final}: {exc.strerror or exc}") from None
            for pair in src.pairs():
                for side, img in (("left", pair.left), ("right", pair.right)):
                    with atomic_write(final / f"{count:06d}_{side}.png") as f:
                        f.write(_encode_png(img))
                stamps.append(pair.stamp_ns)
                count += 1
            report: ExtractReport = src.report
        for line in report.summary_lines():
            log(line)
        if count == 0:
            raise BagError(no_pairs_message(report))
        info = {
            "bags": [str(p) for p in resolve_bag_paths(paths)],
            "topics": dataclasses.asdict(report.topics) if report.topics else None,
            "image_size": list(report.image_size) if report.image_size else None,
            "rectified_by_us": report.rectified_by_us,
            "summary": report.summary_lines(),
            "options": opts.key_fields(),
        }
        rig = report.rig
        if rig is not None:
            rig = rig.rectified()
            if opts.scale != 1.0:
                rig = rig.scaled(opts.scale)
        index = {"version": CACHE_VERSION, "stamps_ns": stamps, "rig": _rig_to_json(rig), "info": info}
        with atomic_write(final / "index.json", "w") as f:
            json.dump(index, f)
        with atomic_write(final / MARKER, "w") as f:  # last: the cache is complete
            f.write("ok\n")
    except BaseException as exc:
        shutil.rmtree(final, ignore_errors=True)
        if _is_disk_full(exc):
            raise CacheError(
                f"out of disk space writing the pair cache in {root} after {count} pairs "
                "(nothing kept): free space or choose another place with --cache DIR"
            ) from None
        if isinstance(exc, OSError) and not isinstance(exc, BagError):
            raise CacheError(f"cannot write the pair cache in {root}: {exc.strerror or exc}") from None
        raise
    log(f"cache: wrote {count} pairs to {final}")
    return PairCache.open(final), False
