"""Reading MCAP files whose end is missing: a recording cut off by a crash or a power loss.

rosbags opens an MCAP file through its summary section, which a recorder writes when it closes;
a file cut off mid-write has none and is refused. The ``mcap`` package's ``StreamReader`` reads
the records from the start instead. ``CutMcapReader`` offers, over the complete chunks before the
cut, the part of rosbags' ``AnyReader`` interface that ``bags.reader.BagSource`` uses
(``paths``, ``connections``, ``start_time`` / ``end_time``, ``messages``, ``deserialize``,
``close``). ``mcap recover`` (the MCAP command-line tool) rebuilds such a file for other tools.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterator, Sequence


@dataclasses.dataclass(frozen=True)
class CutConnection:
    """One channel of the file, as rosbags names a connection's fields."""

    id: int
    topic: str
    msgtype: str
    msgcount: int


class CutMcapReader:
    """The messages of MCAP files up to each one's last complete record (module doc). Several files
    (a split recording whose last split was cut off) are read one after the other, in the order of
    their first message."""

    def __init__(self, paths: Sequence[str | Path], typestore: Any) -> None:
        self.typestore = typestore
        self.cuts: dict[Path, str] = {}  # the files whose scan stopped early, and why
        scans = sorted((self._scan(Path(p)) for p in paths), key=lambda sc: (sc[1] is None, sc[1] or 0))
        self.paths = [sc[0] for sc in scans]
        self._ids: dict[tuple[Path, int], CutConnection] = {}  # (file, its channel id) -> connection
        first = [sc[1] for sc in scans if sc[1] is not None]
        last = [sc[2] for sc in scans if sc[2] is not None]
        for path, _, _, channels, names, counts in scans:
            for c in channels:
                if c.message_encoding == "cdr":
                    conn = CutConnection(len(self._ids), c.topic, names.get(c.schema_id, ""), counts.get(c.id, 0))
                    self._ids[path, c.id] = conn
        self.connections = list(self._ids.values())
        self.message_count = sum(c.msgcount for c in self.connections)
        self.start_time = min(first) if first else 0
        self.end_time = max(last) + 1 if last else 0
        self.note = ""  # the warning its opener gives (bags.reader.open_bags)

    def _scan(self, path: Path) -> tuple[Path, int | None, int | None, list[Any], dict[int, str], dict[int, int]]:
        """(path, first and last log time, channels, schema names, message count per channel) of one file."""
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}  # a writer may repeat a channel's record (rosbags does, per chunk)
        counts: dict[int, int] = {}
        first = last = None
        for rec in self._records(path):
            kind = type(rec).__name__
            if kind == "Schema":
                schemas[rec.id] = rec
            elif kind == "Channel":
                channels[rec.id] = rec
            elif kind == "Message":
                counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                t = int(rec.log_time)
                first, last = (t, t) if first is None else (min(first, t), max(last, t))
        self._register(schemas.values())
        return path, first, last, list(channels.values()), {i: s.name for i, s in schemas.items()}, counts

    def _records(self, path: Path) -> Iterator[Any]:
        """A file's records in order, decompressed out of their chunks, until its end or the cut."""
        from mcap.stream_reader import StreamReader

        with open(path, "rb") as f:
            try:
                yield from StreamReader(f, skip_magic=False, emit_chunks=False).records
            except Exception as exc:  # the mcap package raises its own types, struct's and EOFError
                text = str(exc).strip().splitlines()
                self.cuts[path] = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__

    def _register(self, schemas: Any) -> None:
        """Message definitions the typestore lacks, from the file's own schemas."""
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        for s in schemas:
            if s.name in self.typestore.fielddefs or s.encoding not in ("ros2msg", "ros2idl"):
                continue
            text = s.data.decode()
            try:
                types = get_types_from_msg(text, s.name) if s.encoding == "ros2msg" else get_types_from_idl(text)
                self.typestore.register(types)
            except Exception:  # a definition we cannot parse: its messages fail to deserialise, one by one
                continue

    def messages(self, connections: Sequence[CutConnection] | None = None,
                 start: int | None = None) -> Iterator[tuple[CutConnection, int, bytes]]:
        """(connection, log time in ns, raw CDR bytes) in the files' order, from ``start`` on."""
        wanted = {c.id for c in (connections if connections is not None else self.connections)}
        for path in self.paths:
            for rec in self._records(path):
                if type(rec).__name__ != "Message":
                    continue
                conn = self._ids.get((path, rec.channel_id))
                if conn is None or conn.id not in wanted or (start is not None and rec.log_time < start):
                    continue
                yield conn, int(rec.log_time), rec.data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self.typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        """Nothing is held open between reads."""
