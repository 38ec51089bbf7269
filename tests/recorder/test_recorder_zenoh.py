"""``portcas record`` / ``portcas replay`` over a loopback router: kill -9, SIGTERM, byte-exact replay."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lab.router import start_router
from portcas import wire
from portcas.session import ZenohSettings, open_session
from services.recorder.core import read_recording
from services.recorder.node import RecordConfig, ReplayConfig, record, replay

pytestmark = pytest.mark.zenoh

BOX = "rec2"
PORTCAS = [sys.executable, "-m", "apps.cli"]


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    with start_router() as r:
        yield r.endpoint


@contextlib.contextmanager
def _session(endpoint: str) -> Iterator[Any]:
    s = open_session(ZenohSettings(connect=(endpoint,)))
    try:
        yield s
    finally:
        s.close()


@contextlib.contextmanager
def _recording(router: str, out: Path) -> Iterator[dict[str, Any]]:
    """``record`` into ``out`` in a thread until the block ends; yields its summary (filled in
    once it has stopped)."""
    stop = threading.Event()
    result: dict[str, Any] = {}
    settings = ZenohSettings(connect=(router,))
    th = threading.Thread(
        target=lambda: result.update(record(RecordConfig(BOX, out), settings, stop))
    )
    th.start()
    try:
        yield result
    finally:
        stop.set()
        th.join(10)


def _markers(cam: str, seq: int) -> bytes:
    det = wire.MarkerDetection("left", np.array([100.0 + 0.25 * seq, 200.0]), 40.0)
    return wire.encode(wire.Markers(BOX, cam, time.time_ns(), seq, 1280, 720, (det,)))


def _wait_for_subscriber(pub: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    assert pub.matching_status.matching, "recorder never subscribed"


@pytest.mark.parametrize(
    "send_s",
    [
        2.5,
        # Killed while it still asks for the box file (no one answers here for 2 s): what
        # came meanwhile is written and flushed all the same.
        pytest.param(1.5, id="while-asking-for-the-box-file"),
    ],
)
def test_kill_9_loses_at_most_one_second(router: str, tmp_path: Path, send_s: float) -> None:
    """A recorder killed with SIGKILL mid-stream keeps everything but (at most) the last second."""
    from services.recorder.node import BOX_CONFIG_TIMEOUT_S

    assert send_s > BOX_CONFIG_TIMEOUT_S or send_s + 0.3 < BOX_CONFIG_TIMEOUT_S
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [*PORTCAS, "-q", "record", "--box-id", BOX, "--out", str(out), "--connect", router],
        stderr=subprocess.PIPE,
    )
    rate_hz, sent_t = 100.0, []
    try:
        with _session(router) as s:
            pub = s.declare_publisher(wire.key_markers(BOX, "cam0"))
            _wait_for_subscriber(pub)
            time.sleep(0.3)
            t0 = time.monotonic()
            for seq in range(int(send_s * rate_hz)):
                while time.monotonic() < t0 + seq / rate_hz:
                    time.sleep(0.0005)
                pub.put(_markers("cam0", seq))
                sent_t.append(time.monotonic())
            proc.send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            proc.wait(5)
            pub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    got, info = read_recording(out)
    assert not info.complete  # no footer: it really died
    seqs = [wire.decode(m.payload, wire.Markers).seq for m in got]
    assert seqs == list(range(len(seqs)))  # an unbroken prefix
    last_kept_t = sent_t[seqs[-1]]
    lost_s = t_kill - last_kept_t
    assert len(seqs) >= 40 * send_s and lost_s <= 1.0, (
        f"kept {len(seqs)}/{len(sent_t)}, lost {lost_s:.2f} s"
    )
    print(f"kill -9: kept {len(seqs)} of {len(sent_t)} messages, lost the last {lost_s:.3f} s")


def test_sigterm_finishes_a_complete_indexed_file(router: str, tmp_path: Path) -> None:
    """SIGTERM ends the recorder within 2 s with footer and summary written; --json reports it."""
    out = tmp_path / "term.mcap"
    proc = subprocess.Popen(
        [
            *PORTCAS,
            "-q",
            "record",
            "--box-id",
            BOX,
            "--out",
            str(out),
            "--connect",
            router,
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        with _session(router) as s:
            pub = s.declare_publisher(wire.key_markers(BOX, "cam1"))
            _wait_for_subscriber(pub)
            time.sleep(0.3)
            for seq in range(20):
                pub.put(_markers("cam1", seq))
                time.sleep(0.005)
            time.sleep(1.0)  # delivered and written before the signal
            pub.undeclare()
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    summary = json.loads(stdout)
    got, info = read_recording(out)
    assert info.complete
    assert summary["messages"] == len(got) == 20


def test_replay_republishes_the_same_bytes_in_order_with_the_timing(
    router: str, tmp_path: Path
) -> None:
    """Record three cameras, replay at 2x to a subscriber: identical payloads, order, and pacing."""
    out = tmp_path / "session.mcap"
    settings = ZenohSettings(connect=(router,))
    sent: list[tuple[str, bytes]] = []
    with _recording(router, out) as result, _session(router) as s:
        pubs = {c: s.declare_publisher(wire.key_markers(BOX, c)) for c in ("cam0", "cam1", "cam2")}
        for p in pubs.values():
            _wait_for_subscriber(p)
        time.sleep(0.3)
        for seq in range(60):
            for cam, p in pubs.items():
                payload = _markers(cam, seq)
                p.put(payload)
                sent.append((wire.key_markers(BOX, cam), payload))
            time.sleep(1 / 60)
        time.sleep(1.0)
        for p in pubs.values():
            p.undeclare()
    recorded, info = read_recording(out)
    assert info.complete and result["messages"] == len(sent) == 180
    assert [(m.key, m.payload) for m in recorded] == sent
    span_s = (recorded[-1].log_time_ns - recorded[0].log_time_ns) / 1e9

    heard: list[tuple[str, bytes]] = []
    with _session(router) as s:
        sub = s.declare_subscriber(
            wire.key_all(BOX), lambda smp: heard.append((str(smp.key_expr), smp.payload.to_bytes()))
        )
        time.sleep(0.3)
        summary = replay(ReplayConfig(out, speed=2.0), settings)
        deadline = time.monotonic() + 10
        while len(heard) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
    assert heard == sent
    assert summary["published"] == 180
    assert summary["duration_s"] >= span_s / 2.0 - 0.01  # paced, not dumped


def test_replay_serves_the_recorded_box_file(router: str, tmp_path: Path) -> None:
    """--serve-config answers config/box with the box file kept in the recording."""
    from portcas.box import dump_box, load_box
    from portcas.session import fetch_box
    from services.recorder.core import McapRecorder

    box = load_box(None)
    path = tmp_path / "with_box.mcap"
    with McapRecorder(path, box.id) as rec:
        rec.add(wire.key_config_box(box.id), wire.encode(wire.BoxConfig(box.id, dump_box(box))), 1)
        for i in range(40):  # 2 s of markers keep the replay (and its queryable) alive
            rec.add(wire.key_markers(box.id, "cam0"), _markers("cam0", i), 1 + i * 50_000_000)
    settings = ZenohSettings(connect=(router,))
    th = threading.Thread(target=replay, args=(ReplayConfig(path, serve_config=True), settings))
    th.start()
    try:
        with _session(router) as s:
            got = fetch_box(s, box.id, timeout_s=5.0)
    finally:
        th.join(10)
    assert got.camera_ids == box.camera_ids and got.instrument_names == box.instrument_names


def test_a_box_file_answered_late_is_recorded_beside_the_samples(
    router: str, tmp_path: Path
) -> None:
    """The recorder writes samples while it still asks for the box file, and records the box
    file when it comes (here 0.8 s after the first sample)."""
    from portcas.box import dump_box, load_box

    box_payload = wire.encode(wire.BoxConfig(BOX, dump_box(load_box())))
    out = tmp_path / "late-box.mcap"
    sent: list[bytes] = []
    with _recording(router, out) as result, _session(router) as s:
        pub = s.declare_publisher(wire.key_markers(BOX, "cam0"))
        _wait_for_subscriber(pub)
        for seq in range(40):
            sent.append(_markers("cam0", seq))
            pub.put(sent[-1])
            time.sleep(0.02)
        q = s.declare_queryable(
            wire.key_config_box(BOX),
            lambda query: query.reply(wire.key_config_box(BOX), box_payload),
        )
        for seq in range(40, 60):
            sent.append(_markers("cam0", seq))
            pub.put(sent[-1])
            time.sleep(0.02)
        time.sleep(1.0)  # the recorder asks again within its 2 s
        q.undeclare()
        pub.undeclare()
    recorded, info = read_recording(out)
    assert info.complete
    boxes = [m.payload for m in recorded if m.key == wire.key_config_box(BOX)]
    markers = [m.payload for m in recorded if m.key == wire.key_markers(BOX, "cam0")]
    assert boxes == [box_payload]
    assert markers == sent
    assert result["box_config_recorded"] is True
