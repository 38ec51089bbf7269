"""Pure parts of the web gateway: tokens, validation of page messages, limits, QR, dashboard state.

Nothing here does I/O: messages come in as text or bytes with the gateway's clock, results go out
as ``wire`` messages, plain dicts (JSON for the pages) or PNG bytes.

Camera pages speak JSON over their WebSocket (``PAGE_PROTOCOL``):

- ``{"type": "ping", "id": N, "t_page_ms": T}`` -> ``{"type": "pong", "id": N, "t_page_ms": T,
  "t_gw_ns": G}``: the page estimates its clock's offset to the gateway's, NTP-style, from the
  exchange with the smallest round trip.
- ``{"type": "markers", "seq": N, "t_ns": T, "width_px": W, "height_px": H, "markers": [{"inst",
  "uv_px", "area_px", "roundness"}], "proc_ms": P}``: ``t_ns`` is the capture time already on the
  gateway's clock. The gateway checks it (camera, box, sizes, image bounds, a capture time within
  ``MAX_CLOCK_SKEW_S`` of its own clock) and publishes a ``wire.Markers``.
- ``{"type": "caps", ...}``: what the browser can do (torch, focus lock, frame callbacks), shown in
  the gateway's stats.
- A binary message is the JPEG fallback: 8 bytes little-endian capture ``t_ns`` (gateway clock),
  4 bytes little-endian ``seq``, then a JPEG of the frame; the gateway segments it in Python.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import io
import json
import math
import struct
import time
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np

from portcas import wire
from portcas.box import Box
from portcas.errors import WireFormatError

PAGE_PROTOCOL = 1
MAX_TEXT_BYTES = 64 * 1024
MAX_BLOBS = 16
MAX_OUTLINE_POINTS = 4000
MAX_JPEG_BYTES = 1024 * 1024
JPEG_HEADER = struct.Struct("<QI")
# A capture time farther than this from the gateway's clock is a broken clock offset, not a frame.
MAX_CLOCK_SKEW_S = 5.0
TOKEN_HEX = 32


@dataclass(frozen=True)
class _Outline(wire.Spec):
    """A flat list of an even number (2..2 * MAX_OUTLINE_POINTS) of integer pixel coordinates."""

    def load(self, v: Any, where: str) -> tuple[int, ...]:
        if (
            not isinstance(v, list)
            or len(v) % 2
            or not 2 <= len(v) <= 2 * MAX_OUTLINE_POINTS
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ):
            raise WireFormatError(
                f"{where}: expected an even list of at most {2 * MAX_OUTLINE_POINTS} integers"
            )
        return tuple(v)

    def dump(self, v: Any) -> list[int]:
        return [int(x) for x in v]


# ---------------------------------------------------------------- tokens


def camera_token(secret: bytes, box_id: str, cam: str) -> str:
    """The token in camera ``cam``'s QR link: an HMAC of box and camera under the gateway secret."""
    mac = hmac.new(secret, f"portcas-camera/{box_id}/{cam}".encode(), hashlib.sha256)
    return mac.hexdigest()[:TOKEN_HEX]


def check_token(secret: bytes, box_id: str, cam: str, token: str | None) -> bool:
    """True when ``token`` is camera ``cam``'s token (constant-time compare)."""
    if not token or len(token) != TOKEN_HEX:
        return False
    return hmac.compare_digest(camera_token(secret, box_id, cam), token)


def camera_url(base_url: str, cam: str, token: str) -> str:
    return f"{base_url.rstrip('/')}/camera/{cam}?t={token}"


# ---------------------------------------------------------------- limits and reasons


@dataclass
class RateLimiter:
    """Token bucket: ``rate_hz`` sustained, ``burst`` at once; ``allow(now_s)`` spends one token."""

    rate_hz: float
    burst: float
    _tokens: float = -1.0
    _t_s: float = 0.0

    def allow(self, now_s: float) -> bool:
        if self._tokens < 0:
            self._tokens, self._t_s = self.burst, now_s
        self._tokens = min(self.burst, self._tokens + (now_s - self._t_s) * self.rate_hz)
        self._t_s = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class PageError(ValueError):
    """A page message the gateway rejects; ``reason`` is the short counter name."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class RejectCounter:
    """Rejected page messages by reason (``too_big``, ``rate``, ``malformed``, ...)."""

    counts: Counter[str] = field(default_factory=Counter)
    last: str = ""

    def add(self, err: PageError) -> None:
        self.counts[err.reason] += 1
        self.last = str(err)[: wire.MAX_STR]


# ---------------------------------------------------------------- page messages


def parse_page_text(text: str | bytes) -> dict[str, Any]:
    """A page's JSON message as a dict with a ``type``; raises ``PageError``."""
    if len(text) > MAX_TEXT_BYTES:
        raise PageError("too_big", f"{len(text)} bytes > {MAX_TEXT_BYTES}")
    try:
        d = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise PageError("malformed", f"not JSON: {exc}") from None
    if not isinstance(d, dict) or not isinstance(d.get("type"), str):
        raise PageError("malformed", "expected a JSON object with a 'type'")
    return d


def markers_from_page(
    d: Mapping[str, Any],
    box_id: str,
    cam: str,
    now_ns: int,
    t_pub_ns: int | None = None,
    insts: Sequence[str] = (),
    fit: Any = None,
) -> wire.Markers:
    """Validate a page's ``markers`` message as camera ``cam``'s ``wire.Markers``.

    The camera comes from the page's token, never from the message: a ``cam`` or ``box`` field
    naming anything else is rejected (``wrong_camera``).
    """
    if d.get("cam", cam) != cam or d.get("box", box_id) != box_id:
        raise PageError(
            "wrong_camera", f"message for {d.get('box')}/{d.get('cam')} on {box_id}/{cam}"
        )
    full = {k: d[k] for k in ("t_ns", "seq", "width_px", "height_px", "markers") if k in d}
    full.update(v=wire.VERSION, box=box_id, cam=cam, t_pub_ns=t_pub_ns or now_ns)
    try:
        msg = wire.Markers.from_wire(full)
    except WireFormatError as exc:
        raise PageError("malformed", str(exc)) from None
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise PageError("malformed", f"{type(exc).__name__}: {exc}") from None
    if abs(msg.t_ns - now_ns) > MAX_CLOCK_SKEW_S * 1e9:
        raise PageError(
            "clock",
            f"capture time {(msg.t_ns - now_ns) / 1e9:+.1f} s from the gateway's clock; "
            "the page re-measures its clock offset",
        )
    blobs = parse_blobs(d.get("blobs"), insts, msg.width_px, msg.height_px)
    if blobs:
        if fit is None:
            raise PageError("malformed", "blobs sent but this gateway has no fit for them")
        have = {m.inst for m in msg.detections}
        extra = [
            m for m in resolve_blobs(blobs, fit, msg.width_px, msg.height_px) if m.inst not in have
        ]
        if extra:
            msg = dataclasses.replace(msg, detections=(*msg.detections, *extra))
    return msg


@dataclass(frozen=True)
class PageBlob(wire.Record):
    """A candidate blob the page could not resolve alone (see ``resolve_blobs``).

    Validated by the wire schema's field specs; ``outline`` is the blob's external contour as
    flat ``[x0, y0, x1, y1, ...]`` integers (required unless ``clean``).
    """

    inst: Annotated[str, wire.Str(name=True)]
    roi: Annotated[int, wire.Int(lo=0, hi=MAX_BLOBS - 1)]
    uv_px: Annotated[np.ndarray, wire.Vec(n=2)]
    area_px: Annotated[float, wire.Float(lo=0.0)]
    roundness: Annotated[float, wire.Float(lo=0.0, hi=1.0)]
    passes: Annotated[bool, wire.Bool()]
    on_border: Annotated[bool, wire.Bool()]
    clean: Annotated[bool, wire.Bool()]
    outline: Annotated[tuple[int, ...], _Outline(optional=True)] = ()

    @property
    def outline_px(self) -> np.ndarray | None:
        if not self.outline:
            return None
        return np.asarray(self.outline, dtype=np.float64).reshape(-1, 2)


def parse_blobs(raw: Any, insts: Sequence[str], w: int, h: int) -> list[PageBlob]:
    """Validate a page's ``blobs`` list (bounded count and outline sizes, inside the image)."""
    if raw is None:
        return []
    if not isinstance(raw, list) or len(raw) > MAX_BLOBS:
        raise PageError("malformed", f"blobs: expected a list of at most {MAX_BLOBS}")
    out = []
    for i, b in enumerate(raw):
        try:
            blob = PageBlob.from_map(b, f"blobs[{i}]")
        except WireFormatError as exc:
            raise PageError("malformed", str(exc)) from None
        if blob.inst not in insts:
            raise PageError("malformed", f"blobs[{i}]: unknown instrument {blob.inst!r}")
        if blob.area_px > w * h:
            raise PageError("malformed", f"blobs[{i}].area_px larger than the image")
        o = blob.outline_px
        if not blob.clean and o is None:
            raise PageError("malformed", f"blobs[{i}]: a blob that is not clean needs its outline")
        if o is not None and (o.min() < 0 or o[:, 0].max() >= w or o[:, 1].max() >= h):
            raise PageError("malformed", f"blobs[{i}].outline lies outside the {w}x{h} image")
        out.append(blob)
    return out


def resolve_blobs(
    blobs: Sequence[PageBlob], fit: Any, w: int, h: int
) -> list[wire.MarkerDetection]:
    """One detection per instrument from the page's candidate blobs, as the Python segmenter picks.

    ``fit(outline_px, area_px)`` is the segmenter's partial-marker fit (centre, radius, fraction)
    or None. Per ROI the largest blob that survives wins (first on ties), then the largest ROI
    winner. A blob that is not clean takes the fitted centre; if no fit, it is kept with its moment
    centroid only when it passes the shape tests and is clear of the border.
    """
    per_inst: dict[str, dict[int, tuple[float, wire.MarkerDetection]]] = {}
    for b in blobs:
        uv = b.uv_px
        if not b.clean:
            res = fit(b.outline_px, b.area_px) if b.outline_px is not None else None
            if res is not None and 0.0 <= res[0][0] <= w - 1 and 0.0 <= res[0][1] <= h - 1:
                uv = np.asarray(res[0], dtype=np.float64)
            elif b.on_border or not b.passes:
                continue
        rois = per_inst.setdefault(b.inst, {})
        cur = rois.get(b.roi)
        if cur is None or b.area_px > cur[0]:
            rois[b.roi] = (b.area_px, wire.MarkerDetection(b.inst, uv, b.area_px, b.roundness))
    out = []
    for _inst, rois in per_inst.items():
        best: tuple[float, wire.MarkerDetection] | None = None
        for roi in sorted(rois):
            if best is None or rois[roi][0] > best[0]:
                best = rois[roi]
        if best is not None:
            out.append(best[1])
    return out


def parse_jpeg_frame(data: bytes) -> tuple[int, int, bytes]:
    """(t_ns, seq, jpeg) of a fallback frame; raises ``PageError``."""
    if len(data) > MAX_JPEG_BYTES + JPEG_HEADER.size:
        raise PageError("too_big", f"frame of {len(data)} bytes > {MAX_JPEG_BYTES}")
    if (
        len(data) < JPEG_HEADER.size + 4
        or data[JPEG_HEADER.size : JPEG_HEADER.size + 2] != b"\xff\xd8"
    ):
        raise PageError("malformed", "binary message is not a header plus a JPEG")
    t_ns, seq = JPEG_HEADER.unpack_from(data)
    return int(t_ns), int(seq), data[JPEG_HEADER.size :]


def pong(d: Mapping[str, Any], now_ns: int) -> dict[str, Any]:
    """Answer to a clock ping (echoes the page's id and time, adds the gateway's)."""
    pid, t_page = d.get("id"), d.get("t_page_ms")
    if (
        not isinstance(pid, int)
        or isinstance(pid, bool)
        or not isinstance(t_page, int | float)
        or not math.isfinite(t_page)
    ):
        raise PageError("malformed", "ping needs an integer 'id' and a number 't_page_ms'")
    return {"type": "pong", "id": pid, "t_page_ms": t_page, "t_gw_ns": now_ns}


def page_config(box: Box, cam: str, segmenter: Mapping[str, Any]) -> dict[str, Any]:
    """What the camera page needs to segment like the Python segmenter does."""
    camera = box.camera(cam)
    return {
        "type": "config",
        "protocol": PAGE_PROTOCOL,
        "box": box.id,
        "cam": cam,
        "width_px": camera.width_px,
        "height_px": camera.height_px,
        "fps": camera.fps,
        "colours": [
            {
                "inst": i.name,
                "hsv_low": [int(x) for x in i.marker_hsv_low],
                "hsv_high": [int(x) for x in i.marker_hsv_high],
                "rgb": [int(x) for x in i.marker_rgb],
            }
            for i in box.instruments
        ],
        "segmenter": dict(segmenter),
    }


def segmenter_settings(config: Any) -> dict[str, Any]:
    """The fields of a ``SegmenterConfig`` the page's segmenter uses."""
    keys = (
        "min_area_px",
        "max_area_px",
        "min_circularity",
        "min_roundness",
        "open_px",
        "close_px",
        "clean_roundness",
        "roi_min_half_px",
        "roi_radius_factor",
    )
    return {k: getattr(config, k) for k in keys}


# ---------------------------------------------------------------- QR codes


def qr_png(url: str, scale: int = 6) -> bytes:
    import segno

    buf = io.BytesIO()
    segno.make(url, error="m").save(buf, kind="png", scale=scale, border=2)
    return buf.getvalue()


def qr_text(url: str) -> str:
    """The QR code as terminal text (two rows per character line)."""
    import segno

    buf = io.StringIO()
    segno.make(url, error="m").terminal(out=buf, compact=True)
    return buf.getvalue()


# ---------------------------------------------------------------- dashboard


@dataclass
class _Rate:
    """Arrivals per second from a running count, sampled at most every 0.25 s (O(1) per update)."""

    count: int = 0
    samples: deque[tuple[float, int]] = field(default_factory=lambda: deque(maxlen=16))

    def tick(self, t_s: float, n: int = 1) -> None:
        self.count += n
        if not self.samples or t_s - self.samples[-1][0] >= 0.25:
            self.samples.append((t_s, self.count))

    def hz(self, now_s: float, window_s: float = 2.0) -> float:
        old = next(((t, c) for t, c in self.samples if now_s - t <= window_s), None)
        if old is None or now_s - old[0] < 0.2:
            return 0.0
        return (self.count - old[1]) / (now_s - old[0])


@dataclass
class _BoxView:
    services: dict[str, dict[str, Any]] = field(default_factory=dict)  # "service/node_id" -> info
    cams: dict[str, dict[str, Any]] = field(default_factory=dict)
    cam_rates: dict[str, _Rate] = field(default_factory=dict)
    poses: dict[str, dict[str, Any]] = field(default_factory=dict)
    pose_rates: dict[str, _Rate] = field(default_factory=dict)
    truth: dict[str, list[float]] = field(default_factory=dict)
    sim: dict[str, Any] | None = None
    errors: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=8))
    updated_ns: int = 0


class DashboardState:
    """Everything the dashboard shows, per box, built from decoded wire messages.

    Feed it with ``on_*``; ``snapshot(now_ns)`` gives the JSON-able view the dashboard page draws.
    Latency is capture to arrival here (``t_ns`` of a pose to the gateway's clock).
    """

    def __init__(self, max_boxes: int = 200) -> None:
        self.boxes: dict[str, _BoxView] = {}
        self.max_boxes = max_boxes

    def _box(self, box: str) -> _BoxView | None:
        b = self.boxes.get(box)
        if b is None:
            if len(self.boxes) >= self.max_boxes:
                return None
            b = self.boxes[box] = _BoxView()
        return b

    def on_alive(self, box: str, service: str, node_id: str, alive: bool) -> None:
        b = self._box(box)
        if b is None:
            return
        k = f"{service}/{node_id}"
        if alive:
            b.services.setdefault(k, {"service": service, "node_id": node_id})
        else:
            b.services.pop(k, None)

    def on_stats(self, st: wire.Stats) -> None:
        b = self._box(st.box)
        if b is None:
            return
        k = f"{st.service}/{st.node_id}"
        if k in b.services:
            b.services[k].update(
                rates_hz=dict(st.rates_hz), last_error=st.last_error, details=dict(st.details)
            )
            if st.last_error:
                b.services[k]["last_error"] = st.last_error

    def on_markers(self, m: wire.Markers, now_ns: int) -> None:
        b = self._box(m.box)
        if b is None:
            return
        b.cams[m.cam] = {
            "sees": [d.inst for d in m.detections],
            "uv_px": {d.inst: [round(float(x), 1) for x in d.uv_px] for d in m.detections},
            "size": [m.width_px, m.height_px],
            "latency_ms": round((now_ns - m.t_ns) / 1e6, 1),
            "t_ns": m.t_ns,
        }
        b.updated_ns = now_ns

    def on_pose(self, p: wire.Pose, now_ns: int) -> None:
        b = self._box(p.box)
        if b is None:
            return
        b.poses[p.inst] = {
            "p_mm": [round(float(x), 2) for x in p.p_mm],
            "v_mm_s": [round(float(x), 1) for x in p.v_mm_s],
            "sd_mm": round(float(np.sqrt(max(0.0, np.trace(p.cov_mm2) / 3.0))), 3),
            "status": p.status,
            "latency_ms": round((now_ns - p.t_ns) / 1e6, 1),
            "t_ns": p.t_ns,
        }
        b.updated_ns = now_ns

    def tick(self, key: str, now_ns: int, n: int = 1) -> None:
        """Count ``n`` arrivals on a markers or pose key (rates count every sample, decoded or not)."""
        parts = key.split("/")
        if len(parts) != 5:
            return
        b = self._box(parts[1])
        if b is None:
            return
        if parts[2] == "cam" and parts[4] == "markers":
            b.cam_rates.setdefault(parts[3], _Rate()).tick(now_ns / 1e9, n)
        elif parts[2] == "track" and parts[4] == "pose":
            b.pose_rates.setdefault(parts[3], _Rate()).tick(now_ns / 1e9, n)

    def on_truth(self, t: wire.Truth) -> None:
        b = self._box(t.box)
        if b is not None:
            b.truth[t.inst] = [round(float(x), 2) for x in t.p_mm]

    def on_sim_state(self, s: wire.SimState, now_ns: int) -> None:
        b = self._box(s.box)
        if b is None:
            return
        # Exam mode hides the CVS checklist (the trainee must judge it); training shows it.
        exam = bool(s.metrics.get("exam_mode", 0.0))
        b.sim = {
            "phase": s.phase,
            "mode": "exam" if exam else "training",
            "criteria": None if exam else dict(s.criteria),
            "score": round(s.score, 1),
            "n_errors": s.n_errors,
            "n_critical": s.n_critical,
            "sim_time_s": round(s.sim_time_s, 1),
        }
        b.updated_ns = now_ns

    def on_sim_event(self, e: wire.SimEvent) -> None:
        b = self._box(e.box)
        if b is not None and e.kind == "error":
            b.errors.append(
                {
                    "name": e.name,
                    "severity": e.severity,
                    "message": e.message[:120],
                    "t_s": round(e.sim_time_s, 1),
                }
            )

    def snapshot(self, now_ns: int | None = None) -> dict[str, Any]:
        now_ns = time.time_ns() if now_ns is None else now_ns
        now_s = now_ns / 1e9
        boxes = {}
        for name, b in sorted(self.boxes.items()):
            cams = {}
            for cam, c in b.cams.items():
                stale = now_ns - c["t_ns"] > 1e9
                cams[cam] = {
                    **{k: v for k, v in c.items() if k != "t_ns"},
                    "hz": round(b.cam_rates[cam].hz(now_s), 1) if cam in b.cam_rates else 0.0,
                    "stale": stale,
                }
            poses = {}
            for inst, p in b.poses.items():
                poses[inst] = {
                    **p,
                    "hz": round(b.pose_rates[inst].hz(now_s), 1) if inst in b.pose_rates else 0.0,
                    "stale": now_ns - p["t_ns"] > 1e9,
                }
            boxes[name] = {
                "services": sorted(b.services.values(), key=lambda s: (s["service"], s["node_id"])),
                "cams": dict(sorted(cams.items())),
                "poses": dict(sorted(poses.items())),
                "truth": dict(b.truth),
                "sim": b.sim,
                "errors": list(b.errors),
                "age_ms": round((now_ns - b.updated_ns) / 1e6) if b.updated_ns else None,
            }
        return {"type": "snapshot", "t_gw_ns": now_ns, "boxes": boxes}


def stats_details(
    cams: Sequence[str], pages: Mapping[str, Mapping[str, Any]], rejects: RejectCounter
) -> dict[str, str]:
    """The gateway's ``Stats.details``: pages connected, their capabilities, rejects by reason."""
    out = {
        f"page_{cam}": str(pages[cam].get("state", "-")) if cam in pages else "-" for cam in cams
    }
    for cam, p in pages.items():
        caps = p.get("caps")
        if caps:
            out[f"caps_{cam}"] = ",".join(sorted(k for k, v in caps.items() if v is True))[:200]
    for reason, n in rejects.counts.items():
        out[f"rejected_{reason}"] = str(n)
    return out
