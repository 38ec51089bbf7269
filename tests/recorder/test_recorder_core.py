"""MCAP writing and tolerant reading, replay timing and re-boxing (no zenoh)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from portcas import wire
from portcas.errors import ConfigError
from portcas.session import Node, ZenohSettings
from services.recorder.core import (
    MESSAGE_ENCODING,
    McapRecorder,
    read_recording,
    rebox,
    replay_offsets_s,
    schema_for,
)
from services.recorder.node import RecorderNode

BOX = "rec1"


def _markers(cam: str, seq: int) -> bytes:
    det = wire.MarkerDetection("left", np.array([100.0 + seq, 200.0]), 40.0)
    return wire.encode(wire.Markers(BOX, cam, 1_000_000 * seq, seq, 1280, 720, (det,)))


def _pose(seq: int) -> bytes:
    return wire.encode(
        wire.Pose(
            BOX,
            "left",
            1_000_000 * seq,
            seq,
            np.array([seq, 2.0, 3.0]),
            np.zeros(3),
            np.eye(3),
            np.array([0.0, 0.0, 1.0]),
            "tracking",
        )
    )


def _write(path: Path, n: int, flush_every: int = 0) -> list[tuple[str, bytes, int]]:
    sent = []
    with McapRecorder(path, BOX, chunk_bytes=4096, flush_interval_s=5.0) as rec:
        for i in range(n):
            key, payload = (
                (wire.key_markers(BOX, f"cam{i % 3}"), _markers(f"cam{i % 3}", i))
                if i % 4
                else (wire.key_pose(BOX, "left"), _pose(i))
            )
            t = 1_700_000_000_000_000_000 + i * 33_000_000
            rec.add(key, payload, t)
            sent.append((key, payload, t))
            if flush_every and (i + 1) % flush_every == 0:
                rec.flush()
    return sent


def test_round_trip_keeps_bytes_keys_times_and_schemas(tmp_path: Path) -> None:
    """Every message comes back byte for byte with its key and log time; one channel per key."""
    from mcap.reader import make_reader

    path = tmp_path / "a.mcap"
    sent = _write(path, 200)
    got, info = read_recording(path)
    assert info.complete and info.stopped_at == ""
    assert [(m.key, m.payload, m.log_time_ns) for m in got] == sent
    assert info.metadata["box"] == BOX
    assert set(info.schemas) == {"portcas.Markers", "portcas.Pose"}
    assert json.loads(info.schemas["portcas.Pose"])["fields"]["p_mm"].endswith("ndarray")
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = sorted(c.topic for c in summary.channels.values())
    assert topics == sorted({k for k, _, _ in sent})
    assert {c.message_encoding for c in summary.channels.values()} == {MESSAGE_ENCODING}
    assert summary.statistics is not None and summary.statistics.message_count == 200


def test_truncated_file_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    """Cutting the file anywhere (as kill -9 does) yields an exact prefix of what was written."""
    path = tmp_path / "b.mcap"
    sent = _write(path, 300, flush_every=10)
    data = path.read_bytes()
    n_prev = 0
    for cut in np.linspace(40, len(data) - 40, 60).astype(int):
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        got, info = read_recording(part)
        assert not info.complete
        assert [(m.key, m.payload, m.log_time_ns) for m in got] == sent[: len(got)]
        assert len(got) >= n_prev  # more file never means fewer messages
        n_prev = len(got)
    assert n_prev >= 290  # all but the last, unfinished chunk


def test_flush_interval_bounds_what_a_crash_can_lose(tmp_path: Path) -> None:
    """Without close(), everything older than one flush interval is already on disk."""
    path = tmp_path / "c.mcap"
    rec = McapRecorder(path, BOX, flush_interval_s=0.05)
    for i in range(40):
        rec.add(wire.key_pose(BOX, "left"), _pose(i), time.time_ns())
        time.sleep(0.01)
    # not closed: read the file as a crashed recorder would leave it
    got, info = read_recording(path)
    assert not info.complete
    assert rec.n_flushes >= 4
    assert 40 - len(got) <= 6  # at most one interval (~5 messages) not yet flushed
    rec.close()


def test_topic_globs_select_channels(tmp_path: Path) -> None:
    """--topics globs filter by key."""
    path = tmp_path / "d.mcap"
    _write(path, 40)
    got, _ = read_recording(path, ["portcas/*/track/*/pose"])
    assert got and all(m.key == wire.key_pose(BOX, "left") for m in got)


def test_replay_offsets_follow_log_times_and_speed() -> None:
    """Offsets are the log-time gaps divided by speed, never decreasing; speed 0 means no pacing."""
    t = [10_000_000_000, 10_100_000_000, 10_050_000_000, 11_000_000_000]
    np.testing.assert_allclose(replay_offsets_s(t), [0.0, 0.1, 0.1, 1.0], atol=1e-12)
    np.testing.assert_allclose(replay_offsets_s(t, 2.0), [0.0, 0.05, 0.05, 0.5], atol=1e-12)
    np.testing.assert_array_equal(replay_offsets_s(t, 0), np.zeros(4))
    with pytest.raises(ConfigError):
        replay_offsets_s(t, -1.0)


def test_rebox_moves_key_and_payload_to_another_box() -> None:
    """A replayed message under --as-box decodes with the new box id and the same values."""
    key, payload = rebox(_pose(7), wire.key_pose(BOX, "left"), "copy2")
    assert key == wire.key_pose("copy2", "left")
    msg = wire.decode(payload, wire.Pose)
    assert msg.box == "copy2" and msg.seq == 7 and msg.p_mm[0] == 7.0


def test_schema_lists_every_wire_field() -> None:
    """The schema of a message type names each dataclass field."""
    name, data = schema_for(wire.Markers)
    doc = json.loads(data)
    assert name == "portcas.Markers"
    assert set(doc["fields"]) == {
        "box",
        "cam",
        "t_ns",
        "seq",
        "width_px",
        "height_px",
        "detections",
        "t_pub_ns",
    }


def test_recorder_node_skips_liveliness_and_refuses_foreign_or_huge(tmp_path: Path) -> None:
    """Stats/alive are not recorded; other boxes and oversized payloads are rejected and counted."""
    path = tmp_path / "e.mcap"
    node = Node("recorder", BOX, ZenohSettings())
    with McapRecorder(path, BOX) as rec:
        rn = RecorderNode(BOX, rec, node)
        rn.on_payload(wire.key_pose(BOX, "left"), _pose(1))
        rn.on_payload(wire.key_stats(BOX, "filter", "x"), b"\x80")
        rn.on_payload(wire.key_pose("other", "left"), _pose(2))
        rn.on_payload(wire.key_pose(BOX, "left"), b"\x00" * (2 * 1024 * 1024))
        rn.on_payload(wire.key_pose(BOX, "left"), b"not msgpack but kept as received")
    got, _ = read_recording(path)
    assert [m.payload for m in got] == [_pose(1), b"not msgpack but kept as received"]
    assert node.counters["rejected"] == 2 and node.counters["skipped"] == 1


def test_bad_settings_are_refused() -> None:
    """Flush interval and chunk size out of range raise ConfigError."""
    with pytest.raises(ConfigError, match="flush"):
        McapRecorder(Path("/nonexistent/x.mcap"), BOX, flush_interval_s=0.0)
    with pytest.raises(ConfigError, match="cannot write"):
        McapRecorder(Path("/nonexistent/x.mcap"), BOX)


def test_record_and_replay_flags_reach_their_configs(tmp_path: Path) -> None:
    """Every record / replay flag lands in RecordConfig / ReplayConfig; bad values are refused."""
    from apps.cli import build_parser
    from services.recorder.record_cli import config_from_args

    args = build_parser("record").parse_args(
        [
            "record",
            "--box-id",
            "lab2",
            "--out",
            str(tmp_path / "r.mcap"),
            "--flush-s",
            "0.25",
            "--chunk-kb",
            "16",
            "--duration",
            "3",
            "--no-compress",
        ]
    )
    cfg = config_from_args(args)
    assert (
        cfg.box_id,
        cfg.out,
        cfg.flush_interval_s,
        cfg.chunk_bytes,
        cfg.duration_s,
        cfg.compress,
    ) == ("lab2", tmp_path / "r.mcap", 0.25, 16 * 1024, 3.0, False)
    bad = build_parser("record").parse_args(["record", "--box-id", "bad id", "--out", "x.mcap"])
    with pytest.raises(ConfigError, match="box-id"):
        config_from_args(bad)
    path = tmp_path / "p.mcap"
    _write(path, 3)
    args = build_parser("replay").parse_args(
        [
            "replay",
            str(path),
            "--speed",
            "2.5",
            "--topics",
            "portcas/*/track/**",
            "--as-box",
            "copy",
            "--serve-config",
        ]
    )
    from services.recorder import replay_cli
    from services.recorder.node import ReplayConfig

    rc = replay_cli.config_from_args(args)
    assert rc.path == path
    assert (rc.speed, rc.topics, rc.as_box, rc.serve_config) == (
        2.5,
        ("portcas/*/track/**",),
        "copy",
        True,
    )
    with pytest.raises(ConfigError, match="speed"):
        ReplayConfig(path=path, speed=-1)
    with pytest.raises(ConfigError, match="does not exist"):
        ReplayConfig(path=tmp_path / "missing.mcap")
