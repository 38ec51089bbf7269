"""Wire schema: round trips and strict rejection of malformed messages."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from portcas import wire
from portcas.errors import WireFormatError


def _markers(**over: object) -> dict[str, object]:
    m = wire.Markers(
        "box1",
        "cam0",
        10,
        1,
        1280,
        720,
        (wire.MarkerDetection("left", np.array([100.5, 200.25]), 50.0),),
    ).to_wire()
    m.update(over)
    return m


def _pack(d: object) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def test_every_message_round_trips() -> None:
    """encode -> decode gives the same values for every message type."""
    cov = np.diag([0.01, 0.02, 0.03])
    msgs: list[wire.Message] = [
        wire.Markers(
            "box1",
            "cam0",
            1,
            2,
            640,
            480,
            (wire.MarkerDetection("left", np.array([1.0, 2.0]), 3.0, 0.9),),
            5,
        ),
        wire.Raw("box1", "left", 1, 2, np.array([1.0, 2, 3]), cov, 0.2, ("cam0", "cam2")),
        wire.Pose(
            "box1", "left", 1, 2, np.ones(3), np.zeros(3), cov, np.array([0, 0, 1.0]), "predicting"
        ),
        wire.Truth("box1", "right", 5, np.array([0.0, 1, 2])),
        wire.Input("box1", "left", 1, 1, "hook", False, True, "cvs_timeout"),
        wire.SimEvent("box1", 1, 1, 0.5, "error", "clip_before_cvs", "major", "clip before CVS"),
        wire.SimState(
            "box1",
            1,
            1,
            0.5,
            "dissection",
            {"triangle_cleared": False},
            10.0,
            1,
            0,
            {"left": wire.ToolState("grasper", np.zeros(3), True, False, True)},
            {"path_mm": 3.0},
        ),
        wire.BoxConfig("box1", "[box]\nid='box1'\n"),
        wire.Stats(
            "box1", "filter", "n1", "pi", 10, 5, {"received": 1}, {"received": 30.0}, "", {"a": "b"}
        ),
    ]
    for msg in msgs:
        back = wire.decode(wire.encode(msg), type(msg))
        assert wire.encode(back) == wire.encode(msg)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\xc1garbage", "msgpack"),
        (_pack([1, 2, 3]), "map"),
        (_pack({"v": 2}), "version"),
        (_pack(_markers(t_ns="soon")), "t_ns"),
        (
            _pack(_markers(markers=[{"inst": "left", "uv_px": [math.nan, 1.0], "area_px": 3.0}])),
            "finite",
        ),
        (
            _pack(_markers(markers=[{"inst": "left", "uv_px": [1300.0, 1.0], "area_px": 3.0}])),
            "outside",
        ),
        (
            _pack(_markers(markers=[{"inst": "left", "uv_px": ["a", 1.0], "area_px": 3.0}])),
            "numbers",
        ),
        (_pack(_markers(cam="../etc")), "cam"),
        (_pack(_markers(width_px=True)), "width_px"),
        (b"\x91" * 5000, "msgpack|map"),
        (b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1), "exceeds"),
    ],
)
def test_decode_rejects_malformed_markers(payload: bytes, match: str) -> None:
    with pytest.raises(WireFormatError, match=match):
        wire.decode(payload, wire.Markers)


def test_huge_array_is_refused_before_allocation() -> None:
    """A msgpack header announcing 10^9 items is refused, not allocated."""
    payload = b"\xdd" + (10**9).to_bytes(4, "big")
    with pytest.raises(WireFormatError):
        wire.decode(payload, wire.Markers)


def test_deep_nesting_is_refused() -> None:
    payload = b"\x81\xa1a" * 2000 + b"\xc0"
    with pytest.raises(WireFormatError):
        wire.decode(payload, wire.Raw)


def test_raw_needs_two_cameras_and_a_symmetric_covariance() -> None:
    ok = wire.Raw("box1", "left", 1, 1, np.zeros(3), np.eye(3), 0.1, ("cam0", "cam1")).to_wire()
    with pytest.raises(WireFormatError, match="2 cameras"):
        wire.decode(_pack({**ok, "cameras": ["cam0"]}), wire.Raw)
    with pytest.raises(WireFormatError, match="covariance"):
        wire.decode(_pack({**ok, "cov_mm2": [1, 5, 0, 0, 1, 0, 0, 0, 1]}), wire.Raw)


def test_pose_rejects_unknown_status_and_non_unit_shaft() -> None:
    ok = wire.Pose(
        "box1", "left", 1, 1, np.zeros(3), np.zeros(3), np.eye(3), np.array([0, 0, 1.0]), "tracking"
    ).to_wire()
    with pytest.raises(WireFormatError, match="status"):
        wire.decode(_pack({**ok, "status": "dancing"}), wire.Pose)
    with pytest.raises(WireFormatError, match="unit|within"):
        wire.decode(_pack({**ok, "shaft_dir": [0, 0, 0.5]}), wire.Pose)


def test_keys_and_parse_key_agree() -> None:
    assert wire.parse_key(wire.key_markers("box1", "cam2")) == {
        "box": "box1",
        "kind": "markers",
        "cam": "cam2",
    }
    assert wire.parse_key(wire.key_pose("b", "left"))["inst"] == "left"
    assert wire.parse_key(wire.key_alive("b", "filter", "n1"))["service"] == "filter"
    with pytest.raises(WireFormatError):
        wire.key_pose("box/1", "left")
    with pytest.raises(WireFormatError):
        wire.parse_key("other/thing")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_escape_as_other_errors(data: bytes) -> None:
    """Any byte string either decodes or raises WireFormatError, for every message type."""
    for cls in (wire.Markers, wire.Raw, wire.Pose, wire.Input, wire.SimState, wire.Stats):
        with contextlib.suppress(WireFormatError):
            wire.decode(data, cls)


def test_decode_on_key_binds_the_payload_to_its_key() -> None:
    """A message on another instrument's key, another box or another topic is rejected."""
    raw = wire.Raw("box1", "left", 1, 1, np.zeros(3), np.eye(3), 0.1, ("cam0", "cam1"))
    payload = wire.encode(raw)
    got = wire.decode_on_key(wire.key_raw("box1", "left"), payload, wire.Raw, "box1")
    assert wire.encode(got) == payload
    with pytest.raises(WireFormatError, match="instrument 'left' published on instrument 'right'"):
        wire.decode_on_key(wire.key_raw("box1", "right"), payload, wire.Raw, "box1")
    with pytest.raises(WireFormatError, match="serves box 'box2'"):
        wire.decode_on_key(wire.key_raw("box1", "left"), payload, wire.Raw, "box2")
    with pytest.raises(WireFormatError, match="not a raw key"):
        wire.decode_on_key(wire.key_pose("box1", "left"), payload, wire.Raw, "box1")
