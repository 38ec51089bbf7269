"""Task-model rules on scene facts and actions (pure, no physics)."""

from __future__ import annotations

import numpy as np

from services.simulator.metrics import motion_metrics
from services.simulator.task_model import StructureInfo, TaskModel, criteria_met, scene_facts

STRUCTS = (
    StructureInfo("cystic_duct", "duct", True, False, "cystic duct"),
    StructureInfo("cystic_artery", "artery", True, False, "cystic artery"),
    StructureInfo("common_bile_duct", "duct", False, True, "common bile duct"),
    StructureInfo("right_hepatic_artery", "artery", False, True, "right hepatic artery"),
)
COVERS = np.array([0, 0, 1, 1, 3, -1, -1, -1, -1, -1])
LOWER = np.array([True, True, True, False, False, False])


def _facts(divided: np.ndarray, released: np.ndarray):  # type: ignore[no-untyped-def]
    return scene_facts(STRUCTS, COVERS, divided, LOWER, released)


def _ready(tm: TaskModel) -> None:
    tm.update(1.0, _facts(np.ones(10, bool), np.array([1, 1, 1, 0, 0, 0], bool)))


def test_criteria_follow_the_scene_state() -> None:
    """Each criterion flips exactly when its geometric condition holds."""
    none = _facts(np.zeros(10, bool), np.zeros(6, bool))
    assert criteria_met(none) == dict.fromkeys(criteria_met(none), False)
    only_duct = np.array([1, 1, 0, 0, 0, 1, 1, 1, 1, 1], bool)
    f = _facts(only_duct, np.zeros(6, bool))
    assert f.seen_entering == ("cystic_duct",) and f.hidden_entering == ("cystic_artery",)
    assert not criteria_met(f)["two_structures"]
    f = _facts(np.ones(10, bool), np.array([1, 1, 0, 0, 0, 0], bool))
    assert criteria_met(f) == {
        "triangle_cleared": True,
        "lower_third_off_plate": False,
        "two_structures": True,
    }
    f = _facts(np.ones(10, bool), np.array([1, 1, 1, 0, 0, 0], bool))
    assert all(criteria_met(f).values())


def test_premature_cvs_timeout_is_an_error_and_a_correct_one_confirms() -> None:
    tm = TaskModel(STRUCTS)
    ev = tm.cvs_timeout(0.5)
    assert ev[0].name == "premature_cvs" and ev[0].severity == "major" and not tm.cvs_confirmed
    _ready(tm)
    assert (
        tm.cvs_timeout(2.0)[0].name == "cvs_confirmed"
        and tm.cvs_confirmed
        and tm.phase == "clipping"
    )


def test_clip_and_cut_before_cvs_are_flagged() -> None:
    tm = TaskModel(STRUCTS)
    names = [e.name for e in tm.clip(1.0, "cystic_duct", 0.6)]
    assert "clip_before_cvs" in names
    _ready(tm)  # criteria met but no time-out declared: still before CVS
    names = [e.name for e in tm.cut(2.0, "cystic_duct", 0.3)]
    assert "cut_before_cvs" in names
    assert "no CVS time-out" in next(e.message for e in tm.errors if e.name == "cut_before_cvs")


def test_common_bile_duct_clip_cut_or_burn_is_critical() -> None:
    for act in ("clip", "cut", "burn"):
        tm = TaskModel(STRUCTS)
        _ready(tm)
        tm.cvs_timeout(1.5)
        ev = (
            tm.burn(2.0, "common_bile_duct")
            if act == "burn"
            else getattr(tm, act)(2.0, "common_bile_duct", 0.5)
        )
        crit = [e for e in ev if e.severity == "critical"]
        assert crit and crit[0].name == "bile_duct_injury", act
        # A bile-duct injury fails the case: no score above 0, and the completion says so.
        assert tm.n_critical == 1 and tm.failed and tm.score == 0.0


def test_artery_cut_needs_two_patient_side_clips() -> None:
    """Cutting with fewer than two clips beyond the cut (patient side) bleeds; with two it does not."""
    tm = TaskModel(STRUCTS)
    _ready(tm)
    tm.cvs_timeout(1.5)
    tm.clip(2.0, "cystic_artery", 0.2)  # specimen side only
    assert [e.name for e in tm.cut(3.0, "cystic_artery", 0.4) if e.kind == "error"] == ["bleeding"]
    tm2 = TaskModel(STRUCTS)
    _ready(tm2)
    tm2.cvs_timeout(1.5)
    for s in (0.55, 0.7, 0.2):
        tm2.clip(2.0, "cystic_artery", s)
        tm2.clip(2.0, "cystic_duct", s)
    assert not [e for e in tm2.cut(3.0, "cystic_artery", 0.4) if e.kind == "error"]
    ev = tm2.cut(3.5, "cystic_duct", 0.4)
    assert "cystic_structures_divided" in [e.name for e in ev] and tm2.phase == "bed_dissection"
    tm2.update(5.0, _facts(np.ones(10, bool), np.ones(6, bool)))
    assert tm2.complete and tm2.phase == "complete" and tm2.score == 100.0


def test_burns_off_target_perforation_and_vascular_injury() -> None:
    tm = TaskModel(STRUCTS)
    assert tm.burn(1.0, "liver")[0].name == "energy_off_target"
    assert tm.perforation(2.0, 0.5)[0].name == "gallbladder_perforation"
    _ready(tm)
    tm.cvs_timeout(2.5)
    assert [e.name for e in tm.cut(3.0, "right_hepatic_artery", 0.5) if e.kind == "error"] == [
        "vascular_injury"
    ]
    assert tm.n_critical == 1


def test_motion_metrics_of_a_known_path() -> None:
    """A 100 mm straight minimum-jerk reach then a 1 s rest: length, one movement, idle time."""
    t = np.arange(0, 3.0, 1 / 30)
    u = np.clip(t / 2.0, 0, 1)
    s = 100 * (10 * u**3 - 15 * u**4 + 6 * u**5)
    p = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    m = motion_metrics(t, p)
    assert (
        m["path_length_mm"] == np.float64(m["path_length_mm"])
        and abs(m["path_length_mm"] - 100) < 0.5
    )
    assert m["n_movements"] == 1
    assert 0.9 < m["idle_time_s"] < 1.4
    jittery = p + np.random.default_rng(0).normal(0, 0.5, p.shape)
    assert motion_metrics(t, jittery)["smoothness"] < m["smoothness"] - 3
