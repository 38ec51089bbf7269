"""Align the clocks of unsynchronised recordings from the moving markers themselves.

Each camera's recording has its own clock (a phone's), so the same instant carries different
stamps in different recordings. When a marker moves, the rays of two cameras towards it only meet
if both are taken at the same instant: with camera ``j``'s stamps shifted by the wrong offset,
its ray is the marker's position a little earlier or later, and the two rays miss each other by
about speed x offset error (the component across the epipolar plane). So the offset of ``j`` to
the reference camera is the one that minimises how far the rays miss:

1. every observation becomes a ray in the box frame (``Camera.rays_box``), at its row time
   (rolling shutter: ``portcas.fusion.row_time_ns``);
2. for a candidate offset ``d``, camera ``j``'s rays are interpolated (per instrument, between
   frames no more than 1.5 frame periods apart) to the reference camera's instants ``t - d``;
3. the cost is the mean of the rays' closest distance (mm, capped at ``cap_mm`` so a wrong blob
   does not dominate) over all reference instants that ``j`` covers;
4. a coarse scan over ``+-search_s`` (step ``coarse_ms``), then finer scans around the best, then
   a parabola through the three best points;
5. phones' clocks also run at slightly different rates (tens of ppm: 2 ms a minute), so a long
   recording is cut into windows, the offset found in each, and a line through them gives the
   drift; ``AlignResult.correct_ns`` applies offset and drift.

Pure: numpy in, numbers out. The offsets are those to ADD to each camera's stamps to express them
in the reference camera's clock. A recording whose markers barely move cannot be aligned: the
result says so (``AlignResult.aligned``), rather than returning a number.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from portcas.box import Box
from portcas.errors import ConfigError
from portcas.observation import Observation

FloatArray = NDArray[np.float64]

__all__ = ["AlignResult", "align_offsets"]


@dataclass(frozen=True)
class _Rays:
    """One camera's observations of one instrument: times (N,) ns, rays (N, 3), centre (3,)."""

    t_ns: NDArray[np.int64]
    rays: FloatArray
    origin: FloatArray
    max_gap_ns: int


@dataclass(frozen=True)
class AlignResult:
    """Offsets (ns, to add to each camera's stamps) and how well each was determined.

    ``cost_mm``: the mean ray miss distance at the chosen offset; ``contrast_mm``: how much worse
    the worst offset of the coarse scan was (a flat cost means the markers did not move enough);
    ``pairs``: reference instants used; ``aligned``: whether the offset was found;
    ``drift_ppm``: how fast each clock runs against the reference's (when fitted), the offset
    then being the one at ``drift_ref_ns``.
    """

    reference: str
    offsets_ns: dict[str, int]
    cost_mm: dict[str, float] = field(default_factory=dict)
    contrast_mm: dict[str, float] = field(default_factory=dict)
    pairs: dict[str, int] = field(default_factory=dict)
    aligned: dict[str, bool] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)
    drift_ppm: dict[str, float] = field(default_factory=dict)
    drift_ref_ns: dict[str, int] = field(default_factory=dict)

    def correct_ns(self, cam: str, t_ns: int) -> int:
        """``t_ns`` of camera ``cam`` in the reference clock (offset, plus drift if fitted)."""
        drift = self.drift_ppm.get(cam, 0.0)
        off = self.offsets_ns.get(cam, 0)
        if not drift:
            return int(t_ns) + off
        return int(t_ns) + off - round(drift * 1e-6 * (int(t_ns) - self.drift_ref_ns[cam]))


def _ray_tracks(box: Box, observations: Sequence[Observation]) -> dict[tuple[str, str], _Rays]:
    from portcas.fusion import row_time_ns

    by_key: dict[tuple[str, str], list[Observation]] = {}
    for o in observations:
        by_key.setdefault((o.cam, o.inst), []).append(o)
    out = {}
    for (cam_id, inst), obs in by_key.items():
        cam = box.camera(cam_id)
        readout = cam.capture.readout_ms
        uv = np.asarray([o.uv_px for o in obs], dtype=np.float64).reshape(-1, 2)
        t = np.asarray(
            [row_time_ns(o.t_ns, float(o.uv_px[1]), cam.height_px, readout) for o in obs],
            dtype=np.int64,
        )
        order = np.argsort(t, kind="stable")
        rays = cam.rays_box(uv[order])
        ok = np.isfinite(rays).all(axis=1)
        out[(cam_id, inst)] = _Rays(
            t[order][ok], rays[ok], cam.pose.position_mm.copy(), round(1.5e9 / cam.fps)
        )
    return out


def _interp_rays(tr: _Rays, t_ns: NDArray[np.int64]) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Rays of ``tr`` linearly interpolated to ``t_ns`` (renormalised); mask of covered times."""
    if len(tr.t_ns) < 2:
        return np.full((len(t_ns), 3), np.nan), np.zeros(len(t_ns), dtype=bool)
    i = np.searchsorted(tr.t_ns, t_ns, side="right") - 1
    ok = (i >= 0) & (i < len(tr.t_ns) - 1)
    i = np.clip(i, 0, len(tr.t_ns) - 2)
    t0, t1 = tr.t_ns[i], tr.t_ns[i + 1]
    ok &= (t1 - t0) <= tr.max_gap_ns
    w = ((t_ns - t0) / np.maximum(t1 - t0, 1)).astype(np.float64)[:, None]
    r = tr.rays[i] * (1.0 - w) + tr.rays[i + 1] * w
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    return r, ok


def _miss_mm(o1: FloatArray, r1: FloatArray, o2: FloatArray, r2: FloatArray) -> FloatArray:
    """Closest distance (mm) between rays ``o1 + s r1`` and ``o2 + t r2`` (row-wise)."""
    n = np.cross(r1, r2)
    nn = np.linalg.norm(n, axis=1)
    d = (o2 - o1)[None, :] if np.ndim(o2) == 1 else o2 - o1
    out: FloatArray = np.abs(np.einsum("ij,ij->i", np.broadcast_to(d, n.shape), n)) / np.maximum(
        nn, 1e-9
    )
    return out


def _cost(
    ref: Mapping[str, _Rays],
    other: Mapping[str, _Rays],
    offset_ns: float,
    cap_mm: float,
    window_ns: tuple[int, int] | None = None,
) -> tuple[float, int]:
    """Mean capped ray miss (mm) with ``other``'s stamps shifted by ``offset_ns``; pairs used."""
    total = 0.0
    n = 0
    for inst, tr_ref in ref.items():
        tr = other.get(inst)
        if tr is None:
            continue
        t_ref = tr_ref.t_ns
        rays_ref = tr_ref.rays
        if window_ns is not None:
            sel = (t_ref >= window_ns[0]) & (t_ref < window_ns[1])
            t_ref, rays_ref = t_ref[sel], rays_ref[sel]
        r2, ok = _interp_rays(tr, t_ref - round(offset_ns))
        if not ok.any():
            continue
        miss = _miss_mm(tr_ref.origin, rays_ref[ok], tr.origin, r2[ok])
        total += float(np.minimum(miss, cap_mm).sum())
        n += int(ok.sum())
    return (total / n if n else math.inf), n


def _refine(
    ref: Mapping[str, _Rays],
    other: Mapping[str, _Rays],
    best: float,
    steps_ns: Sequence[float],
    cap_mm: float,
    window_ns: tuple[int, int] | None = None,
) -> tuple[float, float]:
    """Finer scans around ``best`` (21 points per step size), then a parabola through the best;
    also the cost's curvature there (mm / ms^2; how sharply the offset is known)."""
    curv = 0.0
    for step in steps_ns:
        local = best + np.arange(-10, 11) * step
        lc = np.array([_cost(ref, other, d, cap_mm, window_ns)[0] for d in local])
        if not np.isfinite(lc).any():
            return best, 0.0
        k = int(np.nanargmin(np.where(np.isfinite(lc), lc, np.nan)))
        best = float(local[k])
    if 0 < k < len(local) - 1 and np.all(np.isfinite(lc[k - 1 : k + 2])):
        c0, c1, c2 = lc[k - 1], lc[k], lc[k + 1]
        den = c0 - 2 * c1 + c2
        if den > 0:
            best += 0.5 * (c0 - c2) / den * steps_ns[-1]
            curv = float(den / (steps_ns[-1] / 1e6) ** 2)
    # The curvature over the wider last scan is steadier than three neighbouring points.
    wide = np.polyfit((local - best) / 1e6, lc, 2)[0] if np.isfinite(lc).all() else 0.0
    return best, max(curv, 0.0) if wide <= 0 else float(wide)


def _drift(
    ref: Mapping[str, _Rays],
    other: Mapping[str, _Rays],
    best: float,
    cap_mm: float,
    window_s: float,
) -> tuple[float, int, int, float]:
    """Clock drift from the offset in successive windows: ``(ppm, t_mid_ns, windows, offset at
    t_mid)``.

    Returns 0 ppm unless at least 4 windows of ``window_s`` each found an offset and the fitted
    slope is at least three standard errors from zero.
    """
    t_all = np.concatenate([tr.t_ns for tr in ref.values()]) if ref else np.zeros(0, np.int64)
    if t_all.size < 2:
        return 0.0, 0, 0, best
    t0, t1 = int(t_all.min()), int(t_all.max())
    t_mid = (t0 + t1) // 2
    w_ns = round(window_s * 1e9)
    centres, offsets, weights = [], [], []
    for lo in range(t0, t1, w_ns):
        win = (lo, min(lo + w_ns, t1 + 1))
        cost, n = _cost(ref, other, best, cap_mm, win)
        if n < 20 or not math.isfinite(cost):
            continue
        local, curv = _refine(ref, other, best, (0.5e6, 0.2e6), cap_mm, win)
        if curv <= 0:
            continue
        centres.append(0.5 * (win[0] + win[1]) - t_mid)
        offsets.append(local)
        weights.append(curv)
    if len(offsets) < 4:
        return 0.0, t_mid, len(offsets), best
    # Windows whose motion pins the offset sharply (high curvature) count more; a window where
    # the markers moved along the epipolar lines hardly constrains time at all.
    w = np.sqrt(np.asarray(weights))
    (slope, intercept), cov = np.polyfit(
        np.asarray(centres), np.asarray(offsets), 1, w=w, cov="unscaled"
    )
    # Unscaled covariance -> scale by the weighted residual variance of the fit.
    resid = np.asarray(offsets) - (slope * np.asarray(centres) + intercept)
    dof = len(offsets) - 2
    s2 = float(np.sum((w * resid) ** 2) / dof)
    slope_sd = math.sqrt(max(float(cov[0, 0]) * s2, 0.0))
    if abs(slope) < 3.0 * slope_sd:  # not distinguishable from no drift: keep the offset only
        return 0.0, t_mid, len(offsets), best
    return float(slope) * 1e6, t_mid, len(offsets), float(intercept)


def align_offsets(
    box: Box,
    observations: Sequence[Observation],
    reference: str | None = None,
    fixed_ns: Mapping[str, int] | None = None,
    search_s: float = 1.0,
    coarse_ms: float = 4.0,
    cap_mm: float = 3.0,
    min_contrast_mm: float = 0.05,
    drift_window_s: float = 5.0,
    min_drift_ppm: float = 5.0,
) -> AlignResult:
    """Clock offset of every camera to ``reference`` (default: the first camera observed).

    ``observations`` carry each camera's own stamps (``fixed_ns`` offsets already known are
    applied first and those cameras are not searched). Recordings covering at least four
    ``drift_window_s`` windows also get each clock's drift, from the offset found in each window
    (a weighted line fit; kept when significant and at least ``min_drift_ppm``). Returns
    ``AlignResult``.
    """
    if not (0 < search_s <= 3600 and 0 < coarse_ms <= 1000):
        raise ConfigError(f"alignment: search_s = {search_s}, coarse_ms = {coarse_ms}; both > 0")
    fixed = dict(fixed_ns or {})
    cams = list(dict.fromkeys(o.cam for o in observations))
    if not cams:
        raise ConfigError("alignment: no marker was seen in any recording; nothing to align")
    ref_id = reference or cams[0]
    tracks = _ray_tracks(box, observations)
    per_cam: dict[str, dict[str, _Rays]] = {}
    for (cam_id, inst), tr in tracks.items():
        shift = fixed.get(cam_id, 0)
        per_cam.setdefault(cam_id, {})[inst] = _Rays(
            tr.t_ns + shift, tr.rays, tr.origin, tr.max_gap_ns
        )
    result = AlignResult(ref_id, {ref_id: fixed.get(ref_id, 0)})
    ref = per_cam.get(ref_id, {})
    for cam_id in box.camera_ids:
        if cam_id == ref_id:
            continue
        if cam_id in fixed:
            result.offsets_ns[cam_id] = fixed[cam_id]
            result.aligned[cam_id] = True
            result.messages[cam_id] = "given"
            continue
        other = per_cam.get(cam_id)
        if not other or not ref:
            result.offsets_ns[cam_id] = 0
            result.aligned[cam_id] = False
            result.messages[cam_id] = f"no marker seen by both {ref_id} and {cam_id}"
            continue
        step = coarse_ms * 1e6
        grid = np.arange(-search_s * 1e9, search_s * 1e9 + step / 2, step)
        costs = np.array([_cost(ref, other, d, cap_mm)[0] for d in grid])
        finite = np.isfinite(costs)
        if not finite.any():
            result.offsets_ns[cam_id] = 0
            result.aligned[cam_id] = False
            result.messages[cam_id] = f"{cam_id}'s frames never overlap {ref_id}'s in time"
            continue
        best = float(grid[int(np.nanargmin(np.where(finite, costs, np.nan)))])
        contrast = float(np.nanmax(costs[finite]) - np.nanmin(costs[finite]))
        # Finer scans around the best offset, down to 0.1 ms, then a parabola.
        best = _refine(ref, other, best, (step / 8, step / 40), cap_mm)[0]
        if drift_window_s > 0:
            ppm, t_mid, n_win, at_mid = _drift(ref, other, best, cap_mm, drift_window_s)
            if n_win >= 4 and abs(ppm) >= min_drift_ppm:
                # The correction's slope is minus the clock's drift against the reference.
                result.drift_ppm[cam_id] = round(-ppm, 2)
                result.drift_ref_ns[cam_id] = t_mid
                best = at_mid
        cost, n = _cost(ref, other, best, cap_mm)
        result.offsets_ns[cam_id] = round(best)
        result.cost_mm[cam_id] = round(cost, 4)
        result.contrast_mm[cam_id] = round(contrast, 4)
        result.pairs[cam_id] = n
        ok = contrast >= min_contrast_mm
        result.aligned[cam_id] = ok
        result.messages[cam_id] = (
            "aligned"
            if ok
            else f"the markers barely moved (cost contrast {contrast:.3f} mm); offset not found"
        )
        if not ok:
            result.offsets_ns[cam_id] = 0
    return result
