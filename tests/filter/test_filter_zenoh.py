"""The filter over zenoh on loopback: Raw in, Pose out; box fetched or defaulted; clean SIGTERM."""

from __future__ import annotations

import dataclasses
import logging
import subprocess
import time

import numpy as np
import pytest

from lab.router import PORTCAS, stop_process
from portcas import wire
from portcas.box import dump_box, load_box
from portcas.session import ZenohSettings, alive_tokens, session_scope
from services.filter.node import FilterNodeConfig, resolve_box, run
from tests.fakes import serving

pytestmark = pytest.mark.zenoh

BOX = load_box()


def test_raw_in_pose_out_through_a_router(router: str) -> None:
    """Publish Raw for 'left' through the router; Poses come back tracking the point."""
    settings = ZenohSettings(connect=(router,))
    received: list[wire.Pose] = []
    p_true = np.array([-12.0, 4.0, 33.0])
    with (
        serving(run, FilterNodeConfig(box="default", fusion=False), settings) as worker,
        session_scope(settings) as session,
    ):
        sub = session.declare_subscriber(
            wire.key_pose(BOX.id),
            lambda s: received.append(wire.decode(s.payload.to_bytes(), wire.Pose)),
        )
        pub = session.declare_publisher(wire.key_raw(BOX.id, "left"))
        time.sleep(0.3)
        deadline = time.monotonic() + 10.0
        seq = 0
        while len(received) < 3 and time.monotonic() < deadline:
            t_ns = time.time_ns()
            raw = wire.Raw(
                BOX.id,
                "left",
                t_ns,
                seq,
                p_true,
                np.eye(3) * 0.09,
                0.1,
                ("cam0", "cam1"),
                t_obs_pub_ns=t_ns + 1000,
            )
            pub.put(wire.encode(raw))
            seq += 1
            time.sleep(0.033)
        pub.undeclare()
        sub.undeclare()
    assert not worker.is_alive()
    assert len(received) >= 3, "no Pose arrived"
    tracking = [p for p in received if p.status == "tracking"]
    assert tracking and all(p.inst == "left" for p in tracking)
    assert np.linalg.norm(tracking[-1].p_mm - p_true) < 0.01
    assert tracking[-1].t_obs_pub_ns == tracking[-1].t_ns + 1000
    assert abs(np.linalg.norm(tracking[-1].shaft_dir) - 1.0) < 1e-9


def test_box_is_fetched_from_config_box_or_defaults_with_a_warning(
    router: str, caplog: pytest.LogCaptureFixture
) -> None:
    """Without --box the node takes the served box file; with nobody serving, the default box."""
    settings = ZenohSettings(connect=(router,))
    served = dataclasses.replace(BOX, id="trainer7")
    payload = wire.encode(wire.BoxConfig("trainer7", dump_box(served)))
    with session_scope(settings) as session:
        q = session.declare_queryable(
            wire.key_config_box("trainer7"),
            lambda query: query.reply(wire.key_config_box("trainer7"), payload),
        )
        time.sleep(0.3)
        box = resolve_box(FilterNodeConfig(box_id="trainer7", fetch_timeout_s=5.0), settings)
        q.undeclare()
    assert box.id == "trainer7" and box.instrument_names == BOX.instrument_names
    with caplog.at_level(logging.WARNING, logger="portcas.filter"):
        box = resolve_box(FilterNodeConfig(box_id="nobody", fetch_timeout_s=0.3), settings)
    assert box.id == BOX.id
    assert "default box" in caplog.text


def test_filter_command_stops_cleanly_on_sigterm(router: str) -> None:
    """`portcas filter --box default` exits 0 within 2 s of SIGTERM."""
    p = subprocess.Popen(
        [*PORTCAS, "filter", "--box", "default", "--connect", router],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        with session_scope(ZenohSettings(connect=(router,))) as session:
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and p.poll() is None:
                if any(t.get("service") == "filter" for t in alive_tokens(session, BOX.id, 0.5)):
                    break
                time.sleep(0.1)
            else:
                pytest.fail("the filter never declared its liveliness token")
        assert p.poll() is None, p.stderr.read().decode() if p.stderr else ""
    finally:
        rc = stop_process(p, timeout_s=2.0)
    assert rc == 0
