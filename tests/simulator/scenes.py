"""Scenes the simulator tests start from, set up directly rather than played."""

from __future__ import annotations

import numpy as np

from services.simulator.sim import Simulator


def dissect(sim: Simulator) -> None:
    """The scene after the expert's dissection (the expert run itself is in test_sim_runs):
    every strand divided and the lower third of the gallbladder off the plate."""
    for i in range(len(sim.anatomy.strands)):
        sim.strands_divided[i] = True
        sim.physics.remove_strand(i)
    for k in np.flatnonzero(sim.anatomy.attachment_lower_third):
        sim.attachments_released[k] = True
        sim.physics.release_attachment(int(k))
