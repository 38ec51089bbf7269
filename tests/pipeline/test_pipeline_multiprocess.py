"""The tracking pipeline as separate processes over zenoh on loopback: virtual frames -> pose."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from apps.launch import start_tracking
from portcas import wire
from portcas.box import load_box
from portcas.session import ZenohSettings, alive_tokens, query_stats, session_scope

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_virtual_frames_to_pose_within_1_mm_of_truth() -> None:
    """Router, 3 virtual-camera segmenters, triangulator and filter track both tips < 1 mm."""
    box = load_box()
    truth: dict[str, np.ndarray] = {}
    errors: dict[str, list[float]] = {i.name: [] for i in box.instruments}
    cams_used: list[int] = []
    lock = threading.Lock()

    def on_truth(sample: Any) -> None:
        t = wire.decode(sample.payload.to_bytes(), wire.Truth)
        with lock:
            truth[t.inst] = t.p_mm

    def on_pose(sample: Any) -> None:
        p = wire.decode(sample.payload.to_bytes(), wire.Pose)
        with lock:
            if p.status == "tracking" and p.inst in truth:
                errors[p.inst].append(float(np.linalg.norm(p.p_mm - truth[p.inst])))

    def on_raw(sample: Any) -> None:
        r = wire.decode(sample.payload.to_bytes(), wire.Raw)
        with lock:
            cams_used.append(len(r.cameras))

    with start_tracking(box.camera_ids, trajectory="static") as pipe:
        time.sleep(1.0)
        with session_scope(ZenohSettings(connect=(pipe.endpoint,))) as session:
            subs = [
                session.declare_subscriber(wire.key_truth(box.id), on_truth),
                session.declare_subscriber(wire.key_pose(box.id), on_pose),
                session.declare_subscriber(wire.key_raw(box.id), on_raw),
            ]
            deadline = time.monotonic() + 40.0
            # Wait for the services to start and for 3 s of poses after the first one.
            while time.monotonic() < deadline:
                pipe.check()
                with lock:
                    n = min(len(v) for v in errors.values())
                if n >= 60:
                    break
                time.sleep(0.2)
            # A liveliness query from a session a second old has come back empty once with
            # every service publishing (zenoh 1.x): ask again for up to 5 s before judging.
            want = {"segmenter", "triangulator", "filter", "virtualbox"}
            services: set[str] = set()
            ask_until = time.monotonic() + 5.0
            while not want <= services and time.monotonic() < ask_until:
                services = {t["service"] for t in alive_tokens(session, box.id)}
            stats = {s.service: s for s in query_stats(session, box.id)}
            for s in subs:
                s.undeclare()
    for inst, errs in errors.items():
        assert len(errs) >= 60, f"{inst}: only {len(errs)} poses arrived"
        e = np.asarray(errs[len(errs) // 3 :])
        assert float(np.median(e)) < 1.0, f"{inst}: median error {np.median(e):.3f} mm"
        assert float(np.percentile(e, 95)) < 1.5
    assert want <= services
    assert stats["triangulator"].counters["rejected"] == 0
    assert np.median(cams_used) >= 2
