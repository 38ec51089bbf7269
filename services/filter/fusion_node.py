"""The filter's fusion mode: every camera's markers in, a ``Pose`` at each observation out.

Subscribes each camera's ``wire.key_markers(box, cam)`` into its own lane of a
``session.FairInbox`` (a flooding camera fills only its own lane; a token bucket at 1.5x the
camera's declared fps drops the excess before decoding). Each decoded frame passes the stamp
checks of ``portcas.admission`` (future, too old, duplicate, out of order; counted per camera and
reason), then each detection is fused by ``portcas.fusion.Fusion`` at its own row time and a
``Pose`` published for it (``t_ns`` = that time, ``t_obs_pub_ns`` = the frame's publish time).
A tick publishes ``predicting`` / ``lost`` poses when observations stop.

"Now" for the stamp checks is this host's clock mapped into the box's shared clock
(``portcas.clocksync.ClockSync``; identity on the router host).

``node.details`` per camera (``portcas status``): ``fusion.<cam>`` = ``ok`` / ``downweighted`` /
``excluded`` with the camera's apparent lag; counters ``<cam>.rejected_<reason>``; ``fuse_ms``:
the filter's own latency, markers taken from the inbox -> pose published (p50, p90, p99 over the
last ``FUSE_WINDOW`` poses).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from portcas import wire
from portcas.admission import Admission, decode_markers
from portcas.box import Box
from portcas.errors import ConfigError
from portcas.fusion import Fused, Fusion
from portcas.session import Node
from services.filter.core import shaft_direction
from services.filter.node import Track

log = logging.getLogger("portcas.filter")

LOST_REPEAT_S = 1.0
FUSE_WINDOW = 2000  # poses over which ``fuse_ms`` (markers taken -> pose published) is given
DETAILS_PERIOD_S = 0.5


class FusionNode:
    """Decode -> admit -> fuse -> publish (see the module docstring). Usable without zenoh."""

    def __init__(
        self,
        box: Box,
        box_id: str,
        node: Node,
        publish: Callable[[str, wire.Pose], None],
        fusion: Fusion | None = None,
        admission: Admission | None = None,
        shared_now_ns: Callable[[], int] = time.time_ns,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        tick_period_s: float = 1.0 / 30.0,
    ) -> None:
        self.box = box
        self.box_id = box_id
        self.node = node
        self.publish = publish
        self.fusion = fusion or Fusion(box)
        self.admission = admission or Admission({c.id: c.fps for c in box.cameras})
        self.shared_now_ns = shared_now_ns
        self.clock_ns = clock_ns
        self.tick_period_s = tick_period_s
        self._cams = {c.id: c for c in box.cameras}
        self._ports = {i.name: np.asarray(i.port_mm, dtype=np.float64) for i in box.instruments}
        self.out = {name: Track() for name in self._ports}
        self._details_ns = 0
        self._taken_ns = 0
        self._fuse_ms: deque[float] = deque(maxlen=FUSE_WINDOW)
        self._seen_counts: dict[str, dict[str, int]] = {}
        for name in self._ports:
            self.node.details[name] = "waiting"
        self.node.details["mode"] = "fusion"
        self._update_details(0)

    # -- input
    def take_token(self, cam: str) -> bool:
        """Rate check in the subscriber callback (before the payload is copied or decoded)."""
        ok = self.admission.take_token(cam, self.clock_ns())
        if not ok:
            self.node.count(f"{cam}.rejected_rate")
        return ok

    def on_payload(self, key: str, payload: bytes) -> None:
        """Handle one ``markers`` sample; never raises on bad input (counts and logs it)."""
        rx_ns = self.clock_ns()
        self._taken_ns = time.perf_counter_ns()
        msg = self.node.accept(key, payload, self._validate)
        if msg is None:
            return
        reason = self.admission.check_time(msg.cam, msg.t_ns, msg.seq, self.shared_now_ns())
        if reason is not None:
            self.node.count(f"{msg.cam}.rejected_{reason}")
            self.node.reject(f"camera {msg.cam}: frame {msg.seq} {reason.replace('_', ' ')}", key)
            return
        for det in msg.detections:
            if det.inst not in self._ports:
                self.node.reject(f"unknown instrument {det.inst!r}", key)
                continue
            try:
                fused = self.fusion.add(
                    _Obs(msg.cam, det.inst, msg.t_ns, det.uv_px), defer_judges=True
                )
            except ConfigError as exc:
                self.node.reject(exc, key)
                continue
            self.node.count(fused.event)
            if fused.event in ("waiting", "late", "excluded"):
                continue
            o = self.out[det.inst]
            o.last_rx_ns = rx_ns
            o.last_t_ns = max(o.last_t_ns, fused.t_ns)
            if fused.t_ns <= o.last_pose_t_ns:
                # A late observation was fused in the past, or a prediction bridged a stall
                # past it: publish the newest state, so each instrument's poses stay in time
                # order.
                fused = self.fusion.latest(det.inst, msg.cam)
                if fused.t_ns <= o.last_pose_t_ns:
                    continue
            self._emit(fused, msg.t_pub_ns, rx_ns)
        # The camera-health judges learn this frame after its poses are out (off the latency
        # path; the same result as learning it first).
        self.fusion.settle()
        if rx_ns - self._details_ns >= DETAILS_PERIOD_S * 1e9:
            self._update_details(rx_ns)

    def _validate(self, key: str, payload: bytes) -> wire.Markers:
        return decode_markers(key, payload, self.box_id, self._cams)[0]

    # -- time
    def tick(self) -> None:
        """Predicting / lost poses for instruments whose observations stopped."""
        now_ns = self.clock_ns()
        timeout_ns = self.fusion.config.predict_timeout_s * 1e9
        for inst, o in self.out.items():
            if not o.last_rx_ns or now_ns - o.last_rx_ns <= timeout_ns:
                continue
            fused = self.fusion.predict(inst, o.last_t_ns + (now_ns - o.last_rx_ns))
            if (
                fused.status == "lost"
                and o.status == "lost"
                and now_ns - o.last_pub_ns < LOST_REPEAT_S * 1e9
            ):
                continue
            if fused.status == "lost" and fused.ok:
                # Hold the last position once lost (as the Kalman filter mode does).
                fused = Fused(
                    inst,
                    fused.t_ns,
                    self.fusion.tracks[inst].x[0:3].copy(),
                    np.zeros(3),
                    fused.cov_mm2,
                    "lost",
                    "",
                    False,
                    "hold",
                )
            self._emit(fused, 0, now_ns)
        if now_ns - self._details_ns >= DETAILS_PERIOD_S * 1e9:
            self._update_details(now_ns)

    # -- output
    def _emit(self, fused: Fused, t_obs_pub_ns: int, now_ns: int) -> None:
        o = self.out[fused.inst]
        if fused.status != o.status:
            log.info("%s: %s -> %s (%s)", fused.inst, o.status, fused.status, fused.event)
            o.status = fused.status
            self.node.details[fused.inst] = fused.status
        if not fused.ok or not np.isfinite(fused.cov_mm2).all():
            return
        pose = wire.Pose(
            box=self.box_id,
            inst=fused.inst,
            t_ns=max(int(fused.t_ns), 0),
            seq=o.seq,
            p_mm=fused.p_mm,
            v_mm_s=_clip(fused.v_mm_s, 1e5),
            cov_mm2=_clip(fused.cov_mm2, 1e7),
            shaft_dir=shaft_direction(self._ports[fused.inst], fused.p_mm),
            status=fused.status,
            t_obs_pub_ns=int(t_obs_pub_ns),
        )
        o.seq += 1
        o.last_pub_ns = now_ns
        o.last_pose_t_ns = pose.t_ns
        self.publish(fused.inst, pose)
        if t_obs_pub_ns:  # a pose from a frame: markers taken -> this pose published
            self._fuse_ms.append((time.perf_counter_ns() - self._taken_ns) / 1e6)

    def _update_details(self, now_ns: int) -> None:
        """Per camera: fusion state and apparent lag (``fusion.<cam>``) for ``portcas status``."""
        self._details_ns = now_ns
        if self._fuse_ms:
            p50, p90, p99 = np.percentile(np.asarray(self._fuse_ms), (50, 90, 99))
            self.node.details["fuse_ms"] = f"p50 {p50:.3f}, p90 {p90:.3f}, p99 {p99:.3f}"
        for cam, h in self.fusion.health.items():
            lag = h.lag_ms
            lag_text = f", lag {lag:+.1f} ms" if math.isfinite(lag) else ""
            self.node.details[f"fusion.{cam}"] = (
                f"{h.state}{lag_text}, used {h.n_used}, gated {h.n_rejected}"
            )


def _clip(a: np.ndarray, lim: float) -> np.ndarray:
    """``np.clip(a, -lim, lim)``, without the copy when nothing is out of range (a pose)."""
    return a if float(np.abs(a).max()) <= lim else np.clip(a, -lim, lim)


@dataclass(frozen=True)
class _Obs:
    cam: str
    inst: str
    t_ns: int
    uv_px: np.ndarray
