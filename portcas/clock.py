"""One clock for the box: NTP-style offset estimation between a camera host and the router host.

Pure maths (no zenoh): the exchange itself lives in ``portcas.clocksync``.

One exchange gives four timestamps: ``t1`` the client sends (client clock), ``t2`` the server
receives and ``t3`` it replies (server clock), ``t4`` the client receives (client clock). With the
server clock ``S = C + offset``:

- ``offset = ((t2 - t1) + (t3 - t4)) / 2`` and ``delay = (t4 - t1) - (t3 - t2)`` (RFC 5905 §8);
- whatever the asymmetry of the two paths, the true offset lies within ``offset +- delay / 2``,
  so the exchange with the smallest delay of a burst is the most trustworthy (min-delay filter);
- drift: a weighted straight line through the min-delay offsets of successive bursts, so the
  offset at any instant is extrapolated rather than held.

``ClockEstimator.to_shared(t_local_ns)`` maps a local stamp into the shared clock.
``HostClock`` is a host clock with a chosen offset and drift (virtual cameras, tests): a real
phone's clock is simply ``time.time_ns``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ClockEstimate",
    "ClockEstimator",
    "ClockSample",
    "HostClock",
    "offset_delay",
]

NS_PER_S = 1_000_000_000
# A burst's best exchange must not be older than this to count as the current estimate.
DEFAULT_STALE_S = 30.0
# |drift| above this is reported as drifting (a phone crystal is 10-50 ppm; NTP keeps it < 1).
DEFAULT_DRIFT_WARN_PPM = 100.0


def offset_delay(t1_ns: int, t2_ns: int, t3_ns: int, t4_ns: int) -> tuple[float, float]:
    """(offset_ns, delay_ns) of one exchange: server clock minus client clock, and round trip
    minus the server's processing time."""
    offset = ((t2_ns - t1_ns) + (t3_ns - t4_ns)) / 2.0
    delay = float((t4_ns - t1_ns) - (t3_ns - t2_ns))
    return offset, delay


@dataclass(frozen=True)
class ClockSample:
    """One exchange (see the module docstring)."""

    t1_ns: int
    t2_ns: int
    t3_ns: int
    t4_ns: int

    @property
    def offset_ns(self) -> float:
        return offset_delay(self.t1_ns, self.t2_ns, self.t3_ns, self.t4_ns)[0]

    @property
    def delay_ns(self) -> float:
        return offset_delay(self.t1_ns, self.t2_ns, self.t3_ns, self.t4_ns)[1]

    @property
    def valid(self) -> bool:
        """Causal (t4 >= t1, t3 >= t2) and a non-negative delay."""
        return self.t4_ns >= self.t1_ns and self.t3_ns >= self.t2_ns and self.delay_ns >= 0


@dataclass(frozen=True)
class ClockEstimate:
    """The offset (server - local) at ``t_local_ns`` with its uncertainty and the drift.

    ``status``: ``"unknown"`` (no valid exchange yet, or the last one is stale), ``"drifting"``
    (|drift| above the warning level), else ``"ok"``.
    """

    t_local_ns: int
    offset_ns: float
    uncertainty_ns: float
    drift_ppm: float
    n_bursts: int
    age_s: float
    status: str

    @property
    def known(self) -> bool:
        return self.status != "unknown"


@dataclass
class ClockEstimator:
    """Min-delay filtered offset with a drift line over the last ``history`` bursts."""

    history: int = 30
    stale_s: float = DEFAULT_STALE_S
    drift_warn_ppm: float = DEFAULT_DRIFT_WARN_PPM
    min_drift_span_s: float = 5.0
    _points: deque[tuple[int, float, float]] = field(default_factory=deque)  # (t, offset, delay)
    rejected: int = 0
    # The drift line and best recent delay of the current points: every stamp a node converts
    # asks for them, while the points change only once per burst (a few seconds).
    _fitted: tuple[float, float, float, int, float] | None = field(default=None, repr=False)

    def add_burst(self, samples: Sequence[ClockSample]) -> ClockSample | None:
        """Keep the burst's smallest-delay valid exchange; returns it (None if none was valid)."""
        good = [s for s in samples if s.valid]
        self.rejected += len(samples) - len(good)
        if not good:
            return None
        best = min(good, key=lambda s: s.delay_ns)
        # Time of the estimate: the middle of the exchange on the local clock.
        t_mid = best.t1_ns + (best.t4_ns - best.t1_ns) // 2
        if self._points and t_mid <= self._points[-1][0]:
            self._points.clear()  # local clock stepped back: start over
        self._points.append((t_mid, best.offset_ns, best.delay_ns))
        while len(self._points) > self.history:
            self._points.popleft()
        self._fitted = None
        return best

    def _fit(self) -> tuple[float, float, float, int]:
        """(offset at the last point, slope, residual rms, n) of the weighted drift line."""
        t = np.array([p[0] for p in self._points], dtype=np.float64)
        off = np.array([p[1] for p in self._points])
        d = np.array([p[2] for p in self._points])
        n = len(t)
        t_last = t[-1]
        span_s = (t_last - t[0]) / NS_PER_S
        if n < 3 or span_s < self.min_drift_span_s:
            # Too short for a slope: the min-delay offsets of the last few bursts, best first.
            k = int(np.argmin(d[-3:])) + n - min(n, 3)
            return float(off[k]), 0.0, 0.0, n
        # Weights: exchanges with a shorter delay bound the offset more tightly.
        w = 1.0 / np.maximum(d, 1e3) ** 2
        x = (t - t_last) / NS_PER_S
        X = np.stack([np.ones(n), x], axis=1)
        Wx = X * w[:, None]
        coef = np.linalg.solve(X.T @ Wx, Wx.T @ off)
        res = off - X @ coef
        rms = math.sqrt(float(np.sum(w * res * res) / np.sum(w)))
        return float(coef[0]), float(coef[1]), rms, n

    def estimate(self, t_local_ns: int | None = None) -> ClockEstimate:
        """The estimate extrapolated to ``t_local_ns`` (default: now on ``time.time_ns``)."""
        t = time.time_ns() if t_local_ns is None else int(t_local_ns)
        if not self._points:
            return ClockEstimate(t, math.nan, math.nan, math.nan, 0, math.inf, "unknown")
        if self._fitted is None:
            best_delay = min(p[2] for p in list(self._points)[-3:])
            self._fitted = (*self._fit(), best_delay)
        off_last, slope_ns_per_s, rms, n, best_delay = self._fitted
        t_last = self._points[-1][0]
        dt_s = (t - t_last) / NS_PER_S
        offset = off_last + slope_ns_per_s * dt_s
        # Half the best recent delay bounds the asymmetry error; the fit's scatter and an
        # extrapolation allowance (10 % of the drift correction) add to it.
        unc = math.hypot(best_delay / 2.0, rms) + 0.1 * abs(slope_ns_per_s * dt_s)
        drift_ppm = slope_ns_per_s / 1e3
        age_s = abs(dt_s)
        status = "ok"
        if age_s > self.stale_s:
            status = "unknown"
        elif abs(drift_ppm) > self.drift_warn_ppm:
            status = "drifting"
        return ClockEstimate(t, offset, unc, drift_ppm, n, age_s, status)

    def to_shared(self, t_local_ns: int) -> int:
        """``t_local_ns`` in the shared clock (unchanged while the offset is unknown, or smaller
        than its uncertainty: on the router host itself the measured offset is noise)."""
        est = self.estimate(t_local_ns)
        if not math.isfinite(est.offset_ns) or abs(est.offset_ns) <= est.uncertainty_ns:
            return int(t_local_ns)
        return int(t_local_ns) + round(est.offset_ns)


@dataclass
class HostClock:
    """A host clock ``offset_ns`` ahead of ``time.time_ns`` and running ``drift_ppm`` fast.

    Virtual cameras stamp their frames with it, so the segmenter's clock exchange sees exactly the
    offset a phone with that clock would have.
    """

    offset_ns: int = 0
    drift_ppm: float = 0.0
    _ref_ns: int = field(default_factory=time.time_ns)

    def now_ns(self) -> int:
        t = time.time_ns()
        return t + self.offset_ns + round((t - self._ref_ns) * self.drift_ppm * 1e-6)

    def to_true(self, t_host_ns: int) -> int:
        """The ``time.time_ns`` instant at which this clock read ``t_host_ns`` (tests, truth)."""
        x = t_host_ns - self.offset_ns - self._ref_ns
        return self._ref_ns + round(x / (1.0 + self.drift_ppm * 1e-6))
