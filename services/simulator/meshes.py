"""Visual meshes of the hepatocystic structures and the cystic-plate bands (plain arrays).

pybullet draws a ``GEOM_CAPSULE`` visual as the convex hull of a few dozen support points: a
faceted prism with pointed ends. A chain of them (one per polyline segment of a duct or artery,
re-posed every frame) showed a ridge at every joint and pencil-point ends. These meshes replace
them: smooth swept tubes with hemispherical caps, their own vertex normals, and texture
coordinates that run on along the structure (``v`` is the arc length in texture tiles from the
structure's start), so a chain's links join without a seam. The cystic-plate bands are flattened,
tapering webs of uneven width that fan out where they meet the liver, not a comb of equal rods.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TILE_MM = 24.0  # one texture repeat (render.TILE_MM)


@dataclass(frozen=True)
class VisualMesh:
    """Vertices (V, 3) mm, faces (F, 3) counter-clockwise from outside, uv (V, 2), unit vertex
    normals (V, 3)."""

    vertices_mm: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    normals: np.ndarray


def _frames(
    path: np.ndarray, ref: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit tangents and two normals per point of a polyline (K, 3), parallel-transported so the
    rings do not twist; the first normal starts as near ``ref`` as it can."""
    t = np.gradient(path, axis=0) if len(path) > 2 else np.repeat(path[1:] - path[:1], 2, 0)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    if ref is None or abs(float(np.asarray(ref) @ t[0])) > 0.99 * np.linalg.norm(ref):
        ref = np.array([1.0, 0.0, 0.0]) if abs(t[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    ref = np.asarray(ref, dtype=np.float64)
    n1 = np.empty_like(t)
    cur = ref - (ref @ t[0]) * t[0]
    for i in range(len(t)):
        cur = cur - (cur @ t[i]) * t[i]
        cur /= max(float(np.linalg.norm(cur)), 1e-12)
        n1[i] = cur
    return t, n1, np.cross(t, n1)


def swept_tube(
    path_mm: np.ndarray,
    radius_mm: float | np.ndarray,
    n_around: int = 16,
    cap_rings: int = 4,
    v0_mm: float = 0.0,
    aspect: float | np.ndarray = 1.0,
    wobble: np.ndarray | None = None,
    across: np.ndarray | None = None,
) -> VisualMesh:
    """A smooth tube along ``path_mm`` (K, 3) with hemispherical caps.

    ``radius_mm`` and ``aspect`` (the second axis over the first: < 1 flattens it into a band,
    its wide side towards ``across``) per point or scalar; ``wobble`` (K, n_around) multiplies each ring's radius (lumps). The
    texture's ``v`` is ``v0_mm`` plus the arc length, in ``TILE_MM`` tiles (caps included), ``u``
    goes once round (a duplicated seam column, so it wraps without a jump).
    """
    p = np.asarray(path_mm, dtype=np.float64)
    k = len(p)
    r = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), (k,))
    asp = np.broadcast_to(np.asarray(aspect, dtype=np.float64), (k,))
    t, n1, n2 = _frames(p, across)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    phi = 2 * np.pi * np.arange(n_around + 1) / n_around
    cos, sin = np.cos(phi), np.sin(phi)
    wob = np.ones((k, n_around + 1))
    if wobble is not None:
        w = np.asarray(wobble, dtype=np.float64)
        wob = np.concatenate([w, w[:, :1]], axis=1)
    # Rings: start cap (pole side first), body, end cap. Each ring: centre, frame, radius,
    # aspect, its normal's tilt along the axis (cos) and v.
    rows = []
    theta = np.linspace(0.0, np.pi / 2, cap_rings + 1)[1:-1]  # from the pole, pole excluded
    for th in theta:
        rows.append(
            (p[0] - t[0] * r[0] * np.cos(th), 0, np.sin(th), -np.cos(th), -r[0] * np.cos(th))
        )
    for i in range(k):
        rows.append((p[i], i, 1.0, 0.0, s[i]))
    for th in theta[::-1]:
        rows.append(
            (
                p[-1] + t[-1] * r[-1] * np.cos(th),
                k - 1,
                np.sin(th),
                np.cos(th),
                s[-1] + r[-1] * np.cos(th),
            )
        )
    verts, norms, uvs = [], [], []
    for centre, i, sin_th, cos_th, v in rows:
        a = r[i] * sin_th * wob[i]
        radial = cos[:, None] * n1[i] + (asp[i] * sin)[:, None] * n2[i]
        verts.append(centre + a[:, None] * radial)
        # The normal of an elliptical ring: the gradient of (x/a)^2 + (y/(asp a))^2.
        rn = cos[:, None] * n1[i] + (sin / max(asp[i], 1e-3))[:, None] * n2[i]
        rn /= np.linalg.norm(rn, axis=1, keepdims=True)
        norms.append(sin_th * rn + cos_th * t[i])
        uvs.append(np.stack([phi / (2 * np.pi), np.full(n_around + 1, v / TILE_MM)], axis=1))
    n_rings = len(rows)
    m = n_around + 1
    poles_v = [p[0] - t[0] * r[0], p[-1] + t[-1] * r[-1]]
    verts_a = np.vstack([*verts, poles_v])
    norms_a = np.vstack([*norms, -t[0], t[-1]])
    uv_a = np.vstack([*uvs, [[0.5, (-r[0]) / TILE_MM], [0.5, (s[-1] + r[-1]) / TILE_MM]]])
    ii, jj = np.meshgrid(np.arange(n_rings - 1), np.arange(n_around), indexing="ij")
    a0 = (ii * m + jj).ravel()
    faces = [np.stack([a0, a0 + 1, a0 + m], 1), np.stack([a0 + 1, a0 + m + 1, a0 + m], 1)]
    p0, p1 = n_rings * m, n_rings * m + 1
    j = np.arange(n_around)
    last = (n_rings - 1) * m
    faces.append(np.stack([np.full(n_around, p0), j + 1, j], 1))
    faces.append(np.stack([np.full(n_around, p1), last + j, last + j + 1], 1))
    v0 = v0_mm / TILE_MM
    uv_a[:, 1] += v0
    norms_a /= np.maximum(np.linalg.norm(norms_a, axis=1, keepdims=True), 1e-12)
    return VisualMesh(verts_a, np.concatenate(faces).astype(np.int64), uv_a, norms_a)


def capsule(length_mm: float, radius_mm: float, v0_mm: float = 0.0) -> VisualMesh:
    """One link of a chain: a smooth capsule along +z centred at the origin (cap centres at
    +-length/2); ``v0_mm`` is the structure's arc length at its first cap centre, so the texture
    runs on from the link before."""
    half = 0.5 * float(length_mm)
    return swept_tube(
        np.array([[0.0, 0.0, -half], [0.0, 0.0, half]]),
        radius_mm,
        n_around=10,
        v0_mm=v0_mm,
        cap_rings=3,
    )


def plate_band(
    p0_mm: np.ndarray,
    p1_mm: np.ndarray,
    thickness_mm: float,
    across: np.ndarray,
    half_width_mm: float,
    rng: np.random.Generator,
) -> VisualMesh:
    """A cystic-plate attachment from the gallbladder (``p0_mm``) to the liver bed (``p1_mm``):
    a thin web of areolar tissue, its wide side along ``across`` (along the row of attachments,
    so neighbours nearly meet in an uneven veil), uneven in width along it, fanning out where it
    inserts into the liver, slightly bowed and lumpy (seeded by ``rng``)."""
    p0, p1 = np.asarray(p0_mm, float), np.asarray(p1_mm, float)
    d = p1 - p0
    length = max(float(np.linalg.norm(d)), 1e-6)
    n = 5
    f = np.linspace(0.0, 1.0, n)
    # A gentle bow sideways (the band is not a ruler), in its own plane.
    bow = rng.uniform(-0.1, 0.1) * length * np.sin(np.pi * f)
    path = p0 + f[:, None] * d + bow[:, None] * np.asarray(across, float)
    width = half_width_mm * (
        rng.uniform(0.6, 1.1)
        + rng.uniform(0.3, 0.8) * f**2  # fans out into the liver bed
        + 0.2 * np.sin(np.pi * f * rng.uniform(1.5, 3.0) + rng.uniform(0, 6))
    )
    width = np.maximum(width, 0.5 * half_width_mm)
    wobble = 1.0 + 0.1 * rng.standard_normal((n, 8))
    return swept_tube(
        path,
        width,
        n_around=8,
        cap_rings=2,
        aspect=np.clip(0.5 * thickness_mm / width, 0.12, 1.0),
        wobble=wobble,
        across=across,
    )


def smooth_path(points_mm: np.ndarray, step_mm: float) -> np.ndarray:
    """A polyline (K, 3) resampled every ``step_mm`` along a Catmull-Rom curve through it."""
    p = np.asarray(points_mm, dtype=np.float64)
    ext = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    out = []
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1 : i + 3]
        n = max(2, int(np.ceil(np.linalg.norm(p2 - p1) / step_mm)))
        t = np.linspace(0, 1, n, endpoint=False)[:, None]
        out.append(
            0.5
            * (
                2 * p1
                + (p2 - p0) * t
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                + (3 * p1 - p0 - 3 * p2 + p3) * t**3
            )
        )
    out.append(p[-1:])
    return np.vstack(out)
