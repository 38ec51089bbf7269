"""Pure parts of the web gateway: tokens, page-message validation, limits, QR, dashboard state."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from portcas import wire
from services.web import core

SECRET = b"0123456789abcdef0123456789abcdef"


def test_tokens_are_per_camera_and_checked_in_constant_time() -> None:
    t0 = core.camera_token(SECRET, "box1", "cam0")
    assert len(t0) == core.TOKEN_HEX
    assert core.check_token(SECRET, "box1", "cam0", t0)
    assert not core.check_token(SECRET, "box1", "cam1", t0)  # another camera's token
    assert not core.check_token(SECRET, "box2", "cam0", t0)  # another box
    assert not core.check_token(b"x" * 32, "box1", "cam0", t0)  # another gateway
    assert not core.check_token(SECRET, "box1", "cam0", None)
    assert not core.check_token(SECRET, "box1", "cam0", t0[:-1])


def _page(**kw: object) -> dict[str, object]:
    d: dict[str, object] = {
        "type": "markers",
        "seq": 3,
        "t_ns": time.time_ns(),
        "width_px": 1280,
        "height_px": 720,
        "markers": [
            {"inst": "left", "uv_px": [640.25, 360.5], "area_px": 300.0, "roundness": 0.99}
        ],
    }
    d.update(kw)
    return d


def test_page_markers_become_wire_markers_of_the_token_camera() -> None:
    now = time.time_ns()
    msg = core.markers_from_page(_page(t_ns=now - 10_000_000), "box1", "cam2", now)
    assert (msg.box, msg.cam, msg.seq) == ("box1", "cam2", 3)
    np.testing.assert_allclose(msg.detections[0].uv_px, [640.25, 360.5])
    back = wire.decode(wire.encode(msg), wire.Markers)
    assert back.t_ns == now - 10_000_000 and back.t_pub_ns == now


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"cam": "cam1"}, "wrong_camera"),
        ({"box": "other"}, "wrong_camera"),
        ({"markers": [{"inst": "left", "uv_px": [2000.0, 10.0], "area_px": 1.0}]}, "malformed"),
        (
            {"markers": [{"inst": "left", "uv_px": [float("nan"), 1.0], "area_px": 1.0}]},
            "malformed",
        ),
        ({"markers": "nope"}, "malformed"),
        ({"seq": -1}, "malformed"),
        ({"t_ns": 1}, "clock"),
    ],
)
def test_bad_page_markers_are_rejected_with_a_reason(
    change: dict[str, object], reason: str
) -> None:
    with pytest.raises(core.PageError) as err:
        core.markers_from_page(_page(**change), "box1", "cam0", time.time_ns())
    assert err.value.reason == reason


def test_text_limits_and_json_checks() -> None:
    with pytest.raises(core.PageError, match="too_big"):
        core.parse_page_text("x" * (core.MAX_TEXT_BYTES + 1))
    for bad in ("{", "[1, 2]", '{"no": "type"}'):
        with pytest.raises(core.PageError, match="malformed"):
            core.parse_page_text(bad)
    assert core.parse_page_text(json.dumps({"type": "ping"}))["type"] == "ping"
    p = core.pong({"id": 4, "t_page_ms": 12.5}, 99)
    assert p == {"type": "pong", "id": 4, "t_page_ms": 12.5, "t_gw_ns": 99}
    with pytest.raises(core.PageError):
        core.pong({"id": "4", "t_page_ms": 1.0}, 99)


def test_jpeg_frames_need_a_header_and_a_jpeg() -> None:
    frame = core.JPEG_HEADER.pack(123, 7) + b"\xff\xd8\xff\xe0rest"
    assert core.parse_jpeg_frame(frame) == (123, 7, b"\xff\xd8\xff\xe0rest")
    with pytest.raises(core.PageError, match="malformed"):
        core.parse_jpeg_frame(core.JPEG_HEADER.pack(1, 1) + b"notjpeg")
    with pytest.raises(core.PageError, match="too_big"):
        core.parse_jpeg_frame(b"\0" * (core.MAX_JPEG_BYTES + 100))


def test_rate_limiter_allows_the_rate_and_a_burst() -> None:
    rl = core.RateLimiter(rate_hz=30.0, burst=5.0)
    # 10 s at 100 Hz: about 30 Hz plus the burst get through
    allowed = sum(rl.allow(i / 100.0) for i in range(1000))
    assert 300 <= allowed <= 306


def test_qr_png_is_a_png() -> None:
    png = core.qr_png("https://127.0.0.1:8443/camera/cam0?t=" + "a" * 32)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert "\u2588" in core.qr_text("https://x/camera/cam0")


def test_dashboard_state_from_wire_messages() -> None:
    dash = core.DashboardState()
    now = time.time_ns()
    dash.on_alive("b1", "filter", "n1", True)
    dash.on_alive("b1", "web", "n2", True)
    dash.on_alive("b1", "web", "n2", False)
    m = wire.Markers(
        "b1",
        "cam0",
        now - 20_000_000,
        1,
        1280,
        720,
        (wire.MarkerDetection("left", np.array([10.0, 20.0]), 50.0),),
    )
    for k in range(90):  # 3 s at 30 Hz, up to now
        dash.tick("portcas/b1/cam/cam0/markers", now - (89 - k) * 33_333_333)
    dash.on_markers(m, now)
    pose = wire.Pose(
        "b1",
        "left",
        now - 30_000_000,
        1,
        np.array([1.0, 2.0, 3.0]),
        np.zeros(3),
        np.eye(3) * 0.04,
        np.array([0.0, 0.0, 1.0]),
        "tracking",
    )
    dash.on_pose(pose, now)
    dash.on_sim_state(
        wire.SimState("b1", now, 1, 12.0, "dissection", {"a": True, "b": False}, 90.0, 1, 0), now
    )
    dash.on_sim_event(wire.SimEvent("b1", now, 1, 11.0, "error", "bile_leak", "major", "x"))
    snap = dash.snapshot(now)["boxes"]["b1"]
    assert [s["service"] for s in snap["services"]] == ["filter"]
    assert snap["cams"]["cam0"]["sees"] == ["left"]
    assert snap["cams"]["cam0"]["latency_ms"] == pytest.approx(20.0)
    assert snap["cams"]["cam0"]["hz"] == pytest.approx(30.0, abs=1.0)
    assert snap["poses"]["left"]["p_mm"] == [1.0, 2.0, 3.0]
    assert snap["poses"]["left"]["sd_mm"] == pytest.approx(0.2)
    assert snap["sim"]["criteria"] == {"a": True, "b": False}
    assert snap["errors"][0]["name"] == "bile_leak"
    # exam mode hides the CVS checklist
    dash.on_sim_state(
        wire.SimState(
            "b1", now, 2, 13.0, "dissection", {"a": True}, 90.0, 1, 0, metrics={"exam_mode": 1.0}
        ),
        now,
    )
    assert dash.snapshot(now)["boxes"]["b1"]["sim"]["criteria"] is None
    json.dumps(dash.snapshot(now))
