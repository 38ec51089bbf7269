"""The triangulator over zenoh on loopback: Markers in, Raw out, box file served."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from lab.router import PORTCAS, stop_process
from portcas import wire
from portcas.box import load_box, loads_box
from portcas.session import ZenohSettings, session_scope
from services.triangulator.node import TriangulatorConfig, run
from tests.fakes import serving

pytestmark = pytest.mark.zenoh

BOX = load_box()


def test_markers_from_three_cameras_come_back_as_raw_and_box_is_served(router: str) -> None:
    """Publish one frame per camera; receive a Raw within 0.01 mm of truth; get config/box."""
    settings = ZenohSettings(connect=(router,))
    received: list[wire.Raw] = []
    with (
        serving(run, TriangulatorConfig(), settings) as worker,
        session_scope(settings) as session,
    ):
        sub = session.declare_subscriber(
            wire.key_raw(BOX.id),
            lambda s: received.append(wire.decode(s.payload.to_bytes(), wire.Raw)),
        )
        pubs = {c: session.declare_publisher(wire.key_markers(BOX.id, c)) for c in BOX.camera_ids}
        p_true = np.array([12.0, -8.0, 35.0])
        box = None
        deadline = time.monotonic() + 10.0
        while box is None and time.monotonic() < deadline:
            for reply in session.get(wire.key_config_box(BOX.id), timeout=1.0):
                if reply.ok is not None:
                    cfg = wire.decode(reply.ok.payload.to_bytes(), wire.BoxConfig)
                    box = loads_box(cfg.toml)
            if box is None:
                time.sleep(0.1)
        assert box is not None, "no reply on config/box"
        assert box.camera_ids == BOX.camera_ids
        time.sleep(0.3)
        seq = 0
        while not received and time.monotonic() < deadline:
            t_ns = time.time_ns()
            for cam in BOX.cameras:
                uv = cam.project_box(p_true[None, :])[0]
                msg = wire.Markers(
                    BOX.id,
                    cam.id,
                    t_ns,
                    seq,
                    cam.width_px,
                    cam.height_px,
                    (wire.MarkerDetection("left", uv, 40.0),),
                    time.time_ns(),
                )
                pubs[cam.id].put(wire.encode(msg))
            seq += 1
            time.sleep(0.1)
        for p in pubs.values():
            p.undeclare()
        sub.undeclare()
    assert not worker.is_alive()
    assert received, "no Raw arrived"
    raw = received[0]
    assert raw.inst == "left" and raw.cameras == BOX.camera_ids
    assert np.linalg.norm(raw.p_mm - p_true) < 0.01


def test_triangulator_command_stops_cleanly_on_sigterm(router: str) -> None:
    """`portcas triangulator` exits 0 within 2 s of SIGTERM."""
    p = subprocess.Popen(
        [*PORTCAS, "triangulator", "--connect", router],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        time.sleep(1.5)
        assert p.poll() is None, p.stderr.read().decode() if p.stderr else ""
    finally:
        rc = stop_process(p, timeout_s=2.0)
    assert rc == 0
