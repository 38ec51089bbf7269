"""The pybullet boundary: one client object per simulator, metres only inside this module.

Everything outside speaks millimetres in the patient frame; ``to_m`` / ``to_mm`` are the one place
where units change. The world is reset with ``RESET_USE_DEFORMABLE_WORLD`` and advanced with an
explicit ``stepSimulation()`` at a fixed ``dt_s`` (1/160 s by default), always DIRECT (headless;
the ``--gui`` window shows the renderer's image).

What lives here, following the measured limits of pybullet's deformables:

* the gallbladder, an FEM (Neo-Hookean) tet body loaded from our own VTK writer with a finer OBJ
  render mesh; its bed-side nodes are anchored to the world (the cystic plate) and released one by
  one as the hook divides them;
* the liver, the tubes, the strands, clips and marks: static visual bodies without colliders (the
  task layer handles contact with them, so they cost nothing in the solver);
* per instrument and tool type a kinematic (mass 0) body with a small tip collider, moved with
  ``resetBasePositionAndOrientation`` along the trocar -> tip line; inactive tools are parked away;
* per instrument a collider-free "jaw" body that grasped nodes are anchored to, so grasped nodes
  are never anchored to a body whose collider touches them.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from portcas.bounds import bounded, check_bounds
from portcas.errors import ConfigError, PortcasError
from services.simulator.anatomy import (
    COLOURS,
    Anatomy,
    SurfaceMesh,
    write_vtk,
)
from services.simulator.backdrop import anterior_wall, build_backdrop, tissue_pad
from services.simulator.meshes import VisualMesh, capsule, plate_band, smooth_path, swept_tube
from services.simulator.render import write_textured_obj

M_PER_MM = 1e-3
PARK_M = (0.0, 0.0, -5.0)
TOOL_KINDS = ("grasper", "hook", "clipper", "scissors")


def to_m(p_mm: Any) -> np.ndarray:
    """Millimetres -> metres (the only conversion into pybullet)."""
    return np.asarray(p_mm, dtype=np.float64) * M_PER_MM


def to_mm(p_m: Any) -> np.ndarray:
    """Metres -> millimetres (the only conversion out of pybullet)."""
    return np.asarray(p_m, dtype=np.float64) / M_PER_MM


class SimulationError(PortcasError):
    """The physics cannot go on (the simulator window was closed, or the solver diverged)."""


@dataclass(frozen=True)
class Materials:
    """Material and contact parameters (units in the names)."""

    gallbladder_mass_kg: float = bounded(0.06, gt=0)
    gallbladder_mu_pa: float = bounded(6.0e3, gt=0)  # Neo-Hookean shear modulus
    gallbladder_lambda_pa: float = bounded(2.4e4, gt=0)  # Neo-Hookean first Lame parameter
    gallbladder_damping: float = 0.08  # pybullet's Neo-Hookean damping coefficient (s)
    gallbladder_friction: float = 0.6
    # The floor is the gallbladder's one collider: a detached body resting on it at 160 Hz sinks
    # 19.6 mm into it with a 1.2 mm margin, 10.7 mm with 3 mm (12.3 mm at 240 Hz with 1.2).
    collision_margin_mm: float = bounded(3.0, gt=0)
    tool_tip_radius_mm: float = bounded(2.5, gt=0)
    # Kinematic colliders pushed through FEM tissue make pybullet's deformable solver diverge
    # (measured: node jumps of 30-70 mm, then blow-up); tools act through anchors by default.
    tool_collision: bool = False
    gravity_m_s2: float = 9.81

    def __post_init__(self) -> None:
        check_bounds(self, "Materials.")


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send C-level stdout to stderr (pybullet prints mesh statistics on stdout; ours is --json)."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _quat_z_to(direction: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) turning +z onto ``direction``."""
    # Scalar maths: called for every moved body every frame (numpy's overhead dominates here).
    x, y, z = (float(v) for v in direction)
    n = max(math.sqrt(x * x + y * y + z * z), 1e-12)
    x, y, z = x / n, y / n, z / n
    if z < -0.999999:
        return (1.0, 0.0, 0.0, 0.0)
    # axis = (0, 0, 1) x d = (-y, x, 0); w = 1 + cos
    w = 1.0 + z
    m = math.sqrt(y * y + x * x + w * w)
    return (-y / m, x / m, 0.0, w / m)


# The ducts and arteries are drawn this much thicker than their lumen-and-wall radius: their
# sheath of areolar tissue (pybullet's capsule visual, which they were drawn with before, added
# about 1 mm; the visual CVS's thresholds were measured on that).
SHEATH_MM = 0.6
TAIL_MM = 40.0  # the common bile duct drawn on past its modelled end (into the pancreas)
SHEET_FACING = np.array([0.0, -1.0, 0.45]) / np.linalg.norm([0.0, -1.0, 0.45])  # to the scope
SHEET_OVERLAP_MM = 1.2  # fat / peritoneum pads overlap their neighbours: a sheet, not sticks


def _sheet_quat(along: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a frame with z along ``along`` and y (the pad's thin side)
    as close to ``SHEET_FACING`` as that allows."""
    z = np.asarray(along, dtype=np.float64)
    z = z / max(float(np.linalg.norm(z)), 1e-12)
    y = SHEET_FACING - (SHEET_FACING @ z) * z
    if float(np.linalg.norm(y)) < 1e-6:
        y = np.array([0.0, 0.0, 1.0]) - z[2] * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    m = np.stack([x, y, z], axis=1)  # columns: the body axes in the world
    # Rotation matrix -> quaternion from its largest diagonal term (stable for every angle).
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


class Physics:
    """The pybullet world of one simulator (owns its client; call ``close``)."""

    def __init__(
        self,
        anatomy: Anatomy,
        instruments: tuple[str, ...],
        materials: Materials | None = None,
        dt_s: float = 1.0 / 160.0,
    ) -> None:
        with _stdout_to_stderr():
            self._init(anatomy, instruments, materials, dt_s)

    def _init(
        self,
        anatomy: Anatomy,
        instruments: tuple[str, ...],
        materials: Materials | None,
        dt_s: float,
    ) -> None:
        import pybullet
        from pybullet_utils import bullet_client

        if not 1e-4 <= dt_s <= 0.02:
            raise ConfigError(f"physics dt_s = {dt_s}; expected 1e-4 to 0.02 s")
        self.pb = pybullet
        self.materials = materials or Materials()
        self.dt_s = dt_s
        self.anatomy = anatomy
        self.instruments = instruments
        self._dir = Path(tempfile.mkdtemp(prefix="portcas-sim-"))
        # Always headless: the laparoscope image (reports, tests, the --gui window) is
        # ``services.simulator.render``'s.
        self.c = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        c = self.c
        c.resetSimulation(pybullet.RESET_USE_DEFORMABLE_WORLD)
        # Headless: pybullet's OpenGL renderer through EGL (before any body: it draws only bodies
        # made after it loads). The laparoscope image is ``services.simulator.render``'s.
        from services.simulator.render import load_egl

        self.egl = load_egl(c)
        self.mark_kinds: dict[int, str] = {}
        self._n_obj = 0
        c.setTimeStep(dt_s)
        c.setGravity(0.0, 0.0, -self.materials.gravity_m_s2)
        self._build_static()
        self._build_gallbladder()
        self._build_tools()
        self.n_steps = 0
        self.n_wakes = 0

    # ---------------------------------------------------------------- building
    def _mesh_body(
        self,
        mesh: SurfaceMesh,
        rgba: tuple[float, ...],
        uv: np.ndarray | None = None,
        smooth: bool = False,
    ) -> int:
        return self._obj_body(mesh.vertices_mm, mesh.faces, rgba, uv=uv, smooth=smooth)

    def _visual_body(
        self,
        mesh: VisualMesh,
        rgba: tuple[float, ...],
        position_mm: np.ndarray | None = None,
        orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    ) -> int:
        """A visual-only body from a ``meshes.VisualMesh`` (its own normals and UVs)."""
        return self._obj_body(
            mesh.vertices_mm,
            mesh.faces,
            rgba,
            uv=mesh.uv,
            normals=mesh.normals,
            position_mm=position_mm,
            orientation=orientation,
        )

    def _obj_body(
        self,
        vertices_mm: np.ndarray,
        faces: np.ndarray,
        rgba: tuple[float, ...],
        uv: np.ndarray | None = None,
        smooth: bool = False,
        normals: np.ndarray | None = None,
        position_mm: np.ndarray | None = None,
        orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    ) -> int:
        # From an OBJ file, one per body: pybullet's EGL renderer crashes on meshes given as
        # vertex lists, and one file loaded into many shapes crashes the later soft-body load.
        self._n_obj += 1
        obj = write_textured_obj(
            self._dir / f"mesh{self._n_obj}.obj",
            to_m(vertices_mm),
            faces,
            vertices_mm,
            uv=uv,
            smooth=smooth,
            normals=normals,
        )
        vs = self.c.createVisualShape(
            self.pb.GEOM_MESH,
            fileName=str(obj),
            rgbaColor=list(rgba),
            specularColor=[0.25, 0.2, 0.2],
        )
        at = [0.0, 0.0, 0.0] if position_mm is None else to_m(position_mm).tolist()
        return int(
            self.c.createMultiBody(
                baseMass=0,
                baseVisualShapeIndex=vs,
                basePosition=at,
                baseOrientation=list(orientation),
            )
        )

    def _link_body(
        self,
        p0_mm: np.ndarray,
        p1_mm: np.ndarray,
        radius_mm: float,
        rgba: tuple[float, ...],
        arc_mm: float,
    ) -> int:
        """One link of a chain structure: a smooth capsule (``meshes.capsule``; pybullet's own
        capsule visual is a faceted hull with pointed ends) centred between its ends, its
        texture running on from the structure's arc length ``arc_mm`` at ``p0_mm``."""
        d = np.asarray(p1_mm) - np.asarray(p0_mm)
        mesh = capsule(float(np.linalg.norm(d)), radius_mm, v0_mm=arc_mm)
        return self._visual_body(mesh, rgba, (np.asarray(p0_mm) + p1_mm) / 2, _quat_z_to(d))

    def _strand_body(self, i: int) -> int:
        """Strand ``i`` of the fat / peritoneum as a piece of a tissue sheet: a thin, lobulated
        pad along the strand, as wide as the hook's reach on it, its face towards the scope."""
        st = self.anatomy.strands
        p0, p1, r = st.p0_mm[i], st.p1_mm[i], float(st.radius_mm[i])
        layer = str(st.layer[i]) if len(st.layer) else "fat"
        half = [
            float(to_m(r + SHEET_OVERLAP_MM)),
            float(to_m(0.35 * r if layer == "peritoneum" else 0.6 * r)),
            float(to_m(0.5 * float(np.linalg.norm(p1 - p0)) + r)),
        ]
        vs = self.c.createVisualShape(
            self.pb.GEOM_MESH,
            fileName=str(self._pad_obj(i, np.asarray(half) * 1e3)),
            meshScale=half,
            rgbaColor=list(COLOURS[layer]),
        )
        return int(
            self.c.createMultiBody(
                baseMass=0,
                baseVisualShapeIndex=vs,
                basePosition=to_m((p0 + p1) / 2).tolist(),
                baseOrientation=_sheet_quat(p1 - p0),
            )
        )

    def _pad_obj(self, i: int, half_mm: np.ndarray) -> Path:
        """Strand ``i``'s unit tissue pad OBJ (``backdrop.tissue_pad``: lobulated, not a flat
        box). One file per strand: loading one OBJ into many shapes crashes pybullet's later
        soft-body load (measured: segfault in ``loadSoftBody``)."""
        path = self._dir / f"tissue_pad{i}.obj"
        if not path.exists():
            # Seeded per strand: no two pads bulge alike.
            m = tissue_pad(seed=1000 * self.anatomy.seed + i)
            # Texture at the tissue's own scale (the pad is scaled by ``half_mm`` when drawn).
            uv = m.uv * np.array([half_mm[0], half_mm[2]]) / 12.0
            write_textured_obj(path, m.vertices_mm, m.faces, m.vertices_mm, uv=uv, smooth=True)
        return path

    def _sphere_body(self, p_mm: np.ndarray, radius_mm: float, rgba: tuple[float, ...]) -> int:
        vs = self.c.createVisualShape(
            self.pb.GEOM_SPHERE, radius=float(to_m(radius_mm)), rgbaColor=list(rgba)
        )
        return int(
            self.c.createMultiBody(
                baseMass=0, baseVisualShapeIndex=vs, basePosition=to_m(p_mm).tolist()
            )
        )

    def _hidden_visual(self) -> int:
        """A tiny visual inside the body, so renderers never draw a collider's own shape (the EGL
        renderer cannot draw a convex mesh given by vertices, and the floor collider would fight
        the visible floor)."""
        return int(
            self.c.createVisualShape(self.pb.GEOM_SPHERE, radius=1e-4, rgbaColor=[0, 0, 0, 0])
        )

    def body_classes(self) -> dict[int, str]:
        """pybullet body id -> segmentation class (the names in the sim interface note).

        Every body of the scene is listed; divided strands, released attachments and removed
        pieces are gone from it. Tools are multi-link bodies: all their links share the class.
        """
        out: dict[int, str] = {self.liver_body: "liver", self.gb: "gallbladder"}
        for b in self.liver_edge_bodies:
            out[int(b)] = "liver"
        walls = (self.wall_body, self.back_body, self.floor_collider, self.anterior_wall_body)
        for b in (*walls, *self.backdrop):
            out[int(b)] = "wall"
        for s, bodies in zip(self.anatomy.structures, self.structure_bodies, strict=True):
            for b in bodies:
                out[int(b)] = s.cls
        for k, b in self.tail_bodies.items():
            out[int(b)] = self.anatomy.structures[k].cls
        layers = self.anatomy.strands.layer
        for b, layer in zip(self.strand_bodies, layers, strict=True):
            if b >= 0:
                out[int(b)] = "peritoneum" if layer == "peritoneum" else "fat"
        for b in self.attachment_bodies:
            if b >= 0:
                out[int(b)] = "cystic_plate"
        for b in self.tool_body.values():
            out[int(b)] = "tool"
        for b in self.jaw_body.values():
            out[int(b)] = "tool"
        from services.simulator.render import CLASS_ID

        for b, kind in self.mark_kinds.items():
            out[int(b)] = kind if kind in CLASS_ID else "burn"
        return out

    def _build_static(self) -> None:
        a = self.anatomy
        self.liver_body = self._mesh_body(a.liver.mesh, COLOURS["liver"])
        # Resting contact for a released gallbladder is pybullet's own, against a static floor
        # collider (our node projection keeps velocities, so it cannot hold a body up against
        # gravity). The liver gets no collider: the assistant lifts the fundus towards it, and
        # anchored nodes meeting a collider make the solver diverge (measured).
        self.liver_collider = -1
        # The liver's hanging free border, one body per stage of its lift (``anatomy.LiverEdge``);
        # only the stage shown is in place, the others wait far outside every view.
        edge = a.liver_edge.stages if a.liver_edge is not None else ()
        self.liver_edge_bodies = [self._mesh_body(m, COLOURS["liver"], smooth=True) for m in edge]
        self.liver_edge_stage = 0
        for b in self.liver_edge_bodies[1:]:
            self.c.resetBasePositionAndOrientation(b, PARK_M, [0, 0, 0, 1])
        # A thick floor (its top 2 mm under the visual one) so no node tunnels through it.
        floor_col = self.c.createCollisionShape(self.pb.GEOM_BOX, halfExtents=[0.6, 0.6, 0.03])
        self.floor_collider = int(
            self.c.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=floor_col,
                baseVisualShapeIndex=self._hidden_visual(),
                basePosition=[0.0, 0.05, -0.032],
            )
        )
        # The abdominal cavity: a floor of bowel, omentum and posterior peritoneum
        # (``backdrop.py``; the floor visual is its peritoneum, at the collider's top) and a back
        # wall (diaphragm side).
        self.backdrop = self._build_backdrop(floor_z_mm=-2.0)
        self.wall_body = next(b for b, tex in self.backdrop.items() if tex == "wall")
        # The back wall is the floor's peritoneum curving up (a box there drew a straight edge
        # across the field); the body stays, drawn as nothing, for whoever hides it.
        self.back_body = self.c.createMultiBody(
            baseMass=0, baseVisualShapeIndex=self._hidden_visual(), basePosition=[0.0, 0.16, 0.2]
        )
        # The anterior abdominal wall: only the posterior CVS photograph looks up at it.
        m = anterior_wall(a)
        self.anterior_wall_body = self._mesh_body(
            SurfaceMesh(m.vertices_mm, m.faces), (1.0, 1.0, 1.0, 1.0), uv=m.uv, smooth=True
        )
        # Structures entering the gallbladder move with it, and the bile ducts tent at the
        # junction: chains of smooth capsule meshes (one per polyline segment, ``meshes``)
        # re-posed every frame. The others are fixed smooth tubes.
        self.structure_bodies: list[list[int]] = []
        self.chain: list[bool] = []
        self.chain_hidden: list[np.ndarray] = []
        for s in a.structures:
            if s.enters_gallbladder or s.cls in ("common_hepatic_duct", "common_bile_duct"):
                pts = s.points_mm
                arc = s.arc_lengths_mm()
                self.structure_bodies.append(
                    [
                        self._link_body(
                            pts[j], pts[j + 1], s.radius_mm + SHEATH_MM, s.colour, float(arc[j])
                        )
                        for j in range(len(pts) - 1)
                    ]
                )
                self.chain.append(True)
                self.chain_hidden.append(np.zeros(len(pts) - 1, dtype=bool))
            else:
                # Resampled along a spline: a kink at each polyline point shows as a glint.
                path = smooth_path(s.points_mm, 2.0)
                tube = swept_tube(path, s.radius_mm + SHEATH_MM, n_around=12)
                self.structure_bodies.append([self._visual_body(tube, s.colour)])
                self.chain.append(False)
                self.chain_hidden.append(np.zeros(0, dtype=bool))
        # The common bile duct runs on behind the duodenum into the pancreas' head: drawn on
        # past its modelled end (fixed, as that end is), so no view shows it ending in the air.
        self.tail_bodies: dict[int, int] = {}
        for k, s in enumerate(a.structures):
            if s.cls == "common_bile_duct" and len(s.points_mm) > 1:
                p = s.points_mm
                t = (p[-1] - p[-2]) / max(float(np.linalg.norm(p[-1] - p[-2])), 1e-9)
                path = p[-1] + np.linspace(-1.0, TAIL_MM, 12)[:, None] * t
                end_mm = float(s.arc_lengths_mm()[-1]) - 1.0
                tail = swept_tube(path, s.radius_mm + SHEATH_MM, v0_mm=end_mm)
                self.tail_bodies[k] = self._visual_body(tail, s.colour)
        self.strand_bodies = [self._strand_body(i) for i in range(len(a.strands))]
        self.marks: list[int] = []
        self.clip_on: dict[int, tuple[int, float, np.ndarray]] = {}  # clip body -> structure

    def _build_backdrop(self, floor_z_mm: float) -> dict[int, str]:
        """The bowel and omentum on the cavity's floor (``backdrop.py``; visual only): body ->
        its texture's name."""
        out: dict[int, str] = {}
        for m in build_backdrop(self.anatomy, floor_z_mm):
            mesh = SurfaceMesh(m.vertices_mm, m.faces)
            out[self._mesh_body(mesh, (1.0, 1.0, 1.0, 1.0), uv=m.uv, smooth=True)] = m.texture
        return out

    def _build_gallbladder(self) -> None:
        a = self.anatomy
        m = self.materials
        gb = a.gallbladder
        vtk = write_vtk(self._dir / "gallbladder.vtk", to_m(gb.mesh.nodes_mm), gb.mesh.tets)
        obj = write_textured_obj(
            self._dir / "gallbladder.obj",
            to_m(gb.render.vertices_mm),
            gb.render.faces,
            gb.render.vertices_mm,
            # An inflamed wall looks other than a normal one (thick, dusky, injected).
            texture="gallbladder_inflamed" if a.scenario == "inflamed" else "gallbladder",
        )
        self.gb = int(
            self.c.loadSoftBody(
                str(obj),
                simFileName=str(vtk),
                basePosition=[0, 0, 0],
                scale=1.0,
                mass=m.gallbladder_mass_kg,
                useNeoHookean=1,
                NeoHookeanMu=m.gallbladder_mu_pa,
                NeoHookeanLambda=m.gallbladder_lambda_pa,
                NeoHookeanDamping=m.gallbladder_damping,
                collisionMargin=float(to_m(m.collision_margin_mm)),
                useSelfCollision=0,
                frictionCoeff=m.gallbladder_friction,
                useFaceContact=0,
            )
        )
        if self.gb < 0:
            raise ConfigError("pybullet rejected the gallbladder mesh (loadSoftBody returned -1)")
        self.c.changeVisualShape(self.gb, -1, rgbaColor=list(a.gallbladder_rgba), flags=0)
        n = self.node_positions_mm()
        if len(n) != gb.mesh.n_nodes or np.max(np.abs(n - gb.mesh.nodes_mm)) > 1e-3:
            raise ConfigError("pybullet reordered the gallbladder nodes; cannot map anchors")
        self.attachment_anchor = [
            int(self.c.createSoftBodyAnchor(self.gb, int(i), -1, -1)) for i in a.attachments
        ]
        # Seeded, uneven thickness (``anatomy._plate_bands``): not a comb of equal teeth.
        radii = (
            a.attachment_radius_mm
            if len(a.attachment_radius_mm)
            else np.full(len(a.attachments), 1.2)
        )
        # Each a web of areolar tissue (``meshes.plate_band``: uneven, bowed, fanning into
        # the liver bed), its wide side towards its nearest neighbour in the row, seeded.
        rng = np.random.default_rng(7919 * a.seed + 17)
        g = gb.mesh.nodes_mm[a.attachments]
        gap = np.linalg.norm(g[:, None] - g[None], axis=2)
        np.fill_diagonal(gap, np.inf)
        near = np.argmin(gap, axis=1) if len(g) > 1 else np.zeros(len(g), dtype=np.int64)
        self.attachment_bodies = []
        for k, (q, r) in enumerate(zip(a.attachment_liver_mm, radii, strict=True)):
            spacing = float(gap[k, near[k]]) if len(g) > 1 else 4.0
            across = g[near[k]] - g[k] if len(g) > 1 else np.array([1.0, 0.0, 0.0])
            band = plate_band(g[k], q, float(r), across, 0.5 * spacing, rng)
            self.attachment_bodies.append(self._visual_body(band, COLOURS["attachment"]))

    def _build_tools(self) -> None:
        """The instruments' visual bodies (``instruments.InstrumentSet``), per instrument a
        collider-free "jaw" body that grasped nodes are anchored to, and, only with
        ``Materials.tool_collision``, a kinematic tip collider per instrument."""
        from services.simulator.instruments import InstrumentSet

        pb, c = self.pb, self.c
        self.instrument_set = InstrumentSet(c, pb, self.instruments, self._dir)
        # Every instrument body: class "tool", hidden for the posterior CVS photograph.
        self.tool_body: dict[tuple[str, int], int] = {
            ("tool", k): b for k, b in enumerate(self.instrument_set.bodies())
        }
        self.tool_collider: dict[str, int] = {}
        if self.materials.tool_collision:
            r_tip = float(to_m(self.materials.tool_tip_radius_mm))
            for inst in self.instruments:
                col = c.createCollisionShape(pb.GEOM_SPHERE, radius=r_tip)
                self.tool_collider[inst] = int(
                    c.createMultiBody(
                        baseMass=0,
                        baseCollisionShapeIndex=col,
                        baseVisualShapeIndex=self._hidden_visual(),
                        basePosition=PARK_M,
                    )
                )
        self.jaw_body = {
            inst: int(c.createMultiBody(baseMass=0, basePosition=PARK_M))
            for inst in self.instruments
        }
        self.active: dict[str, tuple[str, bool]] = {}
        self.tip_mm: dict[str, np.ndarray] = {}
        self.grasp_anchor: dict[str, list[int]] = {inst: [] for inst in self.instruments}
        self._jaw_pos: dict[str, list[float]] = {}
        # The instruments' jaws open in the plane the scope sees (the pin towards it), or square
        # to a structure (``pin_hint``, set by the simulator per frame).
        self.view_dir = np.array([0.0, 0.82, -0.57])
        self.pin_hint: dict[str, np.ndarray | None] = {inst: None for inst in self.instruments}

    # ---------------------------------------------------------------- per step
    def wake(self) -> None:
        """Wake the gallbladder (pybullet's ``WAKE_UP``; measured to restart a sleeping soft
        body's FEM).

        pybullet puts a soft body to sleep once its nodes have moved slower than its sleeping
        threshold for 2 s (about 2 s after it is built), and then only anchors and
        ``resetMeshData`` move nodes: a pull moves the grasped nodes alone. Moving an anchor's
        body, adding or removing an anchor or setting nodes does not wake it, so everything
        that acts on the tissue calls this.
        """
        self.c.changeDynamics(self.gb, -1, activationState=self.pb.ACTIVATION_STATE_WAKE_UP)
        self.n_wakes += 1

    def step(self, n: int = 1) -> None:
        try:
            for _ in range(n):
                self.c.stepSimulation()
        except self.pb.error as exc:
            raise SimulationError(f"pybullet stopped ({exc})") from None
        self.n_steps += n

    def set_node_positions_mm(self, nodes_mm: np.ndarray) -> None:
        """Move every gallbladder node (N, 3) (``resetMeshData``: positions only, velocities kept)
        and wake the body, so the rest of the tissue answers the push."""
        self.c.resetMeshData(self.gb, vertices=to_m(nodes_mm).tolist())
        self.wake()

    def node_positions_mm(self) -> np.ndarray:
        _, pts = self.c.getMeshData(self.gb, -1, flags=self.pb.MESH_DATA_SIMULATION_MESH)
        return to_mm(np.asarray(pts, dtype=np.float64))

    def set_tool(
        self,
        inst: str,
        kind: str,
        tip_mm: np.ndarray,
        trocar_mm: np.ndarray,
        jaw_closed: bool = False,
        draw: bool = True,
    ) -> None:
        """Place ``inst``'s ``kind`` tool with its tip at ``tip_mm``, its shaft through the trocar.

        One call is one physics step for the jaws: they move towards ``jaw_closed`` by ``dt_s``.
        ``draw=False`` leaves the visual bodies where they are (a sub-step nobody renders).
        """
        self.active[inst] = (kind, bool(jaw_closed))
        tip = np.asarray(tip_mm, float)
        self.tip_mm[inst] = tip.copy()
        hint = self.pin_hint.get(inst)
        self.instrument_set.place(
            inst,
            kind,
            tip,
            np.asarray(trocar_mm, float),
            bool(jaw_closed),
            self.dt_s,
            -self.view_dir if hint is None else hint,
            holding=bool(self.grasp_anchor[inst]),
            draw=draw,
        )
        pos = to_m(tip).tolist()
        if inst in self.tool_collider:
            self.c.resetBasePositionAndOrientation(self.tool_collider[inst], pos, [0, 0, 0, 1])
        if pos != self._jaw_pos.get(inst):
            self._jaw_pos[inst] = pos
            self.c.resetBasePositionAndOrientation(self.jaw_body[inst], pos, [0, 0, 0, 1])
            if self.grasp_anchor[inst]:
                self.wake()  # a moving jaw pulls the tissue it holds

    def tool_tip_mm(self, inst: str) -> np.ndarray:
        if inst not in self.tip_mm:
            return to_mm(PARK_M)
        return self.tip_mm[inst].copy()

    def tint_tool(self, inst: str, energy: bool) -> None:
        """Colour the hook orange while energised."""
        self.instrument_set.tint(inst, energy)

    def grasp(self, inst: str, nodes: np.ndarray) -> None:
        self.release(inst)
        self.grasp_anchor[inst] = [
            int(self.c.createSoftBodyAnchor(self.gb, int(i), self.jaw_body[inst], -1))
            for i in nodes
        ]
        self.wake()

    def release(self, inst: str) -> None:
        if self.grasp_anchor[inst]:
            for anchor in self.grasp_anchor[inst]:
                self.c.removeConstraint(anchor)
            self.grasp_anchor[inst] = []
            self.wake()  # let go: the tissue springs back

    def set_liver_edge(self, lifted: float) -> None:
        """Show the liver's free border lifted by ``lifted`` (0 at rest .. 1 off the hilum)."""
        n = len(self.liver_edge_bodies)
        if n == 0:
            return
        stage = round(float(np.clip(lifted, 0.0, 1.0)) * (n - 1))
        if stage == self.liver_edge_stage:
            return
        bodies = self.liver_edge_bodies
        self.c.resetBasePositionAndOrientation(bodies[self.liver_edge_stage], PARK_M, [0, 0, 0, 1])
        self.c.resetBasePositionAndOrientation(bodies[stage], [0, 0, 0], [0, 0, 0, 1])
        self.liver_edge_stage = stage

    def release_attachment(self, k: int) -> None:
        """Free attachment ``k`` (index into ``anatomy.attachments``) from the liver bed."""
        if self.attachment_anchor[k] >= 0:
            self.c.removeConstraint(self.attachment_anchor[k])
            self.attachment_anchor[k] = -1
            self.c.removeBody(self.attachment_bodies[k])
            self.attachment_bodies[k] = -1
            self.wake()

    # ---------------------------------------------------------------- task-layer visuals
    def remove_strand(self, i: int) -> None:
        if self.strand_bodies[i] >= 0:
            self.c.removeBody(self.strand_bodies[i])
            self.strand_bodies[i] = -1

    def restore_strand(self, i: int) -> None:
        """Put strand ``i`` back (a scene state for the visual CVS checks: fat restored)."""
        if self.strand_bodies[i] < 0:
            self.strand_bodies[i] = self._strand_body(i)

    def add_clip(
        self,
        p_mm: np.ndarray,
        tangent: np.ndarray,
        radius_mm: float,
        jaw_dir: np.ndarray | None = None,
        structure: int | None = None,
        s_frac: float = 0.0,
    ) -> None:
        """A clip at ``p_mm``, its legs along the applier's jaws (``jaw_dir``) as it closed; on
        chain structure ``structure`` at fraction ``s_frac`` it rides with it from then on."""
        if jaw_dir is not None:
            across = np.asarray(jaw_dir, dtype=np.float64)
        else:
            across = np.cross(tangent, [0.0, -1.0, 0.2])
            if np.linalg.norm(across) < 1e-6:
                across = np.cross(tangent, [1.0, 0.0, 0.0])
        from services.simulator.instruments import frame_from, quat

        # A U-shaped titanium clip across the structure: its legs along the jaws, lying on the
        # structure's surface (slightly sunk: the clip flattens it), its crown towards the applier.
        shape = self.instrument_set.clip_shape(2.0 * radius_mm + 5.0, gap_mm=1.7 * radius_mm)
        body = self.c.createMultiBody(
            baseMass=0,
            baseVisualShapeIndex=shape,
            basePosition=to_m(p_mm).tolist(),
            baseOrientation=quat(frame_from(across, np.asarray(tangent, dtype=np.float64))),
        )
        # The applier that closed on it (the nearest) has fired its clip.
        appliers = [i for i, (kind, _) in self.active.items() if kind == "clipper"]
        if appliers:
            p = np.asarray(p_mm, dtype=np.float64)
            self.instrument_set.fired(
                min(appliers, key=lambda i: float(np.linalg.norm(self.tip_mm[i] - p)))
            )
        self.marks.append(int(body))
        self.mark_kinds[int(body)] = "clip"
        if structure is not None:
            self.clip_on[int(body)] = (int(structure), float(s_frac), across)

    def move_structure(self, index: int, pts_mm: np.ndarray) -> None:
        """Re-pose chain structure ``index`` along its current polyline ``pts_mm`` (K, 3)."""
        if not self.chain[index]:
            return
        for j, body in enumerate(self.structure_bodies[index]):
            if self.chain_hidden[index][j]:
                continue
            d = pts_mm[j + 1] - pts_mm[j]
            self.c.resetBasePositionAndOrientation(
                body, to_m((pts_mm[j] + pts_mm[j + 1]) / 2).tolist(), _quat_z_to(d)
            )
        clips = [(b, s, a) for b, (i, s, a) in self.clip_on.items() if i == index]
        if clips:
            from services.simulator.instruments import frame_from, quat

            arc = np.concatenate(
                [[0.0], np.cumsum(np.linalg.norm(np.diff(pts_mm, axis=0), axis=1))]
            )
            for body, s_frac, across in clips:
                at = [np.clip(s_frac + ds, 0.0, 1.0) * arc[-1] for ds in (0.0, -0.02, 0.02)]
                p, p0, p1 = (
                    np.array([np.interp(x, arc, pts_mm[:, k]) for k in range(3)]) for x in at
                )
                self.c.resetBasePositionAndOrientation(
                    body, to_m(p).tolist(), quat(frame_from(across, p1 - p0))
                )

    def hide_structure(self, index: int) -> None:
        """Take chain structure ``index`` out of the view (a coagulated, divided branch)."""
        if not self.chain[index]:
            return
        for j in np.flatnonzero(~self.chain_hidden[index]):
            self.c.resetBasePositionAndOrientation(
                self.structure_bodies[index][j], PARK_M, [0, 0, 0, 1]
            )
        self.chain_hidden[index][:] = True

    def move_strand(self, i: int, p0_mm: np.ndarray, p1_mm: np.ndarray) -> None:
        """Re-pose strand ``i`` between its current ends (its drawn length stays the rest one)."""
        b = self.strand_bodies[i]
        if b >= 0:
            self.c.resetBasePositionAndOrientation(
                b, to_m((p0_mm + p1_mm) / 2).tolist(), _sheet_quat(p1_mm - p0_mm)
            )

    def cut_structure(self, index: int, cuts_s: list[float], gap_mm: float = 3.0) -> None:
        """Redraw structure ``index`` as the pieces left between the cut fractions ``cuts_s``."""
        s = self.anatomy.structures[index]
        if self.chain[index]:
            arc = s.arc_lengths_mm()
            mid = (arc[:-1] + arc[1:]) / 2
            for c in cuts_s:
                gone = np.abs(mid - float(c) * arc[-1]) < max(gap_mm / 2, 0.6 * np.diff(arc).max())
                for j in np.flatnonzero(gone & ~self.chain_hidden[index]):
                    self.c.resetBasePositionAndOrientation(
                        self.structure_bodies[index][j], PARK_M, [0, 0, 0, 1]
                    )
                self.chain_hidden[index] |= gone
            return
        for b in self.structure_bodies[index]:
            self.c.removeBody(b)
        arc = s.arc_lengths_mm()
        total = float(arc[-1])
        bounds = [0.0] + sorted(float(x) * total for x in cuts_s) + [total]
        bodies = []
        for lo, hi in itertools.pairwise(bounds):
            lo_i, hi_i = (
                lo + (gap_mm / 2 if lo > 0 else 0.0),
                hi - (gap_mm / 2 if hi < total else 0.0),
            )
            if hi_i - lo_i < 1.0:
                continue
            pts = np.array([s.point_at(x / total) for x in np.linspace(lo_i, hi_i, 12)])
            tube = swept_tube(pts, s.radius_mm + SHEATH_MM, v0_mm=lo_i)
            bodies.append(self._visual_body(tube, s.colour))
        self.structure_bodies[index] = bodies

    def mark(self, p_mm: np.ndarray, kind: str, radius_mm: float = 1.6) -> None:
        """A burn or blood mark at ``p_mm`` (kind: 'burn' or 'blood')."""
        body = self._sphere_body(p_mm, radius_mm, COLOURS[kind])
        self.marks.append(body)
        self.mark_kinds[body] = kind

    def close(self) -> None:
        # Disconnecting twice raises pybullet.error; the EGL plugin's shutdown messages go to
        # stderr too: stdout is for --json.
        with _stdout_to_stderr(), contextlib.suppress(self.pb.error):
            self.c.disconnect()
        shutil.rmtree(self._dir, ignore_errors=True)
