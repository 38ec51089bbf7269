"""`portcas virtualbox` publishes the trajectory's ground truth and stops cleanly on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lab.router import start_router
from libs.virtualscene.trajectory import parse_trajectory
from portcas import wire
from portcas.box import load_box
from portcas.session import ZenohSettings, open_session

PORTCAS = [sys.executable, "-m", "apps.cli"]


@pytest.mark.zenoh
def test_virtualbox_publishes_truth_on_the_frame_clock() -> None:
    """Truth messages match circle.tips_at((t_ns - epoch) / 1e9) and arrive at ~30 Hz."""
    epoch_ns = 1_000_000_000
    with start_router() as router:
        endpoint = router.endpoint
        node = None
        got: list[bytes] = []
        try:
            node = subprocess.Popen(
                [
                    *PORTCAS,
                    "virtualbox",
                    "--connect",
                    endpoint,
                    "--trajectory",
                    "circle",
                    "--epoch-ns",
                    str(epoch_ns),
                    "--rate-hz",
                    "30",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            session = open_session(ZenohSettings(connect=(endpoint,)))
            try:
                sub = session.declare_subscriber(
                    wire.key_truth("box1"), lambda s: got.append(s.payload.to_bytes())
                )
                time.sleep(3.0)
                sub.undeclare()
            finally:
                session.close()
            t0 = time.monotonic()
            os.kill(node.pid, signal.SIGTERM)
            node.wait(timeout=5)
            assert time.monotonic() - t0 < 2.0
            assert node.returncode == 0, node.stderr.read() if node.stderr else ""
        finally:
            if node is not None and node.poll() is None:
                node.terminate()
                node.wait(timeout=5)
    box = load_box()
    traj = parse_trajectory("circle", box)
    msgs = [wire.decode(p, wire.Truth) for p in got]
    left = sorted(m.t_ns for m in msgs if m.inst == "left")
    assert len(left) >= 20
    assert np.median(np.diff(left)) == round(1e9 / 30)
    for m in msgs:
        np.testing.assert_allclose(
            m.p_mm, traj.tips_at((m.t_ns - epoch_ns) / 1e9)[m.inst], atol=1e-9
        )
