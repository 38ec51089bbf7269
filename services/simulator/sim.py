"""The simulator core: physics + the dissection layer + the task model, advanced frame by frame.

No zenoh here (the node wraps it). Poses arrive in the box frame and are mapped to the patient
frame by the box file's ``PatientMapping``; each instrument's port maps the same way to a virtual
trocar, and the shaft runs from the trocar through the tip. A frame is ``steps_per_frame`` physics
steps (4 at 160 Hz = 40 frames/s, above the 30 Hz of the cameras): tool poses are applied before the first step of a frame, so a
pose that arrives is drawn at the latest one frame later.

The dissection layer is ours (pybullet has no cutting). Per frame: our contact pushes the
gallbladder's surface out of every tool's tip and shaft after each physics step (``contact``);
the duct, the artery and the fat follow the neck (``tissue``; ``self.now`` is the anatomy as it is
now). The energised hook divides fat strands and cystic-plate attachments in contact with it a bit
at a time (dwell), seals a small arterial branch, burns through the wall if held against it, makes
the liver bed bleed if it touches the liver (the wrong plane) and counts energy with nothing in
contact as an error. The clip applier closes a clip on the structure between its jaws and the
clip's quality is measured (angle, span, distance from the bile-duct junction); scissors divide it
(between clips, not through one). A cut artery without two patient-side clips bleeds, and the
bleeding grows until a clip or the hook stops it. The grasper anchors the nodes near its jaw and
tears the wall (perforation, bile spill) when pulled too far against an attached gallbladder.
"""

from __future__ import annotations

import gc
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
from services.simulator.contact import (
    TIP_RADIUS_MM,
    Capsules,
    SurfaceSamples,
    boundary_faces,
    ellipsoid_push_out,
    push_surface_out,
    tool_capsules,
)
from services.simulator.metrics import motion_metrics
from services.simulator.physics import Materials, Physics, SimulationError
from services.simulator.render import Effects, Frame, Renderer
from services.simulator.scope import Assistant, Laparoscope
from services.simulator.task_model import Event, StructureInfo, TaskModel, scene_facts
from services.simulator.tissue import build_skin, neck_displacement_mm

if TYPE_CHECKING:
    from services.simulator.visual_cvs import VisualCVS

TOOLS = ("grasper", "hook", "clipper", "scissors")
MODES = ("training", "assessment")


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings (units in the names)."""

    scenario: str = "normal"
    seed: int = 0
    # 160 Hz: every variant's expert completes as at 240 Hz (0 errors, tissue within 1.9 mm of
    # the tools) for two thirds of the FEM solves, whose cost (pybullet's conjugate-residual
    # iterations) is most of a frame whenever the gallbladder is handled (measured).
    dt_s: float = 1.0 / 160.0
    steps_per_frame: int = 4
    settle_s: float = 0.5
    grasp_radius_mm: float = 8.0
    hook_reach_mm: float = 1.5  # beyond a strand's radius
    attachment_reach_mm: float = 4.0
    burn_margin_mm: float = 0.8  # beyond a structure's radius
    liver_touch_mm: float = 0.3  # hook this close to the liver surface is in the wrong plane
    wall_burn_s: float = 0.6  # energised hook pressing the gallbladder wall this long burns through
    energy_in_air_s: float = 1.2  # an activation touching nothing this long is an error
    attachment_toughness_s: float = 0.12  # contact time that divides one cystic-plate attachment
    coag_s: float = 0.5  # hook dwell that seals a bleeding point or a small branch
    coag_reach_mm: float = 5.0
    clip_reach_mm: float = 3.5  # beyond a structure's radius
    mode: str = "training"  # training: live criteria and hints; assessment: nothing that tells
    perforation_pull_mm: float = 25.0  # traction on an attached gallbladder beyond this tears it
    contact: bool = True  # our tool-tissue contact (tips and shafts push the gallbladder)
    # Texture the scene and draw the renderer's throw-away images while the scene is built,
    # before the procedure's clock starts (the live simulator); else a few a frame, in play.
    prepare_render: bool = False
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
    grasp_origin_mm: np.ndarray | None = None
    path_length_mm: float = 0.0
    shown_tip_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))  # where the tool is drawn
    pushed_gb: bool = False  # this frame the tool pressed the gallbladder wall
    coag_s: dict[str, float] = field(default_factory=dict)  # hook dwell on a sealable branch
    wall_contact_s: float = 0.0  # energised hook pressing the wall, continuous
    burned_through: bool = False
    energy_air_s: float = 0.0  # energy on with nothing in contact, continuous
    warned_air: bool = False
    activation_contact: bool = False  # this activation has touched tissue

    def shaft_dir(self) -> np.ndarray:
        """Unit vector from the tip back along the shaft (towards the trocar)."""
        d = self.trocar_mm - self.shown_tip_mm
        return d / max(float(np.linalg.norm(d)), 1e-9)  # type: ignore[no-any-return]


JAW_LENGTH_MM = 9.0  # clip-applier / scissors jaws, tip to hinge
# How far the tissue can move within one frame (25 ms): the contact broad phase's margin.
CONTACT_SLACK_MM = 6.0
# Throw-away images once the textures are on (shader set-up), ending at the doublet's size; the
# first at WARM_AFTER_S, then one every WARM_EVERY_S, so no one-second window pays for two of them
# (measured 190, 140 and 40 ms of CPU) on top of the physics of a gallbladder being handled.
WARM_SIZES_PX = ((64, 36), (64, 36), (960, 540))
WARM_AFTER_S = 2.0
WARM_EVERY_S = 1.05
TEXTURED_PER_FRAME = 25  # bodies the renderer textures per frame until all are
CONTACT_SKIN_MM = 0.2  # pushed tissue rests this far outside a tool (``push_surface_out``)


@dataclass
class Bleed:
    """A bleeding source: grows (``rate``) until clipped or coagulated (``stopped_s``)."""

    structure: str  # "liver" for the bed
    s_frac: float
    p_mm: np.ndarray
    t0_s: float
    rate: float = 1.0
    stopped_s: float | None = None
    coag_s: float = 0.0


class Simulator:
    """One cholecystectomy: ``set_pose`` / ``set_input`` / ``command``, then ``frame()``."""

    def __init__(
        self, box: Box, config: SimConfig | None = None, anatomy: Anatomy | None = None
    ) -> None:
        self.box = box
        self.config = config or SimConfig()
        cfg = self.config
        self.anatomy = anatomy or build_anatomy(cfg.scenario, cfg.seed)
        # The anatomy as it is now: structures and fat carried by the neck (``tissue``).
        self.now = self.anatomy
        self.skin = build_skin(self.anatomy)
        self.d_neck_mm = np.zeros(3)
        self.physics = Physics(self.anatomy, box.instrument_names, cfg.materials, cfg.dt_s)
        a = self.anatomy
        self.structures = tuple(
            StructureInfo(s.name, s.kind, s.enters_gallbladder, s.critical, s.label, s.coagulable)
            for s in a.structures
        )
        self.task = TaskModel(self.structures)
        self.strands_divided = np.zeros(len(a.strands), dtype=bool)
        self.attachments_released = np.zeros(len(a.attachments), dtype=bool)
        self.strand_damage = np.zeros(len(a.strands))
        self.attachment_damage = np.zeros(len(a.attachments))
        self.bile_spill_mm: list[np.ndarray] = []
        self.bleeds: list[Bleed] = []
        self.rest_nodes_mm = a.gallbladder.mesh.nodes_mm.copy()
        self.edges = a.gallbladder.mesh.edges()
        faces = boundary_faces(a.gallbladder.mesh.tets)
        self.surface_samples = SurfaceSamples.of(faces)
        # A surface sample lies within this of one of its nodes (the longest edge, stretched).
        rest = a.gallbladder.mesh.nodes_mm
        self._contact_reach_mm = 1.5 * float(
            np.linalg.norm(rest[faces] - rest[np.roll(faces, 1, axis=1)], axis=2).max()
        )
        self.rest_edge_mm = np.linalg.norm(
            self.rest_nodes_mm[self.edges[:, 0]] - self.rest_nodes_mm[self.edges[:, 1]], axis=1
        )
        self.camera = Laparoscope.standard_view(a)
        self._renderer: Renderer | None = None
        self._render_ready = False
        self._warm_sizes_px = list(WARM_SIZES_PX)
        self._warm_at_s = WARM_AFTER_S
        # Each contact candidate's distance from every tool when last tested, less what the
        # tools and the tissue can have closed since (mm; this frame's candidates).
        self._contact_clear_mm = np.zeros(0)
        self._view_basis: tuple[tuple[float, ...], np.ndarray] | None = None
        self.effects = Effects()  # smoke and blood, drawn by the renderer
        self.cvs_doublets: list[tuple[float, VisualCVS]] = []  # each time-out's photographs
        self._out_of_view: set[str] = set()
        self.assistant = Assistant()
        self._assist: tuple[int, list[int], np.ndarray, float] = (-1, [], np.zeros(3), 0.0)
        self._assist_done = False  # the assistant's lift is complete
        self.hands: dict[str, Hand] = {}
        for inst in box.instruments:
            trocar = box.patient.to_patient(inst.port_mm)
            # Until a pose arrives the tool rests outside the patient, on the trocar line.
            rest = trocar + 0.35 * (a.view_target_mm - trocar)
            self.hands[inst.name] = Hand(
                inst.name, trocar, rest.copy(), rest.copy(), shown_tip_mm=rest.copy()
            )
        self.max_penetration_mm = 0.0  # deepest tissue node inside a tool shape after a step
        self.max_liver_penetration_mm = 0.0  # deepest a tool was asked to go into the liver
        self.n_edge_stops = 0  # tool steps the liver's hanging border stopped
        self.n_contact_steps = 0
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
        self._fundus = self._fundus_nodes()
        if cfg.prepare_render:
            self.prepare_renderer()

    def prepare_renderer(self) -> None:
        """Texture every body and draw the throw-away images that set up the renderer's shaders
        and sizes now, not in play: spread over the first seconds they cost 90-145 ms of CPU
        each in frames that handle the gallbladder (the assistant's lift), measured."""
        while not self.renderer.prepare(TEXTURED_PER_FRAME):
            pass
        self._render_ready = True
        for w, h in self._warm_sizes_px:
            self.renderer.render(self.camera, w, h, segmentation=True)
        self._warm_sizes_px = []
        # A scene replaced before (a reset) leaves cycles behind: collected now, not by a full
        # collection in play (49 ms in one frame of a second run, measured).
        gc.collect()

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
            h.shown_tip_mm = h.tip_mm.copy()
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
            nodes = self._fundus
            centre = self.nodes_mm[nodes].mean(axis=0)
            body = int(c.createMultiBody(baseMass=0, basePosition=(centre * 1e-3).tolist()))
            anchors = [
                int(c.createSoftBodyAnchor(self.physics.gb, int(i), body, -1)) for i in nodes
            ]
            self._assist = (body, anchors, centre, self.t_s)
            self._assist_done = False
            self.assistant.holding = True
            self.physics.wake()
            self.pending += self.task.note(self.t_s, "assistant", "assistant holds the fundus")
        elif not hold and self.assistant.holding:
            body, anchors, _, _ = self._assist
            for a in anchors:
                c.removeConstraint(a)
            c.removeBody(body)
            self.assistant.holding = False
            self.physics.wake()
            self.pending += self.task.note(self.t_s, "assistant", "assistant lets go")

    def _assist_step(self) -> None:
        if not self.assistant.holding:
            return
        body, _, start, t0 = self._assist
        u = min(1.0, (self.t_s - t0) / 1.0)  # lifted over one second
        if u >= 1.0 and self._assist_done:
            return  # held still: the tissue may come to rest (and pybullet let it sleep)
        self._assist_done = u >= 1.0
        p = start + u * np.asarray(self.assistant.lift_mm)
        self.physics.c.resetBasePositionAndOrientation(body, (p * 1e-3).tolist(), [0, 0, 0, 1])
        self.physics.wake()

    def _liver_edge_step(self) -> None:
        """The liver's free border rides on the fundus the assistant holds up under it: lifted
        in the share of the lift the fundus has made (it falls back when the fundus is let go)."""
        lifted = 0.0
        if self.assistant.holding:
            lift = np.asarray(self.assistant.lift_mm, dtype=np.float64)
            nodes = self._fundus
            moved = self.nodes_mm[nodes] - self.initial_nodes_mm[nodes]
            lifted = float(moved.mean(axis=0) @ lift) / float(lift @ lift)
        self.physics.set_liver_edge(lifted)

    def _fundus_nodes(self) -> np.ndarray:
        """The fundus' surface nodes where the assistant takes it: not those the cystic plate
        holds (a node anchored twice crashed pybullet's step once its plate anchor was removed
        in the dissection of the bed, measured)."""
        gb = self.anatomy.gallbladder
        fundus = np.intersect1d(np.flatnonzero(gb.t_axial > 0.86), gb.surface_nodes)
        return np.setdiff1d(fundus, self.anatomy.attachments)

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
            d = np.linalg.norm(self.nodes_mm - h.shown_tip_mm, axis=1)
            nodes = np.flatnonzero(d < self.config.grasp_radius_mm)
            if nodes.size:
                h.grasped = nodes
                h.max_stretch = 0.0
                h.grasp_origin_mm = None
                self.physics.grasp(h.name, nodes)
                self.pending += self.task.note(
                    self.t_s, "grasp", f"grasped {nodes.size} nodes", h.name
                )
        elif tool in ("clipper", "scissors"):
            hit = self._jaw_hit(h)
            if hit is not None:
                idx, s_frac, along_mm, oblique_deg = hit
                s = self.now.structures[idx]
                length = float(s.arc_lengths_mm()[-1])
                if tool == "clipper":
                    spans = s.radius_mm - 0.3 <= along_mm <= JAW_LENGTH_MM - s.radius_mm + 0.3
                    junction = (
                        (1.0 - s_frac) * length
                        if s.kind == "duct" and s.enters_gallbladder
                        else float("inf")
                    )
                    self.physics.add_clip(
                        s.point_at(s_frac),
                        s.tangent_at(s_frac),
                        s.radius_mm,
                        h.shaft_dir(),
                        structure=idx,
                        s_frac=s_frac,
                    )
                    self.pending += self.task.clip(
                        self.t_s, s.name, s_frac, h.name, oblique_deg, spans, junction, length
                    )
                    self._check_bleeds_clip(s.name, s_frac)
                else:
                    self.pending += self.task.cut(self.t_s, s.name, s_frac, h.name, length)
                    self.physics.cut_structure(idx, self.task.records[s.name].cuts_s)
                    last = self.task.errors[-1].name if self.task.errors else ""
                    if s.kind == "artery" and last in ("bleeding", "vascular_injury"):
                        p = s.point_at(min(1.0, s_frac + 0.04))
                        self.bleeds.append(Bleed(s.name, s_frac, p, self.t_s, 1.0))
                        self.physics.mark(p, "blood", 2.5)
            elif tool == "scissors":
                self._divide_strands(h.shown_tip_mm, h.shown_tip_mm, h.name)

    def _release(self, h: Hand) -> None:
        self.physics.release(h.name)
        h.grasped = np.zeros(0, dtype=np.int64)

    def _jaw_hit(self, h: Hand) -> tuple[int, float, float, float] | None:
        """The structure between ``h``'s jaws: index, fraction along it, where along the jaws
        (mm from the tip towards the hinge) and how oblique (degrees from perpendicular)."""
        tip = h.shown_tip_mm
        u = h.shaft_dir()
        best: tuple[float, int, int] | None = None
        for i, s in enumerate(self.now.structures):
            pts = s.points_mm
            along = (pts - tip) @ u
            perp = np.linalg.norm(pts - tip - along[:, None] * u, axis=1)
            ok = (along > -s.radius_mm - 1.0) & (along < JAW_LENGTH_MM + s.radius_mm)
            if not ok.any():
                continue
            k = int(np.argmin(np.where(ok, perp, np.inf)))
            d = float(perp[k])
            if d <= s.radius_mm + self.config.clip_reach_mm and (best is None or d < best[0]):
                best = (d, i, k)
        if best is None:
            return None
        _, i, k = best
        s = self.now.structures[i]
        arc = s.arc_lengths_mm()
        cands = np.linspace(arc[max(k - 1, 0)], arc[min(k + 1, len(arc) - 1)], 21) / arc[-1]
        pts = np.array([s.point_at(c) for c in cands])
        along = (pts - tip) @ u
        perp = np.linalg.norm(pts - tip - along[:, None] * u, axis=1)
        j = int(np.argmin(perp))
        tang = s.tangent_at(float(cands[j]))
        oblique = float(np.degrees(np.arcsin(min(1.0, abs(float(tang @ u))))))
        return i, float(cands[j]), float(along[j]), oblique

    def _check_bleeds_clip(self, name: str, s_frac: float) -> None:
        """A clip on the patient side of a bleeding cut controls that bleeding."""
        for b in self.bleeds:
            if b.structure == name and b.stopped_s is None and s_frac > b.s_frac:
                b.stopped_s = self.t_s
                self.pending += self.task.note(self.t_s, "bleeding_controlled", f"{name} clipped")

    def _nearest_structure(self, tip_mm: np.ndarray) -> tuple[int, float] | None:
        best: tuple[float, int] | None = None
        for i, s in enumerate(self.now.structures):
            d = float(point_polyline_distance_mm(tip_mm[None], s.points_mm)[0])
            if d <= s.radius_mm + self.config.clip_reach_mm and (best is None or d < best[0]):
                best = (d, i)
        if best is None:
            return None
        s = self.now.structures[best[1]]
        k = int(np.argmin(np.linalg.norm(s.points_mm - tip_mm, axis=1)))
        arc = s.arc_lengths_mm()
        # Refine along the two neighbouring segments.
        cands = np.linspace(arc[max(k - 1, 0)], arc[min(k + 1, len(arc) - 1)], 21) / arc[-1]
        pts = np.array([s.point_at(c) for c in cands])
        return best[1], float(cands[int(np.argmin(np.linalg.norm(pts - tip_mm, axis=1)))])

    def _divide_strands(self, a_mm: np.ndarray, b_mm: np.ndarray, inst: str) -> int:
        st = self.now.strands
        d = segment_segment_distance_mm(a_mm[None], b_mm[None], st.p0_mm, st.p1_mm)
        hit = np.flatnonzero((d < st.radius_mm + self.config.hook_reach_mm) & ~self.strands_divided)
        for i in hit:
            self.strands_divided[i] = True
            self.physics.remove_strand(int(i))
        return int(hit.size)

    # ---------------------------------------------------------------- per frame
    def _energy(self, h: Hand) -> None:
        """The energised hook this frame: divides what it touches a bit at a time, burns the rest.

        Energy counts only in contact: strands and cystic-plate attachments in reach of the swept
        tip take damage in proportion to the contact time (dwell) and divide at 1. Contact with a
        structure burns it (an error), contact with the liver surface is the wrong plane (the bed
        bleeds), pressing the gallbladder wall for longer than ``wall_burn_s`` burns through it
        (perforation, bile spill), and energy with nothing in contact for ``energy_in_air_s`` is
        an error of its own.
        """
        cfg = self.config
        frame_s = cfg.steps_per_frame * cfg.dt_s
        a, b = h.prev_tip_mm, h.shown_tip_mm
        reach = TIP_RADIUS_MM["hook"]
        st = self.now.strands
        d = segment_segment_distance_mm(a[None], b[None], st.p0_mm, st.p1_mm)
        hit = np.flatnonzero((d < st.radius_mm + reach) & ~self.strands_divided)
        self.strand_damage[hit] += frame_s / st.toughness_s[hit]
        n_div = 0
        for i in hit[self.strand_damage[hit] >= 1.0]:
            self.strands_divided[i] = True
            self.physics.remove_strand(int(i))
            n_div += 1
        att = self.anatomy.attachments
        att_a = self.nodes_mm[att]
        att_b = self.anatomy.attachment_liver_mm
        d_att = segment_segment_distance_mm(a[None], b[None], att_a, att_b)
        rel = np.flatnonzero((d_att < cfg.attachment_reach_mm) & ~self.attachments_released)
        self.attachment_damage[rel] += frame_s / cfg.attachment_toughness_s
        released = rel[self.attachment_damage[rel] >= 1.0]
        for k in released:
            self.attachments_released[k] = True
            self.physics.release_attachment(int(k))
        touching: set[str] = set()
        for s in self.now.structures:
            if (
                point_polyline_distance_mm(b[None], s.points_mm)[0]
                < s.radius_mm + cfg.burn_margin_mm
            ):
                touching.add(s.name)
        liver = self.anatomy.liver
        _, depth = ellipsoid_push_out(b[None], liver.centre_mm, liver.radii_mm, reach)
        if depth[0] > -cfg.liver_touch_mm:
            touching.add("liver")
        # Coagulation: dwell on a bleeding point stops it (the liver bed, or a cut artery's end).
        coagulating = False
        for bl in self.bleeds:
            if bl.stopped_s is None and float(np.linalg.norm(b - bl.p_mm)) < cfg.coag_reach_mm:
                coagulating = True
                bl.coag_s += frame_s
                if bl.coag_s >= cfg.coag_s:
                    bl.stopped_s = self.t_s
                    self.pending += self.task.note(
                        self.t_s, "bleeding_controlled", f"{bl.structure} coagulated", h.name
                    )
        for s in self.now.structures:
            if s.coagulable and s.name in touching and s.name not in self.task.coagulated:
                h.coag_s[s.name] = h.coag_s.get(s.name, 0.0) + frame_s
                if h.coag_s[s.name] >= cfg.coag_s:
                    self.pending += self.task.coagulate(self.t_s, s.name, h.name)
                    # A sealed small branch shrinks to char on both sides: nothing left to see.
                    self.physics.hide_structure(self.now.structure_index(s.name))
                    self.physics.mark(b, "burn", 1.0)
                    self.pending += self.task.update(self.t_s, self.facts())
        for target in sorted(touching - h.touching):
            if target == "liver":
                if coagulating:
                    continue
                self.pending += self.task.liver_bed_bleeding(self.t_s, h.name)
                self.bleeds.append(Bleed("liver", 0.0, b.copy(), self.t_s, 0.5))
                self.physics.mark(b, "blood", 2.0)
            else:
                self.pending += self.task.burn(self.t_s, target, h.name)
                if not self.now.structure(target).coagulable:
                    self.physics.mark(b, "burn", 1.2)
        h.touching = touching
        if n_div or rel.size or touching:
            self.effects.energy_at(b, self.t_s)  # tissue in contact: smoke
        h.wall_contact_s = h.wall_contact_s + frame_s if h.pushed_gb else 0.0
        if h.wall_contact_s > cfg.wall_burn_s and not h.burned_through:
            h.burned_through = True
            self.pending += self.task.perforation(self.t_s, 0.0, h.name, cause="hook")
            self.bile_spill_mm.append(b.copy())
            self.physics.mark(b, "bile", 3.0)
        in_contact = bool(hit.size or rel.size or touching or h.pushed_gb)
        # An activation that touches nothing for ``energy_in_air_s`` is the error (holding the
        # pedal a moment after the tissue parts is not).
        h.activation_contact = h.activation_contact or in_contact
        h.energy_air_s += frame_s
        if h.energy_air_s > cfg.energy_in_air_s and not h.activation_contact and not h.warned_air:
            h.warned_air = True
            self.pending += self.task.energy_no_contact(self.t_s, h.energy_air_s, h.name)
        if n_div or released.size:
            self.pending += self.task.update(self.t_s, self.facts())

    def _scope_axes(self) -> np.ndarray:
        """The scope's tip, right, up and view axes (4, 3), computed again only when it moves
        (read every frame)."""
        cam = self.camera
        names = ("yaw_deg", "pitch_deg", "depth_mm", "roll_deg", "fov_deg", "angle_deg")
        key: tuple[float, ...] | None = None
        if all(hasattr(cam, n) for n in names) and hasattr(cam, "port_mm"):
            key = (float(id(cam)), *(float(getattr(cam, n)) for n in names))
            key += tuple(float(x) for x in cam.port_mm)
        if key is None or self._view_basis is None or self._view_basis[0] != key:
            basis = np.stack([cam.tip_mm, cam.right_dir, cam.up_dir, cam.view_dir])
            self._view_basis = (key or (), basis)
        return self._view_basis[1]

    def in_view(self, p_mm: np.ndarray) -> bool:
        """Whether a patient-frame point is inside the laparoscope's round field."""
        cam = self.camera
        tip, right, up, view = self._scope_axes()
        p = np.asarray(p_mm, float) - tip
        z = float(p @ view)
        if not z > 10.0:
            return False
        f = 0.5 * 540 / np.tan(np.radians(cam.fov_deg) / 2)
        x, y = 480.0 + f * float(p @ right) / z, 270.0 - f * float(p @ up) / z
        r = np.hypot(x - 480.0, y - 270.0)
        return bool(r < 0.56 * 540 and 0 <= y < 540)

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
        """Traction against a gallbladder still on its bed tears the wall when the held tissue is
        pulled more than ``perforation_pull_mm`` from where it was taken (a force proxy)."""
        if not h.grasped.size:
            return
        centre = self.nodes_mm[h.grasped].mean(axis=0)
        if h.grasp_origin_mm is None:
            h.grasp_origin_mm = centre
        pull = float(np.linalg.norm(centre - h.grasp_origin_mm))
        h.max_stretch = max(h.max_stretch, pull)
        if pull > self.config.perforation_pull_mm and self.facts().attached_fraction > 0.0:
            self.pending += self.task.perforation(self.t_s, pull, h.name)
            self.bile_spill_mm.append(centre.copy())
            self.physics.mark(centre, "bile", 3.0)
            self._release(h)

    def _skin(self) -> None:
        """Carry the duct, the artery and the fat with the neck (see ``tissue``)."""
        d = neck_displacement_mm(
            self.skin,
            self.nodes_mm,
            self.initial_nodes_mm,
            [h.grasped for h in self.hands.values()],
        )
        if float(np.linalg.norm(d - self.d_neck_mm)) < 0.05:
            return
        self.d_neck_mm = d
        self.now = self.skin.displaced(self.anatomy, d)
        for i, s in enumerate(self.now.structures):
            if self.skin.structure_w[i].any():
                self.physics.move_structure(i, s.points_mm)
        st = self.now.strands
        for i in np.flatnonzero((self.skin.strand_w0 > 0) | (self.skin.strand_w1 > 0)):
            if not self.strands_divided[i]:
                self.physics.move_strand(int(i), st.p0_mm[i], st.p1_mm[i])

    def _aim_jaws(self) -> None:
        """Which way each instrument's jaws open (drawing only): towards the scope, or, for the
        clip applier near a structure, square to it (the pin along the structure)."""
        self.physics.view_dir = self._scope_axes()[3].copy()
        for h in self.hands.values():
            hint = None
            if h.inp.tool == "clipper":
                best = 15.0  # mm: the surgeon turns the jaws as they come near
                for s in self.now.structures:
                    pts = s.points_mm
                    d = np.linalg.norm(pts - h.shown_tip_mm, axis=1)
                    k = int(np.argmin(d))
                    if d[k] < best and len(pts) > 1:
                        best = float(d[k])
                        hint = pts[min(k + 1, len(pts) - 1)] - pts[max(k - 1, 0)]
            self.physics.pin_hint[h.name] = hint

    def _tool_tip_outside_liver(self, tip_mm: np.ndarray, kind: str) -> np.ndarray:
        """The tip stopped at the liver's surface: the liver is rigid here, so it stops the tool."""
        liver = self.anatomy.liver
        r = TIP_RADIUS_MM.get(kind, 2.5)
        q = (tip_mm - liver.centre_mm) / liver.radii_mm
        if float(np.sqrt(q @ q)) > 1.0 + 2.0 * r / float(liver.radii_mm.min()):
            return tip_mm  # clear of the liver (depth below -r): nothing to stop
        out, depth = ellipsoid_push_out(tip_mm[None], liver.centre_mm, liver.radii_mm, r)
        self.max_liver_penetration_mm = max(self.max_liver_penetration_mm, float(depth[0]))
        return out[0]  # type: ignore[no-any-return]

    def _tool_tip_outside_edge(self, tip_mm: np.ndarray, kind: str) -> np.ndarray:
        """The tip stopped at the liver's hanging border, as it hangs now."""
        edge = self.anatomy.liver_edge
        stage = self.physics.liver_edge_stage
        if edge is None or stage >= len(edge.hang_mm) - 1:  # none, or lifted into the liver
            return tip_mm
        r = TIP_RADIUS_MM.get(kind, 2.5)
        out, depth = edge.push_out_mm(stage, tip_mm, r)
        if depth > 0.0:
            self.n_edge_stops += 1
            self.max_liver_penetration_mm = max(self.max_liver_penetration_mm, depth)
        return out

    def _tool_caps(self, hands: list[Hand]) -> tuple[Capsules, np.ndarray]:
        """The tools' capsules as they are drawn now, without the tip of a jaw holding tissue
        (that tissue is between the jaws, not pushed by them); and which of them are tips."""
        caps = tool_capsules(
            np.array([h.shown_tip_mm for h in hands]),
            np.array([h.trocar_mm for h in hands]),
            [h.inp.tool for h in hands],
            list(range(len(hands))),
        )
        keep = np.ones(len(caps.r_mm), dtype=bool)
        for k, h in enumerate(hands):
            if h.grasped.size:
                keep[2 * k] = False
        tip = np.zeros(len(keep), dtype=bool)
        tip[0::2] = True
        caps = Capsules(caps.a_mm[keep], caps.b_mm[keep], caps.r_mm[keep], caps.owner[keep])
        return caps, tip[keep]

    def _contact_candidates(self, move_mm: float) -> SurfaceSamples | None:
        """Broad phase, once per frame: the surface samples the tools can reach this frame.

        From the nodes as the last frame left them: a sample is a candidate when one of its
        nodes is within reach (its distance to its nodes), the tissue's slack in one frame and
        the tools' travel this frame (``move_mm``) of a tool. None: no contact this frame, and
        the mesh need not be read at every step.
        """
        hands = [h for h in self.hands.values() if h.seen_pose]
        if not hands or not self.config.contact:
            return None
        caps, _ = self._tool_caps(hands)
        if not len(caps.r_mm):
            return None
        margin = self._contact_reach_mm + CONTACT_SLACK_MM + 1.5 * move_mm
        near = self.surface_samples.near(self.nodes_mm, caps, margin)
        return near if len(near.w) else None

    def _contact(self, samples: SurfaceSamples | None, move_mm: float) -> None:
        """Push gallbladder nodes out of every tool shape (tips and shafts), after each step;
        only ``samples`` (this frame's candidates) can be inside one.

        A candidate is tested only when it can be inside a tool: its distance from the tools,
        as last tested, less what the tools (``move_mm`` this step) and the tissue (its slack)
        can have closed since, is within the skin. A step with none to test reads nothing.
        """
        if samples is None:
            return
        clear = self._contact_clear_mm
        clear -= move_mm + CONTACT_SLACK_MM / self.config.steps_per_frame
        rows = np.flatnonzero(clear <= CONTACT_SKIN_MM + 1e-6)
        if not len(rows):
            return
        hands = [h for h in self.hands.values() if h.seen_pose]
        caps, is_tip = self._tool_caps(hands)
        nodes = self.physics.node_positions_mm()
        exempt = np.zeros(len(nodes), dtype=bool)
        for h in hands:
            exempt[h.grasped] = True
        depth = np.zeros((len(rows), len(caps.r_mm)))
        new, deepest, moved = push_surface_out(
            nodes, samples, caps, exempt=exempt, depth0=depth, rows0=rows
        )
        self.max_penetration_mm = max(self.max_penetration_mm, deepest)
        # How far the tested candidates are from every tool now (after a push: test all again).
        if not moved:
            clear[rows] = -depth.max(axis=1) if depth.size else np.inf
        else:
            clear[:] = -np.inf
            self.physics.set_node_positions_mm(new)
            self.n_contact_steps += 1
            # Which tools pressed the wall (the hook's dwell on the wall burns through it).
            tips = np.flatnonzero((depth.max(axis=0) > -CONTACT_SKIN_MM) & is_tip)
            pressed = set(caps.owner[tips].tolist())
            for k, h in enumerate(hands):
                h.pushed_gb = h.pushed_gb or k in pressed

    def frame(self) -> list[Event]:
        """Advance one frame: apply poses, step physics, run the task layer; return new events.

        Tool poses are interpolated over the frame's physics steps, and our contact pushes the
        tissue out of the tools after every step.
        """
        cfg = self.config
        starts = {h.name: h.shown_tip_mm.copy() for h in self.hands.values()}
        for h in self.hands.values():
            h.pushed_gb = False
        self._assist_step()
        self._liver_edge_step()
        self._aim_jaws()
        n = cfg.steps_per_frame
        # The tips at each step: interpolated towards the new pose, stopped at the liver.
        tips = {
            h.name: [
                self._tool_tip_outside_edge(
                    self._tool_tip_outside_liver(
                        starts[h.name] + (k + 1) / n * (h.tip_mm - starts[h.name]), h.inp.tool
                    ),
                    h.inp.tool,
                )
                for k in range(n)
            ]
            for h in self.hands.values()
        }
        move_mm = max(
            (float(np.linalg.norm(p - starts[name])) for name, ps in tips.items() for p in ps),
            default=0.0,
        )
        candidates = self._contact_candidates(move_mm)
        # The first step of a frame tests every candidate.
        self._contact_clear_mm = np.full(0 if candidates is None else len(candidates.w), -np.inf)
        # How far any tool shape can move in each step (1.5: the tip capsule's far end swings).
        step_move_mm = [
            1.5
            * max(
                (
                    float(np.linalg.norm(ps[k] - (ps[k - 1] if k else starts[name])))
                    for name, ps in tips.items()
                ),
                default=0.0,
            )
            for k in range(n)
        ]
        for k in range(n):
            for h in self.hands.values():
                h.shown_tip_mm = tips[h.name][k]
                self.physics.set_tool(
                    h.name,
                    h.inp.tool,
                    h.shown_tip_mm,
                    h.trocar_mm,
                    h.inp.jaw_closed,
                    draw=k == n - 1,  # the visuals only where they are seen
                )
            self.physics.step(1)
            self._contact(candidates, step_move_mm[k])
        for h in self.hands.values():
            self.physics.tint_tool(h.name, h.inp.energy and h.inp.tool == "hook")
        self.t_s += cfg.steps_per_frame * cfg.dt_s
        self.n_frames += 1
        self.nodes_mm = self.physics.node_positions_mm()
        if not np.all(np.isfinite(self.nodes_mm)) or np.max(np.abs(self.nodes_mm)) > 1e4:
            raise SimulationError(
                "the gallbladder mesh diverged (non-finite or > 10 m nodes); lower the stiffness"
            )
        self._skin()
        for h in self.hands.values():
            if h.inp.tool == "hook" and h.inp.energy:
                self._energy(h)
                self._energy_in_view(h)
            else:
                h.touching = set()
                self._out_of_view.discard(h.name)
                h.wall_contact_s = h.energy_air_s = 0.0
                h.activation_contact = h.warned_air = False
            self._check_grasp(h)
            if h.seen_pose:
                if h.path_mm:
                    h.path_length_mm += float(np.linalg.norm(h.tip_mm - h.path_mm[-1]))
                h.path_t_s.append(self.t_s)
                h.path_mm.append(h.tip_mm.copy())
            h.prev_tip_mm = h.shown_tip_mm.copy()
        if self.n_frames % 4 == 0:
            self.pending += self.task.update(self.t_s, self.facts())
        if not self._render_ready:
            # The renderer's textures a few bodies a frame: the first image (often the CVS
            # time-out's doublet) then costs only its renders.
            self._render_ready = self.renderer.prepare(TEXTURED_PER_FRAME)
        elif self._warm_sizes_px and self.t_s >= self._warm_at_s:
            if len(self._warm_sizes_px) == len(WARM_SIZES_PX) and self.renderer.last_gl_s > 0:
                self._warm_sizes_px = []  # images drawn already (the --gui window): set up
            else:
                # Then one throw-away image at a time: pybullet's EGL pass (llvmpipe) compiles its
                # shaders on the first two images of any size and sets up each new size
                # (measured 190, 140 and 40 ms of CPU), which would otherwise all land in the CVS
                # time-out.
                w, h = self._warm_sizes_px.pop(0)
                self._warm_at_s = self.t_s + WARM_EVERY_S
                self.renderer.render(self.camera, w, h, segmentation=True)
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
        from services.simulator.render import BloodSource

        # The scene's bleeding (grows until clipped or coagulated) is what the renderer pools.
        self.renderer.effects.blood = [
            BloodSource(b.p_mm, b.t0_s, b.rate, b.stopped_s) for b in self.bleeds
        ]
        self.renderer.effects.advance(self.t_s)
        return self.renderer.render(self.camera, width_px, height_px, segmentation)

    def render(self, width_px: int = 960, height_px: int = 540) -> np.ndarray:
        """The laparoscope image (H, W, 3) uint8 RGB."""
        return self.render_frame(width_px, height_px).rgb

    def close(self) -> None:
        self.physics.close()
