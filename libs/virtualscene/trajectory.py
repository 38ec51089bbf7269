"""Instrument-tip trajectories of the virtual box (pure functions of time, periodic).

Every trajectory is periodic, so separate processes (one renderer per camera, the ground-truth
publisher) agree on where each tip is when they all evaluate ``tips_at(t_s)`` with
``t_s = (time.time_ns() - epoch_ns) / 1e9``.

Specs understood by ``parse_trajectory(spec, box)`` (``name[:key=value,...]``):

- ``grid``: the paper's accuracy grid, 5 x 5 points at 15 mm pitch on the ground board (z = 0)
  centred on the origin, visited in snake order; each point is held for ``hold_s`` (default 1 s,
  of which ``move_s`` = 0.3 s is a minimum-jerk move). The second instrument visits a copy lifted
  by ``dz_mm`` (20 mm) and half a cycle ahead in the order, so the tips never collide.
  Options: ``n``, ``pitch_mm``, ``hold_s``, ``move_s``, ``dz_mm``.
- ``reach``: seeded minimum-jerk reaches between random points of the inner workspace with holds.
  Options: ``seed`` (0), ``n`` (12 reaches per cycle), ``hold_s`` (0.6), ``speed_mm_s`` (80, the
  mean speed of a reach).
- ``circle``: constant-speed circle in a horizontal plane (for filter lag). Options:
  ``radius_mm`` (30), ``speed_mm_s`` (100), ``z_mm`` (20), ``dz_mm`` (25, height step between
  instruments, which also run half a turn apart).
- ``static``: every tip holds one point (the workspace centre, instruments 30 mm apart in x).
- ``file:PATH``: CSV with header ``t_s,inst,x_mm,y_mm,z_mm``; linear interpolation per instrument;
  loops with the period of the last time stamp (plus one sample interval).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from portcas.box import Box
from portcas.camera import FloatArray
from portcas.errors import ConfigError, read_text

__all__ = [
    "CircleTrajectory",
    "PiecewiseTrajectory",
    "Trajectory",
    "minimum_jerk",
    "parse_trajectory",
]


def minimum_jerk(s: FloatArray | float) -> FloatArray:
    """Minimum-jerk profile 10s^3 - 15s^4 + 6s^5 for s in [0, 1] (clipped outside)."""
    x = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    out: FloatArray = x**3 * (10.0 + x * (-15.0 + 6.0 * x))
    return out


class Trajectory:
    """Tip positions (mm, box frame) of each instrument as a periodic function of time."""

    period_s: float
    instruments: tuple[str, ...]

    def tips_at(self, t_s: float) -> dict[str, FloatArray]:
        """``{instrument: (3,) tip position in mm}`` at time ``t_s`` (any real number)."""
        raise NotImplementedError

    def tips_many(self, t_s: FloatArray) -> dict[str, FloatArray]:
        """``{instrument: (T, 3) tip positions in mm}`` at times ``t_s`` (T,) (the renderer's
        per-sample instants: one call per frame instead of one per time step)."""
        ts = np.asarray(t_s, dtype=np.float64).reshape(-1)
        out = {inst: np.full((len(ts), 3), np.nan) for inst in self.instruments}
        for k, t in enumerate(ts):
            for inst, p in self.tips_at(float(t)).items():
                if inst in out:
                    out[inst][k] = p
        return out


@dataclass(frozen=True)
class _Track:
    """Key frames of one instrument: times (K,) from 0 to period and positions (K, 3).

    ``smooth`` selects minimum-jerk blending between key frames (else linear).
    """

    t_s: FloatArray
    p_mm: FloatArray
    smooth: bool

    def at(self, t_s: float) -> FloatArray:
        t = self.t_s
        i = int(np.searchsorted(t, t_s, side="right")) - 1
        i = min(max(i, 0), len(t) - 2)
        dt = t[i + 1] - t[i]
        s = 0.0 if dt <= 0 else (t_s - t[i]) / dt
        w = float(minimum_jerk(s)) if self.smooth else min(max(s, 0.0), 1.0)
        return self.p_mm[i] + w * (self.p_mm[i + 1] - self.p_mm[i])  # type: ignore[no-any-return]

    def at_many(self, t_s: FloatArray) -> FloatArray:
        """``at`` for times ``t_s`` (T,) -> (T, 3)."""
        t = self.t_s
        i = np.clip(np.searchsorted(t, t_s, side="right") - 1, 0, len(t) - 2)
        dt = t[i + 1] - t[i]
        s = np.where(dt > 0, (t_s - t[i]) / np.where(dt > 0, dt, 1.0), 0.0)
        w = minimum_jerk(s) if self.smooth else np.clip(s, 0.0, 1.0)
        out: FloatArray = self.p_mm[i] + w[:, None] * (self.p_mm[i + 1] - self.p_mm[i])
        return out


class PiecewiseTrajectory(Trajectory):
    """Trajectory from per-instrument key frames, repeated with ``period_s``."""

    def __init__(self, tracks: Mapping[str, _Track], period_s: float, name: str = "") -> None:
        if not period_s > 0:
            raise ConfigError(f"trajectory {name!r}: period {period_s} s must be positive")
        self.tracks = dict(tracks)
        self.period_s = float(period_s)
        self.instruments = tuple(self.tracks)
        self.name = name

    def tips_at(self, t_s: float) -> dict[str, FloatArray]:
        phase = math.fmod(float(t_s), self.period_s)
        if phase < 0:
            phase += self.period_s
        return {inst: tr.at(phase) for inst, tr in self.tracks.items()}

    def tips_many(self, t_s: FloatArray) -> dict[str, FloatArray]:
        phase = np.mod(np.asarray(t_s, dtype=np.float64).reshape(-1), self.period_s)
        return {inst: tr.at_many(phase) for inst, tr in self.tracks.items()}


class CircleTrajectory(Trajectory):
    """Constant-speed horizontal circles; instrument k is half a turn apart and ``k * dz_mm`` up."""

    def __init__(
        self,
        instruments: Sequence[str],
        centre_mm: FloatArray,
        radius_mm: float,
        speed_mm_s: float,
        dz_mm: float,
    ) -> None:
        if not radius_mm > 0 or not speed_mm_s > 0:
            raise ConfigError(
                f"circle trajectory: radius_mm = {radius_mm}, speed_mm_s = {speed_mm_s}; both must "
                "be positive"
            )
        self.instruments = tuple(instruments)
        self.centre_mm = np.asarray(centre_mm, dtype=np.float64)
        self.radius_mm = float(radius_mm)
        self.speed_mm_s = float(speed_mm_s)
        self.dz_mm = float(dz_mm)
        self.period_s = 2.0 * math.pi * self.radius_mm / self.speed_mm_s

    def tips_at(self, t_s: float) -> dict[str, FloatArray]:
        omega = 2.0 * math.pi / self.period_s
        phase = math.fmod(float(t_s), self.period_s) * omega
        out = {}
        for k, inst in enumerate(self.instruments):
            a = phase + k * math.pi
            out[inst] = self.centre_mm + np.array(
                [self.radius_mm * math.cos(a), self.radius_mm * math.sin(a), k * self.dz_mm]
            )
        return out


# ---------------------------------------------------------------- spec parsing


def _options(spec: str, text: str, allowed: Mapping[str, float]) -> dict[str, float]:
    out = dict(allowed)
    if not text:
        return out
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in allowed:
            raise ConfigError(
                f"trajectory {spec!r}: option {item!r} not understood; expected key=value with key "
                f"in {sorted(allowed)}"
            )
        try:
            out[key] = float(value)
        except ValueError:
            raise ConfigError(f"trajectory {spec!r}: {key} = {value!r} is not a number") from None
        if not math.isfinite(out[key]):
            raise ConfigError(f"trajectory {spec!r}: {key} = {value!r} must be finite")
    return out


def _hold_move_track(points: FloatArray, hold_s: float, move_s: float) -> tuple[_Track, float]:
    """Hold each point for ``hold_s - move_s``, then move to the next in ``move_s`` (looping)."""
    still = hold_s - move_s
    t, p = [], []
    for i, q in enumerate(points):
        t += [i * hold_s, i * hold_s + still]
        p += [q, q]
    period = len(points) * hold_s
    t.append(period)
    p.append(points[0])
    return _Track(np.asarray(t), np.asarray(p), smooth=True), period


def _grid(spec: str, opts_text: str, box: Box) -> Trajectory:
    o = _options(
        spec, opts_text, {"n": 5, "pitch_mm": 15.0, "hold_s": 1.0, "move_s": 0.3, "dz_mm": 20.0}
    )
    n = int(o["n"])
    if n < 1 or n > 50 or not 0 <= o["move_s"] < o["hold_s"]:
        raise ConfigError(
            f"trajectory {spec!r}: need 1 <= n <= 50 and 0 <= move_s < hold_s; got n = {n}, "
            f"move_s = {o['move_s']}, hold_s = {o['hold_s']}"
        )
    coords = (np.arange(n) - (n - 1) / 2.0) * o["pitch_mm"]
    pts = []
    for row, y in enumerate(coords):
        xs = coords if row % 2 == 0 else coords[::-1]
        pts += [(x, y, 0.0) for x in xs]
    grid = np.asarray(pts, dtype=np.float64)
    tracks = {}
    period = 0.0
    for k, inst in enumerate(box.instruments):
        shift = (k * (len(grid) // 2)) % len(grid)
        order = np.roll(grid, -shift, axis=0) + np.array([0.0, 0.0, k * o["dz_mm"]])
        tracks[inst.name], period = _hold_move_track(order, o["hold_s"], o["move_s"])
    return PiecewiseTrajectory(tracks, period, spec)


def _reach(spec: str, opts_text: str, box: Box) -> Trajectory:
    o = _options(spec, opts_text, {"seed": 0, "n": 12, "hold_s": 0.6, "speed_mm_s": 80.0})
    n = int(o["n"])
    if n < 2 or o["hold_s"] < 0 or o["speed_mm_s"] <= 0:
        raise ConfigError(f"trajectory {spec!r}: need n >= 2, hold_s >= 0 and speed_mm_s > 0")
    rng = np.random.default_rng(int(o["seed"]))
    ws = box.workspace
    centre = ws.centre_mm
    half = (ws.max_mm - ws.min_mm) / 2.0
    # Inner part of the workspace that every camera of a sensible layout sees.
    lo = np.array([centre[0] - 0.5 * half[0], centre[1] - 0.5 * half[1], ws.min_mm[2] + 5.0])
    hi = np.array(
        [centre[0] + 0.5 * half[0], centre[1] + 0.5 * half[1], ws.min_mm[2] + 0.6 * 2 * half[2]]
    )
    tracks = {}
    periods = []
    for k, inst in enumerate(box.instruments):
        # Instruments stay in their own half (left instrument at negative x, and so on).
        side_lo, side_hi = lo.copy(), hi.copy()
        if len(box.instruments) == 2:
            mid = centre[0]
            side_lo[0], side_hi[0] = (lo[0], mid - 5.0) if k == 0 else (mid + 5.0, hi[0])
        pts = rng.uniform(side_lo, side_hi, size=(n, 3))
        t, p = [0.0], [pts[0]]
        for i in range(n):
            a, b = pts[i], pts[(i + 1) % n]
            move = max(0.3, float(np.linalg.norm(b - a)) / o["speed_mm_s"])
            t += [t[-1] + o["hold_s"], t[-1] + o["hold_s"] + move]
            p += [a, b]
        tracks[inst.name] = (np.asarray(t), np.asarray(p))
        periods.append(t[-1])
    period = max(periods)
    out = {}
    for name, (t_arr, p_arr) in tracks.items():
        if t_arr[-1] < period:  # pad with a final hold so every instrument loops on one period
            t_arr = np.append(t_arr, period)
            p_arr = np.vstack([p_arr, p_arr[-1]])
        out[name] = _Track(t_arr, p_arr, smooth=True)
    return PiecewiseTrajectory(out, period, spec)


def _circle(spec: str, opts_text: str, box: Box) -> Trajectory:
    o = _options(
        spec, opts_text, {"radius_mm": 30.0, "speed_mm_s": 100.0, "z_mm": 20.0, "dz_mm": 25.0}
    )
    c = box.workspace.centre_mm
    return CircleTrajectory(
        [i.name for i in box.instruments],
        np.array([c[0], c[1], o["z_mm"]]),
        o["radius_mm"],
        o["speed_mm_s"],
        o["dz_mm"],
    )


def _static(spec: str, opts_text: str, box: Box) -> Trajectory:
    o = _options(spec, opts_text, {"z_mm": 20.0, "dx_mm": 30.0})
    c = box.workspace.centre_mm
    m = len(box.instruments)
    tracks = {}
    for k, inst in enumerate(box.instruments):
        q = np.array([c[0] + (k - (m - 1) / 2.0) * o["dx_mm"], c[1], o["z_mm"]])
        tracks[inst.name] = _Track(np.array([0.0, 1.0]), np.vstack([q, q]), smooth=False)
    return PiecewiseTrajectory(tracks, 1.0, spec)


def _file(spec: str, path_text: str, box: Box) -> Trajectory:
    path = Path(path_text)
    text = read_text(path, f"trajectory {spec!r}")
    rows = list(csv.reader(text.splitlines()))
    header = [h.strip() for h in rows[0]] if rows else []
    need = ["t_s", "inst", "x_mm", "y_mm", "z_mm"]
    if header[:5] != need:
        raise ConfigError(f"{path}: first line must be the header {','.join(need)}; got {header}")
    data: dict[str, list[tuple[float, float, float, float]]] = {}
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < 5:
            raise ConfigError(f"{path}:{lineno}: expected 5 columns {need}; got {row}")
        try:
            t, x, y, z = (float(row[0]), float(row[2]), float(row[3]), float(row[4]))
        except ValueError:
            raise ConfigError(
                f"{path}:{lineno}: t_s and x/y/z_mm must be numbers; got {row}"
            ) from None
        if not all(math.isfinite(v) for v in (t, x, y, z)) or t < 0:
            raise ConfigError(f"{path}:{lineno}: values must be finite and t_s >= 0; got {row}")
        data.setdefault(row[1].strip(), []).append((t, x, y, z))
    if not data:
        raise ConfigError(f"{path}: no samples after the header")
    known = {i.name for i in box.instruments}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"{path}: instruments {unknown} are not in box {box.id!r} ({sorted(known)})"
        )
    t_last = max(s[0] for samples in data.values() for s in samples)
    steps = [np.diff(sorted({s[0] for s in samples})) for samples in data.values()]
    step = min((float(d.min()) for d in steps if len(d)), default=1.0)
    period = t_last + step
    tracks = {}
    for inst, samples in data.items():
        arr = np.asarray(sorted(samples), dtype=np.float64)
        ts, ps = arr[:, 0], arr[:, 1:]
        if len(np.unique(ts)) != len(ts):
            raise ConfigError(f"{path}: instrument {inst!r} has two samples at the same t_s")
        # Close the loop: before the first sample and after the last, blend towards the start.
        ts = np.concatenate([[ts[-1] - period], ts, [ts[0] + period]])
        ps = np.vstack([ps[-1], ps, ps[0]])
        tracks[inst] = _Track(ts, ps, smooth=False)
    return PiecewiseTrajectory(tracks, period, spec)


_KINDS = {"grid": _grid, "reach": _reach, "circle": _circle, "static": _static, "file": _file}


def parse_trajectory(spec: str, box: Box) -> Trajectory:
    """Build the trajectory named by ``spec`` (see the module docstring) for ``box``'s instruments."""
    name, _, rest = str(spec).strip().partition(":")
    kind = _KINDS.get(name)
    if kind is None:
        raise ConfigError(
            f"trajectory {spec!r}: unknown kind {name!r}; expected one of "
            "grid, reach, circle, static or file:PATH (options as name:key=value,...)"
        )
    if name == "file" and not rest:
        raise ConfigError(f"trajectory {spec!r}: give the CSV path as file:PATH")
    return kind(str(spec), rest, box)
