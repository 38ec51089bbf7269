"""The laparoscope's image: colours where the anatomy is, the standard LC orientation, the scope."""

from __future__ import annotations

import numpy as np

from portcas import wire
from portcas.box import Box
from services.simulator.render import CLASS_ID
from services.simulator.scope import Laparoscope
from services.simulator.sim import Simulator
from tests.simulator.scenes import dissect
from tests.simulator.tissue_colours import assert_tissue_colour


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def test_screenshot_colours_show_liver_gallbladder_and_fat_where_they_are(sim: Simulator) -> None:
    """Where the segmentation says liver, the pixels are red-brown; gallbladder pale grey-green;
    fat yellow; behind them bowel, not a flat floor; the liver's surface mottled, not smooth."""
    f = sim.render_frame(480, 270, segmentation=True)
    assert f.classes is not None
    rgb = f.rgb.astype(float)
    n = f.field.sum()
    seen = {}
    for name in ("liver", "gallbladder", "fat", "wall"):
        m = (f.classes == CLASS_ID[name]) & f.field
        seen[name] = m.sum() / n
        assert_tissue_colour(name, rgb[m])
    # At rest the liver's free border hangs over the triangle and hides most of its fat.
    assert seen["liver"] > 0.10 and seen["gallbladder"] > 0.02 and seen["fat"] > 0.005, seen
    assert seen["wall"] > 0.15, seen  # the backdrop fills the lower field
    # Mottled and wet, not a smooth dome: the liver's red varies from pixel to pixel by more
    # than the light's smooth fall-off accounts for (high-pass spread of the red channel).
    import cv2

    red = rgb[:, :, 0].astype(np.float32)
    detail = red - cv2.GaussianBlur(red, (0, 0), 4.0)
    inner = cv2.erode((f.classes == CLASS_ID["liver"]).astype(np.uint8), np.ones((9, 9)))
    assert float(np.std(detail[inner.astype(bool) & f.field])) > 4.0
    # Outside the scope's round field the frame is black (the optic's image is a circle).
    assert rgb[~f.field].mean() < 2.0
    for corner in (rgb[:30, :30], rgb[:30, -30:], rgb[-30:, :30], rgb[-30:, -30:]):
        assert corner.max() == 0


def test_default_view_is_the_standard_lc_orientation(sim: Simulator) -> None:
    """Liver above the gallbladder; the patient's right (-x) on the screen's left."""
    f = sim.render_frame(480, 270, segmentation=True)
    assert f.classes is not None
    liver = _centroid(f.classes == CLASS_ID["liver"])
    gb = _centroid(f.classes == CLASS_ID["gallbladder"])
    assert liver[1] < gb[1] - 20, (liver, gb)  # image rows grow downwards
    # Standard four-port layout: the gallbladder (patient's right) left of the common ducts.
    ducts = _centroid(
        (f.classes == CLASS_ID["common_hepatic_duct"]) | (f.classes == CLASS_ID["common_bile_duct"])
    )
    assert gb[0] < ducts[0] - 40, (gb, ducts)
    shape = sim.anatomy.gallbladder.shape
    fundus = shape.neck_mm + shape.length_mm * shape.axis
    cbd = sim.anatomy.structure("common_bile_duct").point_at(0.5)
    px_f, _ = sim.camera.project(np.array([fundus, cbd]), 480, 270)
    assert px_f[0, 0] < px_f[1, 0] - 60
    cam = sim.camera
    target = sim.anatomy.view_target_mm
    px, z = cam.project(np.array([target + [-40.0, 0, 0], target, target + [40.0, 0, 0]]), 480, 270)
    assert np.all(z > 0)
    assert px[0, 0] < px[1, 0] - 30 and px[2, 0] > px[1, 0] + 30  # patient's right on the left
    assert abs(cam.right_dir[2]) < 1e-9  # the horizon is level (the camera head is upright)
    # Cephalad and anterior is up: a point cephalad of the target sits higher.
    up, _ = cam.project(target + np.array([0.0, 30.0, 10.0]), 480, 270)
    assert up[0, 1] < px[1, 1] - 20


def test_scope_pivots_about_the_umbilical_port_and_the_optic_is_angled() -> None:
    target = np.array([0.0, 20.0, 30.0])
    cam = Laparoscope.aimed_at(target)
    # The 30° view axis passes through the target.
    d = target - cam.tip_mm
    assert np.degrees(np.arccos(d @ cam.view_dir / np.linalg.norm(d))) < 0.5
    assert abs(np.degrees(np.arccos(cam.view_dir @ cam.shaft_dir)) - 30.0) < 1e-6
    port = cam.port_mm.copy()
    for move in ((10.0, 0, 0, 0), (0, -8.0, 0, 0), (0, 0, 25.0, 0), (0, 0, 0, 90.0)):
        cam.move(*move)
        # The tip stays on the shaft line through the port, whatever the move.
        off = cam.tip_mm - port
        assert np.linalg.norm(np.cross(off, cam.shaft_dir)) < 1e-6
        assert abs(np.linalg.norm(off) - cam.depth_mm) < 1e-6
    # Rolling the angled optic turns the view about the shaft but keeps the horizon level.
    before = cam.view_dir.copy()
    cam.move(roll_deg=90.0)
    assert abs(before @ cam.shaft_dir - cam.view_dir @ cam.shaft_dir) < 1e-9
    assert np.linalg.norm(before - cam.view_dir) > 0.3
    assert abs(cam.right_dir[2]) < 1e-9


def _cvs_scene(sim: Simulator) -> None:
    """The dissected scene (the CVS scene), the triangle held open by traction on the
    infundibulum, settled for a few frames."""
    from services.simulator.scripts import hold_traction

    hold_traction(sim)
    dissect(sim)
    for _ in range(8):
        sim.frame()


def test_visual_criteria_flip_when_the_fat_over_the_triangle_is_restored(sim: Simulator) -> None:
    from services.simulator.visual_cvs import judge

    _cvs_scene(sim)
    seen = judge(sim, 480, 270)
    assert seen.criteria == {
        "triangle_cleared": True,
        "lower_third_off_plate": True,
        "two_structures": True,
    }, seen.summary()
    assert sorted(seen.seen_entering) == ["cystic_artery", "cystic_duct"]
    # Restore the fat lying over the cystic duct and artery: the photographs now show it.
    a = sim.anatomy
    for i in np.flatnonzero(
        np.isin(
            a.strands.covers, [a.structure_index("cystic_duct"), a.structure_index("cystic_artery")]
        )
    ):
        sim.physics.restore_strand(int(i))
    again = judge(sim, 480, 270)
    assert not again.criteria["two_structures"], again.summary()
    assert again.criteria["lower_third_off_plate"]
    # And the web across the window: the window is no longer clear.
    for i in np.flatnonzero(a.strands.covers < 0):
        sim.physics.restore_strand(int(i))
    third = judge(sim, 480, 270)
    assert not third.criteria["triangle_cleared"], third.summary()
    assert max(third.anterior.window_fat, third.posterior.window_fat) > 0.1
    # The doublet: two different photographs of the same moment.
    front, back = third.frames["anterior"].rgb, third.frames["posterior"].rgb
    assert front.shape == back.shape and np.mean(np.abs(front.astype(int) - back)) > 10


def test_energy_with_the_hook_out_of_view_is_an_error(sim: Simulator) -> None:
    from services.simulator.scripts import patient_to_box

    def energise_at(p_mm: np.ndarray) -> list[str]:
        sim.set_pose("right", patient_to_box(sim.box.patient, p_mm))
        sim.frame()
        sim.set_input("right", "hook", False, True)
        sim.frame()
        sim.set_input("right", "hook", False, False)
        sim.frame()
        return [e.name for e in sim.task.errors]

    # In view, in the open (nothing to burn): no error.
    free = sim.camera.look_at_mm(60.0)
    assert sim.in_view(free)
    assert "energy_out_of_view" not in energise_at(free)
    # Beside the field of view, well away from the anatomy: flagged once.
    off = sim.camera.tip_mm + 60.0 * sim.camera.view_dir + 80.0 * sim.camera.right_dir
    assert not sim.in_view(off)
    assert energise_at(off).count("energy_out_of_view") == 1


def test_assessment_mode_publishes_no_criteria(box: Box) -> None:
    """Assessment: sim/state has no criteria and no dissection progress, even with the CVS met;
    training publishes all three."""
    from services.simulator.node import SimulatorNode
    from services.simulator.sim import SimConfig

    for mode in ("assessment", "training"):
        s = Simulator(box, SimConfig(seed=1, settle_s=0.2, mode=mode))
        try:
            node = SimulatorNode(s, "box1")
            _cvs_scene(s)
            s.command("right", "cvs_timeout")  # judged by sight: confirmed
            state, events = node.tick()
            msg = wire.decode(wire.encode(state), wire.SimState)
            names = {e.name for e in events}
            if mode == "assessment":
                assert msg.criteria == {}
                assert not any("fraction" in k or "seen" in k for k in msg.metrics)
                assert not names & {"cvs_confirmed", "triangle_cleared", "hint"}
                assert msg.n_errors == 0 and msg.score == 100.0
            else:
                assert set(msg.criteria) == {
                    "triangle_cleared",
                    "lower_third_off_plate",
                    "two_structures",
                }
                assert all(msg.criteria.values())
            assert s.task.cvs_confirmed  # the time-out counts in both modes
        finally:
            s.close()


def test_assistant_holds_the_fundus_cephalad_and_the_scope_rolls_on_command(sim: Simulator) -> None:
    fundus = np.flatnonzero(sim.anatomy.gallbladder.t_axial > 0.86)
    before = sim.nodes_mm[fundus].mean(axis=0)
    sim.command("right", "assistant")
    for _ in range(50):
        sim.frame()
    moved = sim.nodes_mm[fundus].mean(axis=0) - before
    assert moved[1] > 3.5 and moved[2] > 1.0, moved  # cephalad and anterior, over the liver
    # The liver's free border rides up with the fundus, off the hilum.
    assert sim.physics.liver_edge_stage == len(sim.physics.liver_edge_bodies) - 1
    sim.command("right", "assistant")  # lets go
    assert not sim.assistant.holding
    sim.frame()
    assert sim.physics.liver_edge_stage == 0  # and falls back over it
    view = sim.camera.view_dir.copy()
    sim.command("right", "scope_roll", (45.0, 0.0, 0.0))
    assert np.linalg.norm(sim.camera.view_dir - view) > 0.1


def test_duct_and_artery_look_alike_and_nothing_highlights_the_common_bile_duct(
    sim: Simulator,
) -> None:
    """Dissected, the cystic duct, the cystic artery and the common bile duct show the same dull
    cream: no tube is told apart by its colour (the trap the trainee must see through)."""
    dissect(sim)
    sim.assist(True)  # the liver's border rolled up off the hilum with the fundus
    for _ in range(44):
        sim.frame()
    f = sim.render_frame(960, 540, segmentation=True)
    assert f.classes is not None
    rgb = f.rgb.astype(float)
    med = {}
    for name in ("cystic_duct", "cystic_artery", "common_bile_duct"):
        m = (f.classes == CLASS_ID[name]) & f.field
        assert m.sum() > 150, (name, m.sum())
        med[name] = np.median(rgb[m], axis=0)
    duct, artery, cbd = med["cystic_duct"], med["cystic_artery"], med["common_bile_duct"]
    assert np.all(np.abs(duct - artery) < 30), med
    assert np.all(cbd - duct < 25), med  # not brighter or more saturated than the cystic duct
    assert np.all(cbd - artery < 25), med
