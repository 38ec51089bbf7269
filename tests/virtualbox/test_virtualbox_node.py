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


@pytest.mark.zenoh
def test_truth_is_answered_at_any_asked_time() -> None:
    """A query truth/<inst>?t_ns=N replies with the trajectory at exactly N (free-running
    phones' estimates each have their own time); without t_ns it is rejected, not answered."""
    import threading

    from services.virtualbox.node import TruthSettings, VirtualBoxNode, query_t_ns

    assert query_t_ns("t_ns=12") == 12 and query_t_ns("a=1;t_ns=5") == 5
    assert query_t_ns("t_ns=soon") is None and query_t_ns("") is None
    epoch_ns = 3_000_000_000
    box = load_box()
    traj = parse_trajectory("circle", box)
    with start_router() as router:
        zs = ZenohSettings(connect=(router.endpoint,))
        node = VirtualBoxNode(
            TruthSettings(trajectory="circle", epoch_ns=epoch_ns, rate_hz=5.0, zenoh=zs), box=box
        )
        stop = threading.Event()
        worker = threading.Thread(target=node.run, args=(stop,), daemon=True)
        worker.start()
        session = open_session(zs)
        try:
            asked = [epoch_ns + 123_456_789, epoch_ns + 987_654_321]
            got: dict[tuple[str, int], wire.Truth] = {}
            deadline = time.monotonic() + 20.0
            while len(got) < 3 and time.monotonic() < deadline:
                for key, t_ns in (("left", asked[0]), ("*", asked[1])):
                    for reply in session.get(f"{wire.key_truth('box1', key)}?t_ns={t_ns}"):
                        if reply.ok is not None:
                            msg = wire.decode(reply.ok.payload.to_bytes(), wire.Truth)
                            got[(msg.inst, msg.t_ns)] = msg
                time.sleep(0.2)
            empty = list(session.get(wire.key_truth("box1", "left")))
        finally:
            session.close()
            stop.set()
            worker.join(timeout=5)
    assert set(got) == {("left", asked[0]), ("left", asked[1]), ("right", asked[1])}
    for (inst, t_ns), msg in got.items():
        expected = traj.tips_at((t_ns - epoch_ns) / 1e9)[inst]
        assert np.allclose(msg.p_mm, expected, atol=1e-9)
    assert not [r for r in empty if r.ok is not None]
