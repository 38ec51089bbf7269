"""The recorder's and the replayer's zenoh nodes.

``RecorderNode`` subscribes ``portcas/<box>/**`` with a callback that only stamps the arrival time
and queues the sample (unbounded: every sample matters); the main loop appends each to an
``McapRecorder``; liveliness and stats keys are not data and are skipped. At start it asks for
the box file (``config/box``) beside the recording (samples are written from the first one on)
and records the reply, so a recording can be re-tracked without the original box file. Rejected
(counted, logged at most once a second): keys outside the box, payloads larger than
``MAX_RECORD_PAYLOAD_BYTES``. Payloads are stored byte for byte, not decoded:
a recording keeps what was on the wire, hostile messages included.

``replay`` republishes a recording with its original inter-message timing (``speed`` scales it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from portcas import wire
from portcas.errors import ConfigError, WireFormatError
from portcas.session import Node, ZenohSettings
from services.recorder.core import (
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_INTERVAL_S,
    MAX_RECORD_PAYLOAD_BYTES,
    McapRecorder,
    RecordedMessage,
    RecordingInfo,
    is_recorded,
    iter_recording,
    rebox,
    replay_offsets_s,
)

log = logging.getLogger("portcas.recorder")

BOX_CONFIG_TIMEOUT_S = 2.0  # how long a recorder asks for the box file
BOX_CONFIG_ASK_S = 0.5  # one question's wait: a stop is heard within it


@dataclass(frozen=True)
class RecordConfig:
    """Validated settings of one recording."""

    box_id: str
    out: Path
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S
    chunk_bytes: int = DEFAULT_CHUNK_BYTES
    duration_s: float | None = None
    compress: bool = True

    def __post_init__(self) -> None:
        wire.check_box_id_option(self.box_id)
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(
                f"--duration {self.duration_s}; expected a positive number of seconds"
            )


class RecorderNode:
    """Samples in, MCAP messages out. ``on_payload`` is the whole data path (no zenoh needed)."""

    def __init__(
        self,
        box_id: str,
        recorder: McapRecorder,
        node: Node,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.box_id = box_id
        self.prefix = f"portcas/{box_id}/"
        self.recorder = recorder
        self.node = node
        self.clock_ns = clock_ns

    def on_payload(
        self,
        key: str,
        payload: bytes,
        publish_time_ns: int | None = None,
        log_time_ns: int | None = None,
    ) -> None:
        """Record one sample (``log_time_ns``: when it arrived; default now); never raises on
        bad input (counts and logs it)."""
        self.node.count("received")
        if not isinstance(key, str) or not key.startswith(self.prefix):
            self.node.reject(f"key outside box {self.box_id!r}", str(key)[:80])
            return
        if not is_recorded(key):
            self.node.count("skipped")
            return
        if not isinstance(payload, bytes | bytearray | memoryview):
            self.node.reject(f"payload of type {type(payload).__name__}", key)
            return
        if len(payload) > MAX_RECORD_PAYLOAD_BYTES:
            self.node.reject(
                f"payload of {len(payload)} bytes exceeds {MAX_RECORD_PAYLOAD_BYTES}", key
            )
            return
        t_ns = self.clock_ns() if log_time_ns is None else log_time_ns
        self.recorder.add(key, bytes(payload), t_ns, publish_time_ns)
        self.node.count("recorded")

    def ask_box_config(
        self,
        session: Any,
        deliver: Callable[[str, bytes], None],
        stop: threading.Event,
        timeout_s: float = BOX_CONFIG_TIMEOUT_S,
    ) -> bool:
        """Ask ``config/box`` until a valid reply comes (at most ``timeout_s``, or until
        ``stop``) and hand it to ``deliver(key, payload)``: the recording loop's inbox, so
        only that loop writes the file. True if a reply came.

        Asks repeatedly: right after a session opens the queryable may not be known yet.
        """
        key = wire.key_config_box(self.box_id)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not stop.is_set():
            wait_s = min(BOX_CONFIG_ASK_S, max(0.1, deadline - time.monotonic()))
            for reply in session.get(key, timeout=wait_s):
                if reply.ok is None:
                    continue
                payload = reply.ok.payload.to_bytes()
                try:
                    wire.decode(payload, wire.BoxConfig)
                except WireFormatError as exc:
                    self.node.reject(exc, key)
                    continue
                deliver(key, payload)
                return True
            time.sleep(0.1)
        log.info("no config/box reply for box %s; recording without the box file", self.box_id)
        return False


def record(
    config: RecordConfig, settings: ZenohSettings, stop: threading.Event | None = None
) -> dict[str, Any]:
    """Record until SIGTERM / Ctrl-C, ``config.duration_s`` or ``stop``; returns a summary."""
    recorder = McapRecorder(
        config.out, config.box_id, config.chunk_bytes, config.flush_interval_s, config.compress
    )
    asked: list[bool] = []  # [True] once the asking thread has had the box file recorded
    counters: dict[str, int] = {}
    try:
        with Node("recorder", config.box_id, settings) as node:
            rn = RecorderNode(config.box_id, recorder, node)
            # Unbounded and stamped: the callback only stamps the arrival time and queues (never
            # blocks zenoh, never drops); arrival times stay exact while the loop writes.
            inbox = node.inbox(wire.key_all(config.box_id), maxsize=0, stamped=True)
            node.details["file"] = str(config.out)[-wire.MAX_STR // 2 :]
            log.info("recording portcas/%s/** to %s", config.box_id, config.out)
            t_end = None if config.duration_s is None else time.monotonic() + config.duration_s

            def done() -> bool:
                return (stop is not None and stop.is_set()) or (
                    t_end is not None and time.monotonic() >= t_end
                )

            # The box file is asked for beside the loop, not before it: samples that arrive
            # while no one answers (up to BOX_CONFIG_TIMEOUT_S) are written and flushed like
            # any others, so a recorder killed in its first seconds still keeps them.
            stop_asking = threading.Event()
            asker = threading.Thread(
                target=lambda: asked.append(
                    rn.ask_box_config(node.session, inbox.put, stop_asking)
                ),
                name="recorder-box-config",
                daemon=True,
            )
            asker.start()
            try:
                node.serve(inbox, rn.on_payload, lambda _t_ns: recorder.maybe_flush(), 0.05, done)
            except (KeyboardInterrupt, SystemExit):
                log.info("stop requested; finishing %s", config.out)  # the normal way to end
            finally:
                stop_asking.set()
                asker.join(BOX_CONFIG_ASK_S + 1.0)  # before the session closes
                for item in inbox.drain():  # keep what already arrived
                    rn.on_payload(*item)
            counters = dict(node.counters)
    finally:
        recorder.close()
    summary = {
        "file": str(config.out),
        "box": config.box_id,
        "messages": recorder.n_messages,
        "box_config_recorded": asked == [True],
        "flushes": recorder.n_flushes,
        "rejected": counters.get("rejected", 0),
    }
    log.info("recorded %d messages to %s", recorder.n_messages, config.out)
    return summary


@dataclass(frozen=True)
class ReplayConfig:
    """Validated settings of one replay."""

    path: Path
    speed: float = 1.0
    topics: tuple[str, ...] = ()
    as_box: str | None = None
    serve_config: bool = False
    skip_config: bool = True

    def __post_init__(self) -> None:
        if self.speed < 0 or self.speed > 1000:
            raise ConfigError(
                f"--speed {self.speed}; expected 0 (no pacing) or a factor up to 1000"
            )
        if self.as_box is not None:
            try:
                wire.key_config_box(self.as_box)
            except WireFormatError as exc:
                raise ConfigError(f"--as-box: {exc}") from None
        if not self.path.exists():
            raise ConfigError(f"recording {self.path} does not exist")


def load_for_replay(
    config: ReplayConfig,
) -> tuple[list[RecordedMessage], RecordingInfo, bytes | None]:
    """The messages to republish (config/box set apart), the file info and the recorded box file."""
    info = RecordingInfo()
    messages: list[RecordedMessage] = []
    box_payload = None
    for m in iter_recording(config.path, config.topics or None, info):
        key, payload = m.key, m.payload
        if config.as_box is not None:
            try:
                key, payload = rebox(payload, key, config.as_box)
            except WireFormatError as exc:
                log.warning(
                    "not replaying %s (cannot move it to box %s: %s)", key, config.as_box, exc
                )
                continue
            m = RecordedMessage(
                key, payload, m.log_time_ns, m.publish_time_ns, m.sequence, m.schema
            )
        if key.endswith("/config/box"):
            box_payload = payload
            if config.skip_config:
                continue
        messages.append(m)
    if not info.complete:
        log.warning(
            "%s has no footer (recorder was killed?): replaying up to its last complete chunk (%s)",
            config.path,
            info.stopped_at or "end of file",
        )
    return messages, info, box_payload


def _wait_for_mesh(
    session: Any, pubs: list[Any], timeout_s: float = 3.0, settle_s: float = 0.5
) -> None:
    """Wait until every publisher has a subscriber and the set of peers stopped changing.

    Peers mesh directly (a router does not forward between peers), so "some subscriber matches"
    can come before the links to the others: the first messages would miss them.
    """
    deadline = time.monotonic() + timeout_s
    n_links, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        n = len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
        if n != n_links:
            n_links, since = n, time.monotonic()
        matched = all(p.matching_status.matching for p in pubs)
        if matched and time.monotonic() - since >= settle_s:
            return
        time.sleep(0.02)
    log.info("replay: starting with %d zenoh links (some subscribers may join late)", n_links)


def replay(
    config: ReplayConfig,
    settings: ZenohSettings,
    stop: threading.Event | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, Any]:
    """Republish a recording with its original timing; returns a summary."""
    messages, info, box_payload = load_for_replay(config)
    offsets = replay_offsets_s([m.log_time_ns for m in messages], config.speed)
    box_id = config.as_box or info.metadata.get("box") or "replay"
    published = 0
    late_s = 0.0
    with Node("replay", box_id, settings) as node:
        if config.serve_config and box_payload is not None:
            payload = box_payload

            def reply(query: Any) -> None:
                query.reply(wire.key_config_box(box_id), payload)

            node.queryable(wire.key_config_box(box_id), reply)
        # block, not drop: a replay must deliver every recorded message, even unpaced.
        pubs = {
            k: node.publisher(k, congestion="block") for k in dict.fromkeys(m.key for m in messages)
        }
        _wait_for_mesh(node.session, list(pubs.values()))
        t0 = time.monotonic()
        for m, off in zip(messages, offsets, strict=True):
            if stop is not None and stop.is_set():
                break
            wait = t0 + off - time.monotonic()
            if wait > 0:
                sleep(wait)
            else:
                late_s = max(late_s, -wait)
            pubs[m.key].put(m.payload)
            node.count("published")
            published += 1
        elapsed = time.monotonic() - t0
        time.sleep(0.1)  # let the last puts leave before the session closes
    return {
        "file": str(config.path),
        "box": box_id,
        "published": published,
        "recorded": len(messages),
        "complete_file": info.complete,
        "duration_s": round(elapsed, 3),
        "max_late_ms": round(late_s * 1e3, 3),
        "speed": config.speed,
    }


def topics_of(messages: Sequence[RecordedMessage]) -> dict[str, int]:
    """Messages per key expression."""
    out: dict[str, int] = {}
    for m in messages:
        out[m.key] = out.get(m.key, 0) + 1
    return out
