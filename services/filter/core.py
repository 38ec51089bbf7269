"""Kalman filter for one instrument tip: smoothing, outlier gating and dropout bridging.

Pure core: numpy arrays and dataclasses in and out, no zenoh, no clocks. filterpy's
``KalmanFilter`` does the algebra; ``TipFilter`` is our interface around it.

State layout (box frame, millimetres, seconds), ``order_by_dim=False`` i.e. grouped by derivative:

* ``model="cv"`` (constant velocity), 6 states: ``[x, y, z, vx, vy, vz]`` in mm and mm/s.
* ``model="ca"`` (constant acceleration), 9 states: ``[x, y, z, vx, vy, vz, ax, ay, az]`` in mm,
  mm/s and mm/s^2.

Measurement: the triangulated tip ``z_mm`` (3,) with covariance ``R_mm2`` (3, 3); H = [I 0 (0)].

Why two models. A single constant-velocity filter cannot be both quiet at rest and quick on a
reach. Reducing jitter 3x means averaging about 9 frames for a model that knows the tip is still,
but about 36 frames for a CV model (the end point of a fitted line is 2x noisier than a mean), and
a CV filter that slow trails a 40 mm reach by millimetres and its gate throws the reach away
(benchmarks/filter_quality.py at 30 Hz, sigma 0.3 mm: plain CV with q = 10 mm^2/s^4 reduces jitter
2.8x but has 3.4 mm RMS error on 40 mm minimum-jerk reaches, with q = 100 it re-initialised 16
times over 8 reaches; q = 1e5 follows reaches but reduces jitter only 1.2x; the default below
reduces jitter 5.4x with 0.46 mm RMS on reaches, raw 0.49 mm). So each ``TipFilter`` runs an
interacting multiple model (IMM) estimator of two filterpy ``KalmanFilter`` s on the same state:

* "rest": velocity (and acceleration) forced to zero, position a slow random walk of variance
  ``rest_var_mm2_s`` per second;
* "move": CV (or CA) with ``accel_var_mm2_s4``. Q is
  ``Q_discrete_white_noise(order, dt_s, accel_var_mm2_s4, block_size=3, order_by_dim=False)``: for
  ``cv`` the variance of the piecewise-constant white acceleration, for ``ca`` of the per-step
  change of acceleration; mm^2/s^4 both.

The estimate is the probability-weighted mix; the models swap with mean sojourn times
``rest_tau_s`` / ``move_tau_s``. ``rest_model=False`` gives the plain single Kalman filter.

Each ``step(t_ns, z_mm, R_mm2)``:

1. builds F, Q and the mode-switch matrix from the measured ``dt_s`` since the last state
   (variable frame timing);
2. takes R from the triangulator's covariance, eigenvalues floored at ``R_floor_mm2``, or
   ``R_default_mm2`` times I when none is given; then raises each axis to at least the noise
   measured from the data itself (``noise_var_mm2``; ``noise_estimate=False`` to trust R alone);
3. gates on the prior, before updating: d = sqrt(y^T S^-1 y), S = H P^- H^T + R, taking the
   smallest d over the models (an outlier is what no model explains). A measurement with
   d > ``gate_sigma`` (default sqrt(chi2_3(0.99)) = 3.368) is rejected and treated like no
   measurement, except that ``max_rejections`` rejections in a row re-initialise the filter on
   the measurement: the instrument really jumped;
4. bridges dropouts: with no accepted measurement for more than ``predict_timeout_s`` the status
   is ``"predicting"`` (prediction only: the models are merged, the covariance grows, the velocity
   decays with time constant ``damping_tau_s``); after ``lost_timeout_s`` it is ``"lost"``: the
   position is held and the velocity reported as zero. The next measurement re-initialises.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from portcas.errors import ConfigError

__all__ = [
    "GATE_CHI2_3_099",
    "FilterBank",
    "FilterConfig",
    "FilterOutput",
    "TipFilter",
    "shaft_direction",
]

# sqrt of the 99 % quantile of the chi-square distribution with 3 degrees of freedom (11.345).
GATE_CHI2_3_099 = math.sqrt(11.344866730144373)
NS_PER_S = 1_000_000_000
STATUSES = ("tracking", "predicting", "lost")
# Shaft direction reported when the tip sits on the port (or is not finite): straight down (-z),
# into the box, which is where a shaft through a port in the lid points.
DEFAULT_SHAFT_DIR = np.array([0.0, 0.0, -1.0])
# Variance kept on the zeroed derivatives of the rest model so its covariance stays positive.
_REST_DERIV_VAR = 1e-9
# Median of the chi-square distribution with 1 degree of freedom.
_CHI2_1_MEDIAN = 0.454936423119572


@dataclass(frozen=True)
class FilterConfig:
    """Tuning of one tip filter. Validated on construction (raises ``ConfigError``).

    Defaults are tuned for 30 Hz triangulation with 0.3-1 mm noise (``benchmarks/filter_quality.py``).
    """

    model: str = "cv"
    accel_var_mm2_s4: float = 3.0e5
    rest_model: bool = True
    rest_var_mm2_s: float = 3.0e-3
    rest_tau_s: float = 3.0
    move_tau_s: float = 1.0
    gate_sigma: float = GATE_CHI2_3_099
    max_rejections: int = 5
    R_floor_mm2: float = 0.05**2
    R_default_mm2: float = 0.5**2
    predict_timeout_s: float = 0.100
    lost_timeout_s: float = 0.500
    damping_tau_s: float = 0.150
    init_vel_var_mm2_s2: float = 100.0**2
    init_acc_var_mm2_s4: float = 1000.0**2
    noise_estimate: bool = True
    noise_window: int = 150
    noise_min_samples: int = 15

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, value: object, expected: str) -> None:
            if not ok:
                raise ConfigError(f"filter config: {name} = {value!r}; expected {expected}")

        need(self.model in ("cv", "ca"), "model", self.model, '"cv" or "ca"')
        for name in (
            "accel_var_mm2_s4",
            "rest_var_mm2_s",
            "rest_tau_s",
            "move_tau_s",
            "R_floor_mm2",
            "R_default_mm2",
            "init_vel_var_mm2_s2",
            "init_acc_var_mm2_s4",
            "damping_tau_s",
        ):
            v = getattr(self, name)
            ok = (
                isinstance(v, int | float)
                and not isinstance(v, bool)
                and math.isfinite(v)
                and v > 0
            )
            need(ok, name, v, "a finite number > 0")
        need(0 < self.gate_sigma < 1e3, "gate_sigma", self.gate_sigma, "0 < gate_sigma < 1000")
        need(
            isinstance(self.max_rejections, int) and self.max_rejections >= 1,
            "max_rejections",
            self.max_rejections,
            "an integer >= 1",
        )
        need(
            0 < self.predict_timeout_s < self.lost_timeout_s,
            "predict_timeout_s",
            self.predict_timeout_s,
            f"0 < predict_timeout_s < lost_timeout_s ({self.lost_timeout_s})",
        )
        need(self.lost_timeout_s <= 60, "lost_timeout_s", self.lost_timeout_s, "at most 60 s")
        need(
            isinstance(self.noise_window, int) and 5 <= self.noise_window <= 10_000,
            "noise_window",
            self.noise_window,
            "an integer 5..10000 (frames)",
        )
        need(
            isinstance(self.noise_min_samples, int)
            and 3 <= self.noise_min_samples <= self.noise_window,
            "noise_min_samples",
            self.noise_min_samples,
            f"an integer 3..noise_window ({self.noise_window})",
        )

    @property
    def order(self) -> int:
        """Number of states per axis (2 for cv, 3 for ca)."""
        return 2 if self.model == "cv" else 3


@dataclass(frozen=True)
class FilterOutput:
    """The filter's estimate at ``t_ns`` after one step.

    ``p_mm`` (3,) tip, ``v_mm_s`` (3,) velocity, ``cov_mm2`` (3, 3) position covariance (NaN before
    the first measurement). ``accepted`` tells whether this step's measurement was used;
    ``mahalanobis`` is its gate distance from the prior (NaN when no gate was computed).
    ``event`` is one of ``init``, ``update``, ``rejected``, ``reinit``, ``stale`` (measurement not
    newer than the last one used), ``predict``, ``hold``, ``none`` (never initialised).
    ``p_rest`` is the probability of the rest model (NaN without it).
    """

    t_ns: int
    p_mm: np.ndarray
    v_mm_s: np.ndarray
    cov_mm2: np.ndarray
    status: str
    accepted: bool
    mahalanobis: float
    event: str
    p_rest: float = math.nan


def _floor_cov(R_mm2: np.ndarray, floor_mm2: float) -> np.ndarray:
    """Symmetrise ``R_mm2`` and raise its eigenvalues to at least ``floor_mm2``."""
    R: np.ndarray = 0.5 * (R_mm2 + R_mm2.T)
    w, V = np.linalg.eigh(R)
    if np.all(w >= floor_mm2):
        return R
    out: np.ndarray = (V * np.maximum(w, floor_mm2)) @ V.T
    return out


def _merge(
    xs: list[np.ndarray], Ps: list[np.ndarray], w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched Gaussian of the mixture sum_j w_j N(xs_j, Ps_j)."""
    x = sum(wj * xj for wj, xj in zip(w, xs, strict=True))
    P = np.zeros_like(Ps[0])
    for wj, xj, Pj in zip(w, xs, Ps, strict=True):
        d = xj - x
        P += wj * (Pj + d @ d.T)
    return np.asarray(x), P


class TipFilter:
    """Kalman filter (IMM of rest + move models) of one instrument tip; see the module docstring."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()
        c = self.config
        self._n = 3 * c.order
        self._H = np.hstack([np.eye(3), np.zeros((3, self._n - 3))])
        self._kinds = ("rest", "move") if c.rest_model else ("move",)
        # filterpy pulls in scipy (0.6-1.2 s of start-up): imported when a Kalman filter is
        # built, so the fusion filter (the default, which needs none) restarts without it.
        from filterpy.common import Q_discrete_white_noise
        from filterpy.kalman import KalmanFilter

        self._white_noise_q = Q_discrete_white_noise
        self._kfs = []
        for _ in self._kinds:
            kf = KalmanFilter(dim_x=self._n, dim_z=3)
            kf.H = self._H.copy()
            self._kfs.append(kf)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next measurement initialises the filter."""
        self._initialised = False
        self._status = "lost"
        self._t_ns = 0  # time of the committed state
        self._t_accept_ns = 0  # time of the last accepted measurement
        self._rejections = 0
        self._mu = np.full(len(self._kinds), 1.0 / len(self._kinds))
        self._x = np.zeros((self._n, 1))
        self._P = np.eye(self._n)
        self._hold_p_mm: np.ndarray | None = None
        self._z_hist: deque[tuple[int, np.ndarray]] = deque(maxlen=2)
        self._noise_d2 = np.zeros((self.config.noise_window, 3))  # ring buffer
        self._noise_n = 0  # samples written so far
        self._noise_var: np.ndarray | None = None  # cached median estimate

    # ------------------------------------------------------------------ properties
    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def status(self) -> str:
        return self._status

    @property
    def last_accept_ns(self) -> int:
        """Capture time of the last accepted measurement (0 before the first)."""
        return self._t_accept_ns

    @property
    def x(self) -> np.ndarray:
        """A copy of the merged state vector (layout in the module docstring)."""
        return self._x.ravel().copy()

    @property
    def P(self) -> np.ndarray:
        """A copy of the merged state covariance."""
        return self._P.copy()

    # ------------------------------------------------------------------ model matrices
    def _F(self, kind: str, dt_s: float) -> np.ndarray:
        k = self.config.order
        F = np.eye(3 * k)
        if kind == "rest":
            F[3:, 3:] = 0.0
            return F
        I3 = np.eye(3)
        F[0:3, 3:6] = dt_s * I3
        if k == 3:
            F[0:3, 6:9] = 0.5 * dt_s * dt_s * I3
            F[3:6, 6:9] = dt_s * I3
        return F

    def _F_damped(self, dt_s: float) -> np.ndarray:
        """Prediction without measurements: velocity (and acceleration) decay exponentially."""
        tau = self.config.damping_tau_s
        e = math.exp(-dt_s / tau)
        F = np.eye(self._n)
        F[0:3, 3:6] = tau * (1.0 - e) * np.eye(3)
        F[3:6, 3:6] = e * np.eye(3)
        if self.config.order == 3:
            F[6:9, 6:9] = e * e * np.eye(3)
        return F

    def _Q(self, kind: str, dt_s: float) -> np.ndarray:
        c = self.config
        if kind == "rest":
            q = np.zeros((self._n, self._n))
            q[0:3, 0:3] = np.eye(3) * c.rest_var_mm2_s * dt_s
            q[3:, 3:] = np.eye(self._n - 3) * _REST_DERIV_VAR
            return q
        return np.asarray(
            self._white_noise_q(
                c.order, dt=dt_s, var=c.accel_var_mm2_s4, block_size=3, order_by_dim=False
            ),
            dtype=np.float64,
        )

    def _switch(self, dt_s: float) -> np.ndarray:
        """Mode transition matrix M[i, j] = P(model j now | model i before) over ``dt_s``."""
        if len(self._kinds) == 1:
            return np.ones((1, 1))
        p_leave_rest = -math.expm1(-dt_s / self.config.rest_tau_s)
        p_leave_move = -math.expm1(-dt_s / self.config.move_tau_s)
        return np.array([[1.0 - p_leave_rest, p_leave_rest], [p_leave_move, 1.0 - p_leave_move]])

    def _R(self, R_mm2: np.ndarray | None) -> np.ndarray:
        c = self.config
        if R_mm2 is None:
            R = np.eye(3) * max(c.R_default_mm2, c.R_floor_mm2)
        else:
            R = np.asarray(R_mm2, dtype=np.float64)
            if R.shape != (3, 3) or not np.all(np.isfinite(R)):
                raise ConfigError(f"R_mm2 of shape {R.shape}: expected a finite 3x3 covariance")
            R = _floor_cov(R, c.R_floor_mm2)
        var = self.noise_var_mm2
        if var is not None:
            R = R + np.diag(np.maximum(var - np.diag(R), 0.0))
        return R

    @property
    def noise_var_mm2(self) -> np.ndarray | None:
        """Measured per-axis noise variance of the measurements (mm^2), ``None`` until known.

        From second divided differences of consecutive measurements (variable dt): for white noise
        of variance s^2, D = 2((z2 - z1)/h2 - (z1 - z0)/h1)/(h1 + h2) has variance s^2 * sum(c^2)
        with c = (2/(h1(h1+h2)), -2/(h1 h2), 2/(h2(h1+h2))). The median of D^2 / sum(c^2) over the
        last ``noise_window`` frames, divided by the chi2_1 median 0.455, estimates s^2 robustly
        (outliers and short reaches barely move a median). R is raised to at least this on each
        axis, so a triangulator that under-states its covariance cannot make the gate throw away
        good measurements (measured: R declared 6x too small made jitter 2.5x *worse* than raw).
        """
        c = self.config
        if not c.noise_estimate or self._noise_n < c.noise_min_samples:
            return None
        if self._noise_var is None:
            n = min(self._noise_n, c.noise_window)
            self._noise_var = np.median(self._noise_d2[:n], axis=0) / _CHI2_1_MEDIAN
        return self._noise_var.copy()

    def _observe_noise(self, t_ns: int, z: np.ndarray) -> None:
        """Add ``z`` to the second-difference noise estimate (see ``noise_var_mm2``)."""
        if not self.config.noise_estimate:
            return
        hist = self._z_hist
        if hist and (
            t_ns <= hist[-1][0] or t_ns - hist[-1][0] > self.config.predict_timeout_s * NS_PER_S
        ):
            hist.clear()
        if len(hist) == 2:
            (t0, z0), (t1, z1) = hist
            h1, h2 = (t1 - t0) / NS_PER_S, (t_ns - t1) / NS_PER_S
            c0, c2 = 2.0 / (h1 * (h1 + h2)), 2.0 / (h2 * (h1 + h2))
            c1 = -(c0 + c2)
            d = c0 * z0 + c1 * z1 + c2 * z
            self._noise_d2[self._noise_n % self.config.noise_window] = (
                d * d / (c0 * c0 + c1 * c1 + c2 * c2)
            )
            self._noise_n += 1
            self._noise_var = None
        hist.append((t_ns, z.copy()))

    # ------------------------------------------------------------------ outputs
    def _output(
        self, t_ns: int, x: np.ndarray, P: np.ndarray, accepted: bool, d: float, event: str
    ) -> FilterOutput:
        xv = np.asarray(x, dtype=np.float64).ravel()
        if self._status == "lost" and self._hold_p_mm is not None:
            p = self._hold_p_mm.copy()
            v = np.zeros(3)
        else:
            p = xv[0:3].copy()
            v = xv[3:6].copy()
        cov = np.array(P[0:3, 0:3], dtype=np.float64)
        p_rest = float(self._mu[0]) if self.config.rest_model else math.nan
        return FilterOutput(
            t_ns, p, v, 0.5 * (cov + cov.T), self._status, accepted, d, event, p_rest
        )

    def _none(self, t_ns: int, event: str = "none") -> FilterOutput:
        nan3 = np.full(3, np.nan)
        return FilterOutput(
            t_ns, nan3, nan3.copy(), np.full((3, 3), np.nan), "lost", False, math.nan, event
        )

    # ------------------------------------------------------------------ steps
    def step(
        self, t_ns: int, z_mm: np.ndarray | None = None, R_mm2: np.ndarray | None = None
    ) -> FilterOutput:
        """Advance to ``t_ns`` (capture time, ns) with measurement ``z_mm`` (3,) or ``None``.

        ``R_mm2`` (3, 3) is the measurement covariance (the triangulator's), ``None`` for the
        configured default. Raises ``ConfigError`` for a measurement that is not 3 finite numbers.
        """
        t_ns = int(t_ns)
        if z_mm is None:
            if not self._initialised:
                return self._none(t_ns)
            if t_ns < self._t_ns:
                return self._output(self._t_ns, self._x, self._P, False, math.nan, "stale")
            return self._extrapolate(t_ns)
        z = np.asarray(z_mm, dtype=np.float64).ravel()
        if z.shape != (3,) or not np.all(np.isfinite(z)):
            raise ConfigError(f"z_mm = {z_mm!r}: expected 3 finite numbers (mm)")
        R = self._R(R_mm2)
        if not self._initialised or self._status == "lost":
            self._observe_noise(t_ns, z)
            return self._initialise(t_ns, z, R, "init")
        if t_ns <= self._t_accept_ns:
            return self._output(self._t_ns, self._x, self._P, False, math.nan, "stale")
        self._observe_noise(t_ns, z)
        return self._update(t_ns, z, R)

    def _set_all(self, x: np.ndarray, P: np.ndarray) -> None:
        for kf in self._kfs:
            kf.x = x.copy()
            kf.P = P.copy()
        self._x, self._P = x.copy(), P.copy()

    def _initialise(
        self, t_ns: int, z: np.ndarray, R: np.ndarray, event: str, d: float = math.nan
    ) -> FilterOutput:
        c = self.config
        x = np.zeros((self._n, 1))
        x[0:3, 0] = z
        P = np.zeros((self._n, self._n))
        P[0:3, 0:3] = R
        P[3:6, 3:6] = np.eye(3) * c.init_vel_var_mm2_s2
        if c.order == 3:
            P[6:9, 6:9] = np.eye(3) * c.init_acc_var_mm2_s4
        self._set_all(x, P)
        self._mu = np.full(len(self._kinds), 1.0 / len(self._kinds))
        self._initialised = True
        self._status = "tracking"
        self._t_ns = self._t_accept_ns = t_ns
        self._rejections = 0
        self._hold_p_mm = None
        return self._output(t_ns, x, P, True, d, event)

    def _damped(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The merged state predicted to ``t_ns`` without measurements (velocity decaying)."""
        dt_s = max(t_ns - self._t_ns, 0) / NS_PER_S
        F = self._F_damped(dt_s)
        return F @ self._x, F @ self._P @ F.T + self._Q("move", dt_s)

    def _commit_damped(self, t_ns: int) -> None:
        if t_ns <= self._t_ns:
            return
        x, P = self._damped(t_ns)
        self._set_all(x, P)
        self._t_ns = t_ns

    def _extrapolate(self, t_ns: int, d: float = math.nan, event: str = "predict") -> FilterOutput:
        """No usable measurement at ``t_ns``: tracking (uncommitted), predicting or lost."""
        c = self.config
        gap_s = (t_ns - self._t_accept_ns) / NS_PER_S
        if gap_s > c.lost_timeout_s:
            if self._status != "lost":
                # Extrapolate up to the moment the track is declared lost, then hold there.
                self._commit_damped(self._t_accept_ns + round(c.lost_timeout_s * NS_PER_S))
                self._hold_p_mm = self._x[0:3, 0].copy()
                self._status = "lost"
            return self._output(
                t_ns, self._x, self._P, False, d, "hold" if event == "predict" else event
            )
        if gap_s > c.predict_timeout_s:
            self._status = "predicting"
            self._commit_damped(t_ns)
            return self._output(t_ns, self._x, self._P, False, d, event)
        self._status = "tracking"
        x, P = self._damped(t_ns)
        return self._output(t_ns, x, P, False, d, event)

    def _innovation(
        self, x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray
    ) -> tuple[float, float]:
        """Mahalanobis distance of ``z`` from the prior (x, P) and its Gaussian log-likelihood."""
        y = z - (self._H @ x).ravel()
        S = self._H @ P @ self._H.T + R
        m2 = max(float(y @ np.linalg.solve(S, y)), 0.0)
        _, logdet = np.linalg.slogdet(S)
        return math.sqrt(m2), -0.5 * (m2 + float(logdet) + 3.0 * math.log(2.0 * math.pi))

    def _update(self, t_ns: int, z: np.ndarray, R: np.ndarray) -> FilterOutput:
        c = self.config
        dt_s = max(t_ns - self._t_ns, 0) / NS_PER_S
        saved = [(kf.x.copy(), kf.P.copy()) for kf in self._kfs]
        # IMM mixing: each model starts from the mix of all models weighted by the switch odds.
        M = self._switch(dt_s)
        cbar = self._mu @ M
        omega = M * self._mu[:, None] / np.maximum(cbar[None, :], 1e-300)
        xs = [kf.x for kf in self._kfs]
        Ps = [kf.P for kf in self._kfs]
        mixed = [_merge(xs, Ps, omega[:, j]) for j in range(len(self._kfs))]
        d = math.inf
        loglik = np.empty(len(self._kfs))
        for i, (kind, kf, (x0, P0)) in enumerate(zip(self._kinds, self._kfs, mixed, strict=True)):
            kf.x, kf.P = x0, P0
            kf.predict(F=self._F(kind, dt_s), Q=self._Q(kind, dt_s))
            d_i, loglik[i] = self._innovation(kf.x, kf.P, z, R)
            d = min(d, d_i)
        if d > c.gate_sigma:
            for kf, (x, P) in zip(self._kfs, saved, strict=True):
                kf.x, kf.P = x, P
            self._rejections += 1
            if self._rejections >= c.max_rejections:
                return self._initialise(t_ns, z, R, "reinit", d)
            return self._extrapolate(t_ns, d=d, event="rejected")
        zc = z.reshape(3, 1)
        for kf in self._kfs:
            kf.update(zc, R=R)
        w = cbar * np.exp(loglik - loglik.max())
        self._mu = w / w.sum() if np.isfinite(w.sum()) and w.sum() > 0 else cbar
        self._x, self._P = _merge([kf.x for kf in self._kfs], [kf.P for kf in self._kfs], self._mu)
        self._t_ns = self._t_accept_ns = t_ns
        self._rejections = 0
        self._status = "tracking"
        self._hold_p_mm = None
        return self._output(t_ns, self._x, self._P, True, d, "update")


def shaft_direction(port_mm: np.ndarray, tip_mm: np.ndarray) -> np.ndarray:
    """Unit vector(s) from the port to the tip, shape (..., 3) broadcast from the inputs.

    Where the tip sits on the port (< 1e-9 mm apart) or an input is not finite, gives
    ``DEFAULT_SHAFT_DIR`` (straight down, -z) so callers always get a unit vector.
    """
    port = np.asarray(port_mm, dtype=np.float64)
    tip = np.asarray(tip_mm, dtype=np.float64)
    if port.shape[-1:] != (3,) or tip.shape[-1:] != (3,):
        raise ConfigError(f"shaft_direction: port {port.shape}, tip {tip.shape}; expected (..., 3)")
    if port.shape == (3,) and tip.shape == (3,):
        # One tip (a live pose): plain floats, where numpy's per-call cost dominates.
        d0, d1, d2 = (float(t) - float(q) for t, q in zip(tip, port, strict=True))
        n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if not (math.isfinite(n) and n > 1e-9):
            return DEFAULT_SHAFT_DIR.copy()
        return np.array((d0 / n, d1 / n, d2 / n))
    d = tip - port
    with np.errstate(invalid="ignore"):
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        ok = np.isfinite(n) & (n > 1e-9)
        out = np.where(ok, d / np.where(ok, n, 1.0), DEFAULT_SHAFT_DIR)
    return out


@dataclass
class FilterBank:
    """One ``TipFilter`` per instrument, with the instruments' ports for the shaft direction."""

    config: FilterConfig
    ports_mm: Mapping[str, np.ndarray]
    filters: dict[str, TipFilter] = field(init=False)

    def __post_init__(self) -> None:
        self.ports_mm = {
            k: np.asarray(v, dtype=np.float64).reshape(3) for k, v in self.ports_mm.items()
        }
        self.filters = {name: TipFilter(self.config) for name in self.ports_mm}

    def __contains__(self, inst: object) -> bool:
        return inst in self.filters

    def __iter__(self) -> Iterator[str]:
        return iter(self.filters)

    def step(
        self, inst: str, t_ns: int, z_mm: np.ndarray | None = None, R_mm2: np.ndarray | None = None
    ) -> FilterOutput:
        """Step instrument ``inst``'s filter; ``KeyError`` for an instrument not in the bank."""
        return self.filters[inst].step(t_ns, z_mm, R_mm2)

    def shaft_dir(self, inst: str, tip_mm: np.ndarray) -> np.ndarray:
        return shaft_direction(self.ports_mm[inst], tip_mm)
