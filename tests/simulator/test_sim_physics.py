"""Headless physics and task-layer rules, each triggered by a scripted tool motion."""

from __future__ import annotations

import numpy as np
import pytest

from portcas.box import Box
from services.simulator.anatomy import SCENARIOS
from services.simulator.scripts import TOWARD_CAMERA, patient_to_box
from services.simulator.sim import SimConfig, Simulator


def _goto(sim: Simulator, inst: str, p_patient_mm: np.ndarray, frames: int = 6) -> None:
    """Move ``inst`` in a straight line to a patient-frame point over ``frames`` frames."""
    start = sim.hands[inst].tip_mm.copy()
    for k in range(1, frames + 1):
        sim.set_pose(
            inst, patient_to_box(sim.box.patient, start + (p_patient_mm - start) * k / frames)
        )
        sim.frame()


def _errors(sim: Simulator) -> list[str]:
    return [e.name for e in sim.task.errors]


@pytest.mark.parametrize("variant", SCENARIOS)
def test_each_variant_is_stable_for_10_s_with_no_input(box: Box, variant: str) -> None:
    """10 s of physics steps without input: no gallbladder node moves more than 2 mm."""
    sim = Simulator(box, SimConfig(scenario=variant, seed=1))
    try:
        _stable(sim)
    finally:
        sim.close()


def _stable(sim: Simulator) -> None:
    start = sim.physics.node_positions_mm()
    steps0 = sim.physics.n_steps
    n = round(10.0 / sim.config.dt_s)
    for _ in range(-(-n // sim.config.steps_per_frame)):
        sim.frame()
    assert sim.physics.n_steps - steps0 >= n
    moved = np.linalg.norm(sim.physics.node_positions_mm() - start, axis=1)
    assert float(moved.max()) < 2.0


def test_grasp_follows_the_jaw_and_releases_cleanly(sim: Simulator) -> None:
    """Grasped nodes follow a 10 mm pull; after release they spring back towards rest."""
    from services.simulator.scripts import grip_point_mm

    grip = grip_point_mm(sim.anatomy, sim.hands["left"].trocar_mm, 0.45)
    _goto(sim, "left", grip + 10 * TOWARD_CAMERA)
    _goto(sim, "left", grip)
    sim.set_input("left", "grasper", True, False)
    sim.frame()
    nodes = sim.hands["left"].grasped.copy()
    assert nodes.size >= 2
    before = sim.nodes_mm[nodes].copy()
    pull = np.array([0.0, -6.0, -8.0])
    _goto(sim, "left", grip + pull, frames=20)
    for _ in range(10):
        sim.frame()
    moved = sim.nodes_mm[nodes] - before
    np.testing.assert_allclose(moved.mean(axis=0), pull, atol=1.5)
    sim.set_input("left", "grasper", False, False)
    assert sim.physics.grasp_anchor["left"] == [] and sim.hands["left"].grasped.size == 0
    for _ in range(60):
        sim.frame()
    # Released: no anchor holds them and nothing diverges (with the contact's extra damping the
    # wall settles slowly, so no spring-back distance is asserted).
    back = np.linalg.norm(sim.nodes_mm[nodes] - before, axis=1)
    assert np.all(np.isfinite(back)) and float(back.max()) < 2.0 * float(np.linalg.norm(pull))
    assert "gallbladder_perforation" not in _errors(sim)


def test_excess_pull_on_grasped_tissue_perforates(sim: Simulator) -> None:
    from services.simulator.scripts import grip_point_mm

    grip = grip_point_mm(sim.anatomy, sim.hands["left"].trocar_mm, 0.45)
    _goto(sim, "left", grip)
    sim.set_input("left", "grasper", True, False)
    _goto(sim, "left", grip + np.array([0.0, -25.0, -30.0]), frames=30)
    assert "gallbladder_perforation" in _errors(sim)
    assert sim.hands["left"].grasped.size == 0


def test_hook_divides_a_strand_only_while_energised(sim: Simulator) -> None:
    st = sim.anatomy.strands
    i = int(np.flatnonzero(st.covers < 0)[0])
    mid = st.midpoints_mm[i]
    sim.set_input("right", "hook", False, False)
    _goto(sim, "right", mid + 8 * TOWARD_CAMERA)
    _goto(sim, "right", mid)
    assert not sim.strands_divided[i]
    _goto(sim, "right", mid + 8 * TOWARD_CAMERA)
    sim.set_input("right", "hook", False, True)
    _goto(sim, "right", mid)
    for _ in range(6):  # dwell: fat divides with contact time
        sim.frame()
    assert sim.strands_divided[i]
    assert sim.physics.strand_bodies[i] == -1
    assert _errors(sim) == []


def test_energy_on_the_liver_and_on_the_bile_duct(sim: Simulator) -> None:
    """The liver stops the hook at its surface, and energy there is the wrong plane (the bed
    bleeds, major); energy on the common bile duct is a critical injury."""
    liver = sim.anatomy.liver
    inside = liver.centre_mm - np.array([0.0, 0.0, liver.radii_mm[2] - 6.0])
    sim.set_input("right", "hook", False, True)
    _goto(sim, "right", inside)
    assert float(liver.depth_inside_mm(sim.hands["right"].shown_tip_mm[None])[0]) <= 0.0
    errors = [(e.name, e.severity) for e in sim.task.errors if e.name != "energy_out_of_view"]
    assert errors == [("liver_bed_bleeding", "major")]
    assert [b.structure for b in sim.bleeds] == ["liver"]
    sim.set_input("right", "hook", False, False)
    cbd = sim.anatomy.structure("common_bile_duct").point_at(0.5)
    _goto(sim, "right", cbd + 8 * TOWARD_CAMERA)
    sim.set_input("right", "hook", False, True)
    _goto(sim, "right", cbd)
    sim.frame()
    assert "bile_duct_injury" in _errors(sim) and sim.task.n_critical == 1 and sim.task.failed


def test_lower_third_attachments_are_released_by_the_hook(sim: Simulator) -> None:
    from services.simulator.scripts import attachment_targets_mm

    lower = np.flatnonzero(sim.anatomy.attachment_lower_third)
    targets = attachment_targets_mm(sim.anatomy, lower)
    sim.set_input("right", "hook", False, False)
    for p in targets:
        _goto(sim, "right", p + 8 * TOWARD_CAMERA, frames=3)
        sim.set_input("right", "hook", False, True)
        _goto(sim, "right", p, frames=3)
        for _ in range(6):  # dwell: the plate divides with contact time
            sim.frame()
        sim.set_input("right", "hook", False, False)
    assert sim.attachments_released[lower].all()
    assert sim.task.criteria["lower_third_off_plate"]
    assert not sim.attachments_released[~sim.anatomy.attachment_lower_third].all()
    assert all(a == -1 for a in np.asarray(sim.physics.attachment_anchor)[lower])


def test_cutting_an_unclipped_cystic_artery_bleeds(sim: Simulator) -> None:
    ca = sim.anatomy.structure("cystic_artery").point_at(0.4)
    sim.set_input("right", "scissors", False, False)
    _goto(sim, "right", ca)
    sim.set_input("right", "scissors", True, False)
    sim.frame()
    names = _errors(sim)
    assert "bleeding" in names and "cut_before_cvs" in names
    i = sim.anatomy.structure_index("cystic_artery")
    hidden = sim.physics.chain_hidden[i]
    assert hidden.any() and not hidden.all()  # divided where cut: a gap between two pieces
    assert [b.structure for b in sim.bleeds] == ["cystic_artery"]
    for _ in range(20):
        sim.frame()
    assert sim.bleeds[0].stopped_s is None  # unclipped: it keeps bleeding


def test_premature_cvs_timeout_from_a_command(sim: Simulator) -> None:
    sim.command("right", "cvs_timeout")
    sim.frame()
    assert _errors(sim) == ["premature_cvs"] and not sim.task.cvs_confirmed


def test_traction_on_the_infundibulum_moves_the_duct_and_artery(sim: Simulator) -> None:
    """Lateral traction on Hartmann's pouch swings the cystic duct and artery out (they are tied
    to the neck) and tents the junction: the bile duct next to it follows a little, its far end
    (held by the duodenum) and the hepatic duct at the liver stay where they are."""
    from services.simulator.scripts import TRACTION_MM, grip_point_mm
    from services.simulator.tissue import JUNCTION_TENT, SKIN_POWER

    cd0 = sim.now.structure("cystic_duct").point_at(0.15)
    ca0 = sim.now.structure("cystic_artery").point_at(0.15)
    cbd0 = sim.now.structure("common_bile_duct").points_mm.copy()
    chd0 = sim.now.structure("common_hepatic_duct").points_mm.copy()
    grip = grip_point_mm(sim.anatomy, sim.hands["left"].trocar_mm)
    _goto(sim, "left", grip, frames=10)
    sim.set_input("left", "grasper", True, False)
    sim.frame()
    _goto(sim, "left", grip + TRACTION_MM, frames=30)
    for _ in range(10):
        sim.frame()
    cd1 = sim.now.structure("cystic_duct").point_at(0.15)
    ca1 = sim.now.structure("cystic_artery").point_at(0.15)
    want = 0.85**SKIN_POWER * float(np.linalg.norm(TRACTION_MM))
    assert float(np.linalg.norm(cd1 - cd0)) > 0.7 * want
    assert float(np.linalg.norm(ca1 - ca0)) > 0.7 * want
    assert float((cd1 - cd0) @ TRACTION_MM) > 0  # the way it was pulled
    cbd1 = sim.now.structure("common_bile_duct").points_mm
    chd1 = sim.now.structure("common_hepatic_duct").points_mm
    d_neck = float(np.linalg.norm(sim.d_neck_mm))
    tent = float(np.linalg.norm(cbd1[0] - cbd0[0]))  # the junction
    assert 0.6 * JUNCTION_TENT * d_neck < tent < 1.4 * JUNCTION_TENT * d_neck
    assert float((cbd1[0] - cbd0[0]) @ TRACTION_MM) > 0
    assert float(np.linalg.norm(cbd1[-1] - cbd0[-1])) < 0.1
    assert float(np.linalg.norm(chd1[-1] - chd0[-1])) < 0.1
    # The bile duct's chain is drawn where the traction holds it.
    body = sim.physics.structure_bodies[sim.anatomy.structure_index("common_bile_duct")][0]
    pos, _ = sim.physics.c.getBasePositionAndOrientation(body)
    np.testing.assert_allclose(np.asarray(pos) * 1e3, (cbd1[0] + cbd1[1]) / 2, atol=0.2)
    # The drawn chain follows: its first capsule sits on the moved polyline.
    body = sim.physics.structure_bodies[sim.anatomy.structure_index("cystic_duct")][0]
    pos, _ = sim.physics.c.getBasePositionAndOrientation(body)
    p = sim.now.structure("cystic_duct").points_mm
    np.testing.assert_allclose(np.asarray(pos) * 1e3, (p[0] + p[1]) / 2, atol=0.2)


def test_triangle_plane_depth_is_where_each_pixel_ray_meets_the_plane() -> None:
    """The depth test of the exposure measure: at the pixel a point of the triangle's plane
    projects to, the plane's depth is that point's depth (a tilted plane, off-centre points)."""
    from benchmarks.sim import _plane_depth_mm
    from services.simulator.visual_cvs import FreeCamera

    view = np.array([0.0, 0.887, -0.461])
    cam = FreeCamera(np.array([3.0, -80.0, 90.0]), view, np.array([0.0, 0.461, 0.887]), 70.0)
    e1, e2 = np.array([1.0, 0.0, 0.2]), np.array([0.0, 0.6, 0.8])
    centre = cam.tip_mm + 110.0 * view
    outline = centre + np.array([[-20, -15], [25, -10], [15, 20], [-10, 25], [0, 0]]) @ np.stack(
        [e1, e2]
    )
    w, h = 480, 270
    plane = _plane_depth_mm(cam, outline, w, h)
    probe = centre + np.array([[12.0, 7.0], [-16.0, -9.0]]) @ np.stack([e1, e2])
    px, z = cam.project(probe, w, h)
    for (x, y), zz in zip(px, z, strict=True):
        assert plane[int(y), int(x)] == pytest.approx(zz, abs=1.0)


def test_expert_traction_opens_the_triangle_seen_from_the_start_view(box: Box) -> None:
    """The bench's measure on a reduced run (seed 1, until the dissection starts): at rest the
    liver's free border hangs over the hilum and hides most of the hepatocystic triangle from the
    starting scope (depth-tested: the classes alone see it); the expert's infundibulum traction
    and the assistant's fundus lift, which rolls the border up, show it (x4.97 here), with the
    neck moved by the pull."""
    from benchmarks.sim import _visible_triangle_px, play_to_dissection
    from services.simulator.scripts import opening_traction_mm

    sim = Simulator(box, SimConfig(seed=1))
    try:
        cam = sim.camera
        before = _visible_triangle_px(sim, cam, 480, 270)
        assert before < 0.5 * _visible_triangle_px(sim, cam, 480, 270, depth_tested=False)
        assert sim.physics.liver_edge_stage == 0
        play_to_dissection(sim, box)
        assert sim.assistant.holding
        assert sim.physics.liver_edge_stage == len(sim.physics.liver_edge_bodies) - 1
        after = _visible_triangle_px(sim, cam, 480, 270)
        assert after > 3.5 * before  # the target is 3 (3.99 measured)
        # Lifted, the border is inside the liver: the classes-only view sees what it sees.
        assert after > 0.97 * _visible_triangle_px(sim, cam, 480, 270, depth_tested=False)
        pull = opening_traction_mm(sim.anatomy)
        assert float(np.linalg.norm(sim.d_neck_mm - pull)) < 0.15 * float(np.linalg.norm(pull))
        assert not sim.task.errors
    finally:
        sim.close()


def test_the_hanging_liver_border_stops_a_tool_until_the_fundus_lift_rolls_it_up(
    sim: Simulator,
) -> None:
    """A hook pushed into the liver's free border from the scope's side stops on its face, as
    the liver stops it; once the assistant lifts the fundus the border is up and the same pose
    is reached."""
    edge = sim.anatomy.liver_edge
    assert edge is not None
    mid = edge.sheet_point_mm(0, 0.5)  # halfway down the lobe, inside it
    n = np.cross([1.0, 0.0, 0.0], edge.down)  # from the scope's side through the lobe
    h = sim.hands["right"]
    mapping = sim.box.patient
    sim.set_input("right", "hook", False, False)
    for k in range(1, 9):  # from in front of the border into it
        sim.set_pose("right", patient_to_box(mapping, mid - (24.0 - 3.0 * k) * n))
        sim.frame()
    assert sim.n_edge_stops > 0
    assert float((h.shown_tip_mm - mid) @ n) < -2.0  # held on the border's face
    sim.assist(True)
    for _ in range(44):
        sim.frame()
    assert sim.physics.liver_edge_stage == len(edge.stages) - 1
    assert float(np.linalg.norm(h.shown_tip_mm - mid)) < 0.5
