"""The gallbladder answers as tissue late in a run: pybullet lets a resting soft body sleep about
2 s after it is built, and a sleeping body moves only where it is anchored."""

from __future__ import annotations

import numpy as np

from services.simulator.scripts import TOWARD_CAMERA, grip_point_mm, patient_to_box
from services.simulator.sim import Simulator

PULL_MM = np.array([0.0, -6.0, -8.0])  # 10 mm, towards the scope and caudal


def _goto(sim: Simulator, p_mm: np.ndarray, frames: int) -> None:
    start = sim.hands["left"].tip_mm.copy()
    for k in range(1, frames + 1):
        sim.set_pose("left", patient_to_box(sim.box.patient, start + (p_mm - start) * k / frames))
        sim.frame()


def test_late_grasp_pulls_the_neighbours_and_a_release_comes_to_rest(sim: Simulator) -> None:
    """After 4 s untouched (past the time pybullet puts the body to sleep), a 10 mm pull moves
    the free nodes within 15 mm of the grasp by a good part of the pull; released, the body
    stays finite and comes to rest."""
    for _ in range(160):  # 4 s without input
        sim.frame()
    grip = grip_point_mm(sim.anatomy, sim.hands["left"].trocar_mm, 0.45)
    _goto(sim, grip + 10 * TOWARD_CAMERA, 8)
    _goto(sim, grip, 8)
    sim.set_input("left", "grasper", True, False)
    sim.frame()
    held = sim.hands["left"].grasped.copy()
    assert held.size >= 1
    before = sim.nodes_mm.copy()
    centre = before[held].mean(axis=0)
    free = np.ones(len(before), dtype=bool)
    free[held] = False
    free[sim.anatomy.attachments] = False  # fixed to the liver bed
    near = free & (np.linalg.norm(before - centre, axis=1) < 15.0)
    assert near.sum() >= 3
    _goto(sim, grip + PULL_MM, 20)
    for _ in range(12):
        sim.frame()
    moved = np.linalg.norm(sim.nodes_mm - before, axis=1)
    pull = float(np.linalg.norm(PULL_MM))
    assert float(moved[held].mean()) > 0.8 * pull
    # Asleep, only the held nodes follow (the neighbours moved < 0.1 mm): tissue drags them.
    assert float(moved[near].mean()) > 0.25 * pull, moved[near]
    assert float(moved[near].max()) > 0.5 * pull
    sim.set_input("left", "grasper", False, False)
    _goto(sim, grip + 25 * TOWARD_CAMERA, 8)  # the jaw leaves the tissue
    for _ in range(100):
        sim.frame()
    a = sim.nodes_mm.copy()
    for _ in range(20):
        sim.frame()
    b = sim.nodes_mm
    assert np.all(np.isfinite(b))
    assert float(np.linalg.norm(b - before, axis=1).max()) < 2.0 * pull  # no divergence
    assert float(np.linalg.norm(b - a, axis=1).max()) < 0.5  # at rest over the last 0.5 s
