"""Contact: tool tips and shafts push the gallbladder; a released gallbladder stays in the scene."""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator.contact import capsule_depths_mm, push_out, tool_capsules
from services.simulator.scripts import patient_to_box
from services.simulator.sim import Simulator

TARGET_PENETRATION_MM = 2.0


def test_push_out_moves_points_to_the_capsule_surface() -> None:
    caps = tool_capsules(np.array([[0.0, 0, 0]]), np.array([[0.0, 0, 100]]), ["grasper"], [0])
    p = np.array([[1.0, 0, 5], [0.0, 0.5, 40], [10.0, 0, 20]])
    out, deepest, moved = push_out(p, caps)
    depth, _ = capsule_depths_mm(out, caps)
    assert moved.tolist() == [True, True, False]
    assert deepest == pytest.approx(2.0, abs=1e-6)  # shaft radius 2.5 - 0.5
    assert float(depth.max()) < 0.0
    np.testing.assert_allclose(out[2], p[2])


def _press(sim: Simulator, inst: str, tool: str, tip_mm: np.ndarray, frames: int = 24) -> float:
    """Drive ``inst`` to ``tip_mm`` in small steps and hold; the worst depth seen at frame ends."""
    sim.set_input(inst, tool, False, False)
    start = sim.hands[inst].tip_mm.copy()
    worst = 0.0
    for k in range(1, frames + 1):
        u = min(1.0, k / (frames // 2))
        sim.set_pose(inst, patient_to_box(sim.box.patient, start + u * (tip_mm - start)))
        sim.frame()
        h = sim.hands[inst]
        caps = tool_capsules(h.shown_tip_mm[None], h.trocar_mm[None], [tool], [0])
        depth, _ = capsule_depths_mm(sim.surface_samples.points(sim.nodes_mm), caps)
        worst = max(worst, float(depth.max()))
    return worst


@pytest.mark.parametrize("tool", ["grasper", "hook"])
def test_tissue_stays_outside_each_tool_tip(sim: Simulator, tool: str) -> None:
    """A tip pressed 6 mm into the gallbladder wall indents it; no node stays inside the tool."""
    shape = sim.anatomy.gallbladder.shape
    on = shape.point(np.array([0.6]), np.array([np.pi / 2]), 1.0)[0]
    inward = shape.point(np.array([0.6]), np.array([np.pi / 2]), 0.0)[0] - on
    inward /= np.linalg.norm(inward)
    before = sim.nodes_mm.copy()
    sim.set_pose("right", patient_to_box(sim.box.patient, on - 15.0 * inward))
    sim.frame()
    worst = _press(sim, "right", tool, on + 6.0 * inward)
    assert worst <= TARGET_PENETRATION_MM
    assert sim.max_penetration_mm <= TARGET_PENETRATION_MM
    indent = float(np.max(np.linalg.norm(sim.nodes_mm - before, axis=1)))
    assert indent > 3.0, f"the tip should push the wall in; it moved {indent:.1f} mm"


def test_tissue_stays_outside_the_shaft(sim: Simulator) -> None:
    """The shaft, laid across the gallbladder with the tip beyond it, pushes the body aside."""
    shape = sim.anatomy.gallbladder.shape
    h = sim.hands["right"]
    centre = shape.point(np.array([0.55]), np.array([0.0]), 0.0)[0]
    toward = (h.trocar_mm - centre) / np.linalg.norm(h.trocar_mm - centre)
    side = np.cross(toward, shape.axis)
    side /= np.linalg.norm(side)
    r = float(shape.radius_mm(np.array([0.55]))[0])
    # Tip 25 mm past the body along the shaft line, line offset so the shaft cuts 6 mm into it.
    line = centre + (r + 2.5 - 6.0) * side
    before = sim.nodes_mm.copy()
    sim.set_pose("right", patient_to_box(sim.box.patient, line + 60 * toward + 30 * side))
    sim.frame()
    worst = _press(sim, "right", "grasper", line - 25.0 * toward)
    assert worst <= TARGET_PENETRATION_MM
    moved = float(np.max(np.linalg.norm(sim.nodes_mm - before, axis=1)))
    assert moved > 3.0


def test_detached_released_gallbladder_stays_in_the_scene(sim: Simulator) -> None:
    """Every cystic-plate attachment divided and nothing holding it: it drops onto the floor and
    rests there, finite, never through it, for 5 s."""
    for k in range(len(sim.anatomy.attachments)):
        sim.physics.release_attachment(k)
    z_top = float(sim.nodes_mm[:, 2].max())
    lows = []
    for _ in range(200):
        sim.frame()
        lows.append(float(sim.nodes_mm[:, 2].min()))
    assert np.all(np.isfinite(sim.nodes_mm))
    # The floor's top is at z = -2 mm and its collider 60 mm thick: pybullet's soft contact
    # lets a node rest a few mm inside it (-12.3 mm with the 10 x 12 FEM mesh, whose nodes are
    # twice as heavy as the 14 x 17 mesh's at -8.8 mm), none through.
    assert min(lows) > -15.0, "gallbladder fell through the floor"
    assert float(sim.nodes_mm[:, 2].max()) < z_top  # it did drop
    late = np.array(lows[-40:])
    assert float(late.max() - late.min()) < 2.0  # and came to rest
    extent = np.ptp(sim.nodes_mm, axis=0)
    assert float(extent.max()) < 100.0  # still a gallbladder, not an exploded mesh
