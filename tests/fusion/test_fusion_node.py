"""The filter's fusion mode without zenoh: admission with counted reasons, a 50 ms camera, status."""

from __future__ import annotations

import re

import numpy as np
import pytest

from portcas import wire
from portcas.box import Box, load_box, override_capture
from portcas.commands.status import camera_health, render_text
from portcas.session import Node, ZenohSettings
from services.filter.fusion_node import FusionNode
from services.segmenter.node import clock_details
from tests.fusion.synthetic import observe


@pytest.fixture(scope="module")
def box() -> Box:
    # The default box's phones with a global shutter: the synthetic frames are taken that way.
    return override_capture(load_box(), ["readout_ms=0"])


class Rig:
    """A FusionNode fed encoded ``Markers`` on a simulated clock (``now`` in ns)."""

    def __init__(self, box: Box) -> None:
        self.box = box
        self.now = 10**12
        self.node = Node("filter", box.id, ZenohSettings())
        self.poses: list[wire.Pose] = []
        self.fus = FusionNode(
            box,
            box.id,
            self.node,
            lambda inst, pose: self.poses.append(pose),
            shared_now_ns=lambda: self.now,
            clock_ns=lambda: self.now,
        )
        self.seq: dict[str, int] = {}

    def send(self, cam: str, t_ns: int, uv: np.ndarray | None, seq: int | None = None) -> None:
        c = self.box.camera(cam)
        k = self.seq.get(cam, 0) if seq is None else seq
        self.seq[cam] = k + 1
        dets = () if uv is None else (wire.MarkerDetection("left", np.asarray(uv), 50.0),)
        msg = wire.Markers(self.box.id, cam, int(t_ns), k, c.width_px, c.height_px, dets, self.now)
        key = wire.key_markers(self.box.id, cam)
        if self.fus.take_token(cam):
            self.fus.on_payload(key, wire.encode(msg))


def test_out_of_order_duplicate_and_future_frames_are_rejected_with_a_reason(box: Box) -> None:
    rig = Rig(box)
    uv = box.camera("cam0").project_box(np.array([[0.0, 0.0, 30.0]]))[0]
    period = round(1e9 / 30)
    t = rig.now
    for _ in range(5):
        rig.now = t + 3_000_000
        rig.send("cam0", t, uv)
        t += period
    last = t - period
    bad = (
        (last, None),  # same stamp again
        (last - 5 * period, None),  # older than the previous frame
        (t + 200_000_000, None),  # 200 ms in the future
        (t - 2_000_000_000, None),  # 2 s old
        (last + period // 2, rig.seq["cam0"] - 1),  # a repeated sequence number
    )
    for k, (t_bad, seq) in enumerate(bad):
        rig.now = t + k * period  # at the camera's rate: none of these is a rate rejection
        rig.send("cam0", t_bad, uv, seq=seq)
    c = rig.node.counters
    assert c["cam0.rejected_duplicate"] == 2
    assert c["cam0.rejected_out_of_order"] == 1
    assert c["cam0.rejected_future"] == 1
    assert c["cam0.rejected_too_old"] == 1
    assert c["rejected"] == 5
    assert "cam0" in rig.node.last_error
    # The reasons reach `portcas status`.
    cams, _ = camera_health([{"service": "filter", "counters": c, "details": rig.node.details}])
    assert cams["cam0"]["rejected"] == {
        "duplicate": 2,
        "out_of_order": 1,
        "future": 1,
        "too_old": 1,
    }


def test_a_flooding_camera_is_held_to_its_rate(box: Box) -> None:
    rig = Rig(box)
    uv = box.camera("cam1").project_box(np.array([[0.0, 0.0, 30.0]]))[0]
    t0 = rig.now
    for k in range(300):  # 300 distinct frames in 30 ms: 10,000 frames/s
        rig.now = t0 + k * 100_000
        rig.send("cam1", rig.now - 1_000_000, uv)
    admitted = rig.node.counters.get("update", 0) + rig.node.counters.get("waiting", 0)
    assert rig.node.counters["cam1.rejected_rate"] >= 290
    assert admitted <= 10
    # cam0 still gets its share at once.
    rig.send("cam0", rig.now - 1_000_000, box.camera("cam0").project_box(np.zeros((1, 3)))[0])
    assert rig.node.counters.get("cam0.rejected_rate", 0) == 0


def test_camera_50ms_off_uncorrected_shows_in_status_and_does_not_corrupt(box: Box) -> None:
    obs, truth = observe(box, duration_s=5.0, clock_offset_ms=(0.0, 0.0, -50.0), seed=12)
    rig = Rig(box)

    def true_t(o: object) -> int:
        return o.t_ns + (50_000_000 if o.cam == "cam2" else 0)  # type: ignore[attr-defined]

    for o in sorted(obs, key=true_t):  # in the order they arrive
        rig.now = true_t(o) + 4_000_000  # segmentation and network
        rig.send(o.cam, o.t_ns, o.uv_px)
    assert rig.node.details["fusion.cam2"].startswith("excluded")
    assert rig.node.details["fusion.cam0"].startswith("ok")
    # The filter's own latency (markers taken -> pose published), for status and the bench.
    fuse = dict(re.findall(r"(p\d+) ([\d.]+)", rig.node.details["fuse_ms"]))
    assert 0.0 < float(fuse["p50"]) <= float(fuse["p90"]) <= float(fuse["p99"]) < 1000.0
    tracked = [p for p in rig.poses if p.status == "tracking" and p.t_ns > 10**12 + 5e8]
    assert len(tracked) > 250  # cam2 excluded: two cameras, 5 s at 30 fps
    err = np.array([np.linalg.norm(p.p_mm - truth(p.t_ns)[0]) for p in tracked])
    assert err.mean() < 0.25
    assert np.percentile(err, 99) < 1.0
    # What `portcas status` shows: the filter's view and the segmenter's clock.
    services = [
        {"service": "filter", "node_id": "f", "details": dict(rig.node.details), "counters": {}},
        {
            "service": "segmenter",
            "node_id": "s2",
            "details": {"camera": "cam2", **clock_details(None, [33_300_000] * 10)},
        },
    ]
    cams, warnings = camera_health(services)
    assert cams["cam2"]["clock"] == "unsynchronised"
    assert any(w.startswith("cam2: excluded") for w in warnings)
    assert any(w.startswith("cam2: clock offset unsynchronised") for w in warnings)
    text = render_text(
        {
            "boxes": {
                box.id: {
                    "services": services,
                    "progress": None,
                    "cameras": {},
                    "camera_health": cams,
                    "warnings": warnings,
                }
            }
        }
    )
    assert "WARNING cam2: excluded" in text
    assert "camera cam2:" in text and "frame jitter 0.00 ms" in text


def test_a_camera_flooding_wrong_markers_is_excluded_and_the_pose_holds(box: Box) -> None:
    """cam0 floods markers 20-60 px off at 10x its rate; the honest cameras keep the pose right."""
    obs, truth = observe(box, duration_s=4.0, seed=13)
    rig = Rig(box)
    rng = np.random.default_rng(2)
    for o in sorted(obs, key=lambda o: o.t_ns):
        if o.cam == "cam0":
            for k in range(10):  # ten frames per real one, each a lie
                rig.now = o.t_ns + 2_000_000 + k * 100_000
                rig.send("cam0", o.t_ns + k * 1000, o.uv_px + rng.uniform(20, 60, size=2))
        else:
            rig.now = o.t_ns + 4_000_000
            rig.send(o.cam, o.t_ns, o.uv_px)
    assert rig.node.counters["cam0.rejected_rate"] > 0.8 * 10 * len(obs) / 3
    assert rig.node.details["fusion.cam0"].startswith("excluded")
    tracked = [p for p in rig.poses if p.status == "tracking" and p.t_ns > 10**12 + 5e8]
    err = np.array([np.linalg.norm(p.p_mm - truth(p.t_ns)[0]) for p in tracked])
    assert len(err) > 150
    assert err.mean() < 0.3
    assert err.max() < 1.5


def test_poses_stay_in_time_order_when_frames_resume_after_a_stall(box: Box) -> None:
    """The host stalls 300 ms: the filter bridges the gap with predictions, then the frames held
    up arrive at once. No pose may go back in time, and tracking resumes from the frames."""
    obs, truth = observe(box, duration_s=3.0, seed=14)
    obs = sorted(obs, key=lambda o: o.t_ns)
    rig = Rig(box)
    t_stall = obs[0].t_ns + 1_500_000_000
    resume_ns = t_stall + 300_000_000
    predicted = 0
    for o in obs:
        if o.t_ns < t_stall:
            rig.now = o.t_ns + 4_000_000
        elif rig.now < resume_ns:
            for k in range(1, 31):  # the filter's clock ticks through the stall
                rig.now = t_stall + k * 10_000_000
                n = len(rig.poses)
                rig.fus.tick()
                predicted += len(rig.poses) - n
        else:
            rig.now = max(rig.now, o.t_ns + 4_000_000)
        rig.send(o.cam, o.t_ns, o.uv_px)
    assert predicted > 0  # the stall was bridged by predictions
    left = [p.t_ns for p in rig.poses if p.inst == "left"]
    assert np.all(np.diff(left) > 0)
    late = [p for p in rig.poses if p.t_ns > resume_ns + 200_000_000]
    assert len(late) > 30 and all(p.status == "tracking" for p in late)
    err = np.array([np.linalg.norm(p.p_mm - truth(p.t_ns)[0]) for p in late])
    assert err.mean() < 0.25
