"""The camera page on Chromium's file camera (the real camera API): segmenting in the page (the
camera's I420 frames through the YUV table), and the JPEG fallback, where frames go to the
gateway, which segments them with the Python segmenter. Either way the gateway publishes the
markers."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from portcas import wire
from portcas.box import load_box
from portcas.session import ZenohSettings, session_scope
from services.web.fakecam import render_camera_video
from tests.web.browser import camera_flags, chromium

pytestmark = [pytest.mark.slow, pytest.mark.zenoh]


@pytest.mark.parametrize(
    ("query", "mode", "threshold"),
    [("&mode=jpeg", "sending JPEG frames", ""), ("", "segmenting in page", "camera I420 table")],
    ids=["jpeg", "in-page"],
)
def test_page_on_the_file_camera_publishes_markers(
    gateway: Any, tmp_path: Path, query: str, mode: str, threshold: str
) -> None:
    box = load_box(None)
    video, _truth = render_camera_video(
        box, "cam0", "static", tmp_path / "c0.y4m", n_frames=6, fps=10
    )
    expected = {k: box.camera("cam0").project_box(np.array([v]))[0] for k, v in _truth.items()}
    got: list[wire.Markers] = []
    with chromium(camera_flags(video)) as browser:
        page = browser.new_page()
        page.goto(gateway.gw.camera_urls()["cam0"] + query)
        with session_scope(ZenohSettings(connect=(gateway.endpoint,))) as session:
            sub = session.declare_subscriber(
                wire.key_markers("box1", "cam0"),
                lambda s: got.append(wire.decode(s.payload.to_bytes(), wire.Markers)),
            )
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline and len(got) < 10:
                time.sleep(0.2)
            state = page.evaluate(
                "({mode: portcasCamera.mode, sent: portcasCamera.sent,"
                " threshold: portcasCamera.threshold, ts: portcasCamera.timeSource})"
            )
            sub.undeclare()
    assert state["mode"] == mode and state["threshold"] == threshold, state
    assert state["ts"] == "capture", state  # the camera's own capture times
    assert len(got) >= 10, f"{len(got)} markers messages from {state['sent']} frames"
    last = {d.inst: d.uv_px for d in got[-1].detections}
    assert set(last) == {"left", "right"}
    for inst, uv in last.items():
        # the projected sphere centre, within what JPEG, 4:2:0 chroma and a shaft cut allow
        assert np.hypot(*(uv - expected[inst])) < 2.0, (inst, uv, expected[inst])
    assert abs(got[-1].t_ns - time.time_ns()) < 5e9  # capture time on the gateway's clock
