"""Filter quality on simulated 30 Hz triangulations: jitter at rest, lag, reach error, throughput.

Pure core (``services.filter.core``), no zenoh. Measurements are the true tip plus isotropic
Gaussian noise of ``sigma_mm``; the filter gets ``R = sigma_mm^2 I`` (the triangulator's
covariance). Frame times jitter by +-2 ms around the nominal period. Scenarios:

* rest: 8 s holding still. ``jitter`` = per-axis RMS error after the first 2 s (settled).
* ramp: 1 s rest, 0.2 s smooth (raised-cosine) speed-up to 100 mm/s, 1.2 s at 100 mm/s, slow-down.
  ``lag`` = the time shift that best aligns the filtered track to the truth over the
  constant-speed segment (a CV Kalman filter has no steady-state lag on a ramp, so this measures
  the transient it carries out of the speed-up).
* understated R: the filter is told sigma = 0.05 mm while the noise is 0.3 mm, with and without
  the filter's own noise estimate (``FilterConfig.noise_estimate``).
* reaches: minimum-jerk 40 mm reaches in 0.6 s (peak 125 mm/s) in varying directions with 1 s
  holds. ``rms_reach_mm`` = 3-D RMS error while moving; ``lag_reach_ms`` = best-aligning shift
  over the moving segments; ``jitter_hold_mm`` = per-axis RMS error in the holds, from 0.3 s after
  each stop.

Targets (issue): jitter at rest reduced >= 3x vs raw; lag at 100 mm/s <= one frame (33 ms) at
30 Hz, for sigma = 0.3 mm and sigma = 1 mm. ``run()`` reports the default filter (rest + move IMM)
and, for comparison, a plain single CV Kalman filter over a range of fixed process noise.

Run: ``python -m benchmarks.filter_quality`` (JSON on stdout).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from services.filter.core import FilterConfig, TipFilter

RATE_HZ = 30.0
NS = 1_000_000_000

Trajectory = Callable[[np.ndarray], np.ndarray]


def _times_s(duration_s: float, rate_hz: float, rng: np.random.Generator) -> np.ndarray:
    n = int(duration_s * rate_hz)
    t = np.arange(n) / rate_hz + rng.uniform(-0.002, 0.002, n)
    t[0] = 0.0
    return np.maximum.accumulate(t)


def rest_trajectory(p0_mm: Sequence[float] = (10.0, -20.0, 40.0)) -> Trajectory:
    p0 = np.asarray(p0_mm, dtype=np.float64)
    return lambda t: np.broadcast_to(p0, (np.size(t), 3)).copy()


def ramp_speed_mm_s(
    t_s: np.ndarray,
    v_mm_s: float = 100.0,
    t0_s: float = 1.0,
    ramp_s: float = 0.2,
    hold_s: float = 1.2,
) -> np.ndarray:
    """Speed profile of the ramp scenario: raised-cosine up, constant, raised-cosine down."""
    t = np.asarray(t_s, dtype=np.float64)
    up = np.clip((t - t0_s) / ramp_s, 0.0, 1.0)
    t_down = t0_s + ramp_s + hold_s
    down = np.clip((t - t_down) / ramp_s, 0.0, 1.0)
    return v_mm_s * (0.5 - 0.5 * np.cos(np.pi * up)) * (0.5 + 0.5 * np.cos(np.pi * down))


def ramp_trajectory(
    v_mm_s: float = 100.0,
    t0_s: float = 1.0,
    ramp_s: float = 0.2,
    hold_s: float = 1.2,
    p0_mm: Sequence[float] = (-60.0, -20.0, 30.0),
    direction: Sequence[float] = (1.0, 0.3, -0.1),
) -> Trajectory:
    """Position along ``direction`` from integrating ``ramp_speed_mm_s`` (closed form)."""
    u = np.asarray(direction, dtype=np.float64)
    u = u / np.linalg.norm(u)
    p0 = np.asarray(p0_mm, dtype=np.float64)
    t_down = t0_s + ramp_s + hold_s

    def dist(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        a = np.clip(t - t0_s, 0.0, ramp_s)
        s = 0.5 * v_mm_s * (a - ramp_s / np.pi * np.sin(np.pi * a / ramp_s))
        s = s + v_mm_s * np.clip(t - t0_s - ramp_s, 0.0, hold_s)
        b = np.clip(t - t_down, 0.0, ramp_s)
        s = s + 0.5 * v_mm_s * (b + ramp_s / np.pi * np.sin(np.pi * b / ramp_s))
        return s

    return lambda t: p0 + dist(t)[:, None] * u


def reach_trajectory(
    n_reaches: int = 8,
    distance_mm: float = 40.0,
    move_s: float = 0.6,
    hold_s: float = 1.0,
    seed: int = 7,
) -> tuple[Trajectory, list[tuple[float, float]]]:
    """Minimum-jerk point-to-point reaches; returns the trajectory and the moving intervals."""
    rng = np.random.default_rng(seed)
    starts = [np.array([0.0, 0.0, 30.0])]
    for _ in range(n_reaches):
        d = rng.normal(size=3)
        d[2] *= 0.5
        starts.append(starts[-1] + distance_mm * d / np.linalg.norm(d))
    t_starts = [hold_s + i * (move_s + hold_s) for i in range(n_reaches)]
    moving = [(t0, t0 + move_s) for t0 in t_starts]

    def traj(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        p = np.broadcast_to(starts[0], (t.size, 3)).copy()
        for i, t0 in enumerate(t_starts):
            tau = np.clip((t - t0) / move_s, 0.0, 1.0)
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            p += s[:, None] * (starts[i + 1] - starts[i])
        return p

    return traj, moving


def run_filter(
    config: FilterConfig, t_s: np.ndarray, z_mm: np.ndarray, sigma_mm: float
) -> np.ndarray:
    """Filtered positions (N, 3) for measurements ``z_mm`` (N, 3) at ``t_s`` (N,).

    ``sigma_mm`` is the noise the filter is told (R = sigma_mm^2 I).
    """
    f = TipFilter(config)
    R = np.eye(3) * sigma_mm**2
    out = np.empty_like(z_mm)
    for i in range(len(t_s)):
        out[i] = f.step(round(t_s[i] * NS), z_mm[i], R).p_mm
    return out


def best_shift_ms(t_s: np.ndarray, p_mm: np.ndarray, traj: Trajectory, mask: np.ndarray) -> float:
    """Time shift (ms) that minimises the RMS of ``p(t) - truth(t - shift)`` on ``mask``."""
    shifts = np.arange(-100.0, 200.0, 0.5)
    rms = [
        float(np.mean(np.sum((p_mm[mask] - traj(t_s[mask] - s / 1e3)) ** 2, axis=1)))
        for s in shifts
    ]
    i = int(np.argmin(rms))
    if 0 < i < len(shifts) - 1:  # parabolic refinement between grid points
        a, b, c = rms[i - 1], rms[i], rms[i + 1]
        den = a - 2 * b + c
        if den > 0:
            return float(shifts[i] + 0.5 * (a - c) / den * 0.5)
    return float(shifts[i])


def evaluate(
    config: FilterConfig,
    sigma_mm: float,
    rate_hz: float = RATE_HZ,
    seed: int = 1,
    declared_sigma_mm: float | None = None,
) -> dict[str, float]:
    """All quality numbers of one filter configuration at one noise level.

    ``declared_sigma_mm``: the noise the triangulator claims (default: the true ``sigma_mm``).
    """
    rng = np.random.default_rng(seed)
    told = sigma_mm if declared_sigma_mm is None else declared_sigma_mm
    res: dict[str, float] = {}

    # rest
    t = _times_s(8.0, rate_hz, rng)
    truth = rest_trajectory()(t)
    z = truth + rng.normal(scale=sigma_mm, size=truth.shape)
    p = run_filter(config, t, z, told)
    m = t >= 2.0
    res["jitter_raw_mm"] = float(np.sqrt(np.mean((z[m] - truth[m]) ** 2)))
    res["jitter_filtered_mm"] = float(np.sqrt(np.mean((p[m] - truth[m]) ** 2)))
    res["jitter_reduction"] = res["jitter_raw_mm"] / res["jitter_filtered_mm"]

    # ramp at 100 mm/s
    t = _times_s(4.0, rate_hz, rng)
    traj = ramp_trajectory()
    truth = traj(t)
    z = truth + rng.normal(scale=sigma_mm, size=truth.shape)
    p = run_filter(config, t, z, told)
    m = (t >= 1.2) & (t <= 2.4)
    res["lag_ms_100mm_s"] = best_shift_ms(t, p, traj, m)
    res["rms_ramp_mm"] = float(np.sqrt(np.mean(np.sum((p[m] - truth[m]) ** 2, axis=1))))

    # minimum-jerk reaches
    traj, moving = reach_trajectory()
    t = _times_s(moving[-1][1] + 1.0, rate_hz, rng)
    truth = traj(t)
    z = truth + rng.normal(scale=sigma_mm, size=truth.shape)
    p = run_filter(config, t, z, told)
    mov = np.zeros(t.size, dtype=bool)
    hold = np.zeros(t.size, dtype=bool)
    for a, b in moving:
        mov |= (t >= a) & (t <= b)
    for (_, b), (a2, _) in zip(moving, [*moving[1:], (t[-1] + 1, 0)], strict=True):
        hold |= (t >= b + 0.3) & (t < a2)
    res["lag_reach_ms"] = best_shift_ms(t, p, traj, mov)
    res["rms_reach_mm"] = float(np.sqrt(np.mean(np.sum((p[mov] - truth[mov]) ** 2, axis=1))))
    res["rms_reach_raw_mm"] = float(np.sqrt(np.mean(np.sum((z[mov] - truth[mov]) ** 2, axis=1))))
    res["jitter_hold_mm"] = float(np.sqrt(np.mean((p[hold] - truth[hold]) ** 2)))
    return res


def throughput_steps_per_s(config: FilterConfig, n: int = 3000) -> float:
    """``TipFilter.step`` calls per second on a noisy reach (one core, this machine)."""
    rng = np.random.default_rng(3)
    traj, _ = reach_trajectory(n_reaches=4)
    t = np.arange(n) / RATE_HZ
    z = traj(t % 6.0) + rng.normal(scale=0.3, size=(n, 3))
    R = np.eye(3) * 0.09
    f = TipFilter(config)
    t_ns = [round(x * NS) for x in t]
    t0 = time.perf_counter()
    for i in range(n):
        f.step(t_ns[i], z[i], R)
    return n / (time.perf_counter() - t0)


def run(
    config: FilterConfig | None = None,
    sigmas_mm: Sequence[float] = (0.3, 1.0),
    compare: bool = True,
    quick: bool = False,
) -> dict[str, Any]:
    """Benchmark numbers. Top-level keys are the default filter at sigma = 0.3 mm.

    ``quick`` skips the plain-filter comparison (for smoke tests and ``benchmarks.speed``).
    """
    cfg = config or FilterConfig()
    compare = compare and not quick
    per_sigma = {f"sigma_{s:g}mm": evaluate(cfg, s) for s in sigmas_mm}
    out: dict[str, Any] = dict(per_sigma[f"sigma_{sigmas_mm[0]:g}mm"])
    out["filter_updates_per_s"] = throughput_steps_per_s(cfg)
    out["rate_hz"] = RATE_HZ
    out["config"] = dataclasses.asdict(cfg)
    out["per_sigma"] = per_sigma
    targets = {}
    for name, r in per_sigma.items():
        targets[name] = {
            "jitter_reduction_ge_3": r["jitter_reduction"] >= 3.0,
            "lag_le_33ms": r["lag_ms_100mm_s"] <= 1000.0 / RATE_HZ,
        }
    out["targets_met"] = targets
    # Robustness: the triangulator claims 0.05 mm while the noise is 0.3 mm (R 36x too small).
    keys = ("jitter_reduction", "lag_ms_100mm_s", "rms_reach_mm")
    variants = (
        ("default", cfg),
        ("no_noise_estimate", dataclasses.replace(cfg, noise_estimate=False)),
    )
    out["understated_R_0.05_of_0.3mm"] = {
        name: {
            k: round(v, 4) for k, v in evaluate(c, 0.3, declared_sigma_mm=0.05).items() if k in keys
        }
        for name, c in variants
    }
    if compare:
        plain = {}
        for q in (1e1, 1e2, 1e3, 1e4, 1e5):
            c = dataclasses.replace(cfg, rest_model=False, accel_var_mm2_s4=q)
            plain[f"q_{q:g}"] = {
                f"sigma_{s:g}mm": {k: round(v, 4) for k, v in evaluate(c, s).items()}
                for s in sigmas_mm
            }
        out["plain_cv_kf"] = plain
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=("cv", "ca"), default="cv")
    p.add_argument("--accel-var", type=float, default=None, help="process noise var, mm^2/s^4")
    p.add_argument("--no-rest-model", action="store_true", help="plain single Kalman filter")
    p.add_argument("--no-compare", action="store_true", help="skip the plain-KF comparison")
    a = p.parse_args(argv)
    kw: dict[str, Any] = {"model": a.model, "rest_model": not a.no_rest_model}
    if a.accel_var is not None:
        kw["accel_var_mm2_s4"] = a.accel_var
    json.dump(run(FilterConfig(**kw), compare=not a.no_compare), sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
