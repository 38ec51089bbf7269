"""Latency: markers published by a segmenter -> pose received, through zenoh on loopback.

``capture_to_pose_ms`` is the honest figure: from the frame's capture time (the pose's ``t_ns``,
its observation's mid-exposure time in the box's shared clock) to the pose received, so it
includes rendering/readout, segmentation, the network and the fusion. ``capture_to_markers_ms``
is the camera side of it (the virtual phone's rendering stands in for a phone's readout and
processing; on a loaded machine it dominates).

Runs the real services as processes (router, 3 virtual-camera segmenters at 30 fps, triangulator,
filter, 2 instruments) and measures, for every pose, ``receive time - t_obs_pub_ns`` (the latest
publish time of the markers the pose was made from). A growing backlog shows as a rising latency:
we compare the median of the first and last thirds of the run.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any

import numpy as np

from portcas import wire

log = logging.getLogger("portcas.bench.latency")


def run(seconds: float = 20.0, warmup_s: float = 5.0, quick: bool = False) -> dict[str, Any]:
    from apps.launch import start_tracking
    from portcas.box import load_box
    from portcas.session import ZenohSettings, session_scope

    if quick:
        seconds, warmup_s = 6.0, 4.0
    box = load_box()
    lat_ms: list[float] = []
    cap_ms: list[float] = []
    t_rx: list[float] = []
    n_markers = [0]
    lock = threading.Lock()

    def on_pose(sample: Any) -> None:
        now_ns = time.time_ns()
        try:
            pose = wire.decode(sample.payload.to_bytes(), wire.Pose)
        except wire.WireFormatError:
            return
        if pose.status == "tracking" and pose.t_obs_pub_ns:
            with lock:
                lat_ms.append((now_ns - pose.t_obs_pub_ns) / 1e6)
                # The pose's t_ns is its observation's capture (row) time in the box's clock,
                # which on this single host is time.time_ns: segmentation and fusion included.
                cap_ms.append((now_ns - pose.t_ns) / 1e6)
                t_rx.append(time.monotonic())

    cam_ms: list[float] = []

    def on_markers(sample: Any) -> None:
        n_markers[0] += 1
        try:
            m = wire.decode(sample.payload.to_bytes(), wire.Markers)
        except wire.WireFormatError:
            return
        # Capture to publication on the camera host: (virtual) readout and rendering, and
        # the segmentation.
        with lock:
            cam_ms.append((m.t_pub_ns - m.t_ns) / 1e6)

    with (
        start_tracking(box.camera_ids, trajectory="reach") as pipe,
        session_scope(ZenohSettings(connect=(pipe.endpoint,))) as session,
    ):
        subs = [
            session.declare_subscriber(wire.key_pose(box.id), on_pose),
            session.declare_subscriber(wire.key_markers(box.id), on_markers),
        ]
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < warmup_s + seconds:
                time.sleep(1.0)
                pipe.check()
                print(
                    f"\rlatency: {time.monotonic() - t0:4.0f}/{warmup_s + seconds:.0f} s, "
                    f"{len(lat_ms)} poses",
                    end="",
                    file=sys.stderr,
                    flush=True,
                )
            print("", file=sys.stderr)
        finally:
            for s in subs:
                s.undeclare()
    t_start = t0 + warmup_s
    with lock:
        pairs = [(t, v) for t, v in zip(t_rx, lat_ms, strict=True) if t >= t_start]
        caps = np.array([v for t, v in zip(t_rx, cap_ms, strict=True) if t >= t_start])
    if not pairs:
        raise RuntimeError(
            "no poses arrived: the pipeline did not track (see the service logs above)"
        )
    lat = np.array([v for _, v in pairs])
    thirds = np.array_split(lat, 3)
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 3),
        "p90_ms": round(float(np.percentile(lat, 90)), 3),
        "p99_ms": round(float(np.percentile(lat, 99)), 3),
        "max_ms": round(float(lat.max()), 3),
        "capture_to_pose_ms": {
            "p50": round(float(np.percentile(caps, 50)), 3),
            "p90": round(float(np.percentile(caps, 90)), 3),
            "p99": round(float(np.percentile(caps, 99)), 3),
            "max": round(float(caps.max()), 3),
        },
        "capture_to_markers_ms": {
            "p50": round(float(np.percentile(cam_ms, 50)), 3) if cam_ms else None,
            "p99": round(float(np.percentile(cam_ms, 99)), 3) if cam_ms else None,
        },
        "poses_per_s": round(len(lat) / seconds, 1),
        "markers_per_s": round(n_markers[0] / (warmup_s + seconds), 1),
        "backlog_growth_ms": round(float(np.median(thirds[-1]) - np.median(thirds[0])), 3),
        "cameras": len(box.cameras),
        "instruments": len(box.instruments),
        "seconds": seconds,
    }
