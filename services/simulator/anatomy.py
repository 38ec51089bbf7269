"""Procedural, seeded anatomy of the hepatocystic region (pure: numpy, tetgen, trimesh).

Patient frame, millimetres: x to the patient's left as seen by the trainee (the trainee's right),
y away from the trainee, z up -- the same axes as the box frame, so the default box-to-patient
mapping is the identity. Nothing here talks to pybullet; ``services.simulator.physics`` loads what
this module builds.

Contents of an ``Anatomy``:

* ``liver``: a static, slightly lumpy ellipsoid (its collider and surface functions); the drawn
  surface thins in front to a sharp anterior border (``thin_anterior_edge``).
* ``liver_edge``: the liver's free border over the hilum, hanging in front of the hepatocystic
  triangle at rest and rolled up off it, in stages, by the assistant's fundus lift (``LiverEdge``).
* ``gallbladder``: a pear-shaped FEM tetrahedral mesh (``nodes_mm`` (N, 3), ``tets`` (M, 4), every
  tet positively oriented) of ~200 simulation nodes, plus a finer render surface. Its local frame
  (neck point, long axis ``u``, liver-bed direction ``b``) gives each node an axial coordinate
  ``t`` (0 at the neck / Hartmann's pouch, 1 at the fundus).
* ``attachments``: gallbladder surface nodes on the liver-bed side; these are the cystic plate.
* ``structures``: tubular structures as polylines with a radius: cystic duct and cystic artery
  (entering the gallbladder; their first point is the gallbladder end), common hepatic duct,
  common bile duct, right hepatic artery.
* ``strands``: connective tissue and fat of the hepatocystic triangle as segments, in layers: the
  anterior peritoneal leaf lying over the duct and artery (it ``covers`` them: they are not seen
  until it is divided), the fat web between them, and the posterior peritoneal leaf behind them.

At rest (``build_anatomy``) the liver's free border hangs over the hilum, Hartmann's pouch sags
medially over the triangle and the triangle is folded shut under it (``fold``: the neck region of the gallbladder, and the duct, the artery, the
junction and the fat tied to it, carried by the sag); the infundibulum traction that reverses the
sag (lateral, ``OPENING_TRACTION_MM``) unfolds it. ``build_open_anatomy`` is the opened pose, the
construction frame of every landmark.

Scenarios: ``normal``; ``short_duct`` (a short cystic duct: the common bile duct lies close to the
gallbladder neck); ``crossing_artery`` (the right hepatic artery loops through the triangle close to
the neck -- a "caterpillar hump" -- and gives a short cystic artery). ``random`` picks one from the
seed. The seed also jitters every landmark by a few millimetres and draws the strands.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from portcas.errors import ConfigError


@dataclass(frozen=True)
class Variant:
    """A named anatomical variant: what it teaches and how hard it is (1 easy .. 3 hard)."""

    name: str
    label: str
    teaching_point: str
    difficulty: int


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(
            "normal",
            "normal anatomy",
            "Clear the hepatocystic triangle, free the lower third of the gallbladder from the "
            "cystic plate and see two and only two structures entering it before any clip.",
            1,
        ),
        Variant(
            "short_duct",
            "short cystic duct",
            "The common bile duct lies close to the neck: clip the cystic duct near the "
            "gallbladder, never at its junction.",
            2,
        ),
        Variant(
            "anterior_artery",
            "cystic artery anterior to the duct",
            "The artery crosses in front of the duct: the first tubular structure met is not "
            "necessarily the duct; identify both before clipping either.",
            2,
        ),
        Variant(
            "double_artery",
            "double cystic artery",
            "A second, small cystic artery enters the gallbladder: three structures, so 'two and "
            "only two' fails until the branch is coagulated or clipped and divided.",
            3,
        ),
        Variant(
            "low_parallel",
            "low, parallel cystic duct",
            "The cystic duct runs beside the common hepatic duct and joins it low: the common "
            "bile duct can be taken for the cystic duct (the classic bile-duct injury).",
            3,
        ),
        Variant(
            "inflamed",
            "inflamed gallbladder, dense adhesions",
            "Thick fat and dense adhesions hide everything and divide slowly: dissect patiently "
            "in contact, and keep the hook off the wall and the liver.",
            3,
        ),
        Variant(
            "crossing_artery",
            "right hepatic artery caterpillar hump",
            "The right hepatic artery loops through the triangle near the neck and gives a short "
            "cystic artery: clipping the loop is a vascular injury.",
            3,
        ),
    )
}
SCENARIOS = tuple(VARIANTS)
BED_GAP_MM = 8.0  # gallbladder wall to liver surface across the cystic plate
SAG_T = 0.25  # axial extent of the sagging neck region (Hartmann's pouch and infundibulum)
PLATE_T0 = 0.2  # the cystic plate holds the body from here to the fundus

# Realistic colours (linear RGBA 0-1), tuned by eye in colours.toml beside this module.
COLOURS_FILE = Path(__file__).with_name("colours.toml")
_TISSUE = tomllib.loads(COLOURS_FILE.read_text(encoding="utf-8"))["tissue"]
COLOURS: dict[str, tuple[float, float, float, float]] = {
    name: (r, g, b, a) for name, (r, g, b, a) in _TISSUE.items()
}


# ---------------------------------------------------------------- meshes


@dataclass(frozen=True)
class TetMesh:
    """A tetrahedral mesh: ``nodes_mm`` (N, 3), ``tets`` (M, 4) int, positive orientation."""

    nodes_mm: np.ndarray
    tets: np.ndarray

    @property
    def n_nodes(self) -> int:
        return len(self.nodes_mm)

    def volumes_mm3(self) -> np.ndarray:
        return tet_volumes_mm3(self.nodes_mm, self.tets)

    def edges(self) -> np.ndarray:
        """Unique undirected edges (E, 2) of all tets."""
        t = self.tets
        e = np.concatenate(
            [t[:, [0, 1]], t[:, [0, 2]], t[:, [0, 3]], t[:, [1, 2]], t[:, [1, 3]], t[:, [2, 3]]]
        )
        e.sort(axis=1)
        return np.unique(e, axis=0)


@dataclass(frozen=True)
class SurfaceMesh:
    """A triangle surface: ``vertices_mm`` (V, 3), ``faces`` (F, 3) int, outward winding."""

    vertices_mm: np.ndarray
    faces: np.ndarray


def tet_volumes_mm3(nodes_mm: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes (M,) of tets (M, 4) over nodes (N, 3); positive = right-handed."""
    a, b, c, d = (nodes_mm[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0  # type: ignore[no-any-return]


def orient_tets(nodes_mm: np.ndarray, tets: np.ndarray, min_volume_mm3: float = 1e-3) -> np.ndarray:
    """Tets with every negative one flipped and degenerate ones (|V| < min) dropped."""
    tets = np.array(tets, dtype=np.int64)
    vol = tet_volumes_mm3(nodes_mm, tets)
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return tets[np.abs(vol) >= min_volume_mm3]


def write_vtk(path: str | Path, nodes: np.ndarray, tets: np.ndarray) -> Path:
    """Legacy ASCII VTK unstructured grid of tets in the form pybullet's loader accepts.

    One point per line and ``4 i j k l`` cells (meshio's output is rejected by pybullet). The
    coordinates are written as given; the caller chooses the unit.
    """
    p = Path(path)
    lines = [
        "# vtk DataFile Version 2.0",
        "portcas tetrahedral mesh",
        "ASCII",
        "DATASET UNSTRUCTURED_GRID",
        f"POINTS {len(nodes)} double",
    ]
    lines += [f"{q[0]:.7f} {q[1]:.7f} {q[2]:.7f}" for q in np.asarray(nodes, dtype=np.float64)]
    lines.append(f"CELLS {len(tets)} {5 * len(tets)}")
    lines += [f"4 {t[0]} {t[1]} {t[2]} {t[3]}" for t in np.asarray(tets, dtype=np.int64)]
    lines.append(f"CELL_TYPES {len(tets)}")
    lines += ["10"] * len(tets)
    p.write_text("\n".join(lines) + "\n", encoding="ascii")
    return p


def read_vtk(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back what ``write_vtk`` wrote: nodes (N, 3) and tets (M, 4)."""
    words = Path(path).read_text(encoding="ascii").split()
    i = words.index("POINTS")
    n = int(words[i + 1])
    nodes = np.array(words[i + 3 : i + 3 + 3 * n], dtype=np.float64).reshape(n, 3)
    j = words.index("CELLS")
    m = int(words[j + 1])
    cells = np.array(words[j + 3 : j + 3 + 5 * m], dtype=np.int64).reshape(m, 5)
    return nodes, cells[:, 1:]


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Wavefront OBJ of a triangle mesh (coordinates as given)."""
    p = Path(path)
    lines = [f"v {q[0]:.7f} {q[1]:.7f} {q[2]:.7f}" for q in np.asarray(vertices, dtype=np.float64)]
    lines += [f"f {f[0] + 1} {f[1] + 1} {f[2] + 1}" for f in np.asarray(faces, dtype=np.int64)]
    p.write_text("\n".join(lines) + "\n", encoding="ascii")
    return p


# ---------------------------------------------------------------- gallbladder


@dataclass(frozen=True)
class GallbladderShape:
    """Pear-shaped body of revolution about the axis from the neck to the fundus."""

    neck_mm: np.ndarray
    axis: np.ndarray  # u, unit, neck -> fundus
    bed_dir: np.ndarray  # b, unit, perpendicular to u, towards the liver bed
    length_mm: float = 72.0
    r_neck_mm: float = 5.5
    r_max_mm: float = 14.0
    # Hartmann's pouch at rest: the neck region is carried by ``sag_mm`` (3,), in full at the neck
    # and fading to nothing at axial ``SAG_T`` (the body on its bed does not move).
    sag_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def offset_mm(self, t: np.ndarray) -> np.ndarray:
        """Displacement (..., 3) of the cross-section centre at ``t``: the sag of the neck."""
        return self.sag_weight(t)[..., None] * self.sag_mm  # type: ignore[no-any-return]

    def sag_weight(self, t: np.ndarray) -> np.ndarray:
        """Share (0..1) of the sag carried at axial coordinates ``t``."""
        return np.clip(1.0 - np.asarray(t, dtype=np.float64) / SAG_T, 0.0, 1.0)  # type: ignore[no-any-return]

    @property
    def neck_point_mm(self) -> np.ndarray:
        """The neck (Hartmann's pouch end of the axis) where it lies, sag included."""
        return self.neck_mm + self.sag_mm  # type: ignore[no-any-return]

    @property
    def side_dir(self) -> np.ndarray:
        """Unit, perpendicular to u and b, pointing caudad (towards the scope: angle +pi/2)."""
        s = np.cross(self.axis, self.bed_dir)
        return s if s[1] <= 0 else -s  # type: ignore[no-any-return]

    def radius_mm(self, t: np.ndarray) -> np.ndarray:
        """Radius (mm) at axial coordinates ``t`` (0 neck .. 1 fundus)."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
        body = self.r_neck_mm + (self.r_max_mm - self.r_neck_mm) * np.sin(
            0.5 * np.pi * np.minimum(t / 0.62, 1.0)
        )
        r_top = self.r_max_mm
        cap = r_top * np.sqrt(np.clip(1.0 - ((t - 0.8) / 0.2) ** 2, 0.0, 1.0))
        return np.where(t <= 0.8, body, cap)  # type: ignore[no-any-return]

    def point(
        self, t: np.ndarray, angle_rad: np.ndarray, radial: np.ndarray | float = 1.0
    ) -> np.ndarray:
        """Points (N, 3) at axial ``t``, angle about the axis (0 = bed side) and radial fraction."""
        t = np.asarray(t, dtype=np.float64)
        a = np.asarray(angle_rad, dtype=np.float64)
        r = self.radius_mm(t) * radial
        return (
            self.neck_mm
            + (t * self.length_mm)[..., None] * self.axis
            + (r * np.cos(a))[..., None] * self.bed_dir
            + (r * np.sin(a))[..., None] * self.side_dir
            + self.offset_mm(t)
        )

    def unsagged(self, p_mm: np.ndarray) -> np.ndarray:
        """Points (N, 3) moved back by the sag: where they lie on the straight (open) body."""
        p = np.atleast_2d(np.asarray(p_mm, dtype=np.float64))
        if not np.any(self.sag_mm):
            return p
        q = p
        for _ in range(4):  # the offset depends on t, which depends on the point: iterate
            t = ((q - self.neck_mm) @ self.axis) / self.length_mm
            q = p - self.offset_mm(t)
        return q

    def local(self, p_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axial coordinate ``t`` and radial distance (mm) of points (N, 3)."""
        d = self.unsagged(p_mm) - self.neck_mm
        along = d @ self.axis
        radial = np.linalg.norm(d - along[:, None] * self.axis, axis=1)
        return along / self.length_mm, radial

    def depth_inside_mm(self, p_mm: np.ndarray) -> np.ndarray:
        """How far (mm) points (N, 3) lie inside the rest shape (negative = outside)."""
        t, radial = self.local(p_mm)
        inside_axis = (t >= 0) & (t <= 1)
        return np.where(inside_axis, self.radius_mm(t) - radial, -np.inf)  # type: ignore[no-any-return]

    def surface(self, n_around: int, n_along: int) -> SurfaceMesh:
        """Closed triangle surface with a pole at each end; outward winding."""
        ts = np.linspace(0.0, 1.0, n_along)[1:-1]
        angles = 2 * np.pi * np.arange(n_around) / n_around
        T, A = np.meshgrid(ts, angles, indexing="ij")
        ring = self.point(T.ravel(), A.ravel())
        return capped_surface(
            self.neck_point_mm, ring, self.neck_mm + self.length_mm * self.axis, n_around
        )


def capped_surface(
    pole0_mm: np.ndarray, rings_mm: np.ndarray, pole1_mm: np.ndarray, n_around: int
) -> SurfaceMesh:
    """Closed surface through rings of ``n_around`` points ((R * n_around, 3), ring by ring)
    closed by a pole at each end; outward winding (for a body that is star-shaped about its
    vertex mean)."""
    verts = np.vstack([pole0_mm[None], rings_mm, pole1_mm[None]])
    n_rings = len(rings_mm) // n_around
    faces: list[list[int]] = []
    k = np.arange(n_around)
    for j in k:
        faces.append([0, 1 + (j + 1) % n_around, 1 + j])
    for i in range(n_rings - 1):
        for j in k:
            a = 1 + i * n_around + j
            b = 1 + i * n_around + (j + 1) % n_around
            faces += [[a, b, b + n_around], [a, b + n_around, a + n_around]]
    last = len(verts) - 1
    base = 1 + (n_rings - 1) * n_around
    for j in k:
        faces.append([last, base + j, base + (j + 1) % n_around])
    f = np.asarray(faces, dtype=np.int64)
    # Make the winding outward whatever the handedness of the rings.
    centre = verts.mean(axis=0)
    tri = verts[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if np.sum(np.einsum("ij,ij->i", normal, tri.mean(axis=1) - centre)) < 0:
        f = f[:, [0, 2, 1]]
    return SurfaceMesh(verts, f)


def tetrahedralize(surface: SurfaceMesh, minratio: float = 1.8) -> TetMesh:
    """Quality tet mesh of a closed surface with tetgen; every tet positively oriented."""
    import tetgen

    tg = tetgen.TetGen(
        np.asarray(surface.vertices_mm, dtype=np.float64), np.asarray(surface.faces, dtype=np.int32)
    )
    nodes, tets = tg.tetrahedralize(quality=True, minratio=minratio)[:2]
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = orient_tets(nodes, np.asarray(tets))
    used = np.unique(tets)
    if len(used) != len(nodes):
        remap = -np.ones(len(nodes), dtype=np.int64)
        remap[used] = np.arange(len(used))
        nodes, tets = nodes[used], remap[tets]
    return TetMesh(nodes, tets)


@dataclass(frozen=True)
class Gallbladder:
    shape: GallbladderShape
    mesh: TetMesh
    render: SurfaceMesh
    t_axial: np.ndarray  # (N,) axial coordinate of each node
    surface_nodes: np.ndarray  # indices of nodes on the boundary


# The FEM mesh's surface grid. While the body is awake (whenever the tissue is touched),
# pybullet's conjugate-residual solve runs to its cap of 300 iterations every step, at any
# damping or mass, so a step costs what its tets cost: about 5 ms at 14 x 17 (262 nodes),
# 3.1 ms at 10 x 12 (122 nodes, 277 tets), 2.3 ms at 9 x 11 (measured). 9 x 11 changes where
# the hook meets the wall: the live demo's tracked expert burned through it in 2 of 4 runs.
# The render mesh stays fine (``render_*``).
GB_FEM_AROUND, GB_FEM_ALONG = 10, 12


def build_gallbladder(
    shape: GallbladderShape,
    n_around: int = GB_FEM_AROUND,
    n_along: int = GB_FEM_ALONG,
    render_around: int = 36,
    render_along: int = 48,
) -> Gallbladder:
    coarse = shape.surface(n_around, n_along)
    mesh = tetrahedralize(coarse)
    t_axial, radial = shape.local(mesh.nodes_mm)
    on_surface = np.abs(radial - shape.radius_mm(t_axial)) < 0.3
    on_surface |= (t_axial < 1e-6) | (t_axial > 1 - 1e-6)
    return Gallbladder(
        shape, mesh, shape.surface(render_around, render_along), t_axial, np.flatnonzero(on_surface)
    )


# ---------------------------------------------------------------- liver and tubes


@dataclass(frozen=True)
class Liver:
    centre_mm: np.ndarray
    radii_mm: np.ndarray
    mesh: SurfaceMesh

    def depth_inside_mm(self, p_mm: np.ndarray) -> np.ndarray:
        """Approximate penetration depth (mm) of points (N, 3) into the ellipsoid (<0 outside)."""
        q = (np.atleast_2d(p_mm) - self.centre_mm) / self.radii_mm
        rho = np.linalg.norm(q, axis=1)
        return (1.0 - rho) * float(np.min(self.radii_mm))  # type: ignore[no-any-return]


def build_liver(centre_mm: np.ndarray, radii_mm: np.ndarray, rng: np.random.Generator) -> Liver:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4)
    v = np.asarray(sphere.vertices, dtype=np.float64)
    # Low-frequency lumps (about 4 % of the radius) so the surface does not look machined.
    k = rng.normal(size=(4, 3))
    phase = rng.uniform(0, 2 * np.pi, 4)
    bump = 1.0 + 0.04 * np.sum(np.sin(v @ k.T * 2.0 + phase), axis=1) / 2.0
    verts = centre_mm + v * bump[:, None] * radii_mm
    return Liver(
        np.asarray(centre_mm, float),
        np.asarray(radii_mm, float),
        SurfaceMesh(verts, np.asarray(sphere.faces, dtype=np.int64)),
    )


def _tube(
    name: str,
    kind: str,
    control_mm: Any,
    n: int,
    radius_mm: float,
    *,
    enters_gallbladder: bool,
    critical: bool,
    label: str = "",
    **extra: Any,
) -> Structure:
    """Structure ``name`` along the spline through ``control_mm`` (``n`` points); its label is
    its name in words unless ``label`` says otherwise."""
    points_mm = smooth_polyline(np.asarray(control_mm), n)
    label = label or name.replace("_", " ")
    return Structure(name, kind, points_mm, radius_mm, enters_gallbladder, critical, label, **extra)


def smooth_polyline(control_mm: np.ndarray, n: int = 24) -> np.ndarray:
    """Catmull-Rom spline through control points (K, 3), resampled to ``n`` points."""
    c = np.asarray(control_mm, dtype=np.float64)
    ext = np.vstack([2 * c[0] - c[1], c, 2 * c[-1] - c[-2]])
    pts = []
    seg = len(c) - 1
    for s in np.linspace(0, seg, n):
        i = min(int(s), seg - 1)
        u = s - i
        p0, p1, p2, p3 = ext[i], ext[i + 1], ext[i + 2], ext[i + 3]
        pts.append(
            0.5
            * (
                (2 * p1)
                + (-p0 + p2) * u
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3
            )
        )
    return np.asarray(pts)


@dataclass(frozen=True)
class Structure:
    """A tubular structure: polyline ``points_mm`` (K, 3) from its gallbladder (or proximal) end."""

    name: str
    kind: str  # "duct" or "artery"
    points_mm: np.ndarray
    radius_mm: float
    enters_gallbladder: bool
    critical: bool  # clipping / cutting / burning it is a major injury (the bile ducts)
    label: str
    seg_class: str = ""  # segmentation class (Endoscapes-style names); default from the name
    coagulable: bool = False  # small enough to seal with the hook (a small arterial branch)

    @property
    def cls(self) -> str:
        if self.seg_class:
            return self.seg_class
        known = (
            "cystic_duct",
            "cystic_artery",
            "common_hepatic_duct",
            "common_bile_duct",
            "right_hepatic_artery",
        )
        if self.name in known:
            return self.name
        return "other_duct" if self.kind == "duct" else "other_artery"

    @property
    def colour(self) -> tuple[float, float, float, float]:
        return COLOURS["duct"] if self.kind == "duct" else COLOURS["artery"]

    def arc_lengths_mm(self) -> np.ndarray:
        d = np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(d)])  # type: ignore[no-any-return]

    def point_at(self, s: float) -> np.ndarray:
        """Point at fraction ``s`` (0 = first point) of the length."""
        arc = self.arc_lengths_mm()
        target = float(np.clip(s, 0.0, 1.0)) * arc[-1]
        return np.array([np.interp(target, arc, self.points_mm[:, i]) for i in range(3)])

    def tangent_at(self, s: float) -> np.ndarray:
        a, b = self.point_at(max(0.0, s - 0.02)), self.point_at(min(1.0, s + 0.02))
        return (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)  # type: ignore[no-any-return]


def tube_mesh(points_mm: np.ndarray, radius_mm: float, n_around: int = 10) -> SurfaceMesh:
    """A tube surface along a polyline (K, 3), open ends capped by fans."""
    p = np.asarray(points_mm, dtype=np.float64)
    tang = np.gradient(p, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    verts = []
    n1 = np.cross(tang[0], ref)
    n1 /= np.linalg.norm(n1)
    ang = 2 * np.pi * np.arange(n_around) / n_around
    for i in range(len(p)):
        n1 = n1 - (n1 @ tang[i]) * tang[i]  # parallel transport keeps the rings untwisted
        n1 /= np.linalg.norm(n1)
        n2 = np.cross(tang[i], n1)
        verts.append(p[i] + radius_mm * (np.cos(ang)[:, None] * n1 + np.sin(ang)[:, None] * n2))
    v = np.vstack(verts + [p[:1], p[-1:]])
    faces = []
    K = len(p)
    for i in range(K - 1):
        for j in range(n_around):
            a = i * n_around + j
            b = i * n_around + (j + 1) % n_around
            faces += [[a, b, b + n_around], [a, b + n_around, a + n_around]]
    c0, c1 = K * n_around, K * n_around + 1
    for j in range(n_around):
        faces.append([c0, (j + 1) % n_around, j])
        faces.append([c1, (K - 1) * n_around + j, (K - 1) * n_around + (j + 1) % n_around])
    return SurfaceMesh(v, np.asarray(faces, dtype=np.int64))


# ---------------------------------------------------------------- strands


@dataclass(frozen=True)
class Strands:
    """Connective tissue / fat bands: segments ``p0_mm``, ``p1_mm`` (S, 3) with radii (S,).

    ``covers`` (S,) is the index of the structure a strand lies over (-1 for none); ``region`` is
    "triangle" for everything in the hepatocystic triangle.
    """

    p0_mm: np.ndarray
    p1_mm: np.ndarray
    radius_mm: np.ndarray
    covers: np.ndarray
    toughness_s: np.ndarray  # (S,) energised-hook contact time that divides each strand
    layer: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype="<U10"))  # fat|peritoneum

    def __len__(self) -> int:
        return len(self.p0_mm)

    @property
    def midpoints_mm(self) -> np.ndarray:
        return (self.p0_mm + self.p1_mm) / 2.0  # type: ignore[no-any-return]


def point_polyline_closest_mm(
    p_mm: np.ndarray, poly_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) of points (N, 3) to a polyline (K, 3), and the nearest polyline points (N, 3)."""
    p = np.atleast_2d(p_mm)
    a, b = poly_mm[:-1], poly_mm[1:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("nkj,kj->nk", p[:, None, :] - a[None], ab) / denom, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(p[:, None, :] - closest, axis=2)
    k = np.argmin(d, axis=1)
    rows = np.arange(len(p))
    return d[rows, k], closest[rows, k]


def point_polyline_distance_mm(p_mm: np.ndarray, poly_mm: np.ndarray) -> np.ndarray:
    """Distance (N,) of points (N, 3) to a polyline (K, 3)."""
    return point_polyline_closest_mm(p_mm, poly_mm)[0]


def segment_segment_distance_mm(
    p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
) -> np.ndarray:
    """Closest distance between segments p0-p1 and q0-q1 (broadcast over leading axes, (..., 3))."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    eps = 1e-12
    denom = a * e - b * b
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.maximum(denom, eps), 0, 1), 0.0)
    s = np.where(a > eps, s, 0.0)
    t = np.where(e > eps, (b * s + f) / np.maximum(e, eps), 0.0)
    # Clamp t and recompute s where t left [0, 1].
    t_c = np.clip(t, 0, 1)
    s = np.where(
        t != t_c, np.where(a > eps, np.clip((t_c * b - c) / np.maximum(a, eps), 0, 1), 0.0), s
    )
    c1 = p0 + s[..., None] * d1
    c2 = q0 + t_c[..., None] * d2
    return np.linalg.norm(c1 - c2, axis=-1)  # type: ignore[no-any-return]


# ---------------------------------------------------------------- the whole scene


@dataclass(frozen=True)
class Anatomy:
    scenario: str
    seed: int
    liver: Liver
    gallbladder: Gallbladder
    attachments: np.ndarray  # node indices of the cystic-plate attachment
    attachment_lower_third: np.ndarray  # (A,) bool
    structures: tuple[Structure, ...]
    strands: Strands
    view_target_mm: np.ndarray
    notes: tuple[str, ...] = field(default_factory=tuple)
    attachment_liver_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    attachment_radius_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (A,) bands
    liver_edge: LiverEdge | None = None  # the free border over the hilum (at rest only)

    @property
    def variant(self) -> Variant:
        return VARIANTS[self.scenario]

    @property
    def gallbladder_rgba(self) -> tuple[float, float, float, float]:
        return COLOURS["gallbladder_inflamed" if self.scenario == "inflamed" else "gallbladder"]

    scope_port_mm: np.ndarray | None = None  # None: the scope module's umbilical port

    def liver_points_mm(self, p_mm: np.ndarray) -> np.ndarray:
        """Points (N, 3) on the liver's (ellipsoid) surface near points (N, 3) outside it."""
        lv = self.liver
        q = (np.atleast_2d(p_mm) - lv.centre_mm) / lv.radii_mm
        return lv.centre_mm + q / np.linalg.norm(q, axis=1, keepdims=True) * lv.radii_mm  # type: ignore[no-any-return]

    def structure(self, name: str) -> Structure:
        for s in self.structures:
            if s.name == name:
                return s
        raise ConfigError(
            f"anatomy has no structure {name!r}; it has {[s.name for s in self.structures]}"
        )

    def structure_index(self, name: str) -> int:
        return [s.name for s in self.structures].index(self.structure(name).name)


# The construction below is written for a neck-to-junction direction of -x; MIRROR and SHIFT put
# it into the standard layout (fundus lateral on the patient's right, x < 0; ducts medial).
MIRROR = np.array([-1.0, 1.0, 1.0])
SHIFT_MM = np.array([-15.0, 0.0, 0.0])


def _P(x: float, y: float, z: float) -> np.ndarray:
    """An absolute point of the construction frame in the patient frame."""
    return MIRROR * np.array([x, y, z], dtype=np.float64) + SHIFT_MM  # type: ignore[no-any-return]


def _D(dx: float, dy: float, dz: float) -> np.ndarray:
    """An offset of the construction frame in the patient frame."""
    return MIRROR * np.array([dx, dy, dz], dtype=np.float64)  # type: ignore[no-any-return]


def _X(x_mm: float) -> np.ndarray:
    """The patient-frame point (x_mm, 0, 0) (offsets from it are added with ``_D``)."""
    return np.array([x_mm, 0.0, 0.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)  # type: ignore[no-any-return]


def pick_scenario(scenario: str, seed: int) -> str:
    """``scenario`` itself, or for ``random`` the variant drawn from ``seed``."""
    if scenario == "random":
        scenario = SCENARIOS[int(np.random.default_rng(seed).integers(len(SCENARIOS)))]
    if scenario not in SCENARIOS:
        raise ConfigError(f"scenario {scenario!r}; expected one of {[*SCENARIOS, 'random']}")
    return scenario


def _cystic_plate(gb: Gallbladder) -> tuple[np.ndarray, np.ndarray]:
    """Bed-side surface nodes between the neck and the fundus (the cystic plate's attachments)
    and which of them are in the lower third; judged on the straight body, sag taken out."""
    shape = gb.shape
    d = shape.unsagged(gb.mesh.nodes_mm) - shape.neck_mm
    radial = d - np.outer(d @ shape.axis, shape.axis)
    rn = np.linalg.norm(radial, axis=1)
    cos_bed = np.where(rn > 1e-6, (radial @ shape.bed_dir) / np.maximum(rn, 1e-6), 0.0)
    surf = np.zeros(len(d), dtype=bool)
    surf[gb.surface_nodes] = True
    # The plate holds the body from PLATE_T0: the infundibulum below it folds over the triangle
    # at rest and is what the grasper pulls out laterally (fewer lower-third attachments leave
    # too few for the CVS photographs to judge; more leave the pouch hanging, measured).
    att = np.flatnonzero(surf & (cos_bed > 0.55) & (gb.t_axial > PLATE_T0) & (gb.t_axial < 0.93))
    return att, gb.t_axial[att] < 1.0 / 3.0


# Infundibulum traction that opens the hepatocystic triangle (lateral: the patient's right, -x,
# and down, away from the liver's edge, a little caudad). At rest Hartmann's pouch is folded the
# other way, medially and up against the liver's edge, so the cystic duct lies close under the
# liver and beside the common hepatic duct and the triangle is nearly shut; this pull unfolds it.
# Its size is bounded by what the pouch holds: a longer fold hangs on under gravity after the
# settle (more than 2 mm creep in the first seconds at 21.7 mm; grasp misses at 25 mm and more),
# and it stays under the traction that tears an attached wall (``perforation_pull_mm``, 25 mm).
OPENING_TRACTION_MM = np.array([-16.0, -6.0, -8.0])
SAG_PER_DUCT_MM = 0.6


def build_anatomy(scenario: str = "normal", seed: int = 0) -> Anatomy:
    """The hepatocystic region for ``scenario`` (one of ``SCENARIOS`` or ``random``), seeded, at
    rest: Hartmann's pouch sagging medially over the hepatocystic triangle, which is folded shut
    under it (``fold``). ``OPENING_TRACTION_MM`` on the infundibulum opens it again."""
    open_ = build_open_anatomy(scenario, seed)
    # The duct tethers the pouch: it sags at most SAG_PER_DUCT_MM of the duct's length.
    duct_mm = float(open_.structure("cystic_duct").arc_lengths_mm()[-1])
    full = float(np.linalg.norm(OPENING_TRACTION_MM))
    return fold(open_, -OPENING_TRACTION_MM * min(1.0, SAG_PER_DUCT_MM * duct_mm / full))


def fold(open_anatomy: Anatomy, sag_mm: np.ndarray) -> Anatomy:
    """The anatomy at rest from its opened pose: the neck region of the gallbladder carried by
    ``sag_mm`` (3,), and the duct, the artery and the fat tied to it carried with it by the same
    skinning the simulator applies under traction (``tissue``), so traction reverses it."""
    from services.simulator.tissue import build_skin

    a = open_anatomy
    folded = build_skin(a).displaced(a, sag_mm)
    shape = replace(a.gallbladder.shape, sag_mm=np.asarray(sag_mm, dtype=np.float64))
    gb = build_gallbladder(shape)
    att, lower = _cystic_plate(gb)
    out = _plate_bands(
        replace(folded, gallbladder=gb, attachments=att, attachment_lower_third=lower)
    )
    edge = liver_edge(out, (a,))
    return replace(out, liver=_recess_border(out.liver, edge), liver_edge=edge)


def build_open_anatomy(scenario: str = "normal", seed: int = 0) -> Anatomy:
    """The hepatocystic region with the triangle opened (as traction holds it): the
    construction frame of every landmark."""
    scenario = pick_scenario(scenario, seed)
    rng = np.random.default_rng(seed)

    def jit(p: list[float] | np.ndarray, mm: float = 1.5) -> np.ndarray:
        return np.asarray(p, dtype=np.float64) + rng.uniform(-mm, mm, 3)

    # Gallbladder: neck low on the trainee's left, fundus up to the right under the liver.
    neck = jit(_P(-12.0, 6.0, 30.0))
    fundus = jit(_P(48.0, 24.0, 52.0), 2.5)
    axis = _unit(fundus - neck)
    up = np.array([0.0, 0.35, 1.0])
    bed = _unit(up - (up @ axis) * axis)
    shape = GallbladderShape(
        neck,
        axis,
        bed,
        length_mm=float(np.linalg.norm(fundus - neck)),
        r_neck_mm=5.5,
        r_max_mm=float(rng.uniform(13.0, 15.0)) + (2.5 if scenario == "inflamed" else 0.0),
    )
    gb = build_gallbladder(shape)

    # Liver: its underside runs along the gallbladder's bed side (the gallbladder sits in the bed).
    radii = np.array([110.0, 70.0, 30.0])
    mid = shape.point(np.array([0.55]), np.array([0.0]))[0]
    centre = np.array([_P(5.0, 0, 0)[0], mid[1] + 48.0, 0.0])
    q = (mid[:2] - centre[:2]) / radii[:2]
    centre[2] = mid[2] + 1.5 + radii[2] * np.sqrt(max(1.0 - float(q @ q), 0.05))
    liver = build_liver(centre, radii, rng)

    att, lower = _cystic_plate(gb)
    # Lift the liver until no attachment lies inside it: the bed touches, never overlaps.
    depth = float(np.max(liver.depth_inside_mm(gb.mesh.nodes_mm[att])))
    # The cystic plate is a layer of areolar tissue BED_GAP_MM thick: the hook works in it, clear
    # of both the gallbladder wall and the liver.
    liver = build_liver(
        centre + np.array([0.0, 0.0, depth + BED_GAP_MM]), radii, np.random.default_rng(seed)
    )

    # Tubular structures. Cystic duct leaves the neck and joins the hepatic duct at the junction.
    neck_tip = shape.neck_mm
    if scenario == "low_parallel":
        # The duct comes down beside the hepatic duct and runs parallel to it before joining low.
        j0 = jit(_P(-48.0, 3.0, 17.0))
        junction = j0 + _D(1.0, -8.0, -12.0)
        cd_ctrl = [
            neck_tip,
            neck_tip + _D(-14.0, -2.0, -5.0),
            j0 + _D(7.5, -1.5, 0.0),
            j0 + _D(7.5, -5.0, -6.5),
            junction + _D(2.5, 0.0, 0.0),
            junction,
        ]
        duct_x = j0[0]
    elif scenario == "short_duct":
        junction = jit(_P(-27.0, 4.0, 22.0), 1.0)
        cd_ctrl = [neck_tip, (neck_tip + junction) / 2 + np.array([0, -1.0, -1.0]), junction]
        duct_x = junction[0]
    else:
        junction = jit(_P(-48.0, 3.0, 17.0))
        cd_ctrl = [
            neck_tip,
            neck_tip + _D(-14.0, -2.0, -5.0),
            neck_tip + _D(-26.0, -3.0, -10.0),
            junction,
        ]
        duct_x = junction[0]
    cystic_duct = _tube(
        "cystic_duct", "duct", cd_ctrl, 20, 2.2, enters_gallbladder=True, critical=False
    )
    hilum = jit(np.array([duct_x, 0, 0]) + _D(-3.0, 32.0, 58.0))
    chd = _tube(
        "common_hepatic_duct",
        "duct",
        [junction, (junction + hilum) / 2 + _D(-2.0, 0, 0), hilum],
        22 if scenario == "low_parallel" else 16,
        3.2,
        enters_gallbladder=False,
        critical=True,
    )
    cbd_end = junction + _D(2.0, -10.0, -17.0)
    cbd = _tube(
        "common_bile_duct",
        "duct",
        [junction, cbd_end],
        10,
        3.4,
        enters_gallbladder=False,
        critical=True,
    )

    gb_artery_entry = shape.point(np.array([0.13]), np.array([0.75]))[0]  # upper side of the neck
    if scenario == "crossing_artery":
        # Right hepatic artery loops forward through the triangle close to the neck.
        hump = jit(_P(-24.0, 9.0, 38.0), 1.0)
        rha_pts = smooth_polyline(
            np.array(
                [
                    _X(duct_x) + _D(-14, 36.0, 44.0),
                    _X(duct_x) + _D(4, 20.0, 40.0),
                    hump,
                    _P(-16.0, 24.0, 46.0),
                    _P(-6.0, 42.0, 56.0),
                ]
            ),
            28,
        )
        branch = rha_pts[np.argmin(np.linalg.norm(rha_pts - hump, axis=1))]
        ca_ctrl = [gb_artery_entry, (gb_artery_entry + branch) / 2 + [0, -1.0, 1.0], branch]
        notes: tuple[str, ...] = ("right hepatic artery loops through the triangle near the neck",)
    else:
        rha_pts = smooth_polyline(
            np.array(
                [
                    _X(duct_x) + _D(-14, 38.0, 44.0),
                    _X(duct_x) + _D(6, 40.0, 47.0),
                    _P(-10.0, 46.0, 55.0),
                ]
            ),
            16,
        )
        branch = rha_pts[5]
        ca_ctrl = [
            gb_artery_entry,
            gb_artery_entry + _D(-12.0, 6.0, 4.0),
            (gb_artery_entry + branch) / 2 + _D(-4.0, 6.0, 2.0),
            branch,
        ]
        if scenario == "anterior_artery":
            # Enters the front of the neck after crossing in front of (anterior to) the duct.
            gb_artery_entry = shape.point(np.array([0.14]), np.array([1.75]))[0]
            # It crosses the duct's junction end, in front of it (most of the duct stays in view).
            cd_mid = smooth_polyline(np.asarray(cd_ctrl), 20)[16]
            ca_ctrl = [
                gb_artery_entry,
                cd_mid + _D(3.0, -7.5, 2.0),
                cd_mid + _D(-6.0, 2.0, 8.0),
                branch,
            ]
        notes = (VARIANTS[scenario].label,) if scenario != "normal" else ()
    cystic_artery = _tube(
        "cystic_artery", "artery", ca_ctrl, 18, 1.3, enters_gallbladder=True, critical=False
    )
    rha = Structure(
        "right_hepatic_artery", "artery", rha_pts, 2.0, False, True, "right hepatic artery"
    )
    structures: tuple[Structure, ...] = (cystic_duct, cystic_artery, chd, cbd, rha)
    if scenario == "double_artery":
        # A small second branch from the cystic artery to the front of the body.
        entry2 = shape.point(np.array([0.3]), np.array([1.9]))[0]
        origin = cystic_artery.point_at(0.62)
        ca2 = _tube(
            "cystic_artery_2",
            "artery",
            [entry2, (entry2 + origin) / 2 + _D(0.0, -5.0, -3.0), origin],
            14,
            0.9,
            enters_gallbladder=True,
            critical=False,
            label="second cystic artery",
            seg_class="cystic_artery",
            coagulable=True,
        )
        structures = (*structures, ca2)

    inflamed = scenario == "inflamed"
    strands = _build_strands(
        rng,
        gb,
        liver,
        structures,
        web=36 if inflamed else 22,
        r_range_mm=(2.0, 3.0) if inflamed else (1.2, 2.0),
        toughness_s_per_mm=0.12 if inflamed else 0.05,
    )
    target = (neck_tip + junction) / 2 + np.array([4.0, 4.0, 14.0])
    out = _plate_bands(
        Anatomy(scenario, seed, liver, gb, att, lower, structures, strands, target, notes)
    )
    tied = np.vstack(
        [out.attachment_liver_mm, strands.p0_mm, strands.p1_mm, *(s.points_mm for s in structures)]
    )
    return replace(out, liver=thin_anterior_edge(liver, tied))


# The liver's anterior border: the front of the ellipsoid thins to a sharp edge (a real liver's
# inferior border, where the diaphragmatic and visceral surfaces meet), not a rounded dome. Only
# the drawn surface changes: the upper (diaphragmatic) surface tapers over the front half, the
# lower (visceral) one only in front of everything tied to the liver (bands, fat, ducts), so
# nothing attached to it or judged on it moves. The tools are still stopped by the ellipsoid
# (``Liver.depth_inside_mm``); nothing works on the liver that far forward.
EDGE_TOP_FROM = 0.45  # fraction of the front half-depth (y) where the upper surface tapers
EDGE_FROM = 0.8  # where the lower surface starts to, at the least
EDGE_CLEAR = 0.06  # and this far (in y fraction) in front of anything tied to it
EDGE_THICKNESS = 0.08  # what is left of the thickness at the border
EDGE_DROP_MM = 6.0  # the border lies this far below the ellipsoid's equator


def thin_anterior_edge(liver: Liver, keep_mm: np.ndarray) -> Liver:
    """``liver`` with its drawn surface thinned towards the anterior border; the lower surface
    only in front of every point of ``keep_mm`` (N, 3) lying within 12 mm of the liver."""
    c, r = liver.centre_mm, liver.radii_mm
    keep = np.atleast_2d(np.asarray(keep_mm, dtype=np.float64))
    near = keep[liver.depth_inside_mm(keep) > -12.0]
    s_keep = float(np.max(-(near[:, 1] - c[1]) / r[1])) if len(near) else 0.0
    v = liver.mesh.vertices_mm.copy()
    front = -(v[:, 1] - c[1]) / r[1]
    upper = v[:, 2] > c[2]
    s0 = np.where(upper, EDGE_TOP_FROM, min(0.95, max(EDGE_FROM, s_keep + EDGE_CLEAR)))
    u = np.clip((front - s0) / (1.0 - s0), 0.0, 1.0)
    thin = 1.0 - (1.0 - EDGE_THICKNESS) * u * u * (3.0 - 2.0 * u)  # smooth: no ridge
    border_z = c[2] - EDGE_DROP_MM * np.clip((front - EDGE_TOP_FROM) / (1 - EDGE_TOP_FROM), 0, 1)
    v[:, 2] = border_z + (v[:, 2] - border_z) * thin
    return replace(liver, mesh=SurfaceMesh(v, liver.mesh.faces))


# The liver's free (inferior) border over the hilum. On the table, before any traction, the edge
# of segments IV and V hangs down in front of the hepatocystic triangle and hides most of it; the
# assistant pushing the fundus cephalad over the liver lifts the edge off the hilum with it. The
# liver is static (no collider, as before), so the border is drawn as a lobe that continues the
# liver's upper surface over its anterior border (the same texture projection, no seam), in
# stages: stage 0 at rest, each later one hanging less, the last tucked under the border. The
# simulator shows the stage of the fundus' lift (``Simulator._liver_edge_step``).
EDGE_HANG_MM = 32.0  # at rest the free edge hangs this far below the anterior border
EDGE_STAGES = 9
EDGE_CLEAR_MM = 4.0  # at rest the lobe keeps this far in front of the tissue behind it
EDGE_HALF_THICK_MM = 4.0  # at its root, where its face is the liver's upper surface
EDGE_LIP_MM = 1.2  # half-thickness at the free border: a thin lip (rounded by its section)
EDGE_SIDE_HANG = 0.15  # the border's ends hang this fraction of its middle: it tapers into the
# liver's anterior border to each side
EDGE_BEND_MM = 8.0  # over its first this much the face rolls from the upper surface's slope
EDGE_ROLL_MAX_MM = 7.0  # bringing the sheet forward over the liver's drawn border, this far at most
EDGE_CURL_MM = 3.0  # the free border curls back this far, towards the hilum
EDGE_SIDE_MM = 10.0  # the lobe reaches this far beyond the hilum to each side
EDGE_JOIN_MM = 1.5  # the face leaves the liver's upper surface this far behind its border


def _edge_column(cx: np.ndarray) -> np.ndarray:
    """How far (a fraction of its middle's) the lobe hangs at across-fraction ``cx``: its free
    border is a broad, rounded arc, its ends rising into the liver's anterior border."""
    return EDGE_SIDE_HANG + (1.0 - EDGE_SIDE_HANG) * np.clip(1.0 - cx * cx, 0.0, 1.0) ** 0.7  # type: ignore[no-any-return]


def _edge_sheet(
    along_mm: np.ndarray, s: np.ndarray, cx: np.ndarray, hang_mm: float, roll_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """The lobe's mid-sheet offset along its back normal and its half-thickness (mm), at
    ``along_mm`` below the root (fraction ``s`` of the column's hang) and across-fraction ``cx``:
    the face rolls forward ``roll_mm`` over the liver's border (leaving the root along the
    liver's upper surface), thins to a lip and curls back under."""
    u = np.clip(along_mm / EDGE_BEND_MM, 0.0, 1.0)
    roll = roll_mm * (1.0 - (1.0 - u) ** 2)
    curl = EDGE_CURL_MM * s**2 * (hang_mm / EDGE_HANG_MM)
    thick = (EDGE_LIP_MM + (EDGE_HALF_THICK_MM - EDGE_LIP_MM) * (1.0 - s) ** 1.5) * np.sqrt(
        np.clip(1.0 - cx * cx, 0.0, 1.0)
    )
    return curl - roll, thick


@dataclass(frozen=True)
class LiverEdge:
    """The liver's hanging free border: ``stages[k]`` is its surface lifted by k / (n - 1),
    hanging ``hang_mm[k]`` from ``root_mm`` along ``down``, ``2 half_width_mm`` wide; its root
    follows the liver's drawn border, ``root_mm`` + (0, y, z) of ``root_fit`` (2, 3), the
    quadratics (``np.polyval``) in x of that border's offset from where it is at ``root_mm``."""

    stages: tuple[SurfaceMesh, ...]
    root_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    down: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    half_width_mm: float = 0.0
    hang_mm: tuple[float, ...] = ()
    root_fit: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    roll_mm: float = 0.0

    def sheet_point_mm(self, stage: int, s: float) -> np.ndarray:
        """The point (3,) of the lobe's mid-sheet at fraction ``s`` of its middle's hang."""
        hang = self.hang_mm[stage]
        off, _ = _edge_sheet(np.array(s * hang), np.array(s), np.array(0.0), hang, self.roll_mm)
        n = np.cross(np.array([1.0, 0.0, 0.0]), self.down)
        return self.root_mm + s * hang * self.down + float(off) * n  # type: ignore[no-any-return]

    def push_out_mm(self, stage: int, p_mm: np.ndarray, r_mm: float) -> tuple[np.ndarray, float]:
        """A sphere of radius ``r_mm`` at ``p_mm`` (3,) moved out of the lobe of ``stage`` to its
        nearer face (the lobe's drawn shape without its lumps), and how deep it was (0: clear).
        Only the part hanging below its root: the liver itself stops what is above."""
        hang = self.hang_mm[stage]
        d = np.asarray(p_mm, dtype=np.float64) - self.root_mm
        # Far from the lobe (the common case, every physics step for every tool): done.
        reach = hang + self.half_width_mm + 2.0 * EDGE_HALF_THICK_MM + self.roll_mm + r_mm
        if float(d @ d) > reach * reach:
            return p_mm, 0.0
        x = float(d[0])
        d = d - np.array([0.0, np.polyval(self.root_fit[0], x), np.polyval(self.root_fit[1], x)])
        n = np.cross(np.array([1.0, 0.0, 0.0]), self.down)
        along = float(d @ self.down)
        s0 = along / hang
        cx = x / (self.half_width_mm * (1.0 - 0.12 * min(max(s0, 0.0), 1.0) ** 2))
        column = hang * _edge_column(np.array(cx))  # the rounded free border
        if abs(cx) >= 1.0 or not 0.0 <= along <= column:
            return p_mm, 0.0
        off, thick = _edge_sheet(
            np.array(along), np.array(along / column), np.array(cx), hang, self.roll_mm
        )
        across = float(d @ n) - float(off)  # from the mid-sheet
        depth = float(thick) + r_mm - abs(across)
        if depth <= 0.0:
            return p_mm, 0.0
        side = 1.0 if across > 0 else -1.0  # behind (towards the hilum) or in front
        return np.asarray(p_mm, dtype=np.float64) + side * depth * n, float(depth)


def _edge_lobe(
    root_mm: np.ndarray,
    down: np.ndarray,
    half_width_mm: float,
    hang_mm: float,
    bumps: np.ndarray,
    root_fit: np.ndarray,
    roll_mm: float,
    n_along: int = 16,
    n_around: int = 36,
) -> SurfaceMesh:
    """A lobe hanging ``hang_mm`` from ``root_mm`` along ``down`` (unit, in the y-z plane), as wide
    as ``2 half_width_mm`` along x, its root following the liver's border (``root_fit``, as in
    ``LiverEdge``): its face continues the liver's upper surface, rolls forward over the border
    and down, thinning to a rounded lip that curls back under, towards the hilum; its free border
    is an arc, its ends tapering into the liver's anterior border. ``bumps`` (4,) seed its
    unevenness."""
    ex = np.array([1.0, 0.0, 0.0])
    n = np.cross(ex, down)  # behind the lobe (towards the hilum)
    s = np.linspace(0.0, 1.0, n_along) ** 0.8  # finer where the face rolls over the border
    a = 2 * np.pi * np.arange(n_around) / n_around
    S, A = np.meshgrid(s, a, indexing="ij")
    # A lens-shaped section, wide along x and thin across: its sides are sharp, as the border is.
    cx = np.cos(A)
    cn = np.sin(A)
    lumpy = 1.0 + 0.04 * np.sin(3.0 * cx + bumps[0]) * np.sin(4.0 * S + bumps[1])
    width = half_width_mm * (1.0 - 0.12 * S**2)
    column = hang_mm * _edge_column(cx)
    along = column * S * (1.0 + 0.04 * np.sin(2.5 * cx + bumps[2]) * S)
    off, thick = _edge_sheet(along, S, cx, hang_mm, roll_mm)
    x = width * cx
    shift = np.polyval(root_fit[0], x)[..., None] * np.array([0.0, 1.0, 0.0]) + np.polyval(
        root_fit[1], x
    )[..., None] * np.array([0.0, 0.0, 1.0])
    p = root_mm + shift + along[..., None] * down + x[..., None] * ex
    p = p + (thick * lumpy * cn + off)[..., None] * n
    top = root_mm - 0.6 * EDGE_HALF_THICK_MM * down
    # The lip's pole inside its last ring (not below it: that drew a point on the border).
    ring = p.reshape(-1, 3)
    return capped_surface(top, ring, ring[-n_around:].mean(axis=0), n_around)


def _recess_border(liver: Liver, edge: LiverEdge) -> Liver:
    """``liver`` with its drawn anterior border set back just behind the hanging lobe's face, where
    the lobe hangs from it: the border's rounded tip lies a little in front of the upper
    surface's slope, and drew a seam across the lobe's face."""
    if not edge.stages:
        return liver
    v = liver.mesh.vertices_mm.copy()
    d = v - edge.root_mm
    x = d[:, 0]
    d[:, 1] -= np.polyval(edge.root_fit[0], x)
    d[:, 2] -= np.polyval(edge.root_fit[1], x)
    n = np.cross(np.array([1.0, 0.0, 0.0]), edge.down)
    cx = x / edge.half_width_mm
    hang = edge.hang_mm[0]
    along = d @ edge.down
    column = hang * _edge_column(cx)
    s = np.clip(along / column, 0.0, 1.0)
    off, thick = _edge_sheet(np.maximum(along, 0.0), s, cx, hang, edge.roll_mm)
    across = d @ n
    face = off - thick - 0.6  # just behind the lobe's face
    move = (np.abs(cx) < 1.0) & (along > -1.0) & (along < column) & (across < face)
    move &= across > face - 6.0  # the border only, not what lies far in front
    v[move] += (face[move] - across[move])[:, None] * n
    return replace(liver, mesh=SurfaceMesh(v, liver.mesh.faces))


def _border_fit(liver: Liver, x0_mm: float, x1_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The liver's drawn anterior border over x0..x1: its point above the middle (3,) and the
    quadratics in (x - middle) of its y and z offsets from that point (2, 3)."""
    v = liver.mesh.vertices_mm
    xs = np.linspace(x0_mm, x1_mm, 9)
    pts = []
    for x in xs:
        near = v[np.abs(v[:, 0] - x) < 5.0]
        if len(near):
            pts.append(near[np.argmin(near[:, 1])])
    b = np.asarray(pts)
    xc = 0.5 * (x0_mm + x1_mm)
    fit_y = np.polyfit(b[:, 0] - xc, b[:, 1], 2)
    fit_z = np.polyfit(b[:, 0] - xc, b[:, 2], 2)
    mid = np.array([xc, np.polyval(fit_y, 0.0), np.polyval(fit_z, 0.0)])
    fit_y[-1] -= mid[1]
    fit_z[-1] -= mid[2]
    return mid, np.stack([fit_y, fit_z])


def liver_edge(anatomy: Anatomy, others: tuple[Anatomy, ...] = ()) -> LiverEdge:
    """The hanging border over ``anatomy``'s hilum: from the gallbladder's neck to beyond the
    common hepatic duct, in front of everything of ``anatomy`` (and ``others``, the same patient in
    other poses) by ``EDGE_CLEAR_MM``; tilted forward as far as that needs."""
    rng = np.random.default_rng([anatomy.seed, 11])
    liver = anatomy.liver
    chd = anatomy.structure("common_hepatic_duct").points_mm
    x0 = float(anatomy.gallbladder.shape.neck_point_mm[0]) - 24.0
    x1 = float(chd[:, 0].max()) + 8.0
    # Broader than the hilum: its ends taper into the liver's anterior border to each side.
    x0, x1 = x0 - EDGE_SIDE_MM, x1 + EDGE_SIDE_MM
    half = 0.5 * (x1 - x0)
    border, root_fit = _border_fit(liver, x0, x1)  # the drawn anterior border above the hilum
    # Where the lobe's face leaves the liver's upper surface: a little behind the border, just
    # under that surface (so the two meet without a seam and do not fight over depth).
    v = liver.mesh.vertices_mm
    up = v[(np.abs(v[:, 0] - border[0]) < 6.0) & (v[:, 2] > border[2] + 0.3)]
    up = up[(up[:, 1] > border[1] + 1.0) & (up[:, 1] < border[1] + 9.0)]
    slope = (
        float(np.polyfit(up[:, 1] - border[1], up[:, 2] - border[2], 1)[0]) if len(up) > 2 else 0.5
    )
    join = border + np.array([0.0, EDGE_JOIN_MM, EDGE_JOIN_MM * slope - 0.25])
    bumps = rng.uniform(0, 2 * np.pi, 4)
    scenes = (anatomy, *others)

    def clear(mesh: SurfaceMesh) -> bool:
        pts = mesh.vertices_mm
        for a in scenes:
            if np.max(a.gallbladder.shape.depth_inside_mm(pts)) > -EDGE_CLEAR_MM:
                return False
            for st in a.structures:
                d = point_polyline_distance_mm(pts, st.points_mm) - st.radius_mm
                if np.min(d) < EDGE_CLEAR_MM:
                    return False
            st_ = a.strands
            for p0, p1, r in zip(st_.p0_mm, st_.p1_mm, st_.radius_mm, strict=True):
                if np.min(point_polyline_distance_mm(pts, np.stack([p0, p1]))) < r + EDGE_CLEAR_MM:
                    return False
        return True

    # Tilted forward, then (if nothing clears) hanging less: the first lobe clear of it all.
    for drop_mm in np.arange(EDGE_HANG_MM, 9.0, -4.0):  # root to free edge, vertically
        for forward in np.linspace(0.0, 0.9, 19):
            down = _unit(np.array([0.0, -forward, -1.0]))
            n = np.cross([1.0, 0.0, 0.0], down)
            root = join + EDGE_HALF_THICK_MM * n
            # The face leaves the root along the upper surface: the roll's initial slope is its.
            t = _unit(np.array([0.0, -1.0, -slope]))
            roll = float(np.clip(-0.5 * EDGE_BEND_MM * (t @ n) / (t @ down), 0.0, EDGE_ROLL_MAX_MM))
            hang = float(drop_mm / -down[2])
            if clear(_edge_lobe(root, down, half, hang, bumps, root_fit, roll)):
                hangs = tuple(
                    max(2.0, (1 - k / (EDGE_STAGES - 1)) * hang) for k in range(EDGE_STAGES)
                )
                return LiverEdge(
                    tuple(_edge_lobe(root, down, half, h, bumps, root_fit, roll) for h in hangs),
                    root,
                    down,
                    half,
                    hangs,
                    root_fit,
                    roll,
                )
    return LiverEdge(())  # nothing hangs over this hilum


def _plate_bands(anatomy: Anatomy) -> Anatomy:
    """The cystic-plate bands, from each attachment node to the liver surface facing it, their
    thickness seeded and uneven (thin threads to broad bands, as areolar tissue is), not a comb
    of equal teeth. (Fanning their liver ends ~3 mm along the liver put one band of the crossing
    artery variant out of the expert's hook path under traction, measured: left out.)"""
    rng = np.random.default_rng([anatomy.seed, 7])
    nodes = anatomy.gallbladder.mesh.nodes_mm[anatomy.attachments]
    radius_mm = np.clip(rng.lognormal(np.log(1.0), 0.45, len(nodes)), 0.7, 2.4)
    return replace(
        anatomy, attachment_liver_mm=anatomy.liver_points_mm(nodes), attachment_radius_mm=radius_mm
    )


def _build_strands(
    rng: np.random.Generator,
    gb: Gallbladder,
    liver: Liver,
    structures: tuple[Structure, ...],
    web: int = 22,
    r_range_mm: tuple[float, float] = (1.2, 2.0),
    toughness_s_per_mm: float = 0.05,
) -> Strands:
    """Fat and connective tissue of the hepatocystic triangle (covering strands + web)."""
    p0s: list[np.ndarray] = []
    p1s: list[np.ndarray] = []
    radii: list[float] = []
    covers: list[int] = []
    toward_cam = np.array([0.0, -1.0, 0.25])
    toward_cam /= np.linalg.norm(toward_cam)
    # 1. Covering strands: short bands lying across the front of each structure in the triangle.
    for si, s in enumerate(structures):
        if s.name == "common_bile_duct":
            continue
        ss = (0.12, 0.32, 0.52, 0.72) if s.enters_gallbladder else (0.25, 0.5, 0.75)
        if s.name == "common_hepatic_duct":
            ss = (0.15, 0.4)
        for s_frac in ss:
            c = s.point_at(s_frac + rng.uniform(-0.04, 0.04))
            tng = s.tangent_at(s_frac)
            across = np.cross(tng, toward_cam)
            across /= np.linalg.norm(across)
            r = float(rng.uniform(1.8, 2.4))
            centre = c + toward_cam * (s.radius_mm + r + 0.6)
            half = s.radius_mm + 4.0
            p0s.append(centre - half * across)
            p1s.append(centre + half * across)
            radii.append(r)
            covers.append(si)
    # 2. A web between the neck, the cystic duct, the artery and the liver edge.
    cd, ca = structures[0], structures[1]
    sources = []
    for s_frac in np.linspace(0.15, 0.85, 5):
        sources.append(cd.point_at(s_frac) + np.array([0.0, -0.5, cd.radius_mm + 0.8]))
        sources.append(ca.point_at(s_frac) + np.array([0.0, -0.5, -ca.radius_mm - 0.8]))
    neck_pts = gb.shape.point(np.linspace(0.08, 0.3, 4), np.full(4, 2.3), 1.08)
    sources += list(neck_pts)
    liver_pts = []
    for x in np.linspace(
        cd.points_mm[-1, 0] + MIRROR[0] * 4, gb.shape.neck_mm[0] + MIRROR[0] * 6, 5
    ):
        probe = np.array([x, gb.shape.neck_mm[1] + 8.0, 0.0])
        q = (probe[:2] - liver.centre_mm[:2]) / liver.radii_mm[:2]
        probe[2] = (
            liver.centre_mm[2] - liver.radii_mm[2] * np.sqrt(max(1 - float(q @ q), 0.05)) - 1.0
        )
        liver_pts.append(probe)
    sources = np.asarray(sources)
    targets = np.vstack([np.asarray(liver_pts), sources])
    want, tries = web, 0
    while len(p0s) < len(covers) + want and tries < 4000:
        tries += 1
        a = sources[rng.integers(len(sources))]
        b = targets[rng.integers(len(targets))]
        length = float(np.linalg.norm(b - a))
        if not 8.0 <= length <= 30.0:
            continue
        r = float(rng.uniform(*r_range_mm))
        ok = True
        mid = (a + b) / 2
        samples = a + np.linspace(0.2, 0.8, 7)[:, None] * (b - a)
        for s in structures:
            if np.min(point_polyline_distance_mm(samples, s.points_mm)) < s.radius_mm + r + 0.5:
                ok = False
                break
            if point_polyline_distance_mm(mid[None], s.points_mm)[0] < s.radius_mm + r + 3.0:
                ok = False
                break
        if not ok or np.max(gb.shape.depth_inside_mm(samples)) > -0.5:
            continue
        if np.max(liver.depth_inside_mm(samples)) > -0.5:
            continue
        if (
            p0s
            and np.min(np.linalg.norm(np.asarray(p0s) + np.asarray(p1s) - (a + b), axis=1)) < 4.0
        ):
            continue
        p0s.append(a)
        p1s.append(b)
        radii.append(r)
        covers.append(-1)
    n_web = len(p0s)
    # 3. The posterior peritoneal leaf: bands behind the triangle, from the duct to the artery
    # (seen in the posterior view; divided like the rest before the critical view).
    away = -toward_cam
    for s_frac in (0.25, 0.45, 0.65):
        a = cd.point_at(s_frac)
        b = ca.point_at(s_frac)
        span = float(np.linalg.norm(b - a))
        if span < 10.0:
            continue
        u = (b - a) / span
        a_p = a + u * (cd.radius_mm + 2.5) + away * (cd.radius_mm + 3.0)
        b_p = b - u * (ca.radius_mm + 2.5) + away * (ca.radius_mm + 3.0)
        samples = a_p + np.linspace(0.0, 1.0, 9)[:, None] * (b_p - a_p)
        # Clear of every tube (the hook divides it without touching one) and of both organs.
        if any(
            np.min(point_polyline_distance_mm(samples, s.points_mm)) < s.radius_mm + 3.0
            for s in structures
        ):
            continue
        if np.max(gb.shape.depth_inside_mm(samples)) > -1.0:
            continue
        if np.max(liver.depth_inside_mm(samples)) > -1.0:
            continue
        p0s.append(a_p)
        p1s.append(b_p)
        radii.append(1.4)
        covers.append(-1)
    r = np.asarray(radii)
    layer = np.full(len(r), "fat", dtype="<U10")
    # The anterior peritoneal leaf lies over the structures; the posterior one behind them.
    layer[np.asarray(covers) >= 0] = "peritoneum"
    layer[n_web:] = "peritoneum"
    # Thicker bands take longer to divide (about 0.1 s of contact for a 2 mm band).
    return Strands(
        np.asarray(p0s),
        np.asarray(p1s),
        r,
        np.asarray(covers, dtype=np.int64),
        toughness_s_per_mm * r,
        layer,
    )
