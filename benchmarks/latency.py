"""Latency: a frame's capture -> pose received, through the real services over zenoh on loopback.

``capture_to_pose_ms`` is the honest figure: from the capture time of the pose's observation (its
``t_ns``, the marker row's mid-exposure time in the box's shared clock) to the pose received. It
is split into two parts that add up to it, per pose:

- ``sensor_delay_ms``: physics. A frame exists only once its bottom row has been exposed and read
  out (``exposure_ms / 2 + readout_ms / 2`` after the middle row's mid-exposure), so the marker
  row's observation waits ``exposure_ms / 2 + readout_ms * (1 - v / (H - 1))`` for its frame
  (``services.segmenter.sources.sensor_delay_ns``). The virtual phones render ahead and release
  each frame at exactly that time, so the host's rendering is not counted, the sensor's is.
- ``pipeline_ms``: frame released -> pose received (segmentation, zenoh, fusion), itself split into
  ``segment_ms`` (released -> markers published, on the camera host) and the markers -> pose
  figures at the top level (``p50_ms`` ...: ``t_obs_pub_ns`` -> pose received).
- ``hops_ms``: the pipeline after segmentation, hop by hop. ``markers_hop``: markers published ->
  received by the bench's subscriber, which sits beside the filter's on the same router;
  ``filter_and_pose_hop``: that reception -> the pose received (per pose, ``segment_ms`` +
  ``markers_hop`` + ``filter_and_pose_hop`` = ``pipeline_ms``); ``filter_fuse``: the filter's
  own share of it, markers taken from its inbox -> pose published (its ``fuse_ms`` status).

Runs the real services as processes (router, 3 virtual-camera segmenters at 30 fps, triangulator,
filter, 2 instruments). ``cpu_ms_per_s`` is each service's CPU time per second of the measured
window (``/proc``; ``<segmenter> render`` is its phone's render process), and
``segmenter_cpu_ms_per_frame`` / ``render_cpu_ms_per_frame`` the same per delivered frame: on a
loaded machine they say more than the wall-clock latencies. A growing
backlog shows as a rising latency: we compare the median of the first and last thirds of the run.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from portcas import wire

log = logging.getLogger("portcas.bench.latency")

STARTUP_TIMEOUT_S = 60.0  # for the first pose after launching the services


def _pct(values: list[float] | np.ndarray, keys: tuple[int, ...] = (50, 90, 99)) -> dict[str, Any]:
    a = np.asarray(values, dtype=np.float64)
    if not len(a):
        return {f"p{k}": None for k in keys} | {"max": None}
    out: dict[str, Any] = {f"p{k}": round(float(np.percentile(a, k)), 3) for k in keys}
    out["max"] = round(float(a.max()), 3)
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (a live phone's render process)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid:
            out.append(int(entry))
    return out


def _cpu_by_service(procs: list[tuple[str, Any]]) -> dict[str, float]:
    """CPU seconds of each service process and, as ``<name> render``, of its children."""
    out = {}
    for name, p in procs:
        out[name] = _cpu_s(p.pid)
        kids = _children(p.pid)
        if kids:
            out[f"{name} render"] = sum(_cpu_s(k) for k in kids)
    return out


def _filter_fuse_ms(session: Any, box_id: str) -> dict[str, Any]:
    """The filter's ``fuse_ms`` status detail (markers taken -> pose published) as numbers."""
    from portcas.session import query_stats

    for st in query_stats(session, box_id):
        text = st.details.get("fuse_ms", "") if st.service == "filter" else ""
        found = dict(re.findall(r"(p\d+) ([\d.]+)", text))
        if found:
            return {k: float(v) for k, v in found.items()}
    return {}


def run(seconds: float = 20.0, warmup_s: float = 5.0, quick: bool = False) -> dict[str, Any]:
    from apps.launch import start_tracking
    from portcas.box import load_box
    from portcas.session import ZenohSettings, session_scope
    from services.segmenter.sources import release_delay_ns

    if quick:
        seconds, warmup_s = 6.0, 4.0
    box = load_box()
    release_ns = {c.id: release_delay_ns(c.capture) for c in box.cameras}
    lat_ms: list[float] = []
    cap_ms: list[float] = []
    sensor_ms: list[float] = []
    pipe_ms: list[float] = []
    seg_ms: list[float] = []
    t_rx: list[float] = []
    per_cam: dict[str, int] = {}  # frames per camera in the measured window
    cpu0: dict[str, float] = {}  # CPU seconds of each service when that window starts
    lock = threading.Lock()
    # Markers by publish time, so each pose finds the frame it was made from (t_obs_pub_ns).
    frames: OrderedDict[int, tuple[str, int, int]] = OrderedDict()
    hop_ms: list[float] = []  # markers published -> received here (the filter's inbound hop)
    rest_ms: list[float] = []  # markers received here -> their pose received

    def on_pose(sample: Any) -> None:
        now_ns = time.time_ns()
        try:
            pose = wire.decode(sample.payload.to_bytes(), wire.Pose)
        except wire.WireFormatError:
            return
        if pose.status == "tracking" and pose.t_obs_pub_ns:
            with lock:
                frame = frames.get(pose.t_obs_pub_ns)
                if frame is None:
                    return
                cam, t_frame_ns, markers_rx_ns = frame
                released_ns = t_frame_ns + release_ns[cam]
                lat_ms.append((now_ns - pose.t_obs_pub_ns) / 1e6)
                # The pose's t_ns is its observation's capture (row) time in the box's clock,
                # which on this single host is time.time_ns.
                cap_ms.append((now_ns - pose.t_ns) / 1e6)
                sensor_ms.append((released_ns - pose.t_ns) / 1e6)
                pipe_ms.append((now_ns - released_ns) / 1e6)
                hop_ms.append((markers_rx_ns - pose.t_obs_pub_ns) / 1e6)
                rest_ms.append((now_ns - markers_rx_ns) / 1e6)
                t_rx.append(time.monotonic())

    cam_ms: list[float] = []

    def on_markers(sample: Any) -> None:
        rx_ns = time.time_ns()
        try:
            m = wire.decode(sample.payload.to_bytes(), wire.Markers)
        except wire.WireFormatError:
            return
        with lock:
            if cpu0:
                per_cam[m.cam] = per_cam.get(m.cam, 0) + 1
            frames[m.t_pub_ns] = (m.cam, m.t_ns, rx_ns)
            while len(frames) > 2000:
                frames.popitem(last=False)
            # Capture (middle row) to publication on the camera host, and the segmenter's part.
            cam_ms.append((m.t_pub_ns - m.t_ns) / 1e6)
            seg_ms.append((m.t_pub_ns - m.t_ns - release_ns[m.cam]) / 1e6)

    with (
        start_tracking(box.camera_ids, trajectory="reach") as pipe,
        session_scope(ZenohSettings(connect=(pipe.endpoint,))) as session,
    ):
        subs = [
            session.declare_subscriber(wire.key_markers(box.id), on_markers),
            session.declare_subscriber(wire.key_pose(box.id), on_pose),
        ]
        try:
            # The warm-up counts from the first pose: services (and the phones' render
            # processes) take a while to start on a busy host.
            t_launch = time.monotonic()
            t0 = t_launch
            tracking = False
            while time.monotonic() - t0 < warmup_s + seconds:
                time.sleep(1.0)
                pipe.check()
                if not tracking:
                    with lock:
                        tracking = bool(t_rx)
                    t0 = time.monotonic()
                    if time.monotonic() - t_launch > STARTUP_TIMEOUT_S:
                        break
                    continue
                ready = all(
                    _children(p.pid) for name, p in pipe.procs if name.startswith("segmenter")
                )
                since = time.monotonic() - t0
                if not cpu0 and since >= warmup_s and (ready or since >= warmup_s + 5.0):
                    # The CPU window starts once the phones' render processes are up.
                    cpu0 = _cpu_by_service(pipe.procs)
                    t_cpu0 = time.monotonic()
                    with lock:
                        seg_ms.clear()
                        cam_ms.clear()
                print(
                    f"\rlatency: {time.monotonic() - t0:4.0f}/{warmup_s + seconds:.0f} s, "
                    f"{len(lat_ms)} poses",
                    end="",
                    file=sys.stderr,
                    flush=True,
                )
            print("", file=sys.stderr)
            window_s = time.monotonic() - t_cpu0 if cpu0 else 0.0
            cpu1 = _cpu_by_service(pipe.procs)
            filter_fuse = _filter_fuse_ms(session, box.id)
            cpu = {
                name: round(1e3 * (cpu1[name] - cpu0[name]) / window_s, 1)
                for name in cpu0
                if name in cpu1
            }
        finally:
            for s in subs:
                s.undeclare()
    t_start = t0 + warmup_s
    with lock:
        keep = np.array([t >= t_start for t in t_rx], dtype=bool)
        lat = np.array(lat_ms)[keep]
        caps = np.array(cap_ms)[keep]
        sensor = np.array(sensor_ms)[keep]
        pipeline = np.array(pipe_ms)[keep]
        hops = np.array(hop_ms)[keep]
        rest = np.array(rest_ms)[keep]
    if not len(lat):
        raise RuntimeError(
            "no poses arrived: the pipeline did not track (see the service logs above)"
        )
    thirds = np.array_split(lat, 3)
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 3),
        "p90_ms": round(float(np.percentile(lat, 90)), 3),
        "p99_ms": round(float(np.percentile(lat, 99)), 3),
        "max_ms": round(float(lat.max()), 3),
        "capture_to_pose_ms": _pct(caps),
        "sensor_delay_ms": _pct(sensor),
        "pipeline_ms": _pct(pipeline),
        "segment_ms": _pct(seg_ms),
        # The pipeline hop by hop (per pose they add up to pipeline_ms with segment_ms):
        # markers published -> received by a subscriber beside the filter, then -> the pose
        # received; the filter's own part of that (markers taken -> pose published) as the
        # filter measures it (``fuse_ms`` in its status).
        "hops_ms": {
            "markers_hop": _pct(hops),
            "filter_and_pose_hop": _pct(rest),
            "filter_fuse": filter_fuse,
        },
        "capture_to_markers_ms": _pct(cam_ms, (50, 99)),
        "release_delay_ms": {c: round(v / 1e6, 3) for c, v in release_ns.items()},
        "cpu_ms_per_s": cpu,
        # CPU per frame of each virtual phone (render + segmentation + publishing): the figure
        # that does not depend on how loaded the machine is.
        "segmenter_cpu_ms_per_frame": {
            c: round(cpu[f"segmenter {c}"] / max(1e-9, n / window_s), 2)
            for c, n in sorted(per_cam.items())
            if f"segmenter {c}" in cpu
        },
        "render_cpu_ms_per_frame": {
            c: round(cpu[f"segmenter {c} render"] / max(1e-9, n / window_s), 2)
            for c, n in sorted(per_cam.items())
            if f"segmenter {c} render" in cpu
        },
        "frames_per_s_by_camera": {c: round(n / window_s, 1) for c, n in sorted(per_cam.items())},
        "poses_per_s": round(len(lat) / seconds, 1),
        "markers_per_s": round(sum(per_cam.values()) / window_s, 1) if window_s else 0.0,
        "backlog_growth_ms": round(float(np.median(thirds[-1]) - np.median(thirds[0])), 3),
        "cameras": len(box.cameras),
        "instruments": len(box.instruments),
        "seconds": seconds,
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
