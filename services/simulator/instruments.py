"""What the trainee sees of the instruments: 5 mm laparoscopic tools drawn from meshes built here.

Each instrument (one per tracked hand) has a black insulated 5 mm shaft, and per tool kind a
steel head and moving parts:

* **grasper**: an atraumatic grasper, two serrated half-round jaws on a pivot pin;
* **hook**: an L-hook electrode, the shaft tapering to a 1.2 mm rod with a 90° foot;
* **clipper**: a clip applier, two flat jaws with a groove each, loaded with a clip whose legs lie
  in the grooves (it is gone from the jaws once fired, and back when they open again);
* **scissors**: curved (Metzenbaum) blades, side by side, opening about the same pin.

The jaws turn about the pin by an angle that follows the instrument's jaw input at the speed of a
surgeon's hand (``JAW_SPEED_DEG_S``); a grasper closed on tissue stops at ``GRASP_DEG``. The
jaws open in the plane the laparoscope sees best (the pin points towards the scope), except the
clip applier near a structure, which turns its jaws square to it as a surgeon does with the
rotation knob. Applied clips are U-shaped titanium clips closed across the structure.

Only what is seen lives here: the contact model (``contact.py``) keeps its capsules. Closed, the
jaws fit inside the tip capsule (``TIP_RADIUS_MM``, ``TIP_LENGTH_MM``) and the shaft matches
``SHAFT_RADIUS_MM``; ``tests/simulator/test_sim_instruments.py`` checks it. Everything is
separate kinematic visual bodies (no colliders, no joints): movable joints would enter pybullet's
deformable solve (measured ~15x slower steps), and a body without a collider costs the solver
nothing. Meshes go through OBJ files, because pybullet's EGL renderer crashes on meshes given as
vertex lists.

Tool frame (millimetres, right-handed): origin at the tip, +z forward (trocar -> tip), +x the
pivot pin, +y the direction the upper jaw opens to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.simulator.contact import SHAFT_RADIUS_MM, TIP_LENGTH_MM

KINDS = ("grasper", "hook", "clipper", "scissors")
JAW_KINDS = ("grasper", "clipper", "scissors")
HINGE_MM = TIP_LENGTH_MM  # pivot pin this far behind the tip
OPEN_DEG = {"grasper": 28.0, "clipper": 20.0, "scissors": 22.0}  # each jaw, from the axis
GRASP_DEG = 4.0  # a grasper closed on the gallbladder wall: the tissue is between the jaws
JAW_SPEED_DEG_S = 200.0  # fully open to closed in about 0.15 s
SHAFT_LENGTH_MM = 300.0
CLEVIS_MM = 5.0  # steel housing behind the pivot
PARK_MM = (0.0, 0.0, -5000.0)

BLACK = (0.05, 0.05, 0.055, 1.0)  # insulated shaft
STEEL = (0.50, 0.51, 0.54, 1.0)
DARK_STEEL = (0.42, 0.43, 0.46, 1.0)
TITANIUM = (0.86, 0.85, 0.80, 1.0)
ENERGY = (1.0, 0.55, 0.1, 1.0)  # the hook while energised (a cue on screen)


# ---------------------------------------------------------------- meshes (pure numpy)
@dataclass(frozen=True)
class Mesh:
    """Triangles in millimetres: vertices (V, 3), faces (F, 3) counter-clockwise seen from outside."""

    vertices_mm: np.ndarray
    faces: np.ndarray


def loft(sections: list[np.ndarray], z_mm: np.ndarray, cap: bool = True) -> Mesh:
    """A closed tube through cross-sections (each (P, 2), counter-clockwise in x-y) at ``z_mm``.

    Both ends are capped by a fan to the section's centroid.
    """
    n_s, n_p = len(sections), len(sections[0])
    v = np.concatenate(
        [np.column_stack([s, np.full(n_p, z)]) for s, z in zip(sections, z_mm, strict=True)]
    )
    faces = []
    for i in range(n_s - 1):
        a, b = i * n_p, (i + 1) * n_p
        for j in range(n_p):
            k = (j + 1) % n_p
            faces += [(a + j, a + k, b + k), (a + j, b + k, b + j)]
    verts = [v]
    if cap:
        c0 = len(v)
        c1 = c0 + 1
        verts.append(
            np.array(
                [
                    [*sections[0].mean(axis=0), z_mm[0]],
                    [*sections[-1].mean(axis=0), z_mm[-1]],
                ]
            )
        )
        last = (n_s - 1) * n_p
        for j in range(n_p):
            k = (j + 1) % n_p
            faces += [(c0, k, j), (c1, last + j, last + k)]
    return Mesh(np.concatenate(verts), np.asarray(faces, dtype=np.int64))


def merge(*meshes: Mesh) -> Mesh:
    out_v, out_f, n = [], [], 0
    for m in meshes:
        out_v.append(m.vertices_mm)
        out_f.append(m.faces + n)
        n += len(m.vertices_mm)
    return Mesh(np.concatenate(out_v), np.concatenate(out_f))


def _circle(r: float, n: int = 16, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def cylinder(r0: float, r1: float, z0: float, z1: float, n: int = 16) -> Mesh:
    """A (tapered) cylinder along z."""
    return loft([_circle(r0, n), _circle(r1, n)], np.array([z0, z1]))


def rod(p0: np.ndarray, p1: np.ndarray, r: float, n: int = 10) -> Mesh:
    """A cylinder of radius ``r`` from ``p0`` to ``p1`` (any direction)."""
    d = np.asarray(p1, float) - np.asarray(p0, float)
    length = float(np.linalg.norm(d))
    m = cylinder(r, r, 0.0, length, n)
    rot = frame_from(d, np.array([1.0, 0.0, 0.0]))
    return Mesh(m.vertices_mm @ rot.T + np.asarray(p0, float), m.faces)


def grasper_jaw(side: float) -> Mesh:
    """One half-round serrated jaw, pivot at z = 0, tip at z = HINGE_MM (``side`` +1 upper)."""
    length = HINGE_MM
    z = np.concatenate([[-1.6, -0.8], np.linspace(0.0, length - 1.0, 17), [length - 0.5, length]])
    sections = []
    for zi in z:
        u = np.clip(zi / length, 0.0, 1.0)
        r = 2.15 - 0.75 * u  # tapered: 4.3 mm wide at the pivot, 2.8 mm at the tip
        if zi > length - 1.0:  # rounded tip
            r *= np.sqrt(max(1.0 - ((zi - (length - 1.0)) / 1.05) ** 2, 0.04))
        if zi < 0.0:  # the heel round the pin
            r *= 0.9
        # Transverse teeth on the gripping face (0.8 mm pitch), outside the heel.
        tooth = 0.18 * (1.0 + np.sin(2 * np.pi * zi / 0.8)) if 0.5 < zi < length - 0.4 else 0.15
        a = np.linspace(0.0, np.pi, 13)
        sec = np.column_stack([r * np.cos(a), tooth + (r - tooth) * np.sin(a)])
        sections.append(sec)
    m = loft(sections, z)
    return _mirror_y(m) if side < 0 else m


def clipper_jaw(side: float) -> Mesh:
    """A flat clip-applier jaw with a groove for the clip's leg (pivot at z = 0)."""
    length = HINGE_MM
    z = np.concatenate([[-1.6], np.linspace(0.0, length - 0.6, 9), [length]])
    sections = []
    for zi in z:
        u = np.clip(zi / length, 0.0, 1.0)
        half_w = 2.3 - 0.35 * u
        half_h = 1.75 - 0.35 * u
        if zi >= length:
            half_w, half_h = half_w * 0.75, half_h * 0.7
        # Outer half-ellipse, then the groove (0.55 mm wide, 0.45 mm deep) in the flat face.
        a = np.linspace(0.0, np.pi, 11)
        outer = np.column_stack([half_w * np.cos(a), 0.45 + (half_h - 0.45) * np.sin(a)])
        groove = np.array([[-0.55, 0.45], [-0.55, 0.02], [0.55, 0.02], [0.55, 0.45]])
        sections.append(np.concatenate([outer, groove]))
    m = loft(sections, z)
    return _mirror_y(m) if side < 0 else m


def clip_leg(side: float) -> Mesh:
    """The loaded clip's leg, lying in a clipper jaw's groove (pivot at z = 0)."""
    z = np.array([0.8, HINGE_MM - 0.8])
    sec = np.array([[-0.5, -0.12], [0.5, -0.12], [0.5, 0.42], [-0.5, 0.42]])
    m = loft([sec, sec], z)
    return _mirror_y(m) if side < 0 else m


def scissor_blade(side: float) -> Mesh:
    """A curved blade, flat faces normal to the pin (x); the blades lie side by side in x."""
    length = HINGE_MM
    z = np.concatenate([[-1.4], np.linspace(0.0, length, 15)])
    sections = []
    for zi in z:
        u = np.clip(zi / length, 0.0, 1.0)
        width = 0.15 + 1.85 * (1.0 - u**1.4)  # back of the blade, tapering to a point
        curve = 0.9 * u**2  # Metzenbaum curve, the same way for both blades
        x0, x1 = (0.05, 0.7) if side > 0 else (-0.7, -0.05)
        y0, y1 = -0.12, width
        if side < 0:
            y0, y1 = -width, 0.12
        sec = np.array([[x0, y0 + curve], [x1, y0 + curve], [x1, y1 + curve], [x0, y1 + curve]])
        sections.append(sec)
    return loft(sections, z)


def _mirror_y(m: Mesh) -> Mesh:
    v = m.vertices_mm * np.array([1.0, -1.0, 1.0])
    return Mesh(v, m.faces[:, ::-1].copy())  # a reflection turns the winding inside out


def clevis_mesh() -> Mesh:
    """The steel jaw housing behind the pivot, with the pin's heads showing at its sides."""
    housing = cylinder(SHAFT_RADIUS_MM, 2.3, -HINGE_MM - CLEVIS_MM, -HINGE_MM + 0.8, 20)
    pin = rod(np.array([-2.45, 0.0, -HINGE_MM]), np.array([2.45, 0.0, -HINGE_MM]), 0.65, 10)
    return merge(housing, pin)


def hook_sleeve_mesh() -> Mesh:
    """The L-hook's insulation: the shaft's end tapering down onto the electrode (black)."""
    return loft(
        [_circle(r, 20) for r in (SHAFT_RADIUS_MM, SHAFT_RADIUS_MM, 1.6, 0.95)],
        np.array([-HINGE_MM - CLEVIS_MM, -HINGE_MM, -HINGE_MM + 2.0, -HINGE_MM + 3.5]),
    )


def hook_mesh() -> Mesh:
    """The L-hook's bare electrode: a steel rod and the 90° foot at the tip."""
    shank = cylinder(0.6, 0.6, -HINGE_MM + 3.0, 0.0, 10)
    foot = rod(np.array([0.0, -0.2, 0.0]), np.array([0.0, 2.0, -0.35]), 0.5, 10)
    elbow = loft(
        [_circle(0.6 * s, 10) for s in (0.3, 0.9, 1.0, 0.9, 0.3)], np.linspace(-0.6, 0.6, 5)
    )
    return merge(shank, foot, elbow)


def closed_clip_mesh(length_mm: float, gap_mm: float = 0.9) -> Mesh:
    """An applied clip: two flat legs ``gap_mm`` apart joined by the crown at +z (its apex).

    Clip frame: +z along the legs (from the open end to the crown), legs apart along y.
    """
    half = length_mm / 2
    leg_x, leg_t = 0.8, 0.4  # 1.6 mm wide, 0.8 mm thick titanium
    legs = []
    for s in (1.0, -1.0):
        y = s * (gap_mm / 2 + leg_t)
        sec = np.array(
            [[-leg_x, y - leg_t], [leg_x, y - leg_t], [leg_x, y + leg_t], [-leg_x, y + leg_t]]
        )
        legs.append(loft([sec, sec], np.array([-half, half])))
    # The crown: a half ring joining the legs.
    ring = []
    a = np.linspace(-np.pi / 2, np.pi / 2, 9)
    r_mid = gap_mm / 2 + leg_t
    for ai in a:
        c = np.array([0.0, r_mid * np.sin(ai), half + r_mid * np.cos(ai)])
        ring.append(c)
    pieces = [rod(ring[i], ring[i + 1], leg_t * 1.1, 8) for i in range(len(ring) - 1)]
    return merge(*legs, *pieces)


def write_obj(path: Path, m: Mesh) -> Path:
    """A plain OBJ in metres (pybullet's unit)."""
    v = m.vertices_mm * 1e-3
    # Smooth (area-weighted) vertex normals: without them the GL pass shades each part flat.
    tri = m.vertices_mm[m.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(m.vertices_mm)
    for k in range(3):
        np.add.at(vn, m.faces[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    lines = [f"v {q[0]:.7f} {q[1]:.7f} {q[2]:.7f}" for q in v]
    lines += [f"vn {q[0]:.4f} {q[1]:.4f} {q[2]:.4f}" for q in vn]
    lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in m.faces + 1]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


# ---------------------------------------------------------------- poses (pure numpy)
def frame_from(forward: np.ndarray, pin_hint: np.ndarray) -> np.ndarray:
    """Rotation (3, 3), columns (pin, opening, forward): +z onto ``forward``, the pin as close to
    ``pin_hint`` as a direction normal to the shaft can be."""
    z = np.asarray(forward, float)
    z = z / max(float(np.linalg.norm(z)), 1e-12)
    x = np.asarray(pin_hint, float) - float(np.dot(pin_hint, z)) * z
    if float(np.linalg.norm(x)) < 1e-6:
        alt = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = alt - float(alt @ z) * z
    x = x / float(np.linalg.norm(x))
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def quat(rot: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation matrix."""
    m = rot
    t = m[0, 0] + m[1, 1] + m[2, 2]
    if t > 0:
        s = 0.5 / np.sqrt(t + 1.0)
        q = (
            (m[2, 1] - m[1, 2]) * s,
            (m[0, 2] - m[2, 0]) * s,
            (m[1, 0] - m[0, 1]) * s,
            0.25 / s,
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def jaw_rotations(tool_rot: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """World rotations of the upper and lower jaw, each ``angle_deg`` off the axis."""
    a = np.radians(angle_deg)
    return tool_rot @ rot_x(-a), tool_rot @ rot_x(a)


def step_angle(angle_deg: float, target_deg: float, dt_s: float) -> float:
    """The jaw angle one time step on, moving towards ``target_deg`` at ``JAW_SPEED_DEG_S``."""
    d = target_deg - angle_deg
    return float(
        target_deg
        if abs(d) <= JAW_SPEED_DEG_S * dt_s
        else angle_deg + np.sign(d) * JAW_SPEED_DEG_S * dt_s
    )


# ---------------------------------------------------------------- the pybullet bodies
@dataclass
class Instrument:
    """One hand's instrument: its bodies and its state (kind, jaw angle, clip loaded)."""

    name: str
    shaft: int
    heads: dict[str, int]
    jaws: dict[str, tuple[int, int]]
    clip_legs: tuple[int, int]
    sleeve: int  # the hook's insulation
    kind: str = ""
    angle_deg: float = 0.0
    loaded: bool = True  # a clip in the applier's jaws
    energy: bool = False
    shown: set[int] = field(default_factory=set)


class InstrumentSet:
    """The visual bodies of every instrument in one pybullet client (metres inside)."""

    def __init__(self, client: Any, pb: Any, names: tuple[str, ...], mesh_dir: Path) -> None:
        self.c, self.pb = client, pb
        self.dir = Path(mesh_dir)
        self._shapes: dict[str, int] = {}
        self._clip_shapes: dict[tuple[float, float], int] = {}
        self.items: dict[str, Instrument] = {}
        meshes = {
            "clevis": clevis_mesh(),
            "hook": hook_mesh(),
            "sleeve": hook_sleeve_mesh(),
            "grasper_u": grasper_jaw(1.0),
            "grasper_l": grasper_jaw(-1.0),
            "clipper_u": clipper_jaw(1.0),
            "clipper_l": clipper_jaw(-1.0),
            "scissors_u": scissor_blade(1.0),
            "scissors_l": scissor_blade(-1.0),
            "leg_u": clip_leg(1.0),
            "leg_l": clip_leg(-1.0),
        }
        colours = {"hook": STEEL, "sleeve": BLACK, "leg_u": TITANIUM, "leg_l": TITANIUM}
        for key, m in meshes.items():
            self._shapes[key] = self._mesh_shape(key, m, colours.get(key, STEEL))
        shaft = self.c.createVisualShape(
            pb.GEOM_CYLINDER,
            radius=SHAFT_RADIUS_MM * 1e-3,
            length=SHAFT_LENGTH_MM * 1e-3,
            rgbaColor=list(BLACK),
            specularColor=[0.3, 0.3, 0.3],
            visualFramePosition=[0, 0, -(HINGE_MM + CLEVIS_MM + SHAFT_LENGTH_MM / 2) * 1e-3],
        )
        self._shapes["shaft"] = shaft
        for name in names:
            heads = {"hook": self._body("hook")}
            for k in JAW_KINDS:
                heads[k] = self._body("clevis")
            jaws = {k: (self._body(f"{k}_u"), self._body(f"{k}_l")) for k in JAW_KINDS}
            self.items[name] = Instrument(
                name,
                self._body("shaft"),
                heads,
                jaws,
                (self._body("leg_u"), self._body("leg_l")),
                self._body("sleeve"),
            )

    def _mesh_shape(self, key: str, m: Mesh, rgba: tuple[float, ...]) -> int:
        path = write_obj(self.dir / f"instrument_{key}.obj", m)
        return int(
            self.c.createVisualShape(
                self.pb.GEOM_MESH,
                fileName=str(path),
                rgbaColor=list(rgba),
                specularColor=[0.6, 0.6, 0.6],
            )
        )

    def _body(self, shape: str) -> int:
        return int(
            self.c.createMultiBody(
                baseMass=0,
                baseVisualShapeIndex=self._shapes[shape],
                basePosition=[p * 1e-3 for p in PARK_MM],
            )
        )

    def bodies(self) -> list[int]:
        """Every instrument body (segmentation class ``tool``; hidden for the posterior view)."""
        out = []
        for it in self.items.values():
            out += [it.shaft, it.sleeve, *it.heads.values(), *it.clip_legs]
            for u, lo in it.jaws.values():
                out += [u, lo]
        return out

    def _pose(self, body: int, p_mm: np.ndarray, rot: np.ndarray) -> None:
        self.c.resetBasePositionAndOrientation(body, (np.asarray(p_mm) * 1e-3).tolist(), quat(rot))

    def _park(self, body: int) -> None:
        self.c.resetBasePositionAndOrientation(body, [p * 1e-3 for p in PARK_MM], [0, 0, 0, 1])

    def place(
        self,
        name: str,
        kind: str,
        tip_mm: np.ndarray,
        trocar_mm: np.ndarray,
        closed: bool,
        dt_s: float,
        pin_hint: np.ndarray,
        holding: bool = False,
        draw: bool = True,
    ) -> None:
        """Draw ``name``'s ``kind`` tool at ``tip_mm`` along the trocar line, its jaws one time
        step (``dt_s``) further towards the jaw input (``holding``: closed on tissue).
        ``draw=False``: only the jaws' state moves on."""
        it = self.items[name]
        open_deg = OPEN_DEG.get(kind, 0.0)
        target = (GRASP_DEG if holding and kind == "grasper" else 0.0) if closed else open_deg
        if kind != it.kind:
            it.angle_deg = target  # a tool that comes in arrives in its jaw state
        else:
            it.angle_deg = step_angle(it.angle_deg, target, dt_s)
        if kind == "clipper" and not closed:
            it.loaded = True  # the applier reloads as its jaws open
        if not draw:
            it.kind = kind
            return
        tip = np.asarray(tip_mm, float)
        rot = frame_from(tip - np.asarray(trocar_mm, float), pin_hint)
        shown = {it.shaft, it.heads[kind]}
        self._pose(it.shaft, tip, rot)
        self._pose(it.heads[kind], tip, rot)
        if kind == "hook":
            self._pose(it.sleeve, tip, rot)
            shown.add(it.sleeve)
        if kind in it.jaws:
            hinge = tip - HINGE_MM * rot[:, 2]
            up, low = jaw_rotations(rot, it.angle_deg)
            ju, jl = it.jaws[kind]
            self._pose(ju, hinge, up)
            self._pose(jl, hinge, low)
            shown |= {ju, jl}
            if kind == "clipper" and it.loaded:
                self._pose(it.clip_legs[0], hinge, up)
                self._pose(it.clip_legs[1], hinge, low)
                shown |= set(it.clip_legs)
        for b in it.shown - shown:
            self._park(b)
        it.shown = shown
        it.kind = kind

    def fired(self, name: str) -> None:
        """The applier's clip went onto a structure: its jaws are empty until they open."""
        it = self.items[name]
        if it.loaded and it.kind == "clipper":
            it.loaded = False
            for b in it.clip_legs:
                self._park(b)
            it.shown -= set(it.clip_legs)

    def tint(self, name: str, energy: bool) -> None:
        """The hook's steel turns orange while energised (changed only when the look changes)."""
        it = self.items[name]
        if energy != it.energy:
            it.energy = energy
            rgba = list(ENERGY if energy else STEEL)
            self.c.changeVisualShape(it.heads["hook"], -1, rgbaColor=rgba)

    def jaw_angle_deg(self, name: str) -> float:
        return self.items[name].angle_deg

    def clip_shape(self, length_mm: float, gap_mm: float) -> int:
        """The visual shape of an applied clip (one per size, reused)."""
        key = (round(float(length_mm), 1), round(float(gap_mm), 1))
        if key not in self._clip_shapes:
            m = closed_clip_mesh(*key)
            self._clip_shapes[key] = self._mesh_shape(
                f"clip_{key[0]:.1f}_{key[1]:.1f}", m, TITANIUM
            )
        return self._clip_shapes[key]
