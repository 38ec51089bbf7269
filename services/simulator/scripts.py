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
from services.simulator.anatomy import Anatomy, point_polyline_distance_mm

SCRIPTS = ("expert", "careless", "cbd_cut")
# Pauses before a jaw closes or the energy goes on, so tracked (filtered, lagging) tips arrive.
SETTLE_S = 0.3
HOOK_SETTLE_S = 0.1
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
                ScriptInput(e.t_s * factor, e.inst, e.tool, e.jaw_closed, e.energy, e.command)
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
    ) -> None:
        st = self.state[inst]
        if tool is not None:
            st[0] = tool
        if jaw is not None:
            st[1] = jaw
        if energy is not None:
            st[2] = energy
        self.inputs.append(
            ScriptInput(self.t[inst], inst, str(st[0]), bool(st[1]), bool(st[2]), command)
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


def _grasp_fundus(pl: _Planner, anatomy: Anatomy, hand: str) -> None:
    shape = anatomy.gallbladder.shape
    grip = shape.point(np.array([0.86]), np.array([np.pi]), 1.05)[0]
    pl.set(hand, tool="grasper", jaw=False)
    pl.move(hand, grip + 10.0 * TOWARD_CAMERA)
    pl.move(hand, grip, speed_mm_s=30.0)
    pl.hold(hand, SETTLE_S)
    pl.set(hand, jaw=True)
    pl.hold(hand, 0.2)
    pl.move(hand, grip + np.array([2.0, 0.0, 2.5]), speed_mm_s=8.0)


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


def _hook_points(pl: _Planner, hand: str, points: np.ndarray, standoff_mm: float = 6.0) -> None:
    for k in _order(points, pl.pos(hand)):
        p = points[k]
        pl.move(hand, p + standoff_mm * TOWARD_CAMERA, speed_mm_s=80.0)
        pl.move(hand, p, speed_mm_s=40.0, min_s=0.1)
        pl.hold(hand, HOOK_SETTLE_S)
        pl.set(hand, energy=True)
        pl.hold(hand, 0.07)
        pl.set(hand, energy=False)
        pl.move(hand, p + standoff_mm * TOWARD_CAMERA, speed_mm_s=60.0, min_s=0.08)


def clearance_mm(anatomy: Anatomy, p_mm: np.ndarray) -> np.ndarray:
    """Distance (N,) from points (N, 3) to the surface of the nearest tubular structure."""
    p = np.atleast_2d(p_mm)
    return np.min(  # type: ignore[no-any-return]
        [point_polyline_distance_mm(p, s.points_mm) - s.radius_mm for s in anatomy.structures],
        axis=0,
    )


def strand_targets_mm(anatomy: Anatomy) -> np.ndarray:
    """Where the hook touches each strand: the point along it farthest from structures and liver."""
    st = anatomy.strands
    u = np.linspace(0.1, 0.9, 17)
    out = []
    for a, b in zip(st.p0_mm, st.p1_mm, strict=True):
        pts = a + u[:, None] * (b - a)
        score = np.minimum(clearance_mm(anatomy, pts), -anatomy.liver.depth_inside_mm(pts))
        out.append(pts[int(np.argmax(score))])
    return np.asarray(out)


def attachment_targets_mm(anatomy: Anatomy, which: np.ndarray) -> np.ndarray:
    """Where the hook touches attachments ``which`` (indices into ``anatomy.attachments``)."""
    gb = anatomy.gallbladder
    nodes = gb.mesh.nodes_mm[anatomy.attachments[which]]
    d = nodes - gb.shape.neck_mm
    radial = d - np.outer(d @ gb.shape.axis, gb.shape.axis)
    normal = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    out = []
    for n, nrm in zip(nodes, normal, strict=True):
        cands = [n + off * nrm for off in (2.0, 1.5, 1.0, 0.5, 0.0, -0.5, -1.0)]
        cands += [n + off * TOWARD_CAMERA - 1.0 * nrm for off in (1.0, 2.0, 3.0)]
        cands += [n + off * gb.shape.axis for off in (-2.5, 2.5)]
        c = np.asarray(cands)
        ok = (anatomy.liver.depth_inside_mm(c) < 1.0) & (gb.shape.depth_inside_mm(c) < 1.5)
        clear = clearance_mm(anatomy, c)
        # The first acceptable candidate well clear of every structure, else the clearest one.
        good = np.flatnonzero(ok & (clear > 2.0))
        out.append(c[good[0]] if good.size else c[int(np.argmax(np.where(ok, clear, -np.inf)))])
    return np.asarray(out)


def _clip_points(pl: _Planner, hand: str, points: list[np.ndarray], tool: str) -> None:
    pl.set(hand, tool=tool, jaw=False, energy=False)
    for p in points:
        pl.move(hand, p + 8.0 * TOWARD_CAMERA, speed_mm_s=60.0)
        pl.move(hand, p, speed_mm_s=30.0)
        pl.hold(hand, SETTLE_S)
        pl.set(hand, jaw=True)
        pl.hold(hand, 0.1)
        pl.set(hand, jaw=False)
        pl.move(hand, p + 8.0 * TOWARD_CAMERA, speed_mm_s=40.0)


def expert_script(anatomy: Anatomy, box: Box) -> Script:
    left, right = _hands(box)
    pl = _Planner("expert", box, _start(anatomy, box))
    _grasp_fundus(pl, anatomy, left)
    pl.set(right, tool="hook", jaw=False, energy=False)
    _hook_points(pl, right, strand_targets_mm(anatomy))
    lower = np.flatnonzero(anatomy.attachment_lower_third)
    _hook_points(pl, right, attachment_targets_mm(anatomy, lower), standoff_mm=8.0)
    pl.move(right, pl.pos(right) + 15.0 * TOWARD_CAMERA)
    pl.hold(right, 0.3)
    pl.sync()
    pl.set(right, command="cvs_timeout")
    cd, ca = anatomy.structure("cystic_duct"), anatomy.structure("cystic_artery")
    _clip_points(
        pl,
        right,
        [
            cd.point_at(0.62),
            cd.point_at(0.78),
            cd.point_at(0.22),
            ca.point_at(0.55),
            ca.point_at(0.72),
            ca.point_at(0.2),
        ],
        "clipper",
    )
    _clip_points(pl, right, [cd.point_at(0.4), ca.point_at(0.37)], "scissors")
    pl.set(right, tool="hook", jaw=False, energy=False)
    upper = np.flatnonzero(~anatomy.attachment_lower_third)
    _hook_points(pl, right, attachment_targets_mm(anatomy, upper), standoff_mm=8.0)
    pl.move(right, pl.pos(right) + 20.0 * TOWARD_CAMERA)
    pl.hold(right, 0.5)
    return pl.build()


def careless_script(anatomy: Anatomy, box: Box) -> Script:
    left, right = _hands(box)
    pl = _Planner("careless", box, _start(anatomy, box))
    _grasp_fundus(pl, anatomy, left)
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


def build_script(name: str, anatomy: Anatomy, box: Box) -> Script:
    if name == "expert":
        return expert_script(anatomy, box)
    if name == "careless":
        return careless_script(anatomy, box)
    if name == "cbd_cut":
        return cbd_cut_script(anatomy, box)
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
                sim.command(e.inst, e.command)  # type: ignore[attr-defined]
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
                    box.id, e.inst, int(t * 1e9), k, e.tool, e.jaw_closed, e.energy, e.command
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
