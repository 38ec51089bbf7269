"""The simulator core: physics + the dissection layer + the task model, advanced frame by frame.

No zenoh here (the node wraps it). Poses arrive in the box frame and are mapped to the patient
frame by the box file's ``PatientMapping``; each instrument's port maps the same way to a virtual
trocar, and the shaft runs from the trocar through the tip. A frame is ``steps_per_frame`` physics
steps (6 at 240 Hz = 40 frames/s, above the 30 Hz of the cameras): tool poses are applied before the first step of a frame, so a
pose that arrives is drawn at the latest one frame later.

The dissection layer is ours (pybullet has no cutting): per frame the energised hook's swept tip
divides strands and releases cystic-plate anchors it touches and burns whatever else it touches;
the clip applier places a clip on the nearest structure when its jaw closes; scissors divide the
nearest structure (or strands) when they close; the grasper anchors the nodes near its jaw and
tears the gallbladder (perforation) when the tissue around them stretches too far.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from portcas.box import Box
from portcas.errors import ConfigError
from services.simulator.anatomy import (
    Anatomy,
    build_anatomy,
    point_polyline_distance_mm,
    segment_segment_distance_mm,
)
from services.simulator.metrics import motion_metrics
from services.simulator.physics import Materials, Physics, SimulationError
from services.simulator.render import Effects, Frame, Renderer
from services.simulator.scope import Assistant, Laparoscope
from services.simulator.task_model import Event, StructureInfo, TaskModel, scene_facts

if TYPE_CHECKING:
    from services.simulator.visual_cvs import VisualCVS

TOOLS = ("grasper", "hook", "clipper", "scissors")
MODES = ("training", "assessment")


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings (units in the names)."""

    scenario: str = "normal"
    seed: int = 0
    gui: bool = False
    dt_s: float = 1.0 / 240.0
    steps_per_frame: int = 6
    settle_s: float = 0.5
    grasp_radius_mm: float = 8.0
    hook_reach_mm: float = 1.5  # beyond a strand's radius
    attachment_reach_mm: float = 4.0
    burn_margin_mm: float = 0.8  # beyond a structure's radius
    liver_burn_depth_mm: float = 3.0
    gallbladder_burn_depth_mm: float = 2.5
    clip_reach_mm: float = 3.5  # beyond a structure's radius
    perforation_stretch: float = 0.35  # mean strain of the edges at the grasped nodes that tears
    mode: str = "training"  # training: live criteria and hints; assessment: nothing that tells
    materials: Materials = field(default_factory=Materials)

    def __post_init__(self) -> None:
        if self.steps_per_frame < 1:
            raise ConfigError(f"steps_per_frame = {self.steps_per_frame}; expected >= 1")
        if self.settle_s < 0:
            raise ConfigError(f"settle_s = {self.settle_s}; expected >= 0")
        if self.mode not in MODES:
            raise ConfigError(f"mode {self.mode!r}; expected one of {MODES}")


@dataclass
class ToolInput:
    tool: str = "grasper"
    jaw_closed: bool = False
    energy: bool = False


@dataclass
class Hand:
    """One instrument's live state."""

    name: str
    trocar_mm: np.ndarray
    tip_mm: np.ndarray
    prev_tip_mm: np.ndarray
    inp: ToolInput = field(default_factory=ToolInput)
    seen_pose: bool = False
    grasped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    touching: set[str] = field(default_factory=set)
    path_t_s: list[float] = field(default_factory=list)
    path_mm: list[np.ndarray] = field(default_factory=list)
    max_stretch: float = 0.0
    path_length_mm: float = 0.0


class Simulator:
    """One cholecystectomy: ``set_pose`` / ``set_input`` / ``command``, then ``frame()``."""

    def __init__(
        self, box: Box, config: SimConfig | None = None, anatomy: Anatomy | None = None
    ) -> None:
        self.box = box
        self.config = config or SimConfig()
        cfg = self.config
        self.anatomy = anatomy or build_anatomy(cfg.scenario, cfg.seed)
        self.physics = Physics(self.anatomy, box.instrument_names, cfg.materials, cfg.gui, cfg.dt_s)
        a = self.anatomy
        self.structures = tuple(
            StructureInfo(s.name, s.kind, s.enters_gallbladder, s.critical, s.label)
            for s in a.structures
        )
        self.task = TaskModel(self.structures)
        self.strands_divided = np.zeros(len(a.strands), dtype=bool)
        self.attachments_released = np.zeros(len(a.attachments), dtype=bool)
        self.rest_nodes_mm = a.gallbladder.mesh.nodes_mm.copy()
        self.edges = a.gallbladder.mesh.edges()
        self.rest_edge_mm = np.linalg.norm(
            self.rest_nodes_mm[self.edges[:, 0]] - self.rest_nodes_mm[self.edges[:, 1]], axis=1
        )
        self.camera = Laparoscope.standard_view(a)
        self._renderer: Renderer | None = None
        self.effects = Effects()  # smoke and blood, drawn by the renderer
        self.cvs_doublets: list[tuple[float, VisualCVS]] = []  # each time-out's photographs
        self._out_of_view: set[str] = set()
        self.assistant = Assistant()
        self._assist: tuple[int, list[int], np.ndarray, float] = (-1, [], np.zeros(3), 0.0)
        self.hands: dict[str, Hand] = {}
        for inst in box.instruments:
            trocar = box.patient.to_patient(inst.port_mm)
            # Until a pose arrives the tool rests outside the patient, on the trocar line.
            rest = trocar + 0.35 * (a.view_target_mm - trocar)
            self.hands[inst.name] = Hand(inst.name, trocar, rest.copy(), rest.copy())
        self.t_s = 0.0
        self.n_frames = 0
        self.frame_t_s: list[float] = []
        self.nodes_mm = self.physics.node_positions_mm()
        if cfg.settle_s > 0:
            self.physics.step(round(cfg.settle_s / cfg.dt_s))
        for h in self.hands.values():
            self.physics.set_tool(h.name, h.inp.tool, h.tip_mm, h.trocar_mm)
        self.nodes_mm = self.physics.node_positions_mm()
        self.initial_nodes_mm = self.nodes_mm.copy()
        self.task.update(0.0, self.facts())
        self.pending: list[Event] = list(self.task.events)

    # ---------------------------------------------------------------- inputs
    def _hand(self, inst: str) -> Hand:
        h = self.hands.get(inst)
        if h is None:
            raise ConfigError(f"no instrument {inst!r}; the box has {sorted(self.hands)}")
        return h

    def set_pose(self, inst: str, p_box_mm: np.ndarray) -> None:
        """New tip position (box frame, mm) for ``inst``; applied at the next frame."""
        h = self._hand(inst)
        h.tip_mm = np.asarray(
            self.box.patient.to_patient(np.asarray(p_box_mm, dtype=np.float64)), dtype=np.float64
        )
        if not h.seen_pose:
            h.prev_tip_mm = h.tip_mm.copy()
            h.seen_pose = True

    def set_input(self, inst: str, tool: str, jaw_closed: bool, energy: bool) -> None:
        """Tool choice, jaw and energy for ``inst`` (edges act at the next frame)."""
        if tool not in TOOLS:
            raise ConfigError(f"tool {tool!r}; expected one of {TOOLS}")
        h = self._hand(inst)
        old = h.inp
        if tool != old.tool and h.grasped.size:
            self._release(h)
        new = ToolInput(tool, bool(jaw_closed), bool(energy))
        closing = new.jaw_closed and not (old.jaw_closed and old.tool == new.tool)
        opening = old.jaw_closed and not new.jaw_closed
        h.inp = new
        if opening and h.grasped.size:
            self._release(h)
        if closing:
            self._close_jaw(h)

    def command(
        self, inst: str, command: str, camera_delta: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> None:
        if command == "cvs_timeout":
            self.pending += self.cvs_timeout(inst)
        elif command == "camera":
            self.camera.move(*camera_delta)
            self.physics.show_camera(self.camera)
        elif command == "scope_roll":
            self.camera.move(roll_deg=float(camera_delta[0]))
        elif command == "assistant":
            self.assist(not self.assistant.holding)
        elif command in ("", "reset", "quit"):  # reset is the node's job (it rebuilds the scene)
            return
        else:
            raise ConfigError(
                f"command {command!r}; expected cvs_timeout, camera, scope_roll, assistant, "
                "reset or quit"
            )

    def assist(self, hold: bool) -> None:
        """The assistant grasps the fundus and holds it cephalad over the liver (or lets go)."""
        c = self.physics.c
        if hold and not self.assistant.holding:
            gb = self.anatomy.gallbladder
            nodes = np.intersect1d(np.flatnonzero(gb.t_axial > 0.86), gb.surface_nodes)
            centre = self.nodes_mm[nodes].mean(axis=0)
            body = int(c.createMultiBody(baseMass=0, basePosition=(centre * 1e-3).tolist()))
            anchors = [
                int(c.createSoftBodyAnchor(self.physics.gb, int(i), body, -1)) for i in nodes
            ]
            self._assist = (body, anchors, centre, self.t_s)
            self.assistant.holding = True
            self.pending += self.task.note(self.t_s, "assistant", "assistant holds the fundus")
        elif not hold and self.assistant.holding:
            body, anchors, _, _ = self._assist
            for a in anchors:
                c.removeConstraint(a)
            c.removeBody(body)
            self.assistant.holding = False
            self.pending += self.task.note(self.t_s, "assistant", "assistant lets go")

    def _assist_step(self) -> None:
        if not self.assistant.holding:
            return
        body, _, start, t0 = self._assist
        u = min(1.0, (self.t_s - t0) / 1.0)  # lifted over one second
        p = start + u * np.asarray(self.assistant.lift_mm)
        self.physics.c.resetBasePositionAndOrientation(body, (p * 1e-3).tolist(), [0, 0, 0, 1])

    def cvs_timeout(self, inst: str = "") -> list[Event]:
        """The CVS time-out, judged by sight: the doublet is rendered and each criterion read
        from its segmentation images (``visual_cvs``); those verdicts decide the time-out."""
        from services.simulator.visual_cvs import judge

        seen = judge(self)
        self.cvs_doublets.append((self.t_s, seen))
        scene = dict(self.task.criteria)
        self.task.criteria = dict(seen.criteria)
        try:
            events = self.task.cvs_timeout(self.t_s, inst)
        finally:
            self.task.criteria = scene
        if self.config.mode == "training" and not self.task.cvs_confirmed:
            a, p = seen.anterior, seen.posterior
            hint = (
                f"the photographs show: fat {100 * max(a.window_fat, p.window_fat):.0f} % of the "
                f"window, {len(seen.seen_entering)} structure(s) seen entering the gallbladder"
            )
            events += self.task.note(self.t_s, "hint", hint, inst)
        return events

    # ---------------------------------------------------------------- jaw actions
    def _close_jaw(self, h: Hand) -> None:
        tool = h.inp.tool
        if tool == "grasper":
            d = np.linalg.norm(self.nodes_mm - h.tip_mm, axis=1)
            nodes = np.flatnonzero(d < self.config.grasp_radius_mm)
            if nodes.size:
                h.grasped = nodes
                h.max_stretch = 0.0
                self.physics.grasp(h.name, nodes)
                self.pending += self.task.note(
                    self.t_s, "grasp", f"grasped {nodes.size} nodes", h.name
                )
        elif tool in ("clipper", "scissors"):
            hit = self._nearest_structure(h.tip_mm)
            if hit is not None:
                idx, s_frac = hit
                s = self.anatomy.structures[idx]
                if tool == "clipper":
                    self.physics.add_clip(s.point_at(s_frac), s.tangent_at(s_frac), s.radius_mm)
                    self.pending += self.task.clip(self.t_s, s.name, s_frac, h.name)
                else:
                    self.pending += self.task.cut(self.t_s, s.name, s_frac, h.name)
                    self.physics.cut_structure(idx, self.task.records[s.name].cuts_s)
                    if (
                        s.kind == "artery"
                        and self.task.errors
                        and self.task.errors[-1].name in ("bleeding", "vascular_injury")
                    ):
                        self.physics.mark(s.point_at(min(1.0, s_frac + 0.04)), "blood", 2.5)
                        self.effects.bleed_at(s.point_at(min(1.0, s_frac + 0.04)), self.t_s)
            elif tool == "scissors":
                self._divide_strands(h.tip_mm, h.tip_mm, h.name)

    def _release(self, h: Hand) -> None:
        self.physics.release(h.name)
        h.grasped = np.zeros(0, dtype=np.int64)

    def _nearest_structure(self, tip_mm: np.ndarray) -> tuple[int, float] | None:
        best: tuple[float, int] | None = None
        for i, s in enumerate(self.anatomy.structures):
            d = float(point_polyline_distance_mm(tip_mm[None], s.points_mm)[0])
            if d <= s.radius_mm + self.config.clip_reach_mm and (best is None or d < best[0]):
                best = (d, i)
        if best is None:
            return None
        s = self.anatomy.structures[best[1]]
        k = int(np.argmin(np.linalg.norm(s.points_mm - tip_mm, axis=1)))
        arc = s.arc_lengths_mm()
        # Refine along the two neighbouring segments.
        cands = np.linspace(arc[max(k - 1, 0)], arc[min(k + 1, len(arc) - 1)], 21) / arc[-1]
        pts = np.array([s.point_at(c) for c in cands])
        return best[1], float(cands[int(np.argmin(np.linalg.norm(pts - tip_mm, axis=1)))])

    def _divide_strands(self, a_mm: np.ndarray, b_mm: np.ndarray, inst: str) -> int:
        st = self.anatomy.strands
        d = segment_segment_distance_mm(a_mm[None], b_mm[None], st.p0_mm, st.p1_mm)
        hit = np.flatnonzero((d < st.radius_mm + self.config.hook_reach_mm) & ~self.strands_divided)
        for i in hit:
            self.strands_divided[i] = True
            self.physics.remove_strand(int(i))
        return int(hit.size)

    # ---------------------------------------------------------------- per frame
    def _energy(self, h: Hand) -> None:
        cfg = self.config
        a, b = h.prev_tip_mm, h.tip_mm
        n_div = self._divide_strands(a, b, h.name)
        att_pos = self.nodes_mm[self.anatomy.attachments]
        ab = b - a
        tt = np.clip(((att_pos - a) @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
        d_att = np.linalg.norm(att_pos - (a + tt[:, None] * ab), axis=1)
        rel = np.flatnonzero((d_att < cfg.attachment_reach_mm) & ~self.attachments_released)
        for k in rel:
            self.attachments_released[k] = True
            self.physics.release_attachment(int(k))
        touching: set[str] = set()
        for s in self.anatomy.structures:
            if (
                point_polyline_distance_mm(b[None], s.points_mm)[0]
                < s.radius_mm + cfg.burn_margin_mm
            ):
                touching.add(s.name)
        if self.anatomy.liver.depth_inside_mm(b[None])[0] > cfg.liver_burn_depth_mm:
            touching.add("liver")
        if (
            self.anatomy.gallbladder.shape.depth_inside_mm(b[None])[0]
            > cfg.gallbladder_burn_depth_mm
        ):
            touching.add("gallbladder")
        for target in sorted(touching - h.touching):
            self.pending += self.task.burn(self.t_s, target, h.name)
            self.physics.mark(b, "burn", 1.2)
        h.touching = touching
        if n_div or rel.size or touching:
            self.effects.energy_at(b, self.t_s)  # tissue in contact: smoke
        if n_div or rel.size:
            self.pending += self.task.update(self.t_s, self.facts())

    def in_view(self, p_mm: np.ndarray) -> bool:
        """Whether a patient-frame point is inside the laparoscope's round field."""
        px, z = self.camera.project(np.asarray(p_mm, float)[None], 960, 540)
        if not z[0] > 10.0:
            return False
        r = np.hypot(px[0, 0] - 480.0, px[0, 1] - 270.0)
        return bool(r < 0.56 * 540 and 0 <= px[0, 1] < 540)

    def _energy_in_view(self, h: Hand) -> None:
        """Energy with the hook out of the scope's view is an error (once per activation)."""
        if self.in_view(h.tip_mm):
            self._out_of_view.discard(h.name)
            return
        if h.name in self._out_of_view:
            return
        self._out_of_view.add(h.name)
        self.pending.append(
            self.task._emit(
                Event(
                    self.t_s,
                    "error",
                    "energy_out_of_view",
                    "major",
                    "energy applied with the hook out of the laparoscope's view",
                    h.name,
                )
            )
        )

    def _check_grasp(self, h: Hand) -> None:
        if not h.grasped.size:
            return
        e = self.edges
        mask = np.isin(e[:, 0], h.grasped) | np.isin(e[:, 1], h.grasped)
        cur = np.linalg.norm(self.nodes_mm[e[mask, 0]] - self.nodes_mm[e[mask, 1]], axis=1)
        stretch = float(np.mean(np.abs(cur / self.rest_edge_mm[mask] - 1.0))) if mask.any() else 0.0
        h.max_stretch = max(h.max_stretch, stretch)
        if stretch > self.config.perforation_stretch:
            self.pending += self.task.perforation(self.t_s, stretch, h.name)
            self._release(h)

    def frame(self) -> list[Event]:
        """Advance one frame: apply poses, step physics, run the task layer; return new events."""
        cfg = self.config
        for h in self.hands.values():
            self.physics.set_tool(h.name, h.inp.tool, h.tip_mm, h.trocar_mm, h.inp.jaw_closed)
            self.physics.tint_tool(h.name, h.inp.energy and h.inp.tool == "hook")
        self._assist_step()
        self.physics.step(cfg.steps_per_frame)
        self.t_s += cfg.steps_per_frame * cfg.dt_s
        self.n_frames += 1
        self.nodes_mm = self.physics.node_positions_mm()
        if not np.all(np.isfinite(self.nodes_mm)) or np.max(np.abs(self.nodes_mm)) > 1e4:
            raise SimulationError(
                "the gallbladder mesh diverged (non-finite or > 10 m nodes); lower the stiffness"
            )
        for h in self.hands.values():
            if h.inp.tool == "hook" and h.inp.energy:
                self._energy(h)
                self._energy_in_view(h)
            else:
                h.touching = set()
                self._out_of_view.discard(h.name)
            self._check_grasp(h)
            if h.seen_pose:
                if h.path_mm:
                    h.path_length_mm += float(np.linalg.norm(h.tip_mm - h.path_mm[-1]))
                h.path_t_s.append(self.t_s)
                h.path_mm.append(h.tip_mm.copy())
            h.prev_tip_mm = h.tip_mm.copy()
        if self.n_frames % 4 == 0:
            self.pending += self.task.update(self.t_s, self.facts())
        out, self.pending = self.pending, []
        return out

    # ---------------------------------------------------------------- views of the state
    def facts(self):  # type: ignore[no-untyped-def]
        a = self.anatomy
        return scene_facts(
            self.structures,
            a.strands.covers,
            self.strands_divided,
            a.attachment_lower_third,
            self.attachments_released,
        )

    def metrics(self) -> dict[str, dict[str, float]]:
        out = {}
        for name, h in self.hands.items():
            if h.path_mm:
                out[name] = motion_metrics(np.asarray(h.path_t_s), np.asarray(h.path_mm))
            else:
                out[name] = motion_metrics(np.zeros(0), np.zeros((0, 3)))
        return out

    def live_metrics(self) -> dict[str, float]:
        f = self.facts()
        out = {
            "triangle_cleared_fraction": f.triangle_cleared_fraction,
            "lower_third_attached_fraction": f.lower_third_attached_fraction,
            "attached_fraction": f.attached_fraction,
            "structures_seen_entering": float(len(f.seen_entering)),
        }
        for name, h in self.hands.items():
            out[f"{name}_path_mm"] = h.path_length_mm
        return out

    @property
    def renderer(self) -> Renderer:
        """The one laparoscope renderer (GUI screenshots, reports, tests, visual CVS)."""
        if self._renderer is None:
            self._renderer = Renderer(self.physics, effects=self.effects)
        return self._renderer

    def render_frame(
        self, width_px: int = 960, height_px: int = 540, segmentation: bool = False
    ) -> Frame:
        self.renderer.effects.advance(self.t_s)
        return self.renderer.render(self.camera, width_px, height_px, segmentation)

    def render(self, width_px: int = 960, height_px: int = 540) -> np.ndarray:
        """The laparoscope image (H, W, 3) uint8 RGB."""
        return self.render_frame(width_px, height_px).rgb

    def close(self) -> None:
        self.physics.close()
