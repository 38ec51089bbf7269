"""Motion metrics per hand (pure numpy).

Input: tip positions ``p_mm`` (N, 3) sampled at times ``t_s`` (N,), patient frame. Definitions
(ours; the literature has no single formula for smoothness or economy of motion):

* ``time_s``: last minus first sample time.
* ``path_length_mm``: sum of distances between consecutive samples.
* ``n_movements``: number of separate runs where the speed exceeds ``MOVING_MM_S`` for at least
  ``MIN_MOVE_S`` (ICSAD-style count of movements).
* ``idle_time_s``: time spent below ``IDLE_MM_S``.
* ``mean_speed_mm_s``.
* ``smoothness``: log dimensionless jerk, ``-ln( T^5 / L^2 * integral |jerk|^2 dt )``; higher is
  smoother (a minimum-jerk reach scores about -6.4; tremor and stop-and-go score far lower).
"""

from __future__ import annotations

import math

import numpy as np

MOVING_MM_S = 10.0
IDLE_MM_S = 3.0
MIN_MOVE_S = 0.1
METRICS = (
    "time_s",
    "path_length_mm",
    "n_movements",
    "idle_time_s",
    "mean_speed_mm_s",
    "smoothness",
)


def motion_metrics(t_s: np.ndarray, p_mm: np.ndarray) -> dict[str, float]:
    """Metrics of one hand's path (see module docstring); zeros for fewer than 4 samples."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(p_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(t) != len(p):
        raise ValueError(
            f"motion_metrics: expected t (N,) and p (N, 3); got {t.shape} and {p.shape}"
        )
    out = dict.fromkeys(METRICS, 0.0)
    if len(t) < 4 or t[-1] <= t[0]:
        return out
    dt = np.diff(t)
    if np.any(dt <= 0):
        keep = np.concatenate([[True], dt > 0])
        t, p = t[keep], p[keep]
        dt = np.diff(t)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    speed = step / dt
    T = float(t[-1] - t[0])
    L = float(step.sum())
    out["time_s"] = T
    out["path_length_mm"] = L
    out["mean_speed_mm_s"] = L / T
    out["idle_time_s"] = float(dt[speed < IDLE_MM_S].sum())
    moving = speed > MOVING_MM_S
    n_moves = 0
    run_t = 0.0
    for m, d in zip(moving, dt, strict=True):
        if m:
            run_t += float(d)
        else:
            if run_t >= MIN_MOVE_S:
                n_moves += 1
            run_t = 0.0
    if run_t >= MIN_MOVE_S:
        n_moves += 1
    out["n_movements"] = float(n_moves)
    if L > 1e-6 and len(t) >= 5:
        v = np.diff(p, axis=0) / dt[:, None]
        tv = (t[1:] + t[:-1]) / 2
        a = np.diff(v, axis=0) / np.diff(tv)[:, None]
        ta = (tv[1:] + tv[:-1]) / 2
        j = np.diff(a, axis=0) / np.diff(ta)[:, None]
        jerk2 = float(np.sum(np.sum(j**2, axis=1) * np.diff(ta)))
        dj = (T**5 / L**2) * jerk2
        out["smoothness"] = -math.log(max(dj, 1e-12))
    return out
