"""Multi-camera triangulation and the camera-layout condition number (paper Sections 2.5-2.6).

Pure functions on numpy arrays; no I/O, no zenoh. Shapes and units:

- ``uv_px``: ``(C, N, 2)`` marker centroids, camera ``c`` of ``cameras`` in row ``c``; NaN where
  camera ``c`` did not see point ``n``.
- ``p_mm``: ``(N, 3)`` points in the box frame (mm); NaN where fewer than two cameras were usable.
- ``cov_mm2``: ``(N, 3, 3)`` covariance of ``p_mm`` from ``sigma_px`` pixel noise.

Methods:

- ``"paper"``: the paper's Eq. 6-7. For every pair of cameras that see the point, the closest points
  on the two rays (two estimates per pair); the result is the mean of all estimates (six for three
  cameras, two for two). No outlier handling, exactly as published.
- ``"lsq"`` (default): the least-squares intersection of all rays (minimises the summed squared
  distance to the rays, ``sum_c (I - t_c t_c^T)``), refined by Gauss-Newton on the reprojection
  error through ``Camera.project_box`` (so any camera model works). If a used camera then
  reprojects worse than ``outlier_px``, every camera subset of size >= 2 is tried; the largest
  subset whose worst camera is under the threshold wins (ties: lowest RMS error). If none passes,
  the pair with the lowest RMS error is kept and the point is ``flagged``.

Layout assessment: ``condition_number`` is the condition number of the paper's Eq. 9 matrix for
three rays ``t_i = (sin(theta) cos(phi_i), sin(theta) sin(phi_i), cos(theta))``, ``phi_i`` in
``{-phi, 0, +phi}``. Its optimum, 1, is at ``theta = atan(sqrt(2)) = 54.7356 deg``, ``phi = 120
deg`` where the three rays are mutually orthogonal.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from portcas.camera import Camera

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "METHODS",
    "OPTIMUM_PHI_DEG",
    "OPTIMUM_THETA_DEG",
    "Triangulation",
    "condition_number",
    "condition_number_grid",
    "eq9_matrix",
    "layout_rays",
    "optimal_layout",
    "triangulate",
]

METHODS = ("lsq", "paper")
OPTIMUM_THETA_DEG = math.degrees(math.atan(math.sqrt(2.0)))  # 54.7356...
OPTIMUM_PHI_DEG = 120.0

# Central-difference step for the reprojection Jacobian (mm); the projection is smooth on the
# scale of the camera distance (~100 mm), so truncation error is ~1e-10 of the derivative.
_JAC_STEP_MM = 1e-3
# Up to this many points a camera's Jacobians are taken point by point (a live triangulation).
_FEW_POINTS = 8
_GN_ITERATIONS = 6
_GN_TOL_MM = 1e-7
# Smallest eigenvalue of sum(I - t t^T) below which the rays are (nearly) parallel.
_MIN_RAY_EIG = 1e-8


@dataclass(frozen=True)
class Triangulation:
    """Result of ``triangulate`` for ``N`` points seen by up to ``C`` cameras.

    ``p_mm`` (N, 3) box-frame mm, NaN where fewer than 2 cameras were usable; ``cov_mm2``
    (N, 3, 3); ``residual_px`` (N,) RMS reprojection error over the used cameras; ``used`` (C, N)
    which cameras the estimate rests on; ``n_used`` (N,); ``flagged`` (N,) True when no camera
    subset reprojected within ``outlier_px`` (the estimate is then doubtful).
    """

    p_mm: FloatArray
    cov_mm2: FloatArray
    residual_px: FloatArray
    used: BoolArray
    n_used: NDArray[np.int64]
    flagged: BoolArray
    method: str

    @property
    def ok(self) -> BoolArray:
        """(N,) True where a position was computed."""
        return _rows_finite(self.p_mm)


# ---------------------------------------------------------------- geometry helpers


def _rows_finite(a: FloatArray, axis: int = 1) -> BoolArray:
    """True where every value along ``axis`` is finite."""
    return np.asarray(np.isfinite(a).all(axis=axis), dtype=np.bool_)


def _rays_and_origins(
    cameras: Sequence[Camera], uv_px: FloatArray, seen: BoolArray
) -> tuple[FloatArray, FloatArray]:
    """(C, N, 3) unit rays in the box frame (NaN where unseen) and (C, 3) camera centres."""
    C, N = seen.shape
    rays = np.full((C, N, 3), np.nan)
    for c, cam in enumerate(cameras):
        if seen[c].any():
            rays[c, seen[c]] = cam.rays_box(uv_px[c, seen[c]])
    origins = np.stack([cam.pose.position_mm for cam in cameras])
    return rays, origins


def _lsq_point(origins: FloatArray, rays: FloatArray, mask: BoolArray) -> FloatArray:
    """Least-squares intersection of the masked rays: (N, 3), NaN if < 2 rays or parallel."""
    t = np.where(mask[..., None], rays, 0.0)
    w = mask.astype(np.float64)
    # A = sum_c w (I - t t^T), b = sum_c w (I - t t^T) o_c
    eye = np.eye(3)
    P = w[..., None, None] * (eye - t[..., :, None] * t[..., None, :])  # (C, N, 3, 3)
    A = P.sum(axis=0)
    b = np.einsum("cnij,cj->ni", P, origins)
    good = (mask.sum(axis=0) >= 2) & (np.linalg.eigvalsh(A)[:, 0] > _MIN_RAY_EIG)
    A_safe = np.where(good[:, None, None], A, eye)
    p = np.linalg.solve(A_safe, b[..., None])[..., 0]
    p[~good] = np.nan
    return p


def _pair_mean(origins: FloatArray, rays: FloatArray, mask: BoolArray) -> FloatArray:
    """Paper Eq. 6-7: mean of the closest points of every masked camera pair; (N, 3)."""
    C, N = mask.shape
    total = np.zeros((N, 3))
    count = np.zeros(N)
    for i, j in itertools.combinations(range(C), 2):
        both = mask[i] & mask[j]
        if not both.any():
            continue
        ti, tj = rays[i, both], rays[j, both]
        w0 = origins[i] - origins[j]
        b = np.einsum("nk,nk->n", ti, tj)
        d = ti @ w0
        e = tj @ w0
        den = 1.0 - b * b
        ok = den > 1e-12
        den = np.where(ok, den, 1.0)
        ci = (b * e - d) / den
        cj = (e - b * d) / den
        est = origins[i] + ci[:, None] * ti + origins[j] + cj[:, None] * tj
        idx = np.flatnonzero(both)[ok]
        total[idx] += est[ok]
        count[idx] += 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        p = total / count[:, None]
    p[count == 0] = np.nan
    return p


def _project_with_jacobian(
    cameras: Sequence[Camera], p_mm: FloatArray, need: BoolArray
) -> tuple[FloatArray, FloatArray]:
    """Projections (C, N, 2) and Jacobians (C, N, 2, 3) where ``need``: for a few points the
    camera's own ``project_box_jacobian`` (analytic for the pinhole), point by point in floats;
    for many, central differences over the whole batch (numpy's per-call cost then amortised)."""
    C, N = need.shape
    uv = np.full((C, N, 2), np.nan)
    J = np.full((C, N, 2, 3), np.nan)
    h = _JAC_STEP_MM
    offsets = np.concatenate([np.zeros((1, 3)), h * np.eye(3), -h * np.eye(3)])  # (7, 3)
    for c, cam in enumerate(cameras):
        sel = need[c]
        if not sel.any():
            continue
        idx = np.flatnonzero(sel)
        if len(idx) <= _FEW_POINTS:
            for n in idx:
                u, v, ju, jv = cam.project_box_jacobian(p_mm[n].tolist())
                uv[c, n] = (u, v)
                J[c, n] = (ju, jv)
            continue
        P = p_mm[sel]
        pts = (P[None, :, :] + offsets[:, None, :]).reshape(-1, 3)
        proj = cam.project_box(pts).reshape(7, -1, 2)
        uv[c, sel] = proj[0]
        J[c, sel] = np.transpose((proj[1:4] - proj[4:7]) / (2 * h), (1, 2, 0))
    return uv, J


def _gauss_newton(
    cameras: Sequence[Camera], uv_px: FloatArray, mask: BoolArray, p0: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Refine ``p0`` (N, 3) by Gauss-Newton on the reprojection error of the masked cameras.

    Returns the point, its projections (C, N, 2) and Jacobians (C, N, 2, 3). The projections are
    those of the last iterate moved by ``J dp`` (first order in a step below ``_GN_TOL_MM``),
    which saves one projection pass per call.
    """
    p = p0.copy()
    C, N = mask.shape
    out_uv = np.full((C, N, 2), np.nan)
    out_J = np.full((C, N, 2, 3), np.nan)
    active = _rows_finite(p)
    eye = np.eye(3)
    for _ in range(_GN_ITERATIONS):
        if not active.any():
            break
        m = mask & active[None, :]
        proj, J = _project_with_jacobian(cameras, p, m)
        r = proj - uv_px
        valid = m & np.isfinite(r).all(axis=2) & np.isfinite(J).all(axis=(2, 3))
        r = np.where(valid[..., None], r, 0.0)
        Jm = np.where(valid[..., None, None], J, 0.0)
        H = np.einsum("cnki,cnkj->nij", Jm, Jm)
        g = np.einsum("cnki,cnk->ni", Jm, r)
        solvable = active & (valid.sum(axis=0) >= 2) & (np.linalg.det(H) > 1e-12)
        H = np.where(solvable[:, None, None], H, eye)
        dp = -np.linalg.solve(H, g[..., None])[..., 0]
        dp[~solvable] = 0.0
        p += dp
        moved = proj + np.einsum("cnki,ni->cnk", np.where(np.isfinite(J), J, 0.0), dp)
        out_uv[:, active] = moved[:, active]
        out_J[:, active] = J[:, active]
        active = solvable & (np.abs(dp).max(axis=1) > _GN_TOL_MM)
    if active.any():  # not converged in _GN_ITERATIONS: evaluate at the final iterate
        proj, J = _project_with_jacobian(cameras, p, mask & active[None, :])
        out_uv[:, active] = proj[:, active]
        out_J[:, active] = J[:, active]
    return p, out_uv, out_J


def _errors(uv_px: FloatArray, mask: BoolArray, p: FloatArray, proj: FloatArray) -> FloatArray:
    """(C, N) reprojection error norms (px) of the masked cameras; NaN where not masked, inf
    where the point does not project (behind the camera)."""
    need = mask & _rows_finite(p)[None, :]
    e = np.linalg.norm(proj - uv_px, axis=2)
    e = np.where(need & ~np.isfinite(e), np.inf, e)
    return np.where(need, e, np.nan)


def _solve(
    cameras: Sequence[Camera],
    uv_px: FloatArray,
    origins: FloatArray,
    rays: FloatArray,
    mask: BoolArray,
    method: str,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Point (N, 3), per-camera errors (C, N), projections (C, N, 2), Jacobians (C, N, 2, 3)."""
    if method == "paper":
        p = _pair_mean(origins, rays, mask)
        proj, J = _project_with_jacobian(cameras, p, mask & _rows_finite(p)[None, :])
    else:
        p, proj, J = _gauss_newton(cameras, uv_px, mask, _lsq_point(origins, rays, mask))
    return p, _errors(uv_px, mask, p, proj), proj, J


def _rms(err: FloatArray) -> FloatArray:
    """(N,) sqrt of the mean over cameras of the squared error norms (NaN: camera not used)."""
    n = np.isfinite(err).sum(axis=0) + np.isinf(err).sum(axis=0)
    total = np.where(np.isnan(err), 0.0, err**2).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(total / np.maximum(n, 1)), np.nan)


def _max(err: FloatArray) -> FloatArray:
    out: FloatArray = np.where(np.isfinite(err) | np.isinf(err), err, -1.0).max(axis=0)
    return out


def _select_subsets(
    cameras: Sequence[Camera],
    uv_px: FloatArray,
    origins: FloatArray,
    rays: FloatArray,
    seen: BoolArray,
    rows: NDArray[np.intp],
    outlier_px: float,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Best camera subset for the points ``rows``: positions, used mask (C, n) and flag (n,)."""
    C = seen.shape[0]
    n = len(rows)
    s_seen = seen[:, rows]
    s_uv = uv_px[:, rows]
    s_rays = rays[:, rows]
    best_p = np.full((n, 3), np.nan)
    best_used = np.zeros((C, n), dtype=bool)
    best_rms = np.full(n, np.inf)
    best_size = np.zeros(n, dtype=int)
    pair_p = np.full((n, 3), np.nan)
    pair_used = np.zeros((C, n), dtype=bool)
    pair_rms = np.full(n, np.inf)
    for size in range(C, 1, -1):
        for subset in itertools.combinations(range(C), size):
            sub = np.zeros(C, dtype=bool)
            sub[list(subset)] = True
            # Points that see all of this subset and have not found a larger passing subset.
            cand = s_seen[sub].all(axis=0) & (best_size <= size)
            if not cand.any():
                continue
            mask = np.where(cand[None, :], sub[:, None], False)
            p, err, _, _ = _solve(cameras, s_uv, origins, s_rays, mask, "lsq")
            rms = _rms(np.where(mask, err, np.nan))
            worst = _max(np.where(mask, err, np.nan))
            finite = cand & _rows_finite(p) & np.isfinite(rms)
            passes = finite & (worst <= outlier_px) & (rms < best_rms)
            best_p[passes] = p[passes]
            best_used[:, passes] = mask[:, passes]
            best_rms[passes] = rms[passes]
            best_size[passes] = size
            if size == 2:
                better = finite & (rms < pair_rms)
                pair_p[better] = p[better]
                pair_used[:, better] = mask[:, better]
                pair_rms[better] = rms[better]
    flagged = best_size == 0
    best_p[flagged] = pair_p[flagged]
    best_used[:, flagged] = pair_used[:, flagged]
    return best_p, best_used, flagged


# ---------------------------------------------------------------- one point (a live triangulation)
#
# The same algorithm as above for N = 1, in plain floats per camera: a triangulator triangulates
# one marker at a time, where the batch code's ~100 numpy calls cost more than the arithmetic.

_Pt = tuple[float, float, float]
_NAN2 = (math.nan, math.nan)
_NAN23 = ((math.nan,) * 3, (math.nan,) * 3)


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _add_normal(
    H: list[float],
    g: list[float] | None,
    ju: Sequence[float],
    jv: Sequence[float],
    r0: float,
    r1: float,
) -> None:
    """``H += J^T J`` (row-major 3x3) and ``g += J^T r`` for one camera's ``J = [ju; jv]``."""
    for i in range(3):
        for j in range(3):
            H[3 * i + j] += ju[i] * ju[j] + jv[i] * jv[j]
        if g is not None:
            g[i] += ju[i] * r0 + jv[i] * r1


def _lsq_one(origins: FloatArray, rays: list[FloatArray | None], mask: list[bool]) -> _Pt | None:
    """``_lsq_point`` of one point."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    n = 0
    for c, on in enumerate(mask):
        t = rays[c]
        if on and t is not None:
            P = np.eye(3) - np.outer(t, t)
            A += P
            b += P @ origins[c]
            n += 1
    if n < 2 or not np.linalg.eigvalsh(A)[0] > _MIN_RAY_EIG:
        return None
    p = np.linalg.solve(A, b)
    return float(p[0]), float(p[1]), float(p[2])


def _solve_one(
    cameras: Sequence[Camera],
    uvs: list[tuple[float, float]],
    origins: FloatArray,
    rays: list[FloatArray | None],
    mask: list[bool],
) -> tuple[_Pt | None, list[float], list[tuple[float, float]], list[Any]]:
    """``_solve`` (lsq) of one point: the point, per-camera errors, projections, Jacobians."""
    C = len(cameras)
    p = _lsq_one(origins, rays, mask)
    out_uv: list[tuple[float, float]] = [_NAN2] * C
    out_J: list[Any] = [_NAN23] * C
    active = p is not None
    for _ in range(_GN_ITERATIONS):
        if not active:
            break
        assert p is not None
        Hf = [0.0] * 9
        gf = [0.0] * 3
        n_valid = 0
        proj: list[Any] = [None] * C
        for c, on in enumerate(mask):
            if on:
                u, v, ju, jv = cameras[c].project_box_jacobian(p)
                proj[c] = (u, v, ju, jv)
                r0, r1 = u - uvs[c][0], v - uvs[c][1]
                if _finite(r0, r1, *ju, *jv):
                    _add_normal(Hf, gf, ju, jv, r0, r1)
                    n_valid += 1
        H = np.array(Hf).reshape(3, 3)
        solvable = n_valid >= 2 and np.linalg.det(H) > 1e-12
        dp = -np.linalg.solve(H, np.array(gf)) if solvable else np.zeros(3)
        p = (p[0] + float(dp[0]), p[1] + float(dp[1]), p[2] + float(dp[2]))
        for c, pr in enumerate(proj):
            if pr is None:
                out_uv[c], out_J[c] = _NAN2, _NAN23
                continue
            u, v, ju, jv = pr
            du = sum(j * d for j, d in zip(ju, dp.tolist(), strict=True) if math.isfinite(j))
            dv = sum(j * d for j, d in zip(jv, dp.tolist(), strict=True) if math.isfinite(j))
            out_uv[c], out_J[c] = (u + du, v + dv), (ju, jv)
        active = solvable and float(np.abs(dp).max()) > _GN_TOL_MM
    if active and p is not None:  # not converged: evaluate at the final iterate
        for c, on in enumerate(mask):
            if on:
                u, v, ju, jv = cameras[c].project_box_jacobian(p)
                out_uv[c], out_J[c] = (u, v), (ju, jv)
    if p is not None and not _finite(*p):
        p = None
    err = [math.nan] * C
    if p is not None:
        for c, on in enumerate(mask):
            if on:
                e = math.hypot(out_uv[c][0] - uvs[c][0], out_uv[c][1] - uvs[c][1])
                err[c] = e if math.isfinite(e) else math.inf
    return p, err, out_uv, out_J


def _rms_one(err: list[float]) -> float:
    """``_rms`` of one point's errors (NaN: camera not used)."""
    used = [e for e in err if not math.isnan(e)]
    if not used:
        return math.nan
    return math.sqrt(sum(e * e for e in used) / len(used))


def _triangulate_one(
    cameras: Sequence[Camera], uv: FloatArray, outlier_px: float, sigma_px: float
) -> Triangulation:
    """``triangulate(method="lsq")`` of one point ``uv`` (C, 1, 2)."""
    C = len(cameras)
    uvs = [(float(uv[c, 0, 0]), float(uv[c, 0, 1])) for c in range(C)]
    rays: list[FloatArray | None] = [None] * C
    for c, cam in enumerate(cameras):
        if _finite(*uvs[c]):
            t = cam.rays_box(uv[c])[0]
            if np.isfinite(t).all():
                rays[c] = t
    seen = [t is not None for t in rays]
    used = seen if sum(seen) >= 2 else [False] * C
    origins = np.stack([cam.pose.position_mm for cam in cameras])
    p, err, proj, J = _solve_one(cameras, uvs, origins, rays, used)
    flagged = False
    worst = max((e for e in err if not math.isnan(e)), default=-1.0)
    if worst > outlier_px or (any(used) and p is None):
        if sum(used) <= 2:
            flagged = True
        else:
            best: tuple[_Pt | None, list[bool], float, int] = (None, [False] * C, math.inf, 0)
            pair: tuple[_Pt | None, list[bool], float] = (None, [False] * C, math.inf)
            for size in range(C, 1, -1):
                for subset in itertools.combinations(range(C), size):
                    if not all(used[c] for c in subset) or best[3] > size:
                        continue
                    mask = [c in subset for c in range(C)]
                    p_s, err_s, _, _ = _solve_one(cameras, uvs, origins, rays, mask)
                    rms = _rms_one(err_s)
                    if p_s is None or not math.isfinite(rms):
                        continue
                    worst_s = max(e for e in err_s if not math.isnan(e))
                    if worst_s <= outlier_px and rms < best[2]:
                        best = (p_s, mask, rms, size)
                    if size == 2 and rms < pair[2]:
                        pair = (p_s, mask, rms)
            flagged = best[3] == 0
            p, used = (pair[0], pair[1]) if flagged else (best[0], best[1])
            proj, J = [_NAN2] * C, [_NAN23] * C
            if p is not None:
                for c in range(C):
                    if used[c]:
                        u, v, ju, jv = cameras[c].project_box_jacobian(p)
                        proj[c], J[c] = (u, v), (ju, jv)
    ok = p is not None
    used = [u and ok for u in used]
    residual = math.nan
    cov = np.full((1, 3, 3), np.nan)
    if ok:
        residual = _rms_one(
            [
                math.hypot(proj[c][0] - uvs[c][0], proj[c][1] - uvs[c][1]) if used[c] else math.nan
                for c in range(C)
            ]
        )
        Hf = [0.0] * 9
        for c in range(C):
            if used[c]:
                fu, fv = (tuple(x if math.isfinite(x) else 0.0 for x in row) for row in J[c])
                _add_normal(Hf, None, fu, fv, 0.0, 0.0)
        H = np.array(Hf).reshape(3, 3)
        if abs(np.linalg.det(H)) > 1e-18:
            inv = sigma_px**2 * np.linalg.inv(H)
            cov[0] = 0.5 * (inv + inv.T)
    return Triangulation(
        p_mm=np.array([p if p is not None else (math.nan,) * 3], dtype=np.float64),
        cov_mm2=cov,
        residual_px=np.array([residual]),
        used=np.array(used, dtype=bool)[:, None],
        n_used=np.array([sum(used)], dtype=np.int64),
        flagged=np.array([flagged and ok]),
        method="lsq",
    )


# ---------------------------------------------------------------- public API


def triangulate(
    cameras: Sequence[Camera],
    uv_px: FloatArray,
    method: str = "lsq",
    outlier_px: float = 2.0,
    sigma_px: float = 0.3,
) -> Triangulation:
    """Triangulate ``N`` markers from their centroids in ``C >= 2`` cameras.

    ``uv_px`` is ``(C, N, 2)`` (or ``(C, 2)`` for one point) with NaN where a camera did not see
    the point. ``method`` is ``"lsq"`` (default, with outlier rejection) or ``"paper"``
    (pairwise closest points, Eq. 6-7). ``outlier_px`` is the reprojection error above which a
    camera is considered wrong (lsq only); ``sigma_px`` the centroid noise used for ``cov_mm2``.
    """
    if method not in METHODS:
        raise ValueError(f"method = {method!r}; expected one of {list(METHODS)}")
    if not (outlier_px > 0 and math.isfinite(outlier_px)):
        raise ValueError(f"outlier_px = {outlier_px}; expected a positive number of pixels")
    if not (sigma_px > 0 and math.isfinite(sigma_px)):
        raise ValueError(f"sigma_px = {sigma_px}; expected a positive number of pixels")
    uv = np.asarray(uv_px, dtype=np.float64)
    if uv.ndim == 2:
        uv = uv[:, None, :]
    C = len(cameras)
    if uv.ndim != 3 or uv.shape[0] != C or uv.shape[2] != 2:
        raise ValueError(f"uv_px must have shape (C={C}, N, 2); got {np.shape(uv_px)}")
    if C < 2:
        raise ValueError(f"triangulation needs at least 2 cameras; got {C}")
    N = uv.shape[1]
    if method == "lsq" and N == 1 and C <= _FEW_POINTS:
        return _triangulate_one(cameras, uv, outlier_px, sigma_px)
    seen = _rows_finite(uv, axis=2)
    rays, origins = _rays_and_origins(cameras, uv, seen)
    seen &= np.isfinite(rays).all(axis=2)
    used = seen & (seen.sum(axis=0) >= 2)[None, :]

    p, err, proj, J = _solve(cameras, uv, origins, rays, used, method)
    flagged = np.zeros(N, dtype=bool)
    if method == "lsq":
        worst = _max(np.where(used, err, np.nan))
        bad = np.flatnonzero((worst > outlier_px) | (used.any(axis=0) & ~_rows_finite(p)))
        # With exactly two cameras there is no subset to choose; the point is only flagged.
        many = bad[used[:, bad].sum(axis=0) > 2]
        flagged[bad[used[:, bad].sum(axis=0) <= 2]] = True
        if len(many):
            p_sub, used_sub, flag_sub = _select_subsets(
                cameras, uv, origins, rays, used, many, outlier_px
            )
            p[many] = p_sub
            used[:, many] = used_sub
            flagged[many] = flag_sub
            proj_sub, J_sub = _project_with_jacobian(cameras, p_sub, used_sub)
            proj[:, many] = proj_sub
            J[:, many] = J_sub
    ok = _rows_finite(p)
    used &= ok[None, :]
    p[~ok] = np.nan

    # Covariance and residual at the final estimate, from the cameras actually used.
    r = np.linalg.norm(proj - uv, axis=2)
    residual = _rms(np.where(used, r, np.nan))
    Jm = np.where(used[..., None, None] & np.isfinite(J), J, 0.0)
    H = np.einsum("cnki,cnkj->nij", Jm, Jm)
    invertible = ok & (np.abs(np.linalg.det(H)) > 1e-18)
    cov = np.full((N, 3, 3), np.nan)
    if invertible.any():
        cov[invertible] = sigma_px**2 * np.linalg.inv(H[invertible])
        cov[invertible] = 0.5 * (cov[invertible] + np.transpose(cov[invertible], (0, 2, 1)))
    residual = np.where(ok, residual, np.nan)
    return Triangulation(
        p_mm=p,
        cov_mm2=cov,
        residual_px=residual,
        used=used,
        n_used=used.sum(axis=0).astype(np.int64),
        flagged=flagged & ok,
        method=method,
    )


# ---------------------------------------------------------------- layout (paper Eq. 9)


def layout_rays(theta_deg: float, phi_deg: float) -> FloatArray:
    """(3, 3) unit rays ``t_i`` (rows) of the paper's layout at polar ``theta`` and spread ``phi``."""
    th = math.radians(theta_deg)
    phis = np.radians([-phi_deg, 0.0, phi_deg])
    return np.stack(
        [np.sin(th) * np.cos(phis), np.sin(th) * np.sin(phis), np.full(3, np.cos(th))], axis=1
    )


def eq9_matrix(rays: FloatArray) -> FloatArray:
    """The paper's Eq. 9 matrix (9, 3) mapping distances ``(c0, c1, c2)`` to ``d_i - d_j``.

    From Eq. 8, ``d_0 - d_1 = c_1 t_1 - c_0 t_0`` and cyclically, so block row ``k`` holds
    ``-t_k`` in column ``k`` and ``t_(k+1)`` in column ``k+1``.
    """
    t = np.asarray(rays, dtype=np.float64)
    if t.shape != (3, 3):
        raise ValueError(f"rays must have shape (3, 3); got {t.shape}")
    M = np.zeros((9, 3))
    for k in range(3):
        M[3 * k : 3 * k + 3, k] = -t[k]
        M[3 * k : 3 * k + 3, (k + 1) % 3] = t[(k + 1) % 3]
    return M


def condition_number(theta_deg: float, phi_deg: float) -> float:
    """2-norm condition number of the Eq. 9 matrix (SVD); ``inf`` for a degenerate layout."""
    s = np.linalg.svd(eq9_matrix(layout_rays(theta_deg, phi_deg)), compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 1e-12 * s[0] else math.inf


def condition_number_grid(theta_deg: FloatArray, phi_deg: FloatArray) -> FloatArray:
    """Vectorised ``condition_number`` over broadcast arrays of ``theta_deg`` and ``phi_deg``.

    Uses ``M^T M = 3 I - G`` with ``G`` the Gram matrix of the rays, whose eigenvalues have a
    closed form: ``G`` is persymmetric with ``g01 = g12 = a``, ``g02 = b``, so ``(1, 0, -1)`` has
    eigenvalue ``1 - b`` and the symmetric subspace gives ``1 + b/2 +- sqrt(b^2/4 + 2 a^2)``.
    """
    th = np.radians(np.asarray(theta_deg, dtype=np.float64))
    ph = np.radians(np.asarray(phi_deg, dtype=np.float64))
    s2, c2 = np.sin(th) ** 2, np.cos(th) ** 2
    a = s2 * np.cos(ph) + c2
    b = s2 * np.cos(2 * ph) + c2
    root = np.sqrt(0.25 * b * b + 2 * a * a)
    g = np.stack([1 - b, 1 + 0.5 * b + root, 1 + 0.5 * b - root])
    ev = 3.0 - g  # eigenvalues of M^T M
    lo, hi = ev.min(axis=0), ev.max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.sqrt(hi / lo)
    return np.where(lo > 1e-12 * hi, cond, np.inf)


def optimal_layout(step_deg: float = 0.05, refine: bool = False) -> tuple[float, float, float]:
    """Grid search over theta 0-90, phi 0-180 at ``step_deg``: (theta_deg, phi_deg, cond).

    With ``refine``, the grid minimum is then polished by successively finer local grids
    (to ~1e-6 degrees), which finds the exact optimum 54.7356 deg / 120 deg.
    """
    if not 1e-4 <= step_deg <= 10:
        raise ValueError(f"step_deg = {step_deg}; expected 0.0001-10 degrees")
    theta = np.arange(0.0, 90.0 + step_deg / 2, step_deg)
    phi = np.arange(0.0, 180.0 + step_deg / 2, step_deg)
    best = (math.nan, math.nan, math.inf)
    # Row blocks keep memory bounded (the full 0.05 deg grid has 6.5 million cells).
    for start in range(0, len(theta), 200):
        th = theta[start : start + 200]
        cond = condition_number_grid(th[:, None], phi[None, :])
        i, j = np.unravel_index(np.argmin(cond), cond.shape)
        if cond[i, j] < best[2]:
            best = (float(th[i]), float(phi[j]), float(cond[i, j]))
    if refine:
        span = step_deg
        while span > 1e-6:
            th = np.clip(np.linspace(best[0] - span, best[0] + span, 41), 0.0, 90.0)
            ph = np.clip(np.linspace(best[1] - span, best[1] + span, 41), 0.0, 180.0)
            cond = condition_number_grid(th[:, None], ph[None, :])
            i, j = np.unravel_index(np.argmin(cond), cond.shape)
            if cond[i, j] <= best[2]:
                best = (float(th[i]), float(ph[j]), float(cond[i, j]))
            span /= 10.0
    return best
