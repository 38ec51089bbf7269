"""The instruments as the trainee sees them: 5 mm tools whose jaws follow the jaw input, and clips
that stay where they were applied (``services/simulator/instruments.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator import instruments as ins
from services.simulator.contact import SHAFT_RADIUS_MM, TIP_LENGTH_MM, TIP_RADIUS_MM
from services.simulator.scope import Laparoscope
from services.simulator.scripts import patient_to_box
from services.simulator.sim import Simulator


def _axis_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)  # type: ignore[no-any-return]


@pytest.mark.parametrize("kind", ins.KINDS)
def test_closed_tool_fits_its_contact_capsules(kind: str) -> None:
    """Closed, what is drawn is within 1 mm of the contact model's tip and shaft capsules."""
    rot = ins.frame_from(np.array([0.3, 1.0, -0.6]), np.array([0.0, -1.0, 0.5]))
    tip = np.array([5.0, 10.0, 20.0])
    parts = [ins.hook_mesh(), ins.hook_sleeve_mesh()] if kind == "hook" else [ins.clevis_mesh()]
    world = [m.vertices_mm @ rot.T + tip for m in parts]
    if kind != "hook":
        up, low = ins.jaw_rotations(rot, 0.0)
        hinge = tip - ins.HINGE_MM * rot[:, 2]
        for side, r in ((1.0, up), (-1.0, low)):
            mesh = {
                "grasper": ins.grasper_jaw,
                "clipper": ins.clipper_jaw,
                "scissors": ins.scissor_blade,
            }[kind](side)
            world.append(mesh.vertices_mm @ r.T + hinge)
    pts = np.concatenate(world)
    back = tip - TIP_LENGTH_MM * rot[:, 2]
    far = tip - 300.0 * rot[:, 2]
    along = (pts - tip) @ rot[:, 2]
    in_tip = along > -TIP_LENGTH_MM
    d_tip = _axis_distance(pts[in_tip], tip, back)
    d_shaft = _axis_distance(pts[~in_tip], back, far)
    assert d_tip.max() <= TIP_RADIUS_MM[kind] + 1.0, (kind, d_tip.max())
    assert d_shaft.max() <= SHAFT_RADIUS_MM + 0.25, (kind, d_shaft.max())
    assert along.max() <= 1.0  # nothing reaches past the tip capsule's cap
    # The tip really is a tool: the closed jaws reach the tip point and fill the capsule's width.
    assert along.max() >= -0.6
    assert d_tip.max() >= 1.2


def test_jaw_angle_moves_at_hand_speed() -> None:
    a = ins.OPEN_DEG["grasper"]
    for _ in range(12):  # 50 ms
        a = ins.step_angle(a, 0.0, 1.0 / 240.0)
    assert a == pytest.approx(ins.OPEN_DEG["grasper"] - ins.JAW_SPEED_DEG_S * 0.05, abs=1e-6)
    for _ in range(240):
        a = ins.step_angle(a, 0.0, 1.0 / 240.0)
    assert a == 0.0


def _side_on(sim: Simulator) -> tuple[np.ndarray, np.ndarray]:
    """A close scope, and a grasper held across its view (shaft from the image's left, at right
    angles to the view axis), so the jaws open in the image plane: (tip, trocar)."""
    target = sim.anatomy.view_target_mm + np.array([0.0, 0.0, 30.0])
    cam = Laparoscope.aimed_at(target, view_distance_mm=45.0)
    sim.camera = cam
    sim.physics.view_dir = cam.view_dir
    sim.physics.set_liver_edge(1.0)  # rolled up, as the assistant holds it: not in front
    return target, target - 200.0 * cam.right_dir


def _jaws_angle_in_image_deg(sim: Simulator, inst: str) -> float:
    """The angle between the two jaws' principal axes in the segmentation image."""
    frame = sim.render_frame(segmentation=True)
    assert frame.instances is not None
    axes = []
    for b in sim.physics.instrument_set.items[inst].jaws["grasper"]:
        ys, xs = np.nonzero(frame.instances == b)
        assert len(xs) > 100, f"jaw body {b}: {len(xs)} px"
        pts = np.column_stack([xs, ys]).astype(float)
        _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
        axes.append(vt[0])
    c = abs(float(axes[0] @ axes[1]))
    return float(np.degrees(np.arccos(min(c, 1.0))))


def test_grasper_jaws_in_the_image_follow_the_grasp_input(sim: Simulator) -> None:
    inst = "left"
    ph = sim.physics
    tip, trocar = _side_on(sim)
    ph.set_tool(inst, "grasper", tip, trocar, False)
    opened = _jaws_angle_in_image_deg(sim, inst)
    assert ph.instrument_set.jaw_angle_deg(inst) == ins.OPEN_DEG["grasper"]
    # Half-way: the physics steps of 58 ms after the jaw input closed.
    n = round(0.058 / ph.dt_s)
    for _ in range(n):
        ph.set_tool(inst, "grasper", tip, trocar, True)
    half_deg = ph.instrument_set.jaw_angle_deg(inst)
    assert half_deg == pytest.approx(ins.OPEN_DEG["grasper"] - n * ins.JAW_SPEED_DEG_S * ph.dt_s)
    half = _jaws_angle_in_image_deg(sim, inst)
    for _ in range(40):
        ph.set_tool(inst, "grasper", tip, trocar, True)
    assert ph.instrument_set.jaw_angle_deg(inst) == 0.0
    closed = _jaws_angle_in_image_deg(sim, inst)
    # Seen side-on, the jaws part by twice each jaw's angle. The principal axis of a half-round
    # jaw leans a few degrees off its gripping face, hence the tolerance.
    got = (opened, half, closed)
    assert opened == pytest.approx(2 * ins.OPEN_DEG["grasper"], abs=8.0), got
    assert half == pytest.approx(2 * half_deg, abs=8.0), got
    assert closed < 8.0, got
    assert closed + 10.0 < half < opened - 10.0, got


def test_a_clip_applied_stays_on_the_duct_and_in_the_image(sim: Simulator) -> None:
    inst = "right"
    h = sim.hands[inst]
    duct = sim.now.structure("cystic_duct")
    p = duct.point_at(0.45)
    u = (h.trocar_mm - p) / np.linalg.norm(h.trocar_mm - p)
    tip = p - 4.5 * u  # the jaws straddle the duct, as the expert places them
    mapping = sim.box.patient
    sim.set_input(inst, "clipper", False, False)
    above = p + np.array([0.0, -6.0, 8.0])
    sim.set_pose(inst, patient_to_box(mapping, above))
    for _ in range(4):
        sim.frame()
    sim.set_pose(inst, patient_to_box(mapping, tip))
    for _ in range(8):
        sim.frame()
    legs = sim.physics.instrument_set.items[inst].clip_legs
    assert set(legs) <= sim.physics.instrument_set.items[inst].shown  # a clip is loaded
    n_marks = len(sim.physics.marks)
    sim.set_input(inst, "clipper", True, False)
    sim.frame()
    assert sim.task.records["cystic_duct"].clips_s, "no clip on the duct"
    clips = [b for b, k in sim.physics.mark_kinds.items() if k == "clip"]
    assert len(clips) == 1 and len(sim.physics.marks) == n_marks + 1
    assert not set(legs) & sim.physics.instrument_set.items[inst].shown  # the applier fired it
    pos0, _ = sim.physics.c.getBasePositionAndOrientation(clips[0])
    assert np.linalg.norm(np.asarray(pos0) * 1e3 - p) < duct.radius_mm + 1.0

    def clip_px() -> int:
        frame = sim.render_frame(segmentation=True)
        assert frame.classes is not None and frame.instances is not None
        from services.simulator.render import CLASS_ID

        assert ((frame.classes == CLASS_ID["clip"]) == (frame.instances == clips[0])).all()
        return int((frame.instances == clips[0]).sum())

    # Take the applier away, open it (it reloads): the clip stays on the duct and in view.
    sim.set_pose(inst, patient_to_box(mapping, above + np.array([0.0, -10.0, 10.0])))
    for _ in range(3):
        sim.frame()
    sim.set_input(inst, "clipper", False, False)
    for _ in range(40):  # 1 s
        sim.frame()
    assert set(legs) <= sim.physics.instrument_set.items[inst].shown
    n_px = clip_px()
    assert n_px > 40, n_px
    pos1, _ = sim.physics.c.getBasePositionAndOrientation(clips[0])
    # Where it was applied, within what the settling tissue carries the duct (and it) in 1 s.
    assert np.allclose(np.asarray(pos1) * 1e3, np.asarray(pos0) * 1e3, atol=0.3)
    # Traction moves the duct: the clip rides on it (the chain is re-posed as the neck moves).
    idx = sim.now.structure_index("cystic_duct")
    shift = np.array([-3.0, 1.5, 2.0])
    sim.physics.move_structure(idx, sim.now.structures[idx].points_mm + shift)
    pos2, _ = sim.physics.c.getBasePositionAndOrientation(clips[0])
    assert np.allclose(np.asarray(pos2) * 1e3, np.asarray(pos1) * 1e3 + shift, atol=0.3)


def test_a_grasper_closed_on_the_wall_holds_its_jaws_apart_by_the_tissue(sim: Simulator) -> None:
    from services.simulator.scripts import grip_point_mm

    inst = "left"
    h = sim.hands[inst]
    grip = grip_point_mm(sim.anatomy, h.trocar_mm)
    sim.set_input(inst, "grasper", False, False)
    sim.set_pose(inst, patient_to_box(sim.box.patient, grip))
    for _ in range(6):
        sim.frame()
    assert sim.physics.instrument_set.jaw_angle_deg(inst) == ins.OPEN_DEG["grasper"]
    sim.set_input(inst, "grasper", True, False)
    for _ in range(8):  # 0.2 s
        sim.frame()
    assert h.grasped.size > 0, "nothing grasped"
    assert sim.physics.instrument_set.jaw_angle_deg(inst) == ins.GRASP_DEG
    # Let go: the jaws open again.
    sim.set_input(inst, "grasper", False, False)
    for _ in range(8):
        sim.frame()
    assert sim.physics.instrument_set.jaw_angle_deg(inst) == ins.OPEN_DEG["grasper"]
