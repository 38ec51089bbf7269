"""Fusion across time: one tip estimate from marker observations taken at different instants.

Pure core (numpy in and out, no zenoh, no clock reads). Phones are free-running: each camera's
frame is taken at its own instant, and under a rolling shutter each row at its own. So there is
no "frame set" to triangulate; instead every observation (one camera, one marker, one instant) is
a measurement of its own in an extended Kalman filter:

- state ``[x, y, z, vx, vy, vz]`` (box frame, mm and mm/s), constant velocity with white
  acceleration of variance ``accel_var_mm2_s4`` (``Q`` of the piecewise-white-noise model); the
  velocity decays with ``velocity_tau_s`` so a direction no camera observes (along the ray of the
  only camera that sees the marker) stays put instead of running away;
- measurement: the marker's pixel ``uv_px`` (2,), predicted by the camera model's ``project_box``
  (any model: pinhole with distortion, OCamCalib) with its Jacobian (``project_box_jacobian``:
  analytic for the pinhole, central differences otherwise), noise ``sigma_px``;
- time of a measurement: the row time ``t_ns + (v / (H - 1) - 0.5) * readout_ms``
  (``portcas.capture`` conventions: ``t_ns`` is the frame's mid-exposure time of its middle row,
  every camera in the box's shared clock);
- observations that arrive out of time order (within ``reorder_ms``) are fused in order: the
  filter rolls back to the last state before the late one and re-applies the newer ones;
- gating on the prior: ``d^2 = y^T S^-1 y`` with ``d > gate_sigma`` rejected;
  ``max_rejections`` rejections in a row (the marker jumped) or no accepted observation for
  ``lost_timeout_s`` start a new track;
- a track starts from a triangulation: the least-squares intersection of the rays of the latest
  observation of every camera within ``init_window_ms`` (at least two cameras);
- a marker seen by one camera only still corrects the estimate (two of three directions).

Cameras that keep disagreeing (``CameraHealth``): for every observation the innovation ``y`` is
compared with the predicted image velocity ``g = J v``; a camera whose stamps are ``tau`` late
shows ``y ~ -g tau``, so ``tau = -sum(g.y) / sum(g.g)`` (exponentially forgotten) is its apparent
lag (only from predictions shorter than ``health_max_gap_ms``: over a longer gap the error is the
motion model's, not the camera's). A camera lagging the others' median by more than ``downweight_lag_ms`` gets its noise raised
(``downweight_factor``), by more than ``exclude_lag_ms`` (or rejected by the gate more than
``exclude_reject_frac`` of the time while the others are not) it is excluded: its observations
are still evaluated, so it comes back once it agrees again. Never so many that fewer than two
trusted cameras remain.

Entry points: ``Fusion.add(obs)`` (live, one observation at a time), ``Fusion.predict`` (a pose at
any instant), and ``fuse_offline(box, observations)``.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from portcas.bounds import bounded, check_bounds
from portcas.box import Box
from portcas.camera import Camera
from portcas.errors import ConfigError

FloatArray = NDArray[np.float64]

__all__ = [
    "CAMERA_STATES",
    "CameraHealth",
    "Fused",
    "Fusion",
    "FusionConfig",
    "ObservationLike",
    "fuse_offline",
    "readout_ms",
    "row_time_ns",
]

NS_PER_S = 1_000_000_000
CAMERA_STATES = ("ok", "downweighted", "excluded")
# sqrt of the 99.9 % quantile of chi-square with 2 degrees of freedom (13.82).
GATE_CHI2_2_999 = math.sqrt(13.815510557964274)
_HUBER_PX = 3.0
_INIT_WINDOW_SCALES = (1.0, 3.0, 6.0)


class ObservationLike(Protocol):
    """One camera saw one instrument's marker: ``portcas.observation.Observation`` or alike."""

    @property
    def cam(self) -> str: ...

    @property
    def inst(self) -> str: ...

    @property
    def t_ns(self) -> int: ...

    @property
    def uv_px(self) -> Any: ...


@dataclass(frozen=True)
class FusionConfig:
    """Tuning of the fusion (validated; raises ``ConfigError``)."""

    accel_var_mm2_s4: float = bounded(2.0e6, gt=0)
    velocity_tau_s: float = bounded(0.2, gt=0)
    sigma_px: float = bounded(0.4, gt=0)
    gate_sigma: float = bounded(GATE_CHI2_2_999, gt=0)
    max_rejections: int = bounded(6, ge=1)
    init_window_ms: float = bounded(40.0, gt=0)
    init_max_residual_px: float = bounded(8.0, gt=0)
    init_pos_var_mm2: float = bounded(1.0, gt=0)
    init_vel_var_mm2_s2: float = bounded(150.0**2, gt=0)
    reorder_ms: float = bounded(150.0, gt=0)
    predict_timeout_s: float = bounded(0.1, gt=0)
    lost_timeout_s: float = bounded(0.5, gt=0)
    health_forget: float = bounded(0.97, ge=0.5, lt=1)
    health_window: int = bounded(60, ge=5)
    health_max_gap_ms: float = bounded(50.0, gt=0)
    downweight_lag_ms: float = bounded(6.0, gt=0)
    exclude_lag_ms: float = bounded(15.0, gt=0)
    lag_min_evidence_px_s: float = bounded(300.0, gt=0)
    downweight_factor: float = bounded(9.0, gt=0)
    exclude_reject_frac: float = bounded(0.6, gt=0, le=1)

    def __post_init__(self) -> None:
        check_bounds(self, "fusion config: ")
        if self.predict_timeout_s >= self.lost_timeout_s:
            raise ConfigError("fusion config: predict_timeout_s must be < lost_timeout_s")


@dataclass(frozen=True)
class Fused:
    """The tip of ``inst`` at ``t_ns`` after fusing the observation of ``cam`` taken then.

    ``accepted``: the observation corrected the estimate; ``event``: ``init``, ``update``,
    ``rejected`` (gate), ``excluded`` (camera not trusted), ``waiting`` (no track yet; ``p_mm``
    NaN), ``late`` (older than the reorder window; not used), ``predict`` (from ``predict``).
    """

    inst: str
    t_ns: int
    p_mm: FloatArray
    v_mm_s: FloatArray
    cov_mm2: FloatArray
    status: str
    cam: str
    accepted: bool
    event: str
    residual_px: float = math.nan

    @property
    def ok(self) -> bool:
        return bool(np.all(np.isfinite(self.p_mm)))


def readout_ms(cam: Camera) -> float:
    """The camera's rolling-shutter readout (top to bottom row), 0 for a global shutter."""
    capture = getattr(cam, "capture", None)
    value = getattr(capture, "readout_ms", None)
    if value is None:
        value = getattr(cam, "readout_ms", 0.0)
    return float(value or 0.0)


def row_time_ns(t_ns: int, v_px: float, height_px: int, readout: float) -> int:
    """Mid-exposure time of row ``v_px`` of a frame stamped ``t_ns`` (its middle row)."""
    if readout <= 0.0 or height_px < 2:
        return int(t_ns)
    return int(t_ns) + round((v_px / (height_px - 1) - 0.5) * readout * 1e6)


# The filter's maths works on plain floats: a step is a handful of 6x6 and 2x2 products, where
# numpy's per-call overhead (about 1 us a call) costs more than the arithmetic. The state is a
# 6-tuple and the covariance a tuple of six 6-tuples (immutable, so snapshots share them).
Vec = tuple[float, ...]
Mat = tuple[tuple[float, ...], ...]
# (g, y) of one observation for the camera-health lag: predicted image velocity, innovation.
_Judged = tuple[tuple[float, float], tuple[float, float]]


def _transition(dt_s: float, tau_s: float) -> tuple[float, float]:
    """``F = [[I, a I], [0, e I]]``: position gain ``a`` of the velocity and its decay ``e``."""
    e = math.exp(-abs(dt_s) / tau_s)
    return math.copysign(tau_s * (1.0 - e), dt_s), e


def _predict_x(x: Vec, a: float, e: float) -> Vec:
    return (x[0] + a * x[3], x[1] + a * x[4], x[2] + a * x[5], e * x[3], e * x[4], e * x[5])


def _predict(x: Vec, P: Mat, dt_s: float, dt_q_s: float, cfg: FusionConfig) -> tuple[Vec, Mat]:
    """``F x`` and ``F P F^T + Q(dt_q_s)`` (piecewise white acceleration, per axis
    ``[[dt^4/4, dt^3/2], [dt^3/2, dt^2]] * var``)."""
    a, e = _transition(dt_s, cfg.velocity_tau_s)
    var = cfg.accel_var_mm2_s4
    qpp, qpv, qvv = 0.25 * dt_q_s**4 * var, 0.5 * dt_q_s**3 * var, dt_q_s**2 * var
    # F P: rows 0-2 are P[i] + a P[i+3], rows 3-5 are e P[i]; then (F P) F^T the same by columns
    # (written out: the same sums as the loops over i and j, without their overhead).
    rows = []
    for i in range(6):
        if i < 3:
            p, q = P[i], P[i + 3]
            r0, r1, r2 = p[0] + a * q[0], p[1] + a * q[1], p[2] + a * q[2]
            r3, r4, r5 = p[3] + a * q[3], p[4] + a * q[4], p[5] + a * q[5]
            add_p, add_v = qpp, qpv
        else:
            p = P[i]
            r0, r1, r2, r3, r4, r5 = e * p[0], e * p[1], e * p[2], e * p[3], e * p[4], e * p[5]
            add_p, add_v = qpv, qvv
        row = [r0 + a * r3, r1 + a * r4, r2 + a * r5, e * r3, e * r4, e * r5]
        k = i % 3
        row[k] += add_p
        row[k + 3] += add_v
        rows.append(tuple(row))
    return _predict_x(x, a, e), tuple(rows)


def _as_vec(a: Any) -> Vec:
    return tuple(float(v) for v in np.ravel(a))


def intersect_rays(cams: Sequence[Camera], uv_px: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares intersection of the rays of ``uv_px`` (C, 2) in ``cams``; and its worst
    reprojection error (px). NaN point when the rays are (nearly) parallel."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam, uv in zip(cams, uv_px, strict=True):
        t = cam.rays_box(uv[None, :])[0]
        P = np.eye(3) - np.outer(t, t)
        A += P
        b += P @ cam.pose.position_mm
    if np.linalg.eigvalsh(A)[0] < 1e-8:
        return np.full(3, np.nan), math.inf
    p: FloatArray = np.asarray(np.linalg.solve(A, b), dtype=np.float64)
    err = max(
        float(np.linalg.norm(cam.project_box(p[None, :])[0] - uv))
        for cam, uv in zip(cams, uv_px, strict=True)
    )
    return p, err if math.isfinite(err) else math.inf


@dataclass
class CameraHealth:
    """How well one camera agrees with the fused estimate (see the module docstring)."""

    cam: str
    sum_gy: float = 0.0
    sum_gg: float = 0.0
    outcomes: deque[bool] = field(default_factory=lambda: deque(maxlen=60))
    state: str = "ok"
    n_rejected: int = 0
    n_used: int = 0

    @property
    def lag_ms(self) -> float:
        """Apparent lag of this camera's stamps (ms; positive: stamped later than seen)."""
        if self.sum_gg <= 0:
            return math.nan
        return -1e3 * self.sum_gy / self.sum_gg

    def evidence_px_s(self) -> float:
        return math.sqrt(self.sum_gg)

    @property
    def reject_frac(self) -> float:
        return sum(self.outcomes) / len(self.outcomes) if self.outcomes else 0.0


@dataclass
class _Snapshot:
    t_ns: int
    x: Vec
    P: Mat
    t_accept_ns: int
    rejections: int
    initialised: bool


_ZERO6: Vec = (0.0,) * 6
_EYE6: Mat = tuple(tuple(float(i == j) for j in range(6)) for i in range(6))


class _Track:
    """One instrument's filter with its rollback history (state and covariance as floats)."""

    def __init__(self, inst: str) -> None:
        self.inst = inst
        self.initialised = False
        self.xs: Vec = _ZERO6
        self.Ps: Mat = _EYE6
        self.t_ns = 0
        self.t_accept_ns = 0
        self.rejections = 0
        # Time-ordered (t_row_ns, cam index, uv) of recent observations and the state after each.
        self.history: deque[tuple[int, int, tuple[float, float], _Snapshot]] = deque()

    @property
    def x(self) -> FloatArray:
        """State ``[p_mm, v_mm_s]`` (6,) as an array."""
        return np.array(self.xs)

    @property
    def P(self) -> FloatArray:
        """Covariance (6, 6) as an array."""
        return np.array(self.Ps)

    def snapshot(self) -> _Snapshot:
        return _Snapshot(
            self.t_ns, self.xs, self.Ps, self.t_accept_ns, self.rejections, self.initialised
        )

    def restore(self, s: _Snapshot) -> None:
        self.t_ns, self.xs, self.Ps = s.t_ns, s.x, s.P
        self.t_accept_ns, self.rejections, self.initialised = (
            s.t_accept_ns,
            s.rejections,
            s.initialised,
        )


class Fusion:
    """Fuses the observations of every instrument of ``box`` (see the module docstring)."""

    def __init__(
        self, box: Box, config: FusionConfig | None = None, skip: str | None = None
    ) -> None:
        self.box = box
        self.config = config or FusionConfig()
        self.cameras = tuple(box.cameras)
        self._cam_index = {c.id: i for i, c in enumerate(self.cameras)}
        self._readout = [readout_ms(c) for c in self.cameras]
        self.tracks = {name: _Track(name) for name in box.instrument_names}
        self.health = {c.id: CameraHealth(c.id) for c in self.cameras}
        for h in self.health.values():
            h.outcomes = deque(maxlen=self.config.health_window)
        self.counters: dict[str, int] = {}
        # Leave-one-out judges: camera c's innovations are measured against a filter that never
        # saw camera c, so a camera that is off cannot hide its error by pulling the estimate
        # (nor make the honest cameras look off). Three cameras or more; judges do not judge.
        self._skip = skip
        self._judges = (
            {c.id: Fusion(box, self.config, skip=c.id) for c in self.cameras}
            if skip is None and len(self.cameras) >= 3
            else {}
        )
        self._judged: _Judged | None = None
        self._unjudged: list[ObservationLike] = []
        # Steps whose estimate nobody reads (a judge learning, newer observations re-applied
        # after a late one) skip building it: a third of a judge step's cost.
        self._quiet = False

    # ------------------------------------------------------------------ public
    def row_time(self, obs: ObservationLike) -> int:
        c = self._cam_index[obs.cam]
        cam = self.cameras[c]
        return row_time_ns(
            obs.t_ns, float(np.asarray(obs.uv_px)[1]), cam.height_px, self._readout[c]
        )

    def add(self, obs: ObservationLike, defer_judges: bool = False) -> Fused:
        """Fuse one observation; the estimate at its row time. ``KeyError``/``ConfigError`` for
        an unknown camera or instrument or a non-finite pixel.

        ``defer_judges``: the leave-one-out judges (two more filter steps) learn ``obs`` only at
        the next ``settle()``, so a live node publishes the pose first. Settle before the next
        frame's observations of the same instrument and the result is the same.
        """
        c = self._cam_index.get(obs.cam)
        if c is None:
            raise ConfigError(
                f"camera {obs.cam!r} is not in the box ({', '.join(self._cam_index)})"
            )
        track = self.tracks.get(obs.inst)
        if track is None:
            raise ConfigError(f"instrument {obs.inst!r} is not in the box")
        try:
            u, v = (float(a) for a in np.ravel(obs.uv_px))
        except (TypeError, ValueError):
            raise ConfigError(f"uv_px = {obs.uv_px!r}: expected 2 finite pixels") from None
        if not (math.isfinite(u) and math.isfinite(v)):
            raise ConfigError(f"uv_px = {obs.uv_px!r}: expected 2 finite pixels")
        uv = (u, v)
        t = self.row_time(obs)
        cfg = self.config
        self._judged = None
        if self._judges:
            self._judged = self._judges[obs.cam].innovation(obs)
            if self.health[obs.cam].state != "excluded":
                self._unjudged.append(obs)
                if not defer_judges:
                    self.settle()
        hist = track.history
        if hist and t < hist[-1][0]:
            # Late observation: roll back to the state before it and re-apply the newer ones.
            if t < hist[0][0] or hist[-1][0] - t > cfg.reorder_ms * 1e6:
                self._count("late")
                return self._fused(track, t, obs.cam, False, "late")
            k = len(hist)
            while k > 0 and hist[k - 1][0] > t:
                k -= 1
            later = [hist.pop() for _ in range(len(hist) - k)][::-1]
            track.restore(hist[-1][3] if hist else later[0][3])
            if not hist:
                track.initialised = False
            out = self._step(track, t, c, uv, first=True)
            self._quiet = True
            try:
                for t_k, c_k, uv_k, _ in later:
                    self._step(track, t_k, c_k, uv_k, first=False)
            finally:
                self._quiet = False
            self._count("reordered")
            return out
        return self._step(track, t, c, uv, first=True)

    def settle(self) -> None:
        """Let the judges learn the observations ``add(..., defer_judges=True)`` left them."""
        pending, self._unjudged = self._unjudged, []
        for obs in pending:
            for cam, judge in self._judges.items():
                if cam != obs.cam:
                    judge._quiet = True
                    try:
                        judge.add(obs)
                    finally:
                        judge._quiet = False

    def innovation(self, obs: ObservationLike) -> _Judged | None:
        """(g, y) of ``obs`` against this filter's prediction, without fusing it: the predicted
        image velocity ``J v`` (px/s) and the innovation (px). None before a track exists."""
        track = self.tracks.get(obs.inst)
        c = self._cam_index.get(obs.cam)
        if track is None or c is None or not track.initialised:
            return None
        t = self.row_time(obs)
        if abs(t - track.t_ns) > self.config.health_max_gap_ms * 1e6:
            return None  # a long prediction measures the motion model, not the camera
        x = _predict_x(
            track.xs, *_transition((t - track.t_ns) / NS_PER_S, self.config.velocity_tau_s)
        )
        u, v, ju, jv = self.cameras[c].project_box_jacobian(x[0:3])
        uv = np.ravel(obs.uv_px)
        y = (float(uv[0]) - u, float(uv[1]) - v)
        if not all(map(math.isfinite, (*y, *ju, *jv))):
            return None
        g = (
            ju[0] * x[3] + ju[1] * x[4] + ju[2] * x[5],
            jv[0] * x[3] + jv[1] * x[4] + jv[2] * x[5],
        )
        return g, y

    def latest(self, inst: str, cam: str = "") -> Fused:
        """The estimate of ``inst`` at its newest fused time (after a late observation)."""
        track = self.tracks[inst]
        return self._fused(track, track.t_ns, cam, True, "reordered")

    def predict(self, inst: str, t_ns: int) -> Fused:
        """The estimate of ``inst`` at ``t_ns`` without committing it (ticks, any instant)."""
        track = self.tracks[inst]
        if not track.initialised:
            return self._fused(track, t_ns, "", False, "waiting")
        dt = (t_ns - track.t_ns) / NS_PER_S
        x, P = _predict(track.xs, track.Ps, dt, abs(dt), self.config)
        status = self._status(track, t_ns)
        return Fused(
            inst,
            int(t_ns),
            np.array(x[0:3]),
            np.array(x[3:6]),
            np.array([r[0:3] for r in P[0:3]]),
            status,
            "",
            False,
            "predict",
        )

    def camera_state(self, cam: str) -> str:
        return self.health[cam].state

    # ------------------------------------------------------------------ internals
    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def _status(self, track: _Track, t_ns: int) -> str:
        gap_s = (t_ns - track.t_accept_ns) / NS_PER_S
        if gap_s > self.config.lost_timeout_s:
            return "lost"
        if gap_s > self.config.predict_timeout_s:
            return "predicting"
        return "tracking"

    def _fused(
        self, track: _Track, t: int, cam: str, accepted: bool, event: str, res: float = math.nan
    ) -> Fused:
        if self._quiet:
            return _UNREAD
        if not track.initialised:
            nan3 = np.full(3, np.nan)
            return Fused(
                track.inst,
                t,
                nan3,
                nan3.copy(),
                np.full((3, 3), np.nan),
                "lost",
                cam,
                False,
                event,
                res,
            )
        P, x = track.Ps, track.xs
        cov = np.array([[0.5 * (P[i][j] + P[j][i]) for j in range(3)] for i in range(3)])
        return Fused(
            track.inst,
            t,
            np.array(x[0:3]),
            np.array(x[3:6]),
            cov,
            self._status(track, t),
            cam,
            accepted,
            event,
            res,
        )

    def _remember(self, track: _Track, t: int, c: int, uv: tuple[float, float]) -> None:
        hist = track.history
        hist.append((t, c, uv, track.snapshot()))
        keep_ms = self.config.reorder_ms
        if not track.initialised:
            keep_ms = max(keep_ms, self.config.init_window_ms * _INIT_WINDOW_SCALES[-1])
        horizon = t - round(keep_ms * 1e6)
        while len(hist) > 1 and hist[1][0] < horizon:
            hist.popleft()

    def _try_init(self, track: _Track, t: int) -> bool:
        """Start the track from the latest observation of each camera within the window; wider
        windows (3x, 6x) when cameras are slow, the residual test keeping a moving marker out."""
        for scale in _INIT_WINDOW_SCALES:
            if self._init_within(track, t, self.config.init_window_ms * scale * 1e6):
                return True
        return False

    def _init_within(self, track: _Track, t: int, window_ns: float) -> bool:
        cfg = self.config
        latest: dict[int, tuple[int, tuple[float, float]]] = {}
        for t_k, c_k, uv_k, _ in track.history:
            if t - t_k <= window_ns:
                latest[c_k] = (t_k, uv_k)
        if len(latest) < 2:
            return False
        # Every camera if they agree, else the largest subset that does (a lying camera must not
        # keep the track from starting); excluded cameras are left out.
        usable = sorted(c for c in latest if self.health[self.cameras[c].id].state != "excluded")
        found = None
        for size in range(len(usable), 1, -1):
            for cs in itertools.combinations(usable, size):
                p, err = intersect_rays(
                    [self.cameras[c] for c in cs], np.array([latest[c][1] for c in cs])
                )
                ok = bool(np.all(np.isfinite(p))) and err <= cfg.init_max_residual_px
                if ok and (found is None or err < found[1]):
                    found = (p, err)
            if found is not None:
                break
        if found is None:
            return False
        p = found[0]
        track.xs = (*_as_vec(p), 0.0, 0.0, 0.0)
        diag = [cfg.init_pos_var_mm2] * 3 + [cfg.init_vel_var_mm2_s2] * 3
        track.Ps = tuple(tuple(diag[i] if i == j else 0.0 for j in range(6)) for i in range(6))
        track.t_ns = t
        track.t_accept_ns = t
        track.rejections = 0
        track.initialised = True
        return True

    def _step(self, track: _Track, t: int, c: int, uv: tuple[float, float], first: bool) -> Fused:
        cfg = self.config
        cam = self.cameras[c]
        cam_id = cam.id
        if track.initialised and (t - track.t_accept_ns) / NS_PER_S > cfg.lost_timeout_s:
            track.initialised = False
        if not track.initialised:
            self._remember(track, t, c, uv)
            if self._try_init(track, t):
                track.history[-1] = (t, c, uv, track.snapshot())
                if first:
                    self._count("init")
                return self._fused(track, t, cam_id, True, "init")
            return self._fused(track, t, cam_id, False, "waiting")
        dt = (t - track.t_ns) / NS_PER_S
        x, P = _predict(track.xs, track.Ps, dt, dt, cfg)
        hu, hv, ju, jv = cam.project_box_jacobian(x[0:3])
        health = self.health[cam_id]
        if not all(map(math.isfinite, (hu, hv, *ju, *jv))):
            self._remember(track, t, c, uv)
            return self._fused(track, t, cam_id, False, "rejected")
        y0, y1 = uv[0] - hu, uv[1] - hv
        weight = cfg.downweight_factor if health.state == "downweighted" else 1.0
        r = cfg.sigma_px**2 * weight
        # H = [J 0]: M = P H^T (6, 2), S = H P H^T + R (2, 2).
        M = [
            (
                Pi[0] * ju[0] + Pi[1] * ju[1] + Pi[2] * ju[2],
                Pi[0] * jv[0] + Pi[1] * jv[1] + Pi[2] * jv[2],
            )
            for Pi in P
        ]
        s00 = ju[0] * M[0][0] + ju[1] * M[1][0] + ju[2] * M[2][0] + r
        s01 = ju[0] * M[0][1] + ju[1] * M[1][1] + ju[2] * M[2][1]
        s10 = jv[0] * M[0][0] + jv[1] * M[1][0] + jv[2] * M[2][0]
        s11 = jv[0] * M[0][1] + jv[1] * M[1][1] + jv[2] * M[2][1] + r
        det = s00 * s11 - s01 * s10
        if not det > 0.0:  # S = H P H^T + R is positive definite unless P went bad
            self._remember(track, t, c, uv)
            return self._fused(track, t, cam_id, False, "rejected")
        # S^-1 = [[i00, i01], [i10, i11]]
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        d2 = y0 * (i00 * y0 + i01 * y1) + y1 * (i10 * y0 + i11 * y1)
        d = math.sqrt(max(d2, 0.0)) if math.isfinite(d2) else math.inf
        res = math.hypot(y0, y1)
        gated = d > cfg.gate_sigma
        if first and self._skip is None:
            judged: _Judged | None
            if self._judges:
                judged = self._judged
            elif abs(dt) > cfg.health_max_gap_ms * 1e-3:
                judged = None
            else:
                judged = (
                    (
                        ju[0] * x[3] + ju[1] * x[4] + ju[2] * x[5],
                        jv[0] * x[3] + jv[1] * x[4] + jv[2] * x[5],
                    ),
                    (y0, y1),
                )
            self._observe_health(health, judged, gated)
        if health.state == "excluded":
            # Not used, but the track advances in time so it stays causal.
            track.xs, track.Ps, track.t_ns = x, P, t
            self._remember(track, t, c, uv)
            if first:
                self._count("excluded")
            return self._fused(track, t, cam_id, False, "excluded", res)
        if gated:
            track.rejections += 1
            if first:
                health.n_rejected += 1
                self._count("rejected_by_gate")
            if track.rejections >= cfg.max_rejections:
                track.initialised = False
                self._remember(track, t, c, uv)
                if self._try_init(track, t):
                    track.history[-1] = (t, c, uv, track.snapshot())
                    if first:
                        self._count("reinit")
                    return self._fused(track, t, cam_id, True, "init", res)
                return self._fused(track, t, cam_id, False, "rejected", res)
            track.xs, track.Ps, track.t_ns = x, P, t
            self._remember(track, t, c, uv)
            return self._fused(track, t, cam_id, False, "rejected", res)
        # K = M S^-1; x += K y; P -= K M^T (the Joseph form with the optimal gain), symmetric.
        K = [(m0 * i00 + m1 * i10, m0 * i01 + m1 * i11) for m0, m1 in M]
        x = tuple(xi + k0 * y0 + k1 * y1 for xi, (k0, k1) in zip(x, K, strict=True))
        # Symmetrised: each entry is the mean of (i, j) and (j, i), computed once.
        Pn = [[0.0] * 6 for _ in range(6)]
        for i in range(6):
            Pi, (ki0, ki1), (mi0, mi1) = P[i], K[i], M[i]
            for j in range(i, 6):
                kj, mj = K[j], M[j]
                Pn[i][j] = Pn[j][i] = 0.5 * (
                    (Pi[j] - (ki0 * mj[0] + ki1 * mj[1])) + (P[j][i] - (kj[0] * mi0 + kj[1] * mi1))
                )
        track.xs = x
        track.Ps = tuple(map(tuple, Pn))
        track.t_ns = t
        track.t_accept_ns = t
        track.rejections = 0
        if first:
            health.n_used += 1
            self._count("update")
        self._remember(track, t, c, uv)
        return self._fused(track, t, cam_id, True, "update", res)

    def _observe_health(self, h: CameraHealth, judged: _Judged | None, gated: bool) -> None:
        h.outcomes.append(gated)
        if judged is None:
            self._update_states()
            return
        g, y = judged
        lam = self.config.health_forget
        # Huber weight on the residual of the current lag model: a stray blob (large, in no
        # particular direction) barely moves the lag, a consistent offset still pulls it over.
        lag_s = h.lag_ms / 1e3 if math.isfinite(h.lag_ms) else 0.0
        r = math.hypot(y[0] + g[0] * lag_s, y[1] + g[1] * lag_s)
        w = 1.0 if r <= _HUBER_PX else _HUBER_PX / r
        h.sum_gy = lam * h.sum_gy + w * (g[0] * y[0] + g[1] * y[1])
        h.sum_gg = lam * h.sum_gg + w * (g[0] * g[0] + g[1] * g[1])
        self._update_states()

    def _update_states(self) -> None:
        cfg = self.config
        hs = list(self.health.values())
        lags = {h.cam: h.lag_ms for h in hs if h.evidence_px_s() >= cfg.lag_min_evidence_px_s}
        finite = [v for v in lags.values() if math.isfinite(v)]
        ref = statistics.median(finite) if len(finite) >= 3 else (0.0 if finite else math.nan)
        fracs = [h.reject_frac for h in hs]  # once per camera, not once per pair
        for k, h in enumerate(hs):
            rel = abs(lags[h.cam] - ref) if h.cam in lags and math.isfinite(ref) else 0.0
            others = [fracs[j] for j, o in enumerate(hs) if o is not h and o.outcomes]
            rej_bad = (
                len(h.outcomes) >= 10
                and fracs[k] > cfg.exclude_reject_frac
                and bool(others)
                and max(others) < 0.5 * cfg.exclude_reject_frac
            )
            if rel > cfg.exclude_lag_ms or rej_bad:
                want = "excluded"
            elif rel > cfg.downweight_lag_ms:
                want = "downweighted"
            elif h.state == "excluded" and rel > 0.5 * cfg.downweight_lag_ms:
                want = "downweighted"  # hysteresis: come back through down-weighted
            else:
                want = "ok"
            if want == "excluded":
                trusted = sum(1 for o in hs if o is not h and o.state != "excluded")
                if trusted < 2:
                    want = "downweighted"
            h.state = want


# What a quiet step returns (see ``Fusion._quiet``); never published or compared.
_UNREAD = Fused(
    "",
    0,
    np.full(3, np.nan),
    np.full(3, np.nan),
    np.full((3, 3), np.nan),
    "lost",
    "",
    False,
    "unread",
)


def fuse_offline(
    box: Box, observations: Iterable[ObservationLike], config: FusionConfig | None = None
) -> list[Fused]:
    """Fuse recorded observations (any order) into estimates, one per observation, in time order.

    Each estimate is at its observation's row time; compare it with the truth at ``t_ns``.
    """
    fusion = Fusion(box, config)
    obs = list(observations)
    obs.sort(key=lambda o: (fusion.row_time(o), o.cam, o.inst))
    return [fusion.add(o) for o in obs]
