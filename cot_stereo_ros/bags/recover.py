"""Reading an MCAP file whose end is missing: a recording cut off by a crash or a power loss.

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
    """The messages of an MCAP file up to its last complete record (module doc)."""

    def __init__(self, path: str | Path, typestore: Any) -> None:
        self.paths = [Path(path)]
        self.typestore = typestore
        self.cut: str | None = None  # why the scan stopped early (None: the file ended cleanly)
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        counts: dict[int, int] = {}
        first, last = None, None
        for rec in self._records():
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
        self.connections = [
            CutConnection(c.id, c.topic, schemas[c.schema_id].name if c.schema_id in schemas else "", counts.get(c.id, 0))
            for c in channels.values() if c.message_encoding == "cdr"]
        self.message_count = sum(c.msgcount for c in self.connections)
        self.start_time = first if first is not None else 0
        self.end_time = last + 1 if last is not None else 0
        self.note = ""  # the warning its opener gives (bags.reader.open_bags)

    def _records(self) -> Iterator[Any]:
        """The file's records in order, decompressed out of their chunks, until the end or the cut."""
        from mcap.stream_reader import StreamReader

        with open(self.paths[0], "rb") as f:
            try:
                yield from StreamReader(f, skip_magic=False, emit_chunks=False).records
            except Exception as exc:  # the mcap package raises its own types, struct's and EOFError
                text = str(exc).strip().splitlines()
                self.cut = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__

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
        """(connection, log time in ns, raw CDR bytes) in the file's order, from ``start`` on."""
        wanted = {c.id: c for c in (connections if connections is not None else self.connections)}
        for rec in self._records():
            if type(rec).__name__ != "Message" or rec.channel_id not in wanted:
                continue
            if start is not None and rec.log_time < start:
                continue
            yield wanted[rec.channel_id], int(rec.log_time), rec.data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self.typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        """Nothing is held open between reads."""
