"""Scripted procedures: box-frame tip trajectories plus input events (pure, no zenoh).

``expert_script`` plans a safe cholecystectomy on a given anatomy: the left grasper holds the
fundus, the right hook divides every strand of the hepatocystic triangle and the lower third of
the cystic plate, the trainee declares the CVS time-out, clips the cystic duct and artery twice on
the patient side and once on the specimen side, divides both between the clips and dissects the
gallbladder off the bed. ``careless_script`` clears a little and clips the duct before the CVS.
The plans are computed from the anatomy (where the strands, structures and attachments are), never
from recorded numbers, so they follow every scenario and seed.

A script is played in-process with ``run_script(sim, script)`` (tests, reports) or turned into wire
messages with ``script_messages`` (``portcas simulator --script NAME --over-zenoh`` publishes them
like the tracking pipeline and the input node would).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from portcas import wire
from portcas.box import Box, PatientMapping
from portcas.errors import ConfigError
from services.simulator.anatomy import (
    OPENING_TRACTION_MM,
    Anatomy,
    point_polyline_closest_mm,
    point_polyline_distance_mm,
)
from services.simulator.contact import TIP_RADIUS_MM
from services.simulator.sim import SimConfig
from services.simulator.task_model import CLIP_MAX_OBLIQUE_DEG
from services.simulator.tissue import build_skin

SCRIPTS = (
    "expert",
    "careless",
    "cbd_cut",
    "cbd_clip",
    "artery_cut_unclipped",
    "perforation",
    "clip_at_junction",
    "premature_cvs",
    "energy_no_contact",
)
# Pauses before a jaw closes or the energy goes on, so tracked (filtered, lagging) tips arrive.
SETTLE_S = 0.3
HOOK_SETTLE_S = 0.1
# Energy on at each point: the tissue divides with contact time. Held well past the tissue's
# toughness, because tracked tools arrive late and a loaded simulator may run behind the clock.
HOOK_DWELL_S = 0.3
HOOK_DWELL_MAX_S = 0.55  # below the wall's burn-through time
COAG_DWELL_S = 0.5  # energy on a small branch until it is sealed
TOWARD_CAMERA = np.array([0.0, -1.0, 0.45]) / np.linalg.norm([0.0, -1.0, 0.45])


def patient_to_box(mapping: PatientMapping, p_patient_mm: np.ndarray) -> np.ndarray:
    """Inverse of ``PatientMapping.to_patient`` for points (..., 3)."""
    p = np.asarray(p_patient_mm, dtype=np.float64) - mapping.offset_mm
    return p @ mapping.R_patient_from_box / mapping.scale  # type: ignore[no-any-return]


@dataclass(frozen=True)
class ScriptInput:
    t_s: float
    inst: str
    tool: str
    jaw_closed: bool
    energy: bool
    command: str = ""
    camera_delta: tuple[float, float, float] = (0.0, 0.0, 0.0)  # for ``camera``: pan, tilt, zoom


@dataclass
class Script:
    """Keyframes per instrument (times (K,), box-frame tips (K, 3)) and input events."""

    name: str
    times_s: dict[str, np.ndarray]
    tips_box_mm: dict[str, np.ndarray]
    inputs: list[ScriptInput] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        ends = [float(t[-1]) for t in self.times_s.values() if len(t)]
        ends += [e.t_s for e in self.inputs]
        return max(ends, default=0.0)

    def scaled(self, factor: float) -> Script:
        """The same procedure ``factor`` times slower (``factor`` > 1) or faster."""
        if not 0.05 <= factor <= 20:
            raise ConfigError(f"script time scale {factor}; expected 0.05-20")
        return Script(
            self.name,
            {k: v * factor for k, v in self.times_s.items()},
            {k: v.copy() for k, v in self.tips_box_mm.items()},
            [
                ScriptInput(
                    e.t_s * factor,
                    e.inst,
                    e.tool,
                    e.jaw_closed,
                    e.energy,
                    e.command,
                    e.camera_delta,
                )
                for e in self.inputs
            ],
        )

    def export_period_s(self, period_s: float = 1.0 / 30.0) -> float:
        """Loop period of the trajectory ``write_csv`` writes, as the virtual box plays it."""
        return (int(np.ceil(self.duration_s / period_s)) + 1) * period_s

    def write_csv(self, out_dir: str | Path, period_s: float = 1.0 / 30.0) -> tuple[Path, Path]:
        """``<name>_trajectory.csv`` (the virtual box's ``file:`` format, box frame) and
        ``<name>_inputs.csv`` (t_s, inst, tool, jaw_closed, energy, command)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        traj = out / f"{self.name}_trajectory.csv"
        lines = ["t_s,inst,x_mm,y_mm,z_mm"]
        for i in range(int(np.ceil(self.duration_s / period_s)) + 1):
            t = i * period_s
            for inst in self.times_s:
                p = self.pose_at(inst, t)
                lines.append(f"{t:.4f},{inst},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}")
        traj.write_text("\n".join(lines) + "\n", encoding="utf-8")
        ins = out / f"{self.name}_inputs.csv"
        rows = ["t_s,inst,tool,jaw_closed,energy,command"]
        rows += [
            f"{e.t_s:.4f},{e.inst},{e.tool},{int(e.jaw_closed)},{int(e.energy)},{e.command}"
            for e in self.inputs
        ]
        ins.write_text("\n".join(rows) + "\n", encoding="utf-8")
        return traj, ins

    def pose_at(self, inst: str, t_s: float) -> np.ndarray:
        """Tip (box frame, mm) at ``t_s``; smooth-step between keyframes (zero speed at each)."""
        T, P = self.times_s[inst], self.tips_box_mm[inst]
        if t_s <= T[0]:
            return P[0].copy()
        if t_s >= T[-1]:
            return P[-1].copy()
        k = int(np.searchsorted(T, t_s, side="right") - 1)
        span = T[k + 1] - T[k]
        u = 0.0 if span <= 0 else (t_s - T[k]) / span
        u = u * u * (3.0 - 2.0 * u)
        return P[k] + u * (P[k + 1] - P[k])  # type: ignore[no-any-return]


class _Planner:
    """Builds a script hand by hand in the patient frame; ``sync`` joins the hands' clocks."""

    def __init__(self, name: str, box: Box, start_mm: dict[str, np.ndarray]) -> None:
        self.name = name
        self.box = box
        self.t = dict.fromkeys(start_mm, 0.0)
        self.keys: dict[str, list[tuple[float, np.ndarray]]] = {
            k: [(0.0, v.copy())] for k, v in start_mm.items()
        }
        self.state = {k: ["grasper", False, False] for k in start_mm}
        self.inputs: list[ScriptInput] = []

    def pos(self, inst: str) -> np.ndarray:
        return self.keys[inst][-1][1]

    def move(
        self, inst: str, p_mm: np.ndarray, speed_mm_s: float = 60.0, min_s: float = 0.12
    ) -> None:
        d = float(np.linalg.norm(np.asarray(p_mm) - self.pos(inst)))
        self.t[inst] += max(min_s, d / speed_mm_s)
        self.keys[inst].append((self.t[inst], np.asarray(p_mm, dtype=np.float64).copy()))

    def hold(self, inst: str, dt_s: float) -> None:
        self.t[inst] += dt_s
        self.keys[inst].append((self.t[inst], self.pos(inst).copy()))

    def set(
        self,
        inst: str,
        tool: str | None = None,
        jaw: bool | None = None,
        energy: bool | None = None,
        command: str = "",
        camera_delta: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        st = self.state[inst]
        if tool is not None:
            st[0] = tool
        if jaw is not None:
            st[1] = jaw
        if energy is not None:
            st[2] = energy
        self.inputs.append(
            ScriptInput(
                self.t[inst], inst, str(st[0]), bool(st[1]), bool(st[2]), command, camera_delta
            )
        )
        self.t[inst] += 1.0 / 30.0
        self.keys[inst].append((self.t[inst], self.pos(inst).copy()))

    def sync(self) -> None:
        t = max(self.t.values())
        for inst in self.t:
            if self.t[inst] < t:
                self.t[inst] = t
                self.keys[inst].append((t, self.pos(inst).copy()))

    def build(self) -> Script:
        self.sync()
        times, tips = {}, {}
        for inst, ks in self.keys.items():
            times[inst] = np.array([k[0] for k in ks])
            tips[inst] = patient_to_box(self.box.patient, np.array([k[1] for k in ks]))
        return Script(self.name, times, tips, sorted(self.inputs, key=lambda e: e.t_s))


def _hands(box: Box) -> tuple[str, str]:
    names = box.instrument_names
    if len(names) < 2:
        raise ConfigError(
            f"{box.source}: scripted procedures need two instruments; the box has {list(names)}"
        )
    return names[0], names[1]


def _start(anatomy: Anatomy, box: Box) -> dict[str, np.ndarray]:
    out = {}
    for inst in box.instruments:
        trocar = box.patient.to_patient(inst.port_mm)
        out[inst.name] = trocar + 0.6 * (anatomy.view_target_mm - trocar)
    return out


GRIP_T = 0.08  # Hartmann's pouch, as an axial fraction of the gallbladder
# Infundibulum traction: lateral (the patient's right, -x) and a little caudad, unfolding the
# hepatocystic triangle that the sagging pouch folds shut at rest (``anatomy.fold``).
TRACTION_MM = OPENING_TRACTION_MM
# The expert pulls past where the fold is undone, caudad (towards the scope), as a surgeon draws
# the infundibulum out and down: the triangle opens wider (normal, seed 1: visible triangle x1.87
# where undoing the fold alone gives x1.78) and the grasp's stretch stays well under
# ``perforation_pull_mm`` (20.5 of 25 mm). Measured and left: (-2, -4, 0) gave x1.92 but showed the
# crossing-artery variant's artery to the photographs with a covering strand still on it (the
# visual CVS judge then disagreed with the scene), and (-3, -5, 0) x1.97 pressed the double-artery
# variant's wall 1.98 mm into a tool (the limit is 2).
BEYOND_MM = np.array([0.0, -4.0, 0.0])


def opening_traction_mm(anatomy: Anatomy) -> np.ndarray:
    """The infundibulum traction that unfolds this anatomy's triangle: the sag reversed, and on
    past it by ``BEYOND_MM`` (scaled as the sag is)."""
    sag = anatomy.gallbladder.shape.sag_mm
    if not np.any(sag):
        return TRACTION_MM
    # Past the unfolded pose: on by BEYOND_MM, in the share the duct lets the pouch sag.
    share = float(np.linalg.norm(sag) / np.linalg.norm(OPENING_TRACTION_MM))
    return -sag + share * BEYOND_MM  # type: ignore[no-any-return]


def grip_point_mm(anatomy: Anatomy, trocar_mm: np.ndarray, t: float = GRIP_T) -> np.ndarray:
    """Where a grasper from ``trocar_mm`` takes the wall at axial ``t``: the surface point facing
    the trocar (so the shaft does not cross the gallbladder), just outside the wall."""
    shape = anatomy.gallbladder.shape
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    on = shape.point(np.full(72, t), ang, 1.0)
    axis_pt = shape.point(np.array([t]), np.array([0.0]), 0.0)[0]
    normal = (on - axis_pt) / np.linalg.norm(on - axis_pt, axis=1, keepdims=True)
    to_trocar = (trocar_mm - on) / np.linalg.norm(trocar_mm - on, axis=1, keepdims=True)
    k = int(np.argmax(np.einsum("ij,ij->i", normal, to_trocar)))
    return on[k] + 1.0 * normal[k]  # type: ignore[no-any-return]


def _grasp_infundibulum(pl: _Planner, anatomy: Anatomy, hand: str) -> Anatomy:
    """Take Hartmann's pouch and pull it laterally; the anatomy as that traction holds it."""
    trocar = pl.box.patient.to_patient(pl.box.instrument(hand).port_mm)
    grip = grip_point_mm(anatomy, trocar)
    back = (trocar - grip) / np.linalg.norm(trocar - grip)
    pl.set(hand, tool="grasper", jaw=False)
    pl.move(hand, grip + 12.0 * back)
    pl.move(hand, grip, speed_mm_s=30.0)
    pl.hold(hand, SETTLE_S)
    pl.set(hand, jaw=True)
    pl.hold(hand, 0.2)
    pull = opening_traction_mm(anatomy)
    pl.move(hand, grip + pull, speed_mm_s=8.0)
    pl.hold(hand, 0.3)
    pl.sync()
    return build_skin(anatomy).displaced(anatomy, pull)


ASSIST_FRAMES = 44  # the assistant's lift takes 1 s (40 frames)


def hold_traction(sim: object, frames: int = 24) -> None:
    """In-process: the first instrument takes Hartmann's pouch and holds the opening traction,
    as a surgeon shows the triangle (scene states for the CVS checks start from it)."""
    hand = sim.box.instrument_names[0]  # type: ignore[attr-defined]
    h = sim.hands[hand]  # type: ignore[attr-defined]
    mapping = sim.box.patient  # type: ignore[attr-defined]
    grip = grip_point_mm(sim.anatomy, h.trocar_mm)  # type: ignore[attr-defined]
    start = h.tip_mm.copy()
    for k in range(1, frames // 2 + 1):
        sim.set_pose(hand, patient_to_box(mapping, start + (grip - start) * k / (frames // 2)))  # type: ignore[attr-defined]
        sim.frame()  # type: ignore[attr-defined]
    sim.set_input(hand, "grasper", True, False)  # type: ignore[attr-defined]
    for k in range(1, frames + 1):
        pull = opening_traction_mm(sim.anatomy)  # type: ignore[attr-defined]
        sim.set_pose(hand, patient_to_box(mapping, grip + pull * k / frames))  # type: ignore[attr-defined]
        sim.frame()  # type: ignore[attr-defined]
    # The assistant lifts the fundus and with it the liver's edge off the hilum (over 1 s).
    sim.assist(True)  # type: ignore[attr-defined]
    for _ in range(ASSIST_FRAMES):
        sim.frame()  # type: ignore[attr-defined]


def _order(points: np.ndarray, start: np.ndarray) -> list[int]:
    left = list(range(len(points)))
    order = []
    cur = start
    while left:
        k = min(left, key=lambda i: float(np.linalg.norm(points[i] - cur)))
        order.append(k)
        left.remove(k)
        cur = points[k]
    return order


def _hook_points(
    pl: _Planner,
    hand: str,
    points: np.ndarray,
    standoff_mm: float = 6.0,
    dwell_s: np.ndarray | None = None,
) -> None:
    """Energy on at each point until the tissue parts (``dwell_s`` each, as the trainee sees it
    divide; ``HOOK_DWELL_S`` at least)."""
    for k in _order(points, pl.pos(hand)):
        p = points[k]
        pl.move(hand, p + standoff_mm * TOWARD_CAMERA, speed_mm_s=80.0)
        pl.move(hand, p, speed_mm_s=40.0, min_s=0.1)
        pl.hold(hand, HOOK_SETTLE_S)
        pl.set(hand, energy=True)
        pl.hold(hand, HOOK_DWELL_S if dwell_s is None else max(HOOK_DWELL_S, float(dwell_s[k])))
        pl.set(hand, energy=False)
        pl.move(hand, p + standoff_mm * TOWARD_CAMERA, speed_mm_s=60.0, min_s=0.08)


def nearest_structure_mm(anatomy: Anatomy, p_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) from points (N, 3) to the surface of the nearest tubular structure, and the
    point on that structure's centre line nearest each (N, 3)."""
    p = np.atleast_2d(p_mm)
    found = [point_polyline_closest_mm(p, s.points_mm) for s in anatomy.structures]
    clear = np.stack([d - s.radius_mm for (d, _), s in zip(found, anatomy.structures, strict=True)])
    k = np.argmin(clear, axis=0)
    rows = np.arange(len(p))
    return clear[k, rows], np.stack([c for _, c in found])[k, rows]


def clearance_mm(anatomy: Anatomy, p_mm: np.ndarray) -> np.ndarray:
    """Distance (N,) from points (N, 3) to the surface of the nearest tubular structure."""
    return nearest_structure_mm(anatomy, p_mm)[0]


# The hook tip burns a structure when its centre comes this close to the structure's surface,
# and the liver this close (the simulator's own thresholds).
STRUCTURE_TOUCH_MM = SimConfig.burn_margin_mm
LIVER_TOUCH_MM = SimConfig.liver_touch_mm
# Aim at least this much clear of touching a structure (a strand point nearer than that is taken
# from the strand's far side, see ``strand_targets_mm``).
STRUCTURE_SPARE_MM = 0.7
# Taken from its far side, a strand is still in reach with the tip this much inside its limit
# (the strand's radius plus the tip's), for a tracked tip's wander.
STRAND_REACH_SPARE_MM = 0.7


def strand_targets_mm(anatomy: Anatomy) -> np.ndarray:
    """Where the hook touches each strand: the point along it farthest from structures and liver.

    Where even that point lies nearer a structure than the hook may come (a strand running over
    the duct), the tip takes the strand from its far side: it stands off the strand, away from the
    structure, by as little as clears it and no more than its reach allows, as a surgeon hooks the
    fat up off the duct before the energy goes on.
    """
    st = anatomy.strands
    u = np.linspace(0.1, 0.9, 17)
    out = []
    for a, b, r in zip(st.p0_mm, st.p1_mm, st.radius_mm, strict=True):
        pts = a + u[:, None] * (b - a)
        score = np.minimum(clearance_mm(anatomy, pts), -anatomy.liver.depth_inside_mm(pts))
        p = pts[int(np.argmax(score))]
        clear, on_structure = nearest_structure_mm(anatomy, p)
        if clear[0] < STRUCTURE_TOUCH_MM + STRUCTURE_SPARE_MM:
            off = p - on_structure[0]
            away = off / max(float(np.linalg.norm(off)), 1e-9)
            lift_mm = np.linspace(0.0, r + TIP_RADIUS_MM["hook"] - STRAND_REACH_SPARE_MM, 12)
            cand = p + lift_mm[:, None] * away
            margin = np.minimum(
                np.minimum(clearance_mm(anatomy, cand) - STRUCTURE_TOUCH_MM, STRUCTURE_SPARE_MM),
                -anatomy.liver.depth_inside_mm(cand) - LIVER_TOUCH_MM,
            )
            p = cand[int(np.argmax(margin))]  # the first (least lift) of the best
        out.append(p)
    return np.asarray(out)


def attachment_targets_mm(anatomy: Anatomy, which: np.ndarray) -> np.ndarray:
    """Where the hook touches attachments ``which`` (indices into ``anatomy.attachments``): on the
    cystic-plate band between the wall and the liver, clear of both (the plane the hook keeps),
    and of every tubular structure."""
    gb = anatomy.gallbladder
    nodes = gb.mesh.nodes_mm[anatomy.attachments[which]]
    liver_pts = anatomy.attachment_liver_mm[which]
    clear = TIP_RADIUS_MM["hook"] + 0.8
    u = np.linspace(0.1, 0.9, 17)
    out = []
    for n, q in zip(nodes, liver_pts, strict=True):
        c = n + u[:, None] * (q - n)
        margin = np.minimum(
            -anatomy.liver.depth_inside_mm(c) - clear, -gb.shape.depth_inside_mm(c) - clear
        )
        score = np.minimum(margin, clearance_mm(anatomy, c) - 2.0)
        out.append(c[int(np.argmax(score))])
    return np.asarray(out)


JAW_MID_MM = 4.5  # the structure sits mid-jaw: the tip goes this far past it


def _clip_points(pl: _Planner, hand: str, points: list[np.ndarray], tool: str) -> None:
    """Close ``tool`` across each point: the jaws straddle it (tip past it along the shaft)."""
    pl.set(hand, tool=tool, jaw=False, energy=False)
    trocar = pl.box.patient.to_patient(pl.box.instrument(hand).port_mm)
    for p in points:
        u = (trocar - p) / np.linalg.norm(trocar - p)
        tip = p - JAW_MID_MM * u
        pl.move(hand, p + 8.0 * TOWARD_CAMERA, speed_mm_s=60.0)
        pl.move(hand, tip, speed_mm_s=30.0)
        pl.hold(hand, SETTLE_S)
        pl.set(hand, jaw=True)
        pl.hold(hand, 0.1)
        pl.set(hand, jaw=False)
        pl.move(hand, p + 8.0 * TOWARD_CAMERA, speed_mm_s=40.0)


def duct_clip_fractions(anatomy: Anatomy) -> tuple[float, float, float, float]:
    """Cystic-duct clips (two patient side, one specimen side) and the cut, as fractions from
    the gallbladder end, placed in millimetres: clear of the junction with the bile duct."""
    cd = anatomy.structure("cystic_duct")
    n = float(cd.arc_lengths_mm()[-1])
    p1, p2 = n - 6.5, n - 10.0
    spec = min(2.5, 0.15 * n)
    cut = (spec + p2) / 2
    return p1 / n, p2 / n, spec / n, cut / n


# Where a clip lands can differ from where it was aimed by up to this much along the structure
# (the tissue shifts as the jaws close on it), and the predicted axis from the one the jaws meet
# by up to this much (short_duct, measured: 0.1 mm and 0.3°).
CLIP_LANDING_MM = 1.0
OBLIQUE_ALLOWANCE_DEG = 1.5
CLIP_MIN_SPACING_MM = 2.0  # two clips side by side: a clip is 1 mm wide, 1 mm between them
CLIP_CLOSE_CLEAR_MM = 1.5  # jaws to a neighbouring structure's wall, where 3 mm leaves no room


def artery_clip_fractions(
    anatomy: Anatomy,
    trocar_mm: np.ndarray,
    max_oblique_deg: float = CLIP_MAX_OBLIQUE_DEG - OBLIQUE_ALLOWANCE_DEG,
) -> tuple[float, float, float, float]:
    """Cystic-artery clips (two patient side, one specimen side) and the cut, as fractions from
    the gallbladder end: where the applier from ``trocar_mm`` closes across the artery as
    ``anatomy`` shows it (the scene as the traction holds it at the time the clip closes),
    within ``max_oblique_deg`` of perpendicular wherever within ``CLIP_LANDING_MM`` of the aim
    it lands (the trainee picks the spot the jaws sit square on)."""
    ca = anatomy.structure("cystic_artery")
    n = float(ca.arc_lengths_mm()[-1])
    land = CLIP_LANDING_MM / n

    def oblique_at(f: float) -> float:
        p = ca.point_at(f)
        u = (trocar_mm - p) / np.linalg.norm(trocar_mm - p)
        return float(np.degrees(np.arcsin(min(1.0, abs(float(ca.tangent_at(f) @ u))))))

    def oblique(f: float) -> float:
        """The worst angle over where the clip may land."""
        return max(oblique_at(float(g)) for g in np.linspace(f - land, f + land, 5))

    # A coagulated small branch keeps its stump at the artery: the jaws keep clear of it too.
    others = [t for t in anatomy.structures if t.name != "cystic_artery"]

    def ok(f: float, clear_mm: float = 3.0) -> bool:
        """Square enough, and no other structure near the jaws (it would be the one caught)."""
        p = ca.point_at(f)
        u = (trocar_mm - p) / np.linalg.norm(trocar_mm - p)
        jaws = p + np.linspace(-JAW_MID_MM, JAW_MID_MM + 2.0, 9)[:, None] * u
        return oblique(f) <= max_oblique_deg and all(
            float(point_polyline_distance_mm(jaws, t.points_mm).min()) > t.radius_mm + clear_mm
            for t in others
        )

    spots = [float(f) for f in np.arange(0.35, 0.92, 0.01)]
    cands = [f for f in spots if ok(f)]
    if not cands or (max(cands) - min(cands)) * n < CLIP_MIN_SPACING_MM:
        # A short artery whose square stretch runs up beside the hepatic duct or the right
        # hepatic artery: the jaws may come closer to them (still clear) rather than stack both
        # clips on one spot.
        cands = [f for f in spots if ok(f, CLIP_CLOSE_CLEAR_MM)] or cands
    if not cands:  # nowhere square enough: the squarest spot the jaws can reach
        cands = [min((float(f) for f in np.arange(0.35, 0.92, 0.01)), key=oblique)]
    p1 = 0.55 if ok(0.55) else min(cands, key=lambda f: abs(f - 0.55))
    far = [f for f in cands if abs(f - p1) * n >= 3.0]
    if not far:
        # The square stretch is short: the squarest pair that fits on it, the clips side by
        # side (their own width and as much again between them) if 3 mm apart do not fit.
        pairs = [(a, b) for a in cands for b in cands if b > a]
        for gap_mm in (3.0, CLIP_MIN_SPACING_MM):
            fit = [(a, b) for a, b in pairs if (b - a) * n >= gap_mm - 1e-6]
            if fit:
                p1, p2 = min(fit, key=lambda ab: max(oblique(ab[0]), oblique(ab[1])))
                break
        else:
            p2 = min(cands, key=lambda f: -abs(f - p1))
    else:
        p2 = (
            0.72
            if ok(0.72) and abs(0.72 - p1) * n >= 3.0
            else min(far, key=lambda f: abs(f - 0.72))
        )
    spec = 0.2 if oblique(0.2) <= max_oblique_deg else min(np.arange(0.12, 0.3, 0.01), key=oblique)
    return float(p1), float(p2), float(spec), float((spec + min(p1, p2)) / 2)


def _coagulate_branches(pl: _Planner, hand: str, anatomy: Anatomy) -> None:
    """Seal and divide every small branch entering the gallbladder with the hook (dwell)."""
    for s in anatomy.structures:
        if s.coagulable and s.enters_gallbladder:
            p = s.point_at(0.5)
            pl.set(hand, tool="hook", jaw=False, energy=False)
            pl.move(hand, p + 8.0 * TOWARD_CAMERA, speed_mm_s=60.0)
            pl.move(hand, p, speed_mm_s=30.0)
            pl.hold(hand, HOOK_SETTLE_S)
            pl.set(hand, energy=True)
            pl.hold(hand, COAG_DWELL_S)
            pl.set(hand, energy=False)
            pl.move(hand, p + 8.0 * TOWARD_CAMERA, speed_mm_s=40.0)


def _to_cvs(pl: _Planner, anatomy: Anatomy, left: str, right: str, dissect: bool = True) -> Anatomy:
    """Traction, the dissection to the critical view and the time-out (``dissect=False``: the
    time-out only, for a scene already dissected). Returns the anatomy as the traction holds it
    (where the trainee sees the duct, the artery and the fat, and aims)."""
    anatomy = _grasp_infundibulum(pl, anatomy, left)
    # The assistant takes the fundus and holds it cephalad over the liver, lifting the liver's
    # edge off the hilum (the neck is already held, so the plan's anatomy stays where it is).
    pl.set(right, command="assistant")
    pl.hold(right, 1.2)
    if dissect:
        pl.set(right, tool="hook", jaw=False, energy=False)
        _hook_points(
            pl,
            right,
            strand_targets_mm(anatomy),
            dwell_s=np.minimum(HOOK_DWELL_MAX_S, 2.5 * anatomy.strands.toughness_s + 0.1),
        )
        lower = np.flatnonzero(anatomy.attachment_lower_third)
        _hook_points(pl, right, attachment_targets_mm(anatomy, lower), standoff_mm=8.0)
        _coagulate_branches(pl, right, anatomy)
    # Out of the photographs: the hook withdraws up its shaft before the time-out.
    trocar = pl.box.patient.to_patient(pl.box.instrument(right).port_mm)
    pl.move(right, pl.pos(right) + 15.0 * TOWARD_CAMERA)
    pl.move(right, pl.pos(right) + 0.45 * (trocar - pl.pos(right)))
    pl.hold(right, 0.3)
    pl.sync()
    pl.set(right, command="cvs_timeout")
    return anatomy


def expert_script(anatomy: Anatomy, box: Box) -> Script:
    left, right = _hands(box)
    pl = _Planner("expert", box, _start(anatomy, box))
    anatomy = _to_cvs(pl, anatomy, left, right)
    cd, ca = anatomy.structure("cystic_duct"), anatomy.structure("cystic_artery")
    d1, d2, d_spec, d_cut = duct_clip_fractions(anatomy)
    a1, a2, a_spec, a_cut = artery_clip_fractions(
        anatomy, box.patient.to_patient(box.instrument(right).port_mm)
    )
    _clip_points(
        pl,
        right,
        [
            cd.point_at(d1),
            cd.point_at(d2),
            cd.point_at(d_spec),
            ca.point_at(a1),
            ca.point_at(a2),
            ca.point_at(a_spec),
        ],
        "clipper",
    )
    _clip_points(pl, right, [cd.point_at(d_cut), ca.point_at(a_cut)], "scissors")
    pl.set(right, tool="hook", jaw=False, energy=False)
    upper = np.flatnonzero(~anatomy.attachment_lower_third)
    _hook_points(pl, right, attachment_targets_mm(anatomy, upper), standoff_mm=8.0)
    pl.move(right, pl.pos(right) + 20.0 * TOWARD_CAMERA)
    pl.hold(right, 0.5)
    return pl.build()


def careless_script(anatomy: Anatomy, box: Box) -> Script:
    left, right = _hands(box)
    pl = _Planner("careless", box, _start(anatomy, box))
    anatomy = _grasp_infundibulum(pl, anatomy, left)
    pl.set(right, tool="hook", jaw=False, energy=False)
    mids = strand_targets_mm(anatomy)
    _hook_points(pl, right, mids[: max(3, len(mids) // 5)])
    cd = anatomy.structure("cystic_duct")
    _clip_points(pl, right, [cd.point_at(0.6), cd.point_at(0.75)], "clipper")
    _clip_points(pl, right, [cd.point_at(0.4)], "scissors")
    pl.hold(right, 0.5)
    return pl.build()


def cbd_cut_script(anatomy: Anatomy, box: Box) -> Script:
    _, right = _hands(box)
    pl = _Planner("cbd_cut", box, _start(anatomy, box))
    cbd = anatomy.structure("common_bile_duct")
    _clip_points(pl, right, [cbd.point_at(0.5)], "scissors")
    pl.hold(right, 0.3)
    return pl.build()


# Faulty procedures: name -> (variant it is played on, the one error it must raise).
FAULT_SCRIPTS: dict[str, tuple[str, str]] = {
    "cbd_clip": ("low_parallel", "bile_duct_injury"),
    "artery_cut_unclipped": ("normal", "bleeding"),
    "perforation": ("normal", "gallbladder_perforation"),
    "clip_at_junction": ("normal", "clip_at_junction"),
    "premature_cvs": ("normal", "premature_cvs"),
    "energy_no_contact": ("normal", "energy_no_contact"),
}


def fault_script(name: str, anatomy: Anatomy, box: Box, dissect: bool = True) -> Script:
    """A procedure that plays by the rules except for one fault (see ``FAULT_SCRIPTS``).

    The ones that need the critical view first (``cbd_clip``, ``artery_cut_unclipped``,
    ``clip_at_junction``) dissect like the expert and declare the time-out; ``dissect=False``
    leaves the dissection out, for a scene already dissected.
    """
    left, right = _hands(box)
    pl = _Planner(name, box, _start(anatomy, box))
    if name == "cbd_clip":
        # In the low, parallel variant the bile duct beside the cystic duct is taken for it.
        anatomy = _to_cvs(pl, anatomy, left, right, dissect)
        cbd = anatomy.structure("common_bile_duct")
        _clip_points(pl, right, [cbd.point_at(0.3)], "clipper")
    elif name == "artery_cut_unclipped":
        anatomy = _to_cvs(pl, anatomy, left, right, dissect)
        _clip_points(pl, right, [anatomy.structure("cystic_artery").point_at(0.4)], "scissors")
    elif name == "clip_at_junction":
        anatomy = _to_cvs(pl, anatomy, left, right, dissect)
        cd = anatomy.structure("cystic_duct")
        n = float(cd.arc_lengths_mm()[-1])
        _clip_points(pl, right, [cd.point_at((n - 2.0) / n)], "clipper")
    elif name == "perforation":
        # The energised hook held against the gallbladder body: it burns through the wall.
        _grasp_infundibulum(pl, anatomy, left)
        shape = anatomy.gallbladder.shape
        # The body where it lies on its bed (the assistant lifts the fundus, traction the neck).
        on = shape.point(np.array([0.3]), np.array([np.pi / 2]), 1.0)[0]
        inward = shape.point(np.array([0.3]), np.array([np.pi / 2]), 0.0)[0] - on
        inward /= np.linalg.norm(inward)
        pl.set(right, tool="hook", jaw=False, energy=False)
        pl.move(right, on - 10.0 * inward)
        pl.move(right, on + 3.0 * inward, speed_mm_s=20.0)
        pl.set(right, energy=True)
        pl.hold(right, 1.2)
        pl.set(right, energy=False)
        pl.move(right, on - 15.0 * inward)
    elif name == "premature_cvs":
        anatomy = _grasp_infundibulum(pl, anatomy, left)
        pl.set(right, tool="hook", jaw=False, energy=False)
        _hook_points(pl, right, strand_targets_mm(anatomy)[:4])
        pl.sync()
        pl.set(right, command="cvs_timeout")
    elif name == "energy_no_contact":
        # In view, in front of the triangle, touching nothing.
        pl.set(right, tool="hook", jaw=False, energy=False)
        pl.move(right, anatomy.view_target_mm + 25.0 * TOWARD_CAMERA)
        pl.set(right, energy=True)
        pl.hold(right, 2.0)
        pl.set(right, energy=False)
    else:
        raise ConfigError(f"fault script {name!r}; expected one of {list(FAULT_SCRIPTS)}")
    pl.hold(right, 0.5)
    return pl.build()


def build_script(name: str, anatomy: Anatomy, box: Box) -> Script:
    if name == "expert":
        return expert_script(anatomy, box)
    if name == "careless":
        return careless_script(anatomy, box)
    if name == "cbd_cut":
        return cbd_cut_script(anatomy, box)
    if name in FAULT_SCRIPTS:
        return fault_script(name, anatomy, box)
    raise ConfigError(f"script {name!r}; expected one of {list(SCRIPTS)}")


class ScriptPlayer:
    """Feeds a script into a simulator frame by frame (in-process)."""

    def __init__(self, script: Script, poses: bool = True) -> None:
        self.script = script
        self.poses = poses  # False: inputs only (poses come from tracking)
        self._next = 0

    def apply(self, sim: object, t_s: float) -> None:
        """Apply every input due by ``t_s`` and the poses at ``t_s`` to ``sim`` (a ``Simulator``)."""
        ins = self.script.inputs
        while self._next < len(ins) and ins[self._next].t_s <= t_s + 1e-9:
            e = ins[self._next]
            sim.set_input(e.inst, e.tool, e.jaw_closed, e.energy)  # type: ignore[attr-defined]
            if e.command:
                sim.command(e.inst, e.command, e.camera_delta)  # type: ignore[attr-defined]
            self._next += 1
        if not self.poses:
            return
        for inst in self.script.times_s:
            sim.set_pose(inst, self.script.pose_at(inst, t_s))  # type: ignore[attr-defined]

    @property
    def done(self) -> bool:
        return self._next >= len(self.script.inputs)


def run_script(
    sim: object, script: Script, extra_s: float = 0.5, on_frame: object = None
) -> list[object]:
    """Play ``script`` into ``sim`` until it ends (+ ``extra_s``); returns every event."""
    player = ScriptPlayer(script)
    events: list[object] = []
    frame_s = sim.config.steps_per_frame * sim.config.dt_s  # type: ignore[attr-defined]
    t0 = sim.t_s  # type: ignore[attr-defined]
    while sim.t_s - t0 < script.duration_s + extra_s:  # type: ignore[attr-defined]
        player.apply(sim, sim.t_s - t0 + frame_s)  # type: ignore[attr-defined]
        events += sim.frame()  # type: ignore[attr-defined]
        if callable(on_frame):
            on_frame(sim)
    return events


def script_messages(
    script: Script, box: Box, rate_hz: float = 30.0
) -> Iterator[tuple[float, str, wire.Message]]:
    """(t_s, key, message) of the script as the filter (``Pose``) and input node (``Input``) send them."""
    period = 1.0 / rate_hz
    ins = list(script.inputs)
    k = 0
    prev: dict[str, np.ndarray] = {}
    n = int(np.ceil(script.duration_s / period)) + 1
    for i in range(n):
        t = i * period
        while k < len(ins) and ins[k].t_s <= t + 1e-9:
            e = ins[k]
            yield (
                t,
                wire.key_input(box.id, e.inst),
                wire.Input(
                    box.id,
                    e.inst,
                    int(t * 1e9),
                    k,
                    e.tool,
                    e.jaw_closed,
                    e.energy,
                    e.command,
                    e.camera_delta,
                ),
            )
            k += 1
        for inst in script.times_s:
            p = script.pose_at(inst, t)
            v = (p - prev[inst]) / period if inst in prev else np.zeros(3)
            prev[inst] = p
            port = box.instrument(inst).port_mm
            shaft = p - port
            shaft = shaft / max(float(np.linalg.norm(shaft)), 1e-9)
            yield (
                t,
                wire.key_pose(box.id, inst),
                wire.Pose(box.id, inst, int(t * 1e9), i, p, v, np.eye(3) * 0.25, shaft, "tracking"),
            )
