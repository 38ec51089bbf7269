"""The filter's fusion over zenoh in real time: cam2's clock 50 ms behind and uncorrected.

Markers of a moving tip are published live for three cameras through a router, cam2's stamps
50 ms early; `portcas status` (its collect step) shows cam2 excluded, and the poses stay right.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from portcas import wire
from portcas.box import ideal_box_path, load_box
from portcas.commands.status import collect, render_text
from portcas.session import ZenohSettings, session_scope
from services.filter.node import FilterNodeConfig, run
from tests.fakes import serving
from tests.fusion.synthetic import observe

pytestmark = pytest.mark.zenoh


def test_camera_50ms_off_shows_in_status_and_the_pose_holds(router: str) -> None:
    box = load_box(ideal_box_path())  # global shutter, as the synthetic frames are
    obs, truth = observe(box, duration_s=5.0, clock_offset_ms=(0.0, 0.0, -50.0), seed=21)
    settings = ZenohSettings(connect=(router,))
    poses: list[wire.Pose] = []
    with (
        serving(run, FilterNodeConfig(box=str(ideal_box_path())), settings, join_s=10),
        session_scope(settings) as session,
    ):
        sub = session.declare_subscriber(
            wire.key_pose(box.id),
            lambda s: poses.append(wire.decode(s.payload.to_bytes(), wire.Pose)),
        )
        pubs = {
            c.id: session.declare_publisher(wire.key_markers(box.id, c.id)) for c in box.cameras
        }
        time.sleep(1.0)  # the filter's subscriptions reach the router
        t0_obs = min(o.t_ns for o in obs)
        t0 = time.time_ns() + 200_000_000
        shift = t0 - t0_obs

        def true_t(o: object) -> int:
            return o.t_ns + (50_000_000 if o.cam == "cam2" else 0)  # type: ignore[attr-defined]

        for k, o in enumerate(sorted(obs, key=true_t)):
            arrive = true_t(o) + shift + 4_000_000  # segmentation and network
            wait = (arrive - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            cam = box.camera(o.cam)
            msg = wire.Markers(
                box.id,
                o.cam,
                o.t_ns + shift,
                k,
                cam.width_px,
                cam.height_px,
                (wire.MarkerDetection("left", o.uv_px, 50.0),),
                time.time_ns(),
            )
            pubs[o.cam].put(wire.encode(msg))
        time.sleep(0.8)  # the filter refreshes its status details every 0.5 s
        snap = collect(session, box.id, timeout_s=1.0)
        sub.undeclare()
        for p in pubs.values():
            p.undeclare()
    b = snap["boxes"][box.id]
    assert b["camera_health"]["cam2"]["fusion"].startswith("excluded"), b["camera_health"]
    assert any(w.startswith("cam2: excluded") for w in b["warnings"])
    assert "WARNING cam2: excluded" in render_text(snap)
    left = [p.t_ns for p in poses if p.inst == "left"]
    assert left == sorted(left) and len(set(left)) == len(left)  # in time order, no repeats
    tracked = [p for p in poses if p.status == "tracking" and p.t_ns > t0 + 500_000_000]
    assert len(tracked) > 200
    err = np.array([np.linalg.norm(p.p_mm - truth(p.t_ns - shift)[0]) for p in tracked])
    assert err.mean() < 0.3, err.mean()
    assert np.percentile(err, 99) < 1.5
