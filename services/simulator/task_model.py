"""The task model of a safe cholecystectomy: scene facts and actions in, criteria and events out.

Pure (no pybullet, no I/O). The simulator measures the scene (which connective-tissue strands are
divided, which cystic-plate attachments are released, where clips sit) and reports actions (clip,
cut, burn, perforation, the trainee's CVS time-out); this module turns them into the three
Strasberg criteria, the procedure's steps and its errors.

Criteria (computed from the scene, never from a script):

* ``triangle_cleared``: at least ``TRIANGLE_CLEARED_FRACTION`` of the fat and connective-tissue
  strands of the hepatocystic triangle divided;
* ``lower_third_off_plate``: at most ``LOWER_THIRD_ATTACHED_MAX`` of the cystic-plate attachments of
  the lower (neck) third of the gallbladder still attached;
* ``two_structures``: exactly two tubular structures seen entering the gallbladder (every strand
  lying over them divided) and none entering it still hidden.

Errors and their severities: clip / cut before a correct CVS time-out (major); premature CVS
time-out (major); clip, cut or burn of the common bile duct or common hepatic duct (bile-duct
injury, critical); cutting the cystic artery with fewer than two clips on the patient side
(bleeding, major) or the cystic duct (bile leak, major); clip (major) or cut (critical) of the right
hepatic artery (vascular injury); energy on anything but connective tissue (minor); gallbladder
perforation from excess strain on grasped tissue (major).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

TRIANGLE_CLEARED_FRACTION = 0.9
LOWER_THIRD_ATTACHED_MAX = 0.2
PATIENT_SIDE_CLIPS = 2
CRITERIA = ("triangle_cleared", "lower_third_off_plate", "two_structures")
PENALTY = {"critical": 40.0, "major": 10.0, "minor": 3.0, "info": 0.0}
PHASES = ("dissection", "clipping", "bed_dissection", "complete")


@dataclass(frozen=True)
class StructureInfo:
    name: str
    kind: str  # "duct" | "artery"
    enters_gallbladder: bool
    critical: bool
    label: str
    coagulable: bool = False  # a small branch the hook may seal and divide


@dataclass(frozen=True)
class Event:
    """One task-model event (mirrors ``portcas.wire.SimEvent``)."""

    t_s: float
    kind: str  # step | criterion | error | info
    name: str
    severity: str = "info"
    message: str = ""
    inst: str = ""


@dataclass(frozen=True)
class SceneFacts:
    """What the scene looks like now, as the criteria need it."""

    triangle_cleared_fraction: float
    lower_third_attached_fraction: float
    attached_fraction: float
    exposure: dict[str, float]  # structure name -> fraction of covering strands divided
    seen_entering: tuple[str, ...]
    hidden_entering: tuple[str, ...]
    divided: tuple[str, ...] = ()  # structures already divided (a coagulated branch, say)


def scene_facts(
    structures: tuple[StructureInfo, ...],
    strand_covers: np.ndarray,
    strands_divided: np.ndarray,
    attachment_lower_third: np.ndarray,
    attachments_released: np.ndarray,
) -> SceneFacts:
    """Facts from the task layer's arrays: strands (S,), attachments (A,)."""
    divided = np.asarray(strands_divided, dtype=bool)
    covers = np.asarray(strand_covers)
    released = np.asarray(attachments_released, dtype=bool)
    lower = np.asarray(attachment_lower_third, dtype=bool)
    cleared = float(divided.mean()) if divided.size else 1.0
    lower_att = float((~released[lower]).mean()) if lower.any() else 0.0
    att = float((~released).mean()) if released.size else 0.0
    exposure = {}
    for i, s in enumerate(structures):
        mine = covers == i
        exposure[s.name] = float(divided[mine].mean()) if mine.any() else 1.0
    entering = [s.name for s in structures if s.enters_gallbladder]
    seen = tuple(n for n in entering if exposure[n] >= 1.0)
    hidden = tuple(n for n in entering if exposure[n] < 1.0)
    return SceneFacts(cleared, lower_att, att, exposure, seen, hidden)


def criteria_met(f: SceneFacts) -> dict[str, bool]:
    """The three Strasberg criteria from the scene facts (the default ``TaskModel.judge``).

    "Two and only two": every structure entering the gallbladder exposed, and exactly two of
    them still intact (a second artery or accessory duct counts until it is divided).
    """
    intact = [n for n in f.seen_entering if n not in f.divided]
    return {
        "triangle_cleared": f.triangle_cleared_fraction >= TRIANGLE_CLEARED_FRACTION,
        "lower_third_off_plate": f.lower_third_attached_fraction <= LOWER_THIRD_ATTACHED_MAX,
        "two_structures": len(intact) == 2 and not f.hidden_entering,
    }


# Clip quality (see ``TaskModel.clip``).
CLIP_MAX_OBLIQUE_DEG = 30.0
CLIP_JUNCTION_CLEAR_MM = 5.0
CUT_CLIP_CLEAR_MM = 1.5


@dataclass
class _StructureRecord:
    clips_s: list[float] = field(default_factory=list)
    clips_mm: list[float] = field(default_factory=list)  # arc length from the gallbladder end
    cuts_s: list[float] = field(default_factory=list)


class TaskModel:
    """Keeps the procedure's state; every method returns the events it caused."""

    def __init__(self, structures: tuple[StructureInfo, ...]) -> None:
        self.structures = structures
        self.by_name = {s.name: s for s in structures}
        self.records = {s.name: _StructureRecord() for s in structures}
        self.criteria = dict.fromkeys(CRITERIA, False)
        # Criteria from the scene facts; replace or compose (e.g. with a judgement by sight).
        self.judge: Callable[[SceneFacts], dict[str, bool]] = criteria_met
        self.coagulated: set[str] = set()
        self.cvs_confirmed = False
        self.cvs_time_s: float | None = None
        self.events: list[Event] = []
        self.gallbladder_off_bed = False
        self.bile_spilled = False
        self.complete = False
        self._last_facts: SceneFacts | None = None

    # ---------------------------------------------------------------- bookkeeping
    def _emit(self, ev: Event) -> Event:
        self.events.append(ev)
        return ev

    @property
    def errors(self) -> list[Event]:
        return [e for e in self.events if e.kind == "error"]

    @property
    def n_critical(self) -> int:
        return sum(1 for e in self.errors if e.severity == "critical")

    @property
    def score(self) -> float:
        """100 minus the penalties; 0 when the case failed (a bile-duct injury)."""
        if self.failed:
            return 0.0
        return max(0.0, 100.0 - sum(PENALTY[e.severity] for e in self.errors))

    @property
    def failed(self) -> bool:
        """A bile-duct injury fails the case, whatever else went well."""
        return any(e.name == "bile_duct_injury" for e in self.errors)

    @property
    def phase(self) -> str:
        if self.complete:
            return "complete"
        if self.cystic_structures_divided:
            return "bed_dissection"
        if self.cvs_confirmed:
            return "clipping"
        return "dissection"

    @property
    def cystic_structures_divided(self) -> bool:
        entering = [s.name for s in self.structures if s.enters_gallbladder]
        return bool(entering) and all(self.records[n].cuts_s for n in entering)

    def clips(self, name: str) -> list[float]:
        return list(self.records[name].clips_s)

    # ---------------------------------------------------------------- scene updates
    def update(self, t_s: float, facts: SceneFacts) -> list[Event]:
        """Re-evaluate the criteria and the completion steps from the current scene."""
        out = []
        self._last_facts = facts
        if self.coagulated:
            facts = replace(facts, divided=tuple(sorted(set(facts.divided) | self.coagulated)))
        now = self.judge(facts)
        for name in CRITERIA:
            if now[name] != self.criteria[name]:
                verb = "met" if now[name] else "lost"
                out.append(
                    self._emit(
                        Event(t_s, "criterion", name, "info", f"{name.replace('_', ' ')} {verb}")
                    )
                )
        self.criteria = now
        if not self.gallbladder_off_bed and facts.attached_fraction == 0.0:
            self.gallbladder_off_bed = True
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "step",
                        "gallbladder_off_bed",
                        "info",
                        "gallbladder dissected off the liver bed",
                    )
                )
            )
        if not self.complete and self.gallbladder_off_bed and self.cystic_structures_divided:
            self.complete = True
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "step",
                        "procedure_complete",
                        "info",
                        (
                            "procedure complete: CASE FAILED (bile-duct injury), score 0"
                            if self.failed
                            else f"procedure complete, score {self.score:.0f}"
                        ),
                    )
                )
            )
        return out

    # ---------------------------------------------------------------- actions
    def cvs_timeout(self, t_s: float, inst: str = "") -> list[Event]:
        if self.cvs_confirmed:
            return [
                self._emit(Event(t_s, "info", "cvs_timeout", "info", "CVS already confirmed", inst))
            ]
        missing = [n for n in CRITERIA if not self.criteria[n]]
        if missing:
            return [
                self._emit(
                    Event(
                        t_s,
                        "error",
                        "premature_cvs",
                        "major",
                        "CVS time-out declared but not met: " + ", ".join(missing),
                        inst,
                    )
                )
            ]
        self.cvs_confirmed = True
        self.cvs_time_s = t_s
        return [
            self._emit(
                Event(
                    t_s,
                    "step",
                    "cvs_confirmed",
                    "info",
                    "critical view of safety confirmed at time-out",
                    inst,
                )
            )
        ]

    def _before_cvs(self, t_s: float, what: str, s: StructureInfo, inst: str) -> list[Event]:
        if self.cvs_confirmed:
            return []
        why = "criteria not met" if not all(self.criteria.values()) else "no CVS time-out declared"
        return [
            self._emit(
                Event(
                    t_s,
                    "error",
                    f"{what}_before_cvs",
                    "major",
                    f"{what} of the {s.label} before CVS ({why})",
                    inst,
                )
            )
        ]

    def clip(
        self,
        t_s: float,
        name: str,
        s_frac: float,
        inst: str = "",
        oblique_deg: float = 0.0,
        spans: bool = True,
        junction_mm: float = float("inf"),
        length_mm: float = 0.0,
    ) -> list[Event]:
        """A clip closed on ``name`` at fraction ``s_frac``.

        Quality (measured by the simulator): ``oblique_deg`` from perpendicular to the structure
        (more than ``CLIP_MAX_OBLIQUE_DEG`` is an oblique clip), ``spans`` whether the jaws cross
        the whole width (a clip that does not is no occlusion and does not count), and
        ``junction_mm`` the distance to the junction with the common bile duct (closer than
        ``CLIP_JUNCTION_CLEAR_MM`` narrows or occludes it).
        """
        s = self.by_name[name]
        out = self._before_cvs(t_s, "clip", s, inst)
        rec = self.records[name]
        if spans:
            rec.clips_s.append(float(s_frac))
            rec.clips_mm.append(float(s_frac * length_mm))
        else:
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "error",
                        "clip_incomplete",
                        "major",
                        f"clip on the {s.label} does not span its width: no occlusion",
                        inst,
                    )
                )
            )
        if oblique_deg > CLIP_MAX_OBLIQUE_DEG:
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "error",
                        "clip_oblique",
                        "minor",
                        f"clip {oblique_deg:.0f}° from perpendicular to the {s.label}",
                        inst,
                    )
                )
            )
        if not s.critical and junction_mm < CLIP_JUNCTION_CLEAR_MM:
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "error",
                        "clip_at_junction",
                        "major",
                        f"clip {junction_mm:.1f} mm from the common bile duct junction",
                        inst,
                    )
                )
            )
        if s.critical and s.kind == "duct":
            out.append(
                self._emit(
                    Event(
                        t_s, "error", "bile_duct_injury", "critical", f"clip on the {s.label}", inst
                    )
                )
            )
        elif s.critical:
            out.append(
                self._emit(
                    Event(t_s, "error", "vascular_injury", "major", f"clip on the {s.label}", inst)
                )
            )
        out.append(
            self._emit(
                Event(
                    t_s,
                    "step",
                    "clip_applied",
                    "info",
                    f"clip {len(rec.clips_s)} on the {s.label} at {100 * s_frac:.0f} %",
                    inst,
                )
            )
        )
        return out

    def cut(
        self, t_s: float, name: str, s_frac: float, inst: str = "", length_mm: float = 0.0
    ) -> list[Event]:
        """Scissors closed on ``name`` at ``s_frac``: between two clips, never through one."""
        s = self.by_name[name]
        out = self._before_cvs(t_s, "cut", s, inst)
        rec = self.records[name]
        at_mm = s_frac * length_mm
        through = [k for k, c in enumerate(rec.clips_mm) if abs(c - at_mm) < CUT_CLIP_CLEAR_MM]
        if length_mm > 0 and through:
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "error",
                        "cut_through_clip",
                        "major",
                        f"cut through a clip on the {s.label}: the clip is lost",
                        inst,
                    )
                )
            )
            for k in sorted(through, reverse=True):
                del rec.clips_s[k], rec.clips_mm[k]
        patient_side = sum(1 for c in rec.clips_s if c > s_frac)
        rec.cuts_s.append(float(s_frac))
        if s.critical and s.kind == "duct":
            out.append(
                self._emit(
                    Event(t_s, "error", "bile_duct_injury", "critical", f"{s.label} divided", inst)
                )
            )
        elif s.critical:
            out.append(
                self._emit(
                    Event(t_s, "error", "vascular_injury", "critical", f"{s.label} divided", inst)
                )
            )
        elif patient_side < PATIENT_SIDE_CLIPS:
            name_err, what = (
                ("bleeding", "cystic artery bleeding")
                if s.kind == "artery"
                else ("bile_leak", "bile leak")
            )
            out.append(
                self._emit(
                    Event(
                        t_s,
                        "error",
                        name_err,
                        "major",
                        f"{what}: {s.label} cut with {patient_side} clip(s) on the patient side",
                        inst,
                    )
                )
            )
        out.append(
            self._emit(Event(t_s, "step", "structure_divided", "info", f"{s.label} divided", inst))
        )
        out += self._cystic_structures_divided(t_s, s, inst)
        return out

    def _cystic_structures_divided(self, t_s: float, s: StructureInfo, inst: str) -> list[Event]:
        """The step event once the last structure entering the gallbladder is divided."""
        if not (s.enters_gallbladder and self.cystic_structures_divided):
            return []
        return [
            self._emit(
                Event(
                    t_s,
                    "step",
                    "cystic_structures_divided",
                    "info",
                    "cystic duct and artery divided",
                    inst,
                )
            )
        ]

    def coagulate(self, t_s: float, name: str, inst: str = "") -> list[Event]:
        """A small branch sealed and divided with the hook (no clip needed)."""
        s = self.by_name[name]
        self.coagulated.add(name)
        self.records[name].cuts_s.append(0.5)
        out = [
            self._emit(
                Event(t_s, "step", "structure_divided", "info", f"{s.label} coagulated", inst)
            )
        ]
        out += self._cystic_structures_divided(t_s, s, inst)
        return out

    def burn(self, t_s: float, target: str, inst: str = "") -> list[Event]:
        s = self.by_name.get(target)
        if s is not None and s.coagulable:
            return []
        if s is not None and s.critical and s.kind == "duct":
            return [
                self._emit(
                    Event(
                        t_s,
                        "error",
                        "bile_duct_injury",
                        "critical",
                        f"energy on the {s.label}",
                        inst,
                    )
                )
            ]
        label = s.label if s is not None else target.replace("_", " ")
        return [
            self._emit(
                Event(t_s, "error", "energy_off_target", "minor", f"energy on the {label}", inst)
            )
        ]

    def perforation(
        self, t_s: float, stretch: float, inst: str = "", cause: str = "grasper"
    ) -> list[Event]:
        msg = (
            "hook burned through the gallbladder wall: bile spill"
            if cause == "hook"
            else f"gallbladder torn by the grasper (pulled {stretch:.0f} mm): bile spill"
        )
        self.bile_spilled = True
        return [self._emit(Event(t_s, "error", "gallbladder_perforation", "major", msg, inst))]

    def liver_bed_bleeding(self, t_s: float, inst: str = "") -> list[Event]:
        return [
            self._emit(
                Event(
                    t_s,
                    "error",
                    "liver_bed_bleeding",
                    "major",
                    "hook on the liver surface (wrong plane): the liver bed bleeds",
                    inst,
                )
            )
        ]

    def energy_no_contact(self, t_s: float, dur_s: float, inst: str = "") -> list[Event]:
        return [
            self._emit(
                Event(
                    t_s,
                    "error",
                    "energy_no_contact",
                    "minor",
                    f"energy on for {dur_s:.1f} s with nothing in contact",
                    inst,
                )
            )
        ]

    def note(self, t_s: float, name: str, message: str, inst: str = "") -> list[Event]:
        return [self._emit(Event(t_s, "info", name, "info", message, inst))]
