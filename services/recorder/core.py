"""MCAP recordings of PortCAS topics: writing that survives ``kill -9``, reading that tolerates it.

File layout (MCAP, profile ``portcas``):

- one *channel* per key expression (``portcas/<box>/cam/cam0/markers`` ...), message encoding
  ``msgpack``: each message's data is the exact payload bytes seen on zenoh;
- one *schema* per wire message type (``portcas.Markers`` ...), encoding ``portcas-wire+json``:
  a JSON description of the message's fields (name -> type) and the wire version;
- ``log_time`` = receive time (ns since the Unix epoch, recorder's clock), ``publish_time`` = the
  zenoh timestamp when the sample carried one, else the receive time; ``sequence`` counts per
  channel;
- metadata record ``portcas``: box id, wire version, start time.

``McapRecorder`` writes small chunks and closes the chunk in progress, flushes and ``fsync``\\ s at
least every ``flush_interval_s`` (default 0.5 s), so a killed recorder loses at most that much.
``iter_recording`` reads chunk by chunk, validating each chunk's CRC, and stops quietly at the
first incomplete record: a file cut off by ``kill -9`` (no summary, no footer) reads up to its
last complete chunk. ``replay_offsets_s`` is the replay timing, pure.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import os
import struct
import time
import typing
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from portcas import wire
from portcas.errors import ConfigError, WireFormatError

PROFILE = "portcas"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "portcas-wire+json"
DEFAULT_CHUNK_BYTES = 64 * 1024
DEFAULT_FLUSH_INTERVAL_S = 0.5
# Larger than any payload a PortCAS decoder accepts: a recording holds what was on the wire.
MAX_RECORD_PAYLOAD_BYTES = wire.MAX_BOX_PAYLOAD_BYTES

# parse_key kind -> wire message class
MESSAGE_TYPES: dict[str, type[wire.Message]] = {
    "markers": wire.Markers,
    "raw": wire.Raw,
    "pose": wire.Pose,
    "truth": wire.Truth,
    "input": wire.Input,
    "sim/state": wire.SimState,
    "sim/event": wire.SimEvent,
    "config/box": wire.BoxConfig,
    "stats": wire.Stats,
}
NOT_RECORDED = ("alive", "stats")


def message_type(key: str) -> type[wire.Message] | None:
    """The wire class carried on ``key`` (None for keys outside the topic table)."""
    try:
        return MESSAGE_TYPES.get(wire.parse_key(key)["kind"])
    except WireFormatError:
        return None


def is_recorded(key: str) -> bool:
    """Every PortCAS topic except liveliness and stats (they are not data)."""
    try:
        return wire.parse_key(key)["kind"] not in NOT_RECORDED
    except WireFormatError:
        return key.startswith("portcas/")


def _type_name(t: Any) -> str:
    if isinstance(t, type):
        return t.__name__
    return str(t).replace("typing.", "").replace("numpy.", "").replace("portcas.wire.", "")


def schema_for(cls: type[wire.Message] | None) -> tuple[str, bytes]:
    """(schema name, JSON field description) of a wire message class."""
    if cls is None:
        doc = {
            "message": "unknown",
            "version": wire.VERSION,
            "fields": {},
            "doc": "a key outside the PortCAS topic table; payload kept as received",
        }
        return "portcas.Unknown", json.dumps(doc, sort_keys=True).encode()
    hints = typing.get_type_hints(cls)
    fields = {
        f.name: _type_name(hints.get(f.name, f.type))
        for f in dataclasses.fields(typing.cast(Any, cls))
    }
    doc = {
        "message": cls.__name__,
        "kind": cls.KIND,
        "version": wire.VERSION,
        "fields": fields,
        "encoding": "msgpack map with 'v'; see portcas.wire",
        "doc": (cls.__doc__ or "").strip(),
    }
    return f"portcas.{cls.__name__}", json.dumps(doc, sort_keys=True).encode()


class McapRecorder:
    """Write messages into an MCAP file, flushing and fsync-ing every ``flush_interval_s``."""

    def __init__(
        self,
        path: Path,
        box_id: str,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        compress: bool = True,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        if not 0.01 <= flush_interval_s <= 5.0:
            raise ConfigError(f"flush interval {flush_interval_s} s; expected 0.01..5 s")
        if not 1024 <= chunk_bytes <= 64 * 1024 * 1024:
            raise ConfigError(f"chunk size {chunk_bytes} bytes; expected 1 KiB..64 MiB")
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise ConfigError(f"cannot write the recording {self.path}: {exc}") from None
        self._writer: Any = Writer(
            self._file,
            chunk_size=chunk_bytes,
            compression=CompressionType.ZSTD if compress else CompressionType.NONE,
        )
        self._writer.start(profile=PROFILE, library=f"portcas {wire.VERSION}")
        self._writer.add_metadata(
            "portcas",
            {"box": box_id, "wire_version": str(wire.VERSION), "start_ns": str(time.time_ns())},
        )
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._dirty = False
        self.n_messages = 0
        self.n_flushes = 0
        self._closed = False

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            name, data = schema_for(message_type(key))
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name, SCHEMA_ENCODING, data)
                self._schemas[name] = sid
            cid = self._writer.register_channel(key, MESSAGE_ENCODING, sid, {"key_expr": key})
            self._channels[key] = cid
            self._sequence[cid] = 0
        return cid

    def add(
        self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one message (flushes when the interval has passed)."""
        cid = self._channel(key)
        seq = self._sequence[cid]
        self._sequence[cid] = seq + 1
        self._writer.add_message(
            cid,
            log_time_ns,
            bytes(payload),
            publish_time_ns if publish_time_ns else log_time_ns,
            seq,
        )
        self.n_messages += 1
        self._dirty = True
        self.maybe_flush()

    def maybe_flush(self, now: float | None = None) -> bool:
        """Flush if ``flush_interval_s`` has passed since the last flush; True if it did."""
        t = time.monotonic() if now is None else now
        if self._dirty and t - self._last_flush >= self.flush_interval_s:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the chunk in progress, write it out and ``fsync``: it now survives a crash."""
        self._writer.flush()
        os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()
        self._dirty = False
        self.n_flushes += 1

    def close(self) -> None:
        """Write the summary and footer (an indexed, complete file) and close it."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class RecordedMessage:
    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    schema: str


@dataclass
class RecordingInfo:
    """What ``iter_recording`` found besides the messages."""

    metadata: dict[str, str] = field(default_factory=dict)
    complete: bool = False
    n_chunks: int = 0
    stopped_at: str = ""
    schemas: dict[str, bytes] = field(default_factory=dict)


def _topic_ok(key: str, topics: Sequence[str] | None) -> bool:
    return not topics or any(fnmatch.fnmatchcase(key, pattern) for pattern in topics)


def iter_recording(
    path: Path, topics: Sequence[str] | None = None, info: RecordingInfo | None = None
) -> Iterator[RecordedMessage]:
    """Messages of an MCAP recording in file order; ``topics`` are fnmatch globs on the key.

    Reads chunk by chunk (CRC-checked) and stops at the first incomplete or corrupt record,
    recording why in ``info.stopped_at``; ``info.complete`` is True when the footer was reached.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    info = info if info is not None else RecordingInfo()
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    try:
        f = open(path, "rb")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise ConfigError(f"cannot read the recording {path}: {exc}") from None
    with f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=256 * 1024 * 1024)
        records = reader.records

        def inner(rec: Any) -> Iterable[Any]:
            if isinstance(rec, Chunk):
                info.n_chunks += 1
                return breakup_chunk(rec, validate_crc=True)
            return (rec,)

        while True:
            try:
                rec = next(records)
                parts = list(inner(rec))
            except StopIteration:
                break
            except (McapError, struct.error, ValueError, EOFError, OSError) as exc:
                # zstd / CRC / short reads: the tail of a file cut off mid-write
                info.stopped_at = f"{type(exc).__name__}: {exc}"[:200]
                break
            for r in parts:
                if isinstance(r, Schema):
                    schemas[r.id] = r.name
                    info.schemas[r.name] = r.data
                elif isinstance(r, Channel):
                    channels[r.id] = (r.topic, schemas.get(r.schema_id, ""))
                elif isinstance(r, Metadata) and r.name == "portcas":
                    info.metadata = dict(r.metadata)
                elif isinstance(r, Message):
                    topic, schema = channels.get(r.channel_id, ("", ""))
                    if topic and _topic_ok(topic, topics):
                        yield RecordedMessage(
                            topic, bytes(r.data), r.log_time, r.publish_time, r.sequence, schema
                        )
                elif isinstance(r, Footer):
                    info.complete = True


def read_recording(
    path: Path, topics: Sequence[str] | None = None
) -> tuple[list[RecordedMessage], RecordingInfo]:
    """All messages (file order) and what was found about the file."""
    info = RecordingInfo()
    return list(iter_recording(path, topics, info)), info


def replay_offsets_s(log_times_ns: Sequence[int] | np.ndarray, speed: float = 1.0) -> np.ndarray:
    """Seconds after replay start at which each message is due (speed 2 = twice as fast).

    ``speed`` 0 means "as fast as possible" (all offsets 0). Out-of-order log times (several
    recorders merged) never make the schedule go backwards.
    """
    t = np.asarray(log_times_ns, dtype=np.int64)
    if speed < 0 or not np.isfinite(speed):
        raise ConfigError(f"--speed {speed}; expected a positive factor, or 0 for no pacing")
    if t.size == 0 or speed == 0:
        return np.zeros(t.size)
    rel = np.maximum.accumulate(t - t[0]) / 1e9
    return np.asarray(rel / speed, dtype=np.float64)


def rebox(payload: bytes, key: str, box_id: str) -> tuple[str, bytes]:
    """The key and payload of a recorded message moved to box ``box_id`` (for side-by-side replay)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "portcas":
        raise WireFormatError(f"key {key!r} is not a PortCAS key")
    wire.key_config_box(box_id)  # validates the id
    d = wire.unpack(payload, MAX_RECORD_PAYLOAD_BYTES)
    if "box" in d:
        d["box"] = box_id
    import msgpack

    return "/".join([parts[0], box_id, *parts[2:]]), msgpack.packb(d, use_bin_type=True)
