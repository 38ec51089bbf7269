"""Contact of our own between kinematic instruments and soft tissue (pure numpy).

pybullet's deformable-vs-kinematic contact was measured slow and jumpy (node jumps of tens of
millimetres, then divergence; see ``benchmarks/sim.py``), so the simulator keeps tool colliders off
and pushes gallbladder nodes out of every tool shape itself after each physics step
(``Physics.set_node_positions_mm`` -> ``resetMeshData``). Resting contact under gravity (a detached
gallbladder on the floor or the liver) stays with pybullet's static colliders, because
``resetMeshData`` sets positions but keeps velocities.

A tool is two capsules: the tip (jaws or hook, ``TIP_LENGTH_MM`` long) and the 5 mm shaft back to
the trocar. Capsules are segments ``a``, ``b`` (C, 3) with radii (C,).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TIP_LENGTH_MM = 10.0
SHAFT_RADIUS_MM = 2.5
# Contact radii of the tips: the L-hook is a 1 mm wire but its elbow sweeps a 4 mm width.
TIP_RADIUS_MM = {"grasper": 2.2, "hook": 2.0, "clipper": 2.4, "scissors": 2.0}
# Surface samples' barycentric weights: in a face (its centroid, half-way from it to each corner)
# and along an edge (its midpoint and quarter points).
FACE_WEIGHTS = (
    (1 / 3, 1 / 3, 1 / 3),
    (2 / 3, 1 / 6, 1 / 6),
    (1 / 6, 2 / 3, 1 / 6),
    (1 / 6, 1 / 6, 2 / 3),
)
EDGE_WEIGHTS = (0.5, 0.25, 0.75)


@dataclass(frozen=True)
class Capsules:
    """Segments ``a_mm``, ``b_mm`` (C, 3), radii ``r_mm`` (C,), owner index ``owner`` (C,)."""

    a_mm: np.ndarray
    b_mm: np.ndarray
    r_mm: np.ndarray
    owner: np.ndarray

    @staticmethod
    def empty() -> Capsules:
        z = np.zeros((0, 3))
        return Capsules(z, z.copy(), np.zeros(0), np.zeros(0, dtype=np.int64))


def tool_capsules(
    tips_mm: np.ndarray, trocars_mm: np.ndarray, kinds: list[str], owners: list[int]
) -> Capsules:
    """Tip and shaft capsules of tools with tips (T, 3) entering through trocars (T, 3)."""
    a, b, r, o = [], [], [], []
    for tip, troc, kind, own in zip(tips_mm, trocars_mm, kinds, owners, strict=True):
        d = troc - tip
        n = float(np.linalg.norm(d))
        u = d / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
        back = tip + TIP_LENGTH_MM * u
        a += [tip, back]
        b += [back, troc]
        r += [TIP_RADIUS_MM.get(kind, SHAFT_RADIUS_MM), SHAFT_RADIUS_MM]
        o += [own, own]
    if not a:
        return Capsules.empty()
    return Capsules(np.asarray(a), np.asarray(b), np.asarray(r), np.asarray(o, dtype=np.int64))


def _depths_t(p: np.ndarray, caps: Capsules) -> tuple[np.ndarray, np.ndarray]:
    """Depth (N, C) of points (N, 3) inside each capsule and the closest axis points (N, C, 3)
    (the arithmetic of the per-point push: the same roundings at a point resting on the skin)."""
    ab = caps.b_mm - caps.a_mm
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ncj,cj->nc", p[:, None, :] - caps.a_mm[None], ab) / denom, 0.0, 1.0)
    closest = caps.a_mm[None] + t[..., None] * ab[None]
    dist = np.linalg.norm(p[:, None, :] - closest, axis=2)
    return caps.r_mm[None] - dist, closest


def capsule_depths_mm(p_mm: np.ndarray, caps: Capsules) -> tuple[np.ndarray, np.ndarray]:
    """Depth (N, C) of points (N, 3) inside each capsule (>0 inside) and closest axis points (N, C, 3)."""
    return _depths_t(np.atleast_2d(np.asarray(p_mm, dtype=np.float64)), caps)


def push_out(
    p_mm: np.ndarray,
    caps: Capsules,
    skin_mm: float = 0.2,
    exempt: np.ndarray | None = None,
    depth0: np.ndarray | None = None,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Points (N, 3) moved out of every capsule (to ``skin_mm`` beyond its surface).

    Returns the new points, the deepest penetration before the push (mm, 0 if none) and the mask
    (N,) of points moved. ``exempt`` (N,) bool marks points left alone (nodes held by a jaw).
    Two passes resolve a point squeezed between two capsules (tip and shaft meet at an angle);
    the second tests only the points the first moved (the others did not change). ``depth0``
    (N, C), if given, receives the depths before the push.
    """
    p = np.array(p_mm, dtype=np.float64)
    moved = np.zeros(len(p), dtype=bool)
    if not len(caps.r_mm) or not len(p):
        return p, 0.0, moved
    deepest = 0.0
    idx = np.arange(len(p))
    for k in range(2):
        q = p[idx]
        depth, closest_all = _depths_t(q, caps)
        if exempt is not None:
            depth[exempt[idx]] = -np.inf
        if k == 0:
            deepest = float(max(0.0, depth.max()))
            if depth0 is not None:
                depth0[...] = depth
        inside = depth > -skin_mm
        if not inside.any():
            break
        n_i, c_i = np.nonzero(inside)
        # A point inside one capsule (nearly every one) off its axis: one push, all at once.
        d_all = q[n_i] - closest_all[n_i, c_i]
        dn_all = np.linalg.norm(d_all, axis=1)
        single = (np.bincount(n_i, minlength=len(idx))[n_i] == 1) & (dn_all >= 1e-9)
        if single.any():
            ns, cs = n_i[single], c_i[single]
            out_mm = (caps.r_mm[cs] + skin_mm)[:, None]
            p[idx[ns]] = closest_all[ns, cs] + d_all[single] / dn_all[single, None] * out_mm
            moved[idx[ns]] = True
        # The rest one push per (point, capsule) pair, in order (a point inside two takes both).
        for n, c in zip(n_i[~single].tolist(), c_i[~single].tolist(), strict=True):
            g = idx[n]
            d = p[g] - closest_all[n, c]
            dn = float(np.linalg.norm(d))
            if dn < 1e-9:  # on the axis: push perpendicular to it
                ax = caps.b_mm[c] - caps.a_mm[c]
                d = np.cross(ax, [0.0, 0.0, 1.0])
                if np.linalg.norm(d) < 1e-9:
                    d = np.array([1.0, 0.0, 0.0])
                dn = float(np.linalg.norm(d))
            p[g] = closest_all[n, c] + d / dn * (caps.r_mm[c] + skin_mm)
            moved[g] = True
        idx = idx[np.unique(n_i)]
    return p, deepest, moved


def ellipsoid_push_out(
    p_mm: np.ndarray, centre_mm: np.ndarray, radii_mm: np.ndarray, skin_mm: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) moved radially (in the ellipsoid's scaled space) onto its surface + skin.

    Returns the new points and the approximate depth (N,) each was inside (<= 0 outside).
    """
    p = np.atleast_2d(np.asarray(p_mm, dtype=np.float64))
    q = (p - centre_mm) / radii_mm
    rho = np.maximum(np.linalg.norm(q, axis=1), 1e-9)
    depth = (1.0 - rho) * float(np.min(radii_mm)) + skin_mm
    out = p.copy()
    inside = depth > 0
    if inside.any():
        scale = 1.0 + skin_mm / float(np.min(radii_mm))
        out[inside] = centre_mm + (q[inside] / rho[inside, None]) * scale * radii_mm
    return out, depth


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles (F, 3) on the boundary of a tet mesh (faces used by exactly one tet)."""
    t = np.asarray(tets, dtype=np.int64)
    f = np.concatenate([t[:, [0, 1, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 3]], t[:, [1, 2, 3]]])
    key = np.sort(f, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return f[count[inv.ravel()] == 1]


@dataclass(frozen=True)
class SurfaceSamples:
    """Contact samples of a tet surface: each a weighted sum of up to three nodes.

    ``nodes`` (M, 3) node indices, ``w`` (M, 3) weights (rows sum to 1): the nodes themselves,
    the face centroids, points half-way from each centroid to a corner, and each edge's midpoint
    and quarter points, so a thin tip (a 2 mm hook) cannot slip between samples of the coarse FEM
    mesh (edges up to about 10 mm).
    """

    nodes: np.ndarray
    w: np.ndarray

    @staticmethod
    def of(faces: np.ndarray) -> SurfaceSamples:
        f = np.asarray(faces, dtype=np.int64)
        verts = np.unique(f)
        edges = np.unique(
            np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [0, 2]]]), 1), axis=0
        )
        on_edges = np.stack([edges[:, 0], edges[:, 1], edges[:, 1]], 1)
        in_face = [np.tile(w, (len(f), 1)) for w in FACE_WEIGHTS]
        on_edge = [np.tile([a, 1.0 - a, 0.0], (len(edges), 1)) for a in EDGE_WEIGHTS]
        nodes = np.concatenate(
            [np.stack([verts, verts, verts], 1)]
            + [f] * len(FACE_WEIGHTS)
            + [on_edges] * len(EDGE_WEIGHTS)
        )
        w = np.concatenate([np.tile([1.0, 0.0, 0.0], (len(verts), 1)), *in_face, *on_edge])
        return SurfaceSamples(nodes, w)

    def points(self, nodes_mm: np.ndarray) -> np.ndarray:
        return np.einsum("mk,mkj->mj", self.w, nodes_mm[self.nodes])  # type: ignore[no-any-return]

    def near(self, nodes_mm: np.ndarray, caps: Capsules, reach_mm: float) -> SurfaceSamples:
        """The samples that can touch a capsule: one of their nodes within ``reach_mm`` (the
        longest surface edge or more) of its surface. The rest need no test this step."""
        depth, _ = capsule_depths_mm(nodes_mm, caps)
        close = depth.max(axis=1) > -reach_mm if len(caps.r_mm) else np.zeros(len(nodes_mm), bool)
        keep = close[self.nodes].any(axis=1)
        return SurfaceSamples(self.nodes[keep], self.w[keep])


def push_surface_out(
    nodes_mm: np.ndarray,
    samples: SurfaceSamples,
    caps: Capsules,
    exempt: np.ndarray | None = None,
    skin_mm: float = 0.2,
    depth0: np.ndarray | None = None,
    rows0: np.ndarray | None = None,
) -> tuple[np.ndarray, float, bool]:
    """Nodes (N, 3) moved so no surface sample lies inside a capsule.

    A sample inside is moved to the capsule surface; each of its nodes takes that displacement
    (a node touched by several samples takes the largest). Returns the new nodes, the deepest
    penetration before the push (mm) and whether anything moved. ``exempt`` (N,) nodes stay put.
    ``rows0`` (ascending indices), if given, are the only samples that can be inside (the rest
    are known to be clear): the first pass tests those alone, the second every sample on a node
    that moved. ``depth0`` (len(rows0) or M, C), if given, receives the tested samples' depth
    in each capsule before the push.
    """
    out = np.array(nodes_mm, dtype=np.float64)
    if not len(caps.r_mm):
        return out, 0.0, False
    deepest = 0.0
    any_moved = False
    # The samples to test (the second pass: those on nodes that moved).
    rows = np.arange(len(samples.w)) if rows0 is None else rows0
    for k in range(2):
        nodes_k, w_k = samples.nodes[rows], samples.w[rows]
        pts = np.einsum("mk,mkj->mj", w_k, out[nodes_k])
        new, d, moved = push_out(pts, caps, skin_mm, depth0=depth0 if k == 0 else None)
        if k == 0:
            deepest = d
        if not moved.any():
            break
        delta = np.zeros_like(out)
        m_i = np.flatnonzero(moved)
        dm = new[m_i] - pts[m_i]
        nm = np.linalg.norm(dm, axis=1)
        # Each node takes the largest displacement of the samples it is in (the first such
        # sample on ties): assign in ascending size, so the largest is written last.
        r_i, c_i = np.nonzero((w_k[m_i] > 0) & (nm[:, None] > 0))
        order = np.lexsort((-r_i, nm[r_i]))
        delta[nodes_k[m_i][r_i[order], c_i[order]]] = dm[r_i[order]]
        if exempt is not None:
            delta[exempt] = 0.0
        out += delta
        any_moved = True
        changed = np.any(delta != 0.0, axis=1)
        rows = np.flatnonzero(changed[samples.nodes].any(axis=1))
    return out, deepest, any_moved
