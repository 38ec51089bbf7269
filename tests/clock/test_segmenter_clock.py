"""A phone whose clock is 5 s ahead: the segmenter measures it against the router's clock and
publishes its frames' stamps in the router's clock (``--no-clock-sync``: as they are)."""

from __future__ import annotations

import dataclasses
import time

import pytest

from portcas import wire
from portcas.box import Box, load_box
from portcas.clocksync import serve_clock
from portcas.session import ZenohSettings, open_session
from services.segmenter.node import SegmenterNode, SegmenterSettings
from tests.fakes import serving

OFFSET_MS = 5000.0


def _phone_box() -> Box:
    box = load_box()
    cams = [
        dataclasses.replace(c, capture=dataclasses.replace(c.capture, clock_offset_ms=OFFSET_MS))
        for c in box.cameras
    ]
    return dataclasses.replace(box, cameras=cams)


def _stamps_minus_publish_s(router: str, clock_sync: bool) -> list[float]:
    box = _phone_box()
    zs = ZenohSettings(connect=(router,))
    session = open_session(zs)
    got: list[wire.Markers] = []
    try:
        clock_q = serve_clock(session)  # stands in for `portcas router` on the router host
        sub = session.declare_subscriber(
            wire.key_markers(box.id, "cam0"),
            lambda s: got.append(wire.decode(s.payload.to_bytes(), wire.Markers)),
        )
        settings = SegmenterSettings(
            camera_id="cam0",
            source="virtual",
            trajectory="grid",
            epoch_ns=time.time_ns(),
            zenoh=zs,
            clock_sync=clock_sync,
        )
        with serving(SegmenterNode(settings, box=box).run, join_s=10):
            deadline = time.monotonic() + 30.0
            while len(got) < 12 and time.monotonic() < deadline:
                time.sleep(0.1)
        sub.undeclare()
        clock_q.undeclare()
    finally:
        session.close()
    assert len(got) >= 12, f"only {len(got)} frames"
    # Publish times are this host's true clock (the router's, on one host); skip the first frames,
    # which may be stamped before the first exchange answered.
    return [(m.t_ns - m.t_pub_ns) / 1e9 for m in got[4:]]


@pytest.mark.zenoh
def test_segmenter_publishes_stamps_in_the_routers_clock(router: str) -> None:
    corrected = _stamps_minus_publish_s(router, clock_sync=True)
    # Capture precedes publication by rendering + segmentation, never by the phone's 5 s.
    assert all(-2.0 < d <= 0.0 for d in corrected), corrected


@pytest.mark.zenoh
def test_no_clock_sync_keeps_the_phones_own_clock(router: str) -> None:
    raw = _stamps_minus_publish_s(router, clock_sync=False)
    assert all(3.0 < d < 5.1 for d in raw), raw
