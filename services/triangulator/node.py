"""The triangulator's zenoh node: markers from every camera in, one ``Raw`` per instrument out.

Subscribes ``wire.key_markers(box)`` (all cameras) through a FIFO channel drained by one worker
loop, groups each instrument's detections across cameras (``grouping.Grouper``), triangulates each
group (``core.triangulate``) and publishes ``wire.Raw`` on ``wire.key_raw(box, inst)``. It also
serves the box file on ``wire.key_config_box(box)`` so segmenters need no local config.

Rejected (counted in ``rejected``, logged at most once a second, never fatal): payloads that are
not a valid ``Markers`` message (malformed msgpack, NaN, wrong types, pixels outside the
message's image), a key/message camera or box mismatch, an unknown camera, an image size other
than the box camera's, pixels outside the box camera's image, duplicate or unknown instruments.

``TriangulatorNode.on_payload(key, payload)`` is the whole data path, usable without zenoh: give
it a ``session.Node`` (which counts even when not entered) and a ``publish(inst, raw)`` callable.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from portcas import wire
from portcas.admission import Admission, AdmissionConfig, decode_markers
from portcas.box import Box, dump_box, load_box
from portcas.clocksync import ClockSync
from portcas.errors import ConfigError, WireFormatError
from portcas.session import Node, ZenohSettings
from portcas.triangulation import METHODS, triangulate
from services.triangulator.grouping import Group, Grouper

log = logging.getLogger("portcas.triangulator")

SERVICE = "triangulator"
FIFO_DEPTH = 256
FLUSH_PERIOD_S = 0.005
DETAILS_PERIOD_S = 0.5
RECENT_S = 1.0


@dataclass(frozen=True)
class TriangulatorConfig:
    """Validated settings of one triangulator (built once from the command line)."""

    box_path: Path | None = None
    box_id: str | None = None
    method: str = "lsq"
    window_ms: float | None = None  # None: half the frame period of the fastest camera
    outlier_px: float = 2.0
    sigma_px: float = 0.3
    camera_timeout_s: float = 1.0
    # Hold every camera's stamps to the box clock (future / too old); off to replay recordings
    # with their original stamps. Rate, duplicate and out-of-order checks always apply.
    check_stamps: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"--method {self.method!r}; expected one of {', '.join(METHODS)}")
        if self.window_ms is not None and not (0 < self.window_ms <= 1000):
            raise ConfigError(f"--window-ms {self.window_ms}; expected 0-1000 ms (e.g. 16)")
        if not (0 < self.outlier_px < 1e4 and math.isfinite(self.outlier_px)):
            raise ConfigError(
                f"--outlier-px {self.outlier_px}; expected a positive pixel count (e.g. 2)"
            )
        if not (0 < self.sigma_px < 1e3):
            raise ConfigError(
                f"--sigma-px {self.sigma_px}; expected a positive pixel noise (e.g. 0.3)"
            )
        if not (0 < self.camera_timeout_s <= 60):
            raise ConfigError(f"--camera-timeout-s {self.camera_timeout_s}; expected 0-60 s")
        wire.check_box_id_option(self.box_id)

    def window_ns(self, box: Box) -> int:
        if self.window_ms is not None:
            return int(self.window_ms * 1e6)
        fps = max(c.fps for c in box.cameras)
        return int(0.5e9 / fps)


class TriangulatorNode:
    """Decode -> group -> triangulate -> publish. See the module docstring."""

    def __init__(
        self,
        box: Box,
        config: TriangulatorConfig,
        node: Node,
        publish: Callable[[str, wire.Raw], None],
        clock_ns: Callable[[], int] = time.monotonic_ns,
        shared_now_ns: Callable[[], int] | None = None,
    ) -> None:
        if len(box.cameras) < 2:
            raise ConfigError(
                f"{box.source}: the box has {len(box.cameras)} camera(s); "
                "triangulation needs at least 2"
            )
        self.box_id = config.box_id or box.id
        self.box = box if box.id == self.box_id else dataclasses.replace(box, id=self.box_id)
        self.config = config
        self.node = node
        self.publish = publish
        self.clock_ns = clock_ns
        self.cameras = self.box.cameras
        self._cams = {c.id: c for c in self.cameras}
        self._insts = set(self.box.instrument_names)
        self.grouper = Grouper(
            self.box.camera_ids,
            config.window_ns(self.box),
            int(config.camera_timeout_s * 1e9),
            frame_period_ns=[round(1e9 / c.fps) for c in self.cameras],
        )
        self._dropped_seen = dict(self.grouper.dropped)
        self._seq: dict[str, int] = {}
        self._seen_rx_ns: dict[str, dict[str, int]] = {c: {} for c in self.box.camera_ids}
        self._details_ns = 0
        # None: no stamp checks against the box clock (in-process use with synthetic clocks).
        self.shared_now_ns = shared_now_ns
        self.admission = Admission(
            {c.id: c.fps for c in self.cameras},
            AdmissionConfig(max_future_ms=1e4, max_age_ms=6e4)
            if shared_now_ns is None
            else AdmissionConfig(),
        )
        self.box_payload = wire.encode(wire.BoxConfig(self.box_id, dump_box(self.box)))
        self.node.details["method"] = config.method
        self.node.details["window_ms"] = f"{self.grouper.window_ns / 1e6:.1f}"
        self._update_details(self.clock_ns())

    # -- input
    def on_payload(self, key: str, payload: bytes) -> None:
        """Handle one ``markers`` sample; never raises on bad input (counts and logs it)."""
        now_ns = self.clock_ns()
        msg = self.node.accept(key, payload, self._validate)
        if msg is None:
            return
        if self.shared_now_ns is not None:
            reason = self.admission.check_time(msg.cam, msg.t_ns, msg.seq, self.shared_now_ns())
            if reason is not None:
                self.node.count(f"{msg.cam}.rejected_{reason}")
                self.node.reject(
                    f"camera {msg.cam}: frame {msg.seq} {reason.replace('_', ' ')}", key
                )
                return
        uv_by_inst: dict[str, np.ndarray] = {}
        for det in msg.detections:
            if det.inst not in self._insts:
                self.node.reject(
                    f"unknown instrument {det.inst!r} (box has {', '.join(sorted(self._insts))})",
                    key,
                )
                continue
            uv_by_inst[det.inst] = det.uv_px
            self._seen_rx_ns[msg.cam][det.inst] = now_ns
        self._update_camera_details(msg.cam, now_ns)
        groups = self.grouper.add_frame(msg.cam, msg.t_ns, msg.t_pub_ns, uv_by_inst, now_ns)
        self._emit(groups)
        self._count_drops()

    def take_token(self, cam: str) -> bool:
        """Per-camera rate check in the subscriber callback, before anything is decoded."""
        ok = self.admission.take_token(cam, self.clock_ns())
        if not ok:
            self.node.count(f"{cam}.rejected_rate")
        return ok

    def _validate(self, key: str, payload: bytes) -> wire.Markers:
        msg, cam = decode_markers(key, payload, self.box_id, self._cams)
        if msg.detections:
            uv = np.stack([d.uv_px for d in msg.detections])
            inside = cam.in_image(uv)
            if not inside.all():
                bad = uv[~inside][0]
                raise WireFormatError(
                    f"uv_px {list(bad)} lies outside camera {msg.cam!r}'s "
                    f"{cam.width_px}x{cam.height_px} image"
                )
        return msg

    # -- time
    def flush(self) -> None:
        """Emit groups whose window expired; refresh the status details now and then."""
        now_ns = self.clock_ns()
        self._emit(self.grouper.flush(now_ns))
        if now_ns - self._details_ns >= DETAILS_PERIOD_S * 1e9:
            self._update_details(now_ns)

    # -- output
    def _emit(self, groups: list[Group]) -> None:
        for g in groups:
            if g.n_seen < 2:
                self.node.count("too_few_cameras")
                continue
            tri = triangulate(
                self.cameras,
                g.uv_px[:, None, :],
                method=self.config.method,
                outlier_px=self.config.outlier_px,
                sigma_px=self.config.sigma_px,
            )
            p, cov = tri.p_mm[0], tri.cov_mm2[0]
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(cov))) or np.any(
                np.abs(cov) > 1e8
            ):
                self.node.count("degenerate")
                continue
            used = tri.used[:, 0]
            if tri.flagged[0]:
                self.node.count("flagged")
            if not g.complete:
                self.node.count("partial_groups")
            seq = self._seq.get(g.inst, 0)
            self._seq[g.inst] = seq + 1
            t_used = g.t_cam_ns[used]
            t_ns = int(t_used[0]) + round(float(np.mean(t_used - t_used[0])))
            raw = wire.Raw(
                box=self.box_id,
                inst=g.inst,
                t_ns=t_ns,
                seq=seq,
                p_mm=p,
                cov_mm2=cov,
                residual_px=float(min(tri.residual_px[0], 1e6)),
                cameras=tuple(c.id for c, u in zip(self.cameras, used, strict=True) if u),
                method=self.config.method,
                t_obs_pub_ns=int(g.t_pub_cam_ns[used].max()),
            )
            self.publish(g.inst, raw)
            self.node.count("triangulated")

    def _count_drops(self) -> None:
        for k, v in self.grouper.dropped.items():
            if v > self._dropped_seen[k]:
                self.node.count(f"dropped_{k}", v - self._dropped_seen[k])
                self._dropped_seen[k] = v

    def _update_camera_details(self, cam: str, now_ns: int) -> None:
        seen = self._seen_rx_ns[cam]
        recent = sorted(i for i, t in seen.items() if now_ns - t <= RECENT_S * 1e9)
        self.node.details[cam] = ",".join(recent) if recent else "-"

    def _update_details(self, now_ns: int) -> None:
        """Status details: per camera, the instruments it saw in the last second."""
        self._details_ns = now_ns
        for cam in self._seen_rx_ns:
            self._update_camera_details(cam, now_ns)

    def reply_box(self, query: Any) -> None:
        """``config/box`` queryable: the box file as ``BoxConfig``."""
        query.reply(wire.key_config_box(self.box_id), self.box_payload)


def run(
    config: TriangulatorConfig, settings: ZenohSettings, stop: threading.Event | None = None
) -> int:
    """Run the node until SIGTERM / Ctrl-C (or until ``stop`` is set, for in-process use)."""
    box = load_box(config.box_path)
    box_id = config.box_id or box.id
    with Node(SERVICE, box_id, settings) as node:
        pubs = {i: node.publisher(wire.key_raw(box_id, i)) for i in box.instrument_names}

        def publish(inst: str, raw: wire.Raw) -> None:
            node.put(pubs[inst], raw)

        clock = ClockSync(node.session, box_id).start() if config.check_stamps else None
        tri = TriangulatorNode(
            box,
            config,
            node,
            publish,
            shared_now_ns=(lambda: clock.to_shared(time.time_ns())) if clock else None,
        )
        node.queryable(wire.key_config_box(box_id), tri.reply_box)
        # One bounded lane per camera: a flooding camera fills only its own.
        inbox = node.fair_inbox(
            {c.id: wire.key_markers(box_id, c.id) for c in box.cameras}, admit=tri.take_token
        )
        log.info(
            "triangulating %s for cameras %s (method %s, window %.1f ms)",
            ", ".join(box.instrument_names),
            ", ".join(box.camera_ids),
            config.method,
            tri.grouper.window_ns / 1e6,
        )
        # Wakes on each sample at once; otherwise at the next flush of expired groups.
        try:
            node.serve(inbox, tri.on_payload, lambda _t_ns: tri.flush(), FLUSH_PERIOD_S, stop)
        finally:
            if clock is not None:
                clock.stop()
    return 0
