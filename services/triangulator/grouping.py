"""Group each instrument's marker observations across cameras into one instant (pure, no I/O).

Cameras capture on their own clocks and their messages arrive in any order. ``Grouper`` collects,
per instrument, the observations whose capture times lie within ``window_ns`` of the first
observation of a group (default: half a frame period, so two frames of one camera never share a
group) and emits the group

- as soon as every *live* camera has reported for that instant, either with a detection or with a
  frame in which it did not see the instrument (``add_frame``), so a complete group costs no
  waiting; or
- when ``window_ns`` has passed (receiver clock, ``now_ns``) since its first observation arrived,
  so a camera that missed the frame costs at most one window of latency.

Free-running cameras (given their ``frame_period_ns``) are predicted: from a camera's last capture
time and period the grouper knows whether it has a frame within the window of a group at all
(if not, the group does not wait for it) and when that frame should arrive (its capture time plus
the camera's highest receive delay over its last ``LATENCY_FRAMES`` frames). A camera whose phase
lags the group's first one, or whose link is a few milliseconds slower, is waited for until then,
up to ``MAX_WAIT_WINDOWS`` windows after the first arrival; a camera later than that is not.

A camera that has sent nothing for ``camera_timeout_ns`` (default 1 s) is no longer waited for;
every camera counts as live from the grouper's first call until that timeout has passed.
Groups of one instrument are emitted in capture order. An observation that belongs to an instant
already emitted (within ``window_ns`` after, or anywhere before, the newest emitted group's first
observation, from a camera that had not reported for it) is dropped as ``stale``; one not newer
than the previous observation of the same camera and instrument as ``out_of_order``. A camera
that did report for the emitted instant is simply on its next frame and starts a new group. ``dropped`` counts
both, plus ``unknown_camera``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["Group", "Grouper"]

DEFAULT_CAMERA_TIMEOUT_NS = 1_000_000_000
# A second of frames at 30 fps: long enough to catch a link's jitter, short enough to follow it.
LATENCY_FRAMES = 32
# A camera expected later than this many windows after a group's first arrival is not waited for:
# the pose stream would fall more than a frame behind for it.
MAX_WAIT_WINDOWS = 3
# Slack on a predicted capture time (a phone's frame interval jitters by a millisecond or two) and
# on a predicted arrival (scheduling on the receiving host).
PREDICTION_SLACK_NS = 3_000_000


@dataclass(frozen=True)
class Group:
    """One instrument at one instant, across the box's cameras (in ``Grouper.camera_ids`` order).

    ``uv_px`` (C, 2) NaN where a camera did not see the marker; ``t_cam_ns`` / ``t_pub_cam_ns``
    (C,) capture / publish times (0 where not seen); ``t_ns`` the mean capture time of the
    detections; ``complete`` True when every live camera reported (False: the window expired).
    """

    inst: str
    t_ns: int
    uv_px: NDArray[np.float64]
    t_cam_ns: NDArray[np.int64]
    t_pub_cam_ns: NDArray[np.int64]
    complete: bool

    @property
    def seen(self) -> NDArray[np.bool_]:
        return np.asarray(np.isfinite(self.uv_px).all(axis=1), dtype=np.bool_)

    @property
    def n_seen(self) -> int:
        return int(self.seen.sum())


_NEVER = 2**63 - 1


@dataclass
class _Pending:
    anchor_ns: int
    first_rx_ns: int
    uv_px: NDArray[np.float64]
    t_cam_ns: NDArray[np.int64]
    t_pub_cam_ns: NDArray[np.int64]
    reported: NDArray[np.bool_]


@dataclass
class _InstState:
    pending: list[_Pending] = field(default_factory=list)
    last_emitted_anchor_ns: int | None = None
    last_emitted_reported: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    last_t_by_cam: dict[int, int] = field(default_factory=dict)


class Grouper:
    """Collects observations of instruments across ``camera_ids`` into ``Group``s (see module)."""

    def __init__(
        self,
        camera_ids: Sequence[str],
        window_ns: int,
        camera_timeout_ns: int = DEFAULT_CAMERA_TIMEOUT_NS,
        frame_period_ns: Sequence[int] | None = None,
    ) -> None:
        if len(camera_ids) < 1 or len(set(camera_ids)) != len(camera_ids):
            raise ValueError(f"camera_ids = {list(camera_ids)}: expected distinct camera ids")
        if window_ns <= 0:
            raise ValueError(f"window_ns = {window_ns}; expected a positive window")
        if camera_timeout_ns <= 0:
            raise ValueError(f"camera_timeout_ns = {camera_timeout_ns}; expected > 0")
        if frame_period_ns is not None and (
            len(frame_period_ns) != len(camera_ids) or min(frame_period_ns) <= 0
        ):
            raise ValueError(
                f"frame_period_ns = {list(frame_period_ns)}: expected one positive period "
                f"per camera ({len(camera_ids)})"
            )
        self.camera_ids = tuple(camera_ids)
        self.window_ns = int(window_ns)
        self.camera_timeout_ns = int(camera_timeout_ns)
        self.frame_period_ns = None if frame_period_ns is None else tuple(map(int, frame_period_ns))
        # Per camera: newest capture time placed, and recent receive delays (now - capture).
        self._last_t_cam_ns: dict[int, int] = {}
        self._delays_ns: dict[int, deque[int]] = {}
        self._delay_hi_ns: dict[int, int] = {}
        self._index = {c: i for i, c in enumerate(self.camera_ids)}
        self._last_rx_ns: dict[int, int] = {}
        self._start_ns: int | None = None
        self._insts: dict[str, _InstState] = {}
        self.dropped: dict[str, int] = {"stale": 0, "out_of_order": 0, "unknown_camera": 0}
        # Until when a flush without new frames can emit nothing: no pending window expires and
        # no camera times out before it (a triangulator's timer flushes 200 times a second).
        self._quiet_until_ns = -1

    # -- state
    def live_cameras(self, now_ns: int) -> NDArray[np.bool_]:
        """(C,) cameras that reported within ``camera_timeout_ns`` of ``now_ns``."""
        if self._start_ns is None:
            self._start_ns = now_ns
        live = np.zeros(len(self.camera_ids), dtype=bool)
        for i in range(len(self.camera_ids)):
            t = self._last_rx_ns.get(i, self._start_ns)
            live[i] = now_ns - t <= self.camera_timeout_ns
        return live

    @property
    def n_pending(self) -> int:
        return sum(len(s.pending) for s in self._insts.values())

    # -- input
    def add(
        self,
        cam: str,
        inst: str,
        uv_px: Sequence[float] | NDArray[np.float64],
        t_ns: int,
        t_pub_ns: int,
        now_ns: int,
    ) -> list[Group]:
        """Add one detection of ``inst`` by ``cam``; returns the groups now ready."""
        return self.add_frame(cam, t_ns, t_pub_ns, {inst: uv_px}, now_ns, others_unseen=False)

    def add_frame(
        self,
        cam: str,
        t_ns: int,
        t_pub_ns: int,
        uv_by_inst: Mapping[str, Sequence[float] | NDArray[np.float64]],
        now_ns: int,
        others_unseen: bool = True,
    ) -> list[Group]:
        """Add one camera frame: its detections, and (``others_unseen``) that every other known
        instrument was not seen in it, so their groups need not wait for this camera."""
        if self._start_ns is None:
            self._start_ns = now_ns
        c = self._index.get(cam)
        if c is None:
            self.dropped["unknown_camera"] += 1
            return []
        self._last_rx_ns[c] = now_ns
        self._quiet_until_ns = -1
        if t_ns > self._last_t_cam_ns.get(c, -_NEVER):
            self._last_t_cam_ns[c] = t_ns
            delays = self._delays_ns.setdefault(c, deque(maxlen=LATENCY_FRAMES))
            delays.append(now_ns - t_ns)
            self._delay_hi_ns[c] = max(delays)
        out: list[Group] = []
        for inst, uv in uv_by_inst.items():
            st = self._insts.setdefault(inst, _InstState())
            out += self._place(
                st, inst, c, np.asarray(uv, dtype=np.float64), t_ns, t_pub_ns, now_ns
            )
        if others_unseen:
            for inst, st in list(self._insts.items()):
                if inst not in uv_by_inst:
                    out += self._place(st, inst, c, None, t_ns, t_pub_ns, now_ns)
        out += self.flush(now_ns)
        return out

    def _place(
        self,
        st: _InstState,
        inst: str,
        c: int,
        uv: NDArray[np.float64] | None,
        t_ns: int,
        t_pub_ns: int,
        now_ns: int,
    ) -> list[Group]:
        last = st.last_t_by_cam.get(c)
        if last is not None and t_ns <= last:
            if uv is not None:
                self.dropped["out_of_order"] += 1
            return []
        if (
            st.last_emitted_anchor_ns is not None
            and t_ns <= st.last_emitted_anchor_ns + self.window_ns
            and not st.last_emitted_reported[c]
        ):
            if uv is not None:
                self.dropped["stale"] += 1
            return []
        st.last_t_by_cam[c] = t_ns
        target = None
        for g in st.pending:
            if abs(t_ns - g.anchor_ns) <= self.window_ns and not g.reported[c]:
                target = g
                break
        if target is None:
            C = len(self.camera_ids)
            target = _Pending(
                anchor_ns=t_ns,
                first_rx_ns=now_ns,
                uv_px=np.full((C, 2), np.nan),
                t_cam_ns=np.zeros(C, dtype=np.int64),
                t_pub_cam_ns=np.zeros(C, dtype=np.int64),
                reported=np.zeros(C, dtype=bool),
            )
            st.pending.append(target)
            st.pending.sort(key=lambda g: g.anchor_ns)
        target.reported[c] = True
        if uv is not None:
            target.uv_px[c] = uv
            target.t_cam_ns[c] = t_ns
            target.t_pub_cam_ns[c] = t_pub_ns
        return []

    def flush(self, now_ns: int) -> list[Group]:
        """Emit every group that is complete or whose window has expired (in capture order)."""
        if now_ns < self._quiet_until_ns:
            return []
        live = self.live_cameras(now_ns)
        out: list[Group] = []
        waiting_ns: list[int] = []  # the deadlines of the groups left pending
        for inst, st in self._insts.items():
            ready_upto = -1
            deadlines = [self._deadline_ns(g, live) for g in st.pending]
            for k, deadline in enumerate(deadlines):
                if deadline is None or now_ns >= deadline:
                    ready_upto = k
            waiting_ns += [d for d in deadlines[ready_upto + 1 :] if d is not None]
            if ready_upto < 0:
                continue
            for g, deadline in zip(st.pending[: ready_upto + 1], deadlines, strict=False):
                complete = deadline is None
                if st.last_emitted_anchor_ns is None or g.anchor_ns >= st.last_emitted_anchor_ns:
                    st.last_emitted_anchor_ns = g.anchor_ns
                    st.last_emitted_reported = g.reported
                seen = np.isfinite(g.uv_px).all(axis=1)
                if not seen.any():
                    continue  # every camera reported the instrument unseen: nothing to emit
                out.append(
                    Group(
                        inst=inst,
                        t_ns=g.anchor_ns + round(float(np.mean(g.t_cam_ns[seen] - g.anchor_ns))),
                        uv_px=g.uv_px,
                        t_cam_ns=g.t_cam_ns,
                        t_pub_cam_ns=g.t_pub_cam_ns,
                        complete=complete,
                    )
                )
            del st.pending[: ready_upto + 1]
        self._quiet_until_ns = self._next_change_ns(live, waiting_ns)
        return out

    def _next_change_ns(self, live: NDArray[np.bool_], waiting_ns: list[int]) -> int:
        """The first instant a flush could emit more: a pending group's deadline (``waiting_ns``)
        or a live camera timing out (which completes the groups waiting for it)."""
        if not waiting_ns:
            return _NEVER  # nothing pending: nothing to emit until a frame comes
        start = self._start_ns if self._start_ns is not None else 0
        timeouts = [
            self._last_rx_ns.get(i, start) + self.camera_timeout_ns + 1
            for i in range(len(self.camera_ids))
            if live[i]
        ]
        return min(waiting_ns + timeouts)

    def _deadline_ns(self, g: _Pending, live: NDArray[np.bool_]) -> int | None:
        """When ``g`` is emitted without the cameras still missing; None: nothing is missing (every
        live camera reported, or has no frame within ``g``'s window)."""
        expected_ns = -1
        missing = False
        for c in np.flatnonzero(live & ~g.reported):
            arrival_ns = self._expected_arrival_ns(int(c), g.anchor_ns)
            if arrival_ns is None:
                continue  # its frames fall outside this group's window
            missing = True
            expected_ns = max(expected_ns, arrival_ns)
        if not missing:
            return None
        window_end_ns = g.first_rx_ns + self.window_ns
        if expected_ns > g.first_rx_ns + MAX_WAIT_WINDOWS * self.window_ns:
            return window_end_ns  # too late to be worth waiting for: one window, as for a miss
        return max(window_end_ns, expected_ns)

    def _expected_arrival_ns(self, c: int, anchor_ns: int) -> int | None:
        """Receive time by which camera ``c``'s frame within the window of ``anchor_ns`` should be
        here; None when its next frames fall outside that window; -1 when unknown (no period or
        history: the window alone decides)."""
        if self.frame_period_ns is None:
            return -1
        last_ns = self._last_t_cam_ns.get(c)
        delay_ns = self._delay_hi_ns.get(c)
        if last_ns is None or delay_ns is None:
            return -1
        period_ns = self.frame_period_ns[c]
        # Its first frame after the last one placed that is not before the window's start.
        k = max(1, -(-(anchor_ns - self.window_ns - last_ns) // period_ns))
        t_next_ns = last_ns + k * period_ns
        if t_next_ns > anchor_ns + self.window_ns + PREDICTION_SLACK_NS:
            return None
        return t_next_ns + delay_ns + PREDICTION_SLACK_NS
