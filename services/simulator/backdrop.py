"""What lies below and beside the gallbladder in a patient: the backdrop of the laparoscope's view.

In the standard view of a laparoscopic cholecystectomy the gallbladder and the hepatocystic
triangle are seen against the bowel, not a floor: the duodenum curving below the common bile duct
(which runs behind it), the stomach's antrum on the patient's left, the hepatic flexure of the colon
with its haustra on the patient's right, the greater omentum's yellow veil caudally, and between
them the pink-tan peritoneum of the posterior wall.

These are static, visual-only meshes (no collider, no mass: they cost the physics nothing and the
renderer a few thousand triangles), built here as plain arrays (``BackdropMesh``: vertices in mm,
faces, texture coordinates) and placed from the anatomy's landmarks, so every variant gets them in
the right place. ``Physics`` creates their bodies; they are class ``wall`` in the segmentation
(the visual CVS counts the wall as "seen through the window", like the liver), and each has its
own texture (``render.texture_image``: ``bowel``, ``colon``, ``omentum``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.simulator.anatomy import Anatomy, tube_mesh
from services.simulator.meshes import smooth_path

TEXTURE_TILE_MM = 24.0  # one texture repeat, as the organs' planar mapping (render.TILE_MM)


@dataclass(frozen=True)
class BackdropMesh:
    """One backdrop organ: vertices (V, 3) mm, faces (F, 3), uv (V, 2) and its texture's name."""

    name: str
    texture: str
    vertices_mm: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


def bowel_tube(
    name: str,
    texture: str,
    points_mm: np.ndarray,
    radius_mm: float,
    haustra_mm: float = 0.0,
    n_around: int = 18,
) -> BackdropMesh:
    """A loop of bowel along ``points_mm`` (K, 3): a tube, its ends tapered shut, its wall
    pouched every ``haustra_mm`` (the colon's haustra; 0: smooth, as the duodenum)."""
    path = smooth_path(points_mm, 3.0)
    mesh = tube_mesh(path, radius_mm, n_around)
    k = len(path)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_mm = np.concatenate([[0.0], np.cumsum(seg)])
    # Radius along the loop: tapered over the last 12 mm at each end (a loop leaving the view
    # under its neighbours), pouched between haustral folds.
    taper = np.clip(np.minimum(s_mm, s_mm[-1] - s_mm) / 12.0, 0.25, 1.0)
    pouch = 1.0
    if haustra_mm > 0:
        pouch = 1.0 + 0.13 * np.abs(np.sin(np.pi * s_mm / haustra_mm)) ** 0.6 - 0.07
    scale = np.repeat(taper * pouch, n_around)
    v = mesh.vertices_mm.copy()
    rings = v[: k * n_around]
    centres = np.repeat(path, n_around, axis=0)
    v[: k * n_around] = centres + scale[:, None] * (rings - centres)
    circumference = 2 * np.pi * radius_mm
    around = np.tile(np.arange(n_around) / n_around, k) * max(1, round(circumference / 24.0))
    along = np.repeat(s_mm, n_around) / TEXTURE_TILE_MM
    uv = np.stack([along, around], axis=1)
    uv = np.vstack([uv, [[0.0, 0.0], [along[-1], 0.0]]])  # the two cap centres
    return BackdropMesh(name, texture, v, mesh.faces, uv)


def lumpy_sheet(
    name: str,
    texture: str,
    x_mm: tuple[float, float],
    y_mm: tuple[float, float],
    z_mm: float,
    bulges: np.ndarray,
    edge_sink_mm: float,
    n_xy: tuple[int, int] = (48, 32),
) -> BackdropMesh:
    """A sheet facing up (+z) over ``x_mm`` x ``y_mm`` at height ``z_mm``, raised by Gaussian
    ``bulges`` (B, 4: x, y, radius, height in mm) and sinking by ``edge_sink_mm`` over its last
    10 mm (so it tucks under its neighbours); ``n_xy`` vertices along x and y."""
    nx, ny = n_xy
    xs = np.linspace(*x_mm, nx)
    ys = np.linspace(*y_mm, ny)
    X, Y = np.meshgrid(xs, ys)  # (ny, nx)
    Z = np.full_like(X, z_mm)
    for cx, cy, r, hgt in np.asarray(bulges, dtype=np.float64):
        Z += hgt * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * r * r))
    u = np.minimum(X - x_mm[0], x_mm[1] - X)
    w = np.minimum(Y - y_mm[0], y_mm[1] - Y)
    Z -= edge_sink_mm * (1 - np.clip(np.minimum(u, w) / 10.0, 0, 1))
    v = np.stack([X, Y, Z], axis=2).reshape(-1, 3)
    uv = v[:, :2] / TEXTURE_TILE_MM
    return BackdropMesh(name, texture, v, _grid_faces(ny, nx), uv)


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Triangles (F, 3) of a rows x cols grid of vertices stored row by row."""
    i, j = np.meshgrid(np.arange(cols - 1), np.arange(rows - 1))
    a = (j * cols + i).ravel()
    faces = np.concatenate(
        [np.stack([a, a + 1, a + cols], 1), np.stack([a + 1, a + cols + 1, a + cols], 1)]
    )
    return faces.astype(np.int64)


def cove_sheet(
    name: str,
    texture: str,
    bulges: np.ndarray,
    x_mm: tuple[float, float],
    y_mm: tuple[float, float],
    z_mm: float,
    cove_radius_mm: float,
    wall_top_mm: float,
) -> BackdropMesh:
    """The cavity's floor (facing up at ``z_mm`` over ``x_mm`` x ``y_mm``) curving up at its
    cephalad end (``y_mm[1]``) in a cove of ``cove_radius_mm`` into the back wall, which rises
    to ``wall_top_mm``: one surface, so no straight edge shows where floor and wall meet.
    ``bulges`` (B, 4: x, s, radius, height in mm; s is the distance along the surface from
    ``y_mm[0]``, which is y on the floor) raise it along its normal."""
    y0, y1 = y_mm
    r = cove_radius_mm
    yc = y1 - r  # where the floor starts to curve up
    flat = np.linspace(y0, yc, 30)
    ang = np.linspace(0.0, np.pi / 2, 10)[1:]
    rise = np.linspace(z_mm + r, wall_top_mm, 10)[1:]
    # Profile (y, z), its unit normal (towards the cavity) and arc length s.
    py = np.concatenate([flat, yc + r * np.sin(ang), np.full(len(rise), y1)])
    pz = np.concatenate([np.full(len(flat), z_mm), z_mm + r - r * np.cos(ang), rise])
    ny = np.concatenate([np.zeros(len(flat)), -np.sin(ang), -np.ones(len(rise))])
    nz = np.concatenate([np.ones(len(flat)), np.cos(ang), np.zeros(len(rise))])
    s_mm = y0 + np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(py), np.diff(pz)))])
    nx = 40
    xs = np.linspace(*x_mm, nx)
    X, S = np.meshgrid(xs, s_mm)  # (rows, nx)
    lift = np.zeros_like(X)
    for cx, cs, rad, hgt in np.asarray(bulges, dtype=np.float64):
        lift += hgt * np.exp(-((X - cx) ** 2 + (S - cs) ** 2) / (2 * rad * rad))
    Y = py[:, None] + lift * ny[:, None]
    Z = pz[:, None] + lift * nz[:, None]
    v = np.stack([X, Y, Z], axis=2).reshape(-1, 3)
    uv = np.stack([X.ravel(), S.ravel()], axis=1) / TEXTURE_TILE_MM
    return BackdropMesh(name, texture, v, _grid_faces(len(s_mm), nx), uv)


def anterior_wall(anatomy: Anatomy, clearance_mm: float = 40.0) -> BackdropMesh:
    """The parietal peritoneum of the anterior abdominal wall, facing down into the cavity
    ``clearance_mm`` above the liver's highest point: what the posterior (gallbladder flipped)
    view sees beyond the triangle and round the liver, instead of a black void. The standard
    view looks down and never reaches it."""
    t = anatomy.view_target_mm
    x0, y0 = float(t[0]), float(t[1])
    z = float(anatomy.liver.mesh.vertices_mm[:, 2].max()) + clearance_mm
    rng = np.random.default_rng(11)
    folds = _bulges(rng, 16, (x0 - 250, x0 + 250), (y0 - 300, y0 + 200), (20, 50), (2, 8))
    m = lumpy_sheet(
        "anterior_wall",
        "wall",
        (x0 - 300, x0 + 300),
        (y0 - 360, y0 + 240),
        z,
        folds,
        0.0,
        n_xy=(24, 24),  # seen far off, dim: coarse is enough
    )
    # Facing down: bulges hang into the cavity, faces wound the other way.
    v = m.vertices_mm.copy()
    v[:, 2] = 2 * z - v[:, 2]
    return BackdropMesh(m.name, m.texture, v, np.ascontiguousarray(m.faces[:, ::-1]), m.uv)


def _bulges(
    rng: np.random.Generator,
    n: int,
    x_mm: tuple[float, float],
    y_mm: tuple[float, float],
    r_mm: tuple[float, float],
    h_mm: tuple[float, float],
) -> np.ndarray:
    return np.stack(
        [
            rng.uniform(*x_mm, n),
            rng.uniform(*y_mm, n),
            rng.uniform(*r_mm, n),
            rng.uniform(*h_mm, n),
        ],
        axis=1,
    )


def build_backdrop(
    anatomy: Anatomy, floor_z_mm: float, back_y_mm: float = 160.0
) -> list[BackdropMesh]:
    """The backdrop organs of ``anatomy``'s patient on the cavity's floor at ``floor_z_mm``:
    the posterior peritoneum, duodenum, antrum, hepatic flexure and omentum (module docstring).

    Placed around the standard view's aim point (``view_target_mm``), so each lies where the
    standard view sees the floor: the flexure at the lower left (the patient's right, caudal),
    the duodenum below the common bile duct's end, the antrum at the right, the omentum along the
    bottom of the field."""
    t = anatomy.view_target_mm
    x0, y0, z0 = float(t[0]), float(t[1]), float(floor_z_mm)
    d = anatomy.structure("common_bile_duct").points_mm[-1]
    rng = np.random.default_rng(7)
    # Posterior peritoneum: the kidney's bulge under the right lobe (Morison's pouch), gentle
    # folds elsewhere; it covers the cavity's flat floor and curves up into the back wall (the
    # diaphragm's side) at ``back_y_mm``.
    folds = _bulges(rng, 14, (x0 - 150, x0 + 150), (y0 - 100, y0 + 150), (15, 40), (1, 5))
    kidney = np.array([[x0 - 80, y0 + 40, 40, 8]])
    back = _bulges(
        rng, 10, (x0 - 200, x0 + 220), (back_y_mm + 20, back_y_mm + 200), (20, 45), (2, 7)
    )
    retro = cove_sheet(
        "retroperitoneum",
        "wall",
        np.vstack([folds, kidney, back]),
        (x0 - 200, x0 + 220),
        (y0 - 160, back_y_mm),
        z0,
        60.0,
        400.0,
    )
    # The duodenum's first part comes from the pylorus (patient's left) across the distal bile
    # duct, which runs on behind it; its second part descends on the patient's right.
    r_duo = 11.0
    zd = z0 + r_duo
    duodenum = np.array(
        [
            [d[0] + 58, d[1] + 18, zd + 1],
            [d[0] + 28, d[1] - 2, zd + 2],
            [d[0] + 2, d[1] - 14, zd + 1],
            [d[0] - 14, d[1] - 38, zd],
            [d[0] - 18, d[1] - 90, zd - 2],
        ]
    )
    r_ant = 22.0
    antrum = np.array(
        [
            [d[0] + 150, d[1] + 84, z0 + r_ant + 4],
            [d[0] + 104, d[1] + 44, z0 + r_ant + 2],
            [d[0] + 74, d[1] + 26, zd + 5],
            [d[0] + 58, d[1] + 18, zd + 1],
        ]
    )
    # The hepatic flexure: from under the right lobe, lateral and caudal to the fundus, turning
    # medially into the transverse colon along the bottom of the field.
    r_col = 16.0
    zc = z0 + r_col - 3
    colon = np.array(
        [
            [x0 - 150, y0 + 30, zc],
            [x0 - 112, y0 - 12, zc],
            [x0 - 76, y0 - 34, zc],
            [x0 - 30, y0 - 52, zc],
            [x0 + 40, y0 - 66, zc],
            [x0 + 160, y0 - 74, zc],
        ]
    )
    # The greater omentum hangs from the transverse colon caudally; its upper edge lies over
    # the colon at the bottom of the field.
    veil = _bulges(rng, 30, (x0 - 40, x0 + 170), (y0 - 150, y0 - 40), (6, 14), (2, 6))
    omentum = lumpy_sheet(
        "omentum", "omentum", (x0 - 50, x0 + 180), (y0 - 160, y0 - 44), z0 + 26.0, veil, 10.0
    )
    return [
        retro,
        bowel_tube("duodenum", "bowel", duodenum, r_duo),
        bowel_tube("antrum", "bowel", antrum, r_ant),
        bowel_tube("colon", "colon", colon, r_col, haustra_mm=24.0, n_around=22),
        omentum,
    ]


def tissue_pad(seed: int = 3, n_around: int = 14, n_rings: int = 8) -> BackdropMesh:
    """A unit pad of fat or peritoneum (about [-1, 1]³; ``Physics`` scales it to each strand):
    a rounded, boxy lens (superellipsoid, exponent 4 across, so it covers the strand's sheet as
    the old flat pad did) whose surface bulges in lobules instead of showing flat faces."""
    rng = np.random.default_rng(seed)
    theta = np.linspace(0, np.pi, n_rings + 1)[1:-1]  # polar angle from +y (the face's normal)
    phi = 2 * np.pi * np.arange(n_around) / n_around

    def spow(c: np.ndarray, e: float) -> np.ndarray:
        return np.sign(c) * np.abs(c) ** e  # type: ignore[no-any-return]

    T, P = np.meshgrid(theta, phi, indexing="ij")  # (rings, around)
    e = 0.5  # superellipsoid exponent 2 / 4: boxy, rounded corners
    x = spow(np.sin(T), e) * spow(np.cos(P), e)
    z = spow(np.sin(T), e) * spow(np.sin(P), e)
    y = spow(np.cos(T), 1.0)
    lumps = (
        1.0
        + 0.08 * np.sin(3 * P + rng.uniform(0, 6)) * np.sin(2 * T)
        + 0.06 * np.sin(5 * P + rng.uniform(0, 6)) * np.sin(3 * T)
    )
    # An uneven outline (tissue torn and stretched, not cut with a ruler): a seeded scallop
    # round the rim, as much out as in (the pad covers what the flat pad covered).
    rim = 1.0 + (
        0.05 * np.sin(2 * P + rng.uniform(0, 6))
        + 0.04 * np.sin(5 * P + rng.uniform(0, 6))
        + 0.03 * np.sin(9 * P + rng.uniform(0, 6))
    )
    v = np.stack([x * lumps * rim, y * lumps, z * lumps * rim], axis=2).reshape(-1, 3)
    v = np.vstack([v, [[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]])
    top, bottom = len(v) - 2, len(v) - 1
    faces = []
    for i in range(n_rings - 2):
        for j in range(n_around):
            a = i * n_around + j
            b = i * n_around + (j + 1) % n_around
            faces += [[a, a + n_around, b], [b, a + n_around, b + n_around]]
    last = (n_rings - 2) * n_around
    for j in range(n_around):
        faces.append([top, j, (j + 1) % n_around])
        faces.append([bottom, last + (j + 1) % n_around, last + j])
    uv = np.stack([v[:, 0], v[:, 2]], axis=1) * 0.5
    faces_out = np.asarray(faces, np.int64)[:, ::-1]  # counter-clockwise seen from outside
    v[:, 1] = np.clip(v[:, 1], -1.0, 1.0)  # its thickness stays the strand's
    return BackdropMesh("pad", "fat", v, np.ascontiguousarray(faces_out), uv)
