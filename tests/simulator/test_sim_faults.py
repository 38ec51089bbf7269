"""Each faulty procedure raises exactly its error, from the physics; a bile-duct injury fails the case."""

from __future__ import annotations

import pytest

from portcas.box import Box
from services.simulator.scripts import FAULT_SCRIPTS, fault_script, run_script
from services.simulator.sim import SimConfig, Simulator
from tests.simulator.scenes import dissect

NEEDS_CVS = ("cbd_clip", "artery_cut_unclipped", "clip_at_junction")


def _dissect(sim: Simulator) -> None:
    """The dissected scene, as the task model sees it."""
    dissect(sim)
    sim.task.update(sim.t_s, sim.facts())


@pytest.mark.parametrize("name", list(FAULT_SCRIPTS))
def test_each_faulty_script_raises_exactly_its_error(box: Box, name: str) -> None:
    variant, error = FAULT_SCRIPTS[name]
    sim = Simulator(box, SimConfig(scenario=variant, seed=1))
    try:
        if name in NEEDS_CVS:
            _dissect(sim)
        run_script(sim, fault_script(name, sim.anatomy, box, dissect=name not in NEEDS_CVS))
        assert [e.name for e in sim.task.errors] == [error]
        if name == "cbd_clip":
            # A bile-duct injury fails the case: no score above 0, shown as such.
            assert sim.task.failed and sim.task.score == 0.0
        else:
            assert not sim.task.failed and sim.task.score > 0.0
        if name == "artery_cut_unclipped":
            assert [b.structure for b in sim.bleeds] == ["cystic_artery"]
            assert sim.bleeds[0].stopped_s is None  # it keeps bleeding until clipped
        if name == "perforation":
            assert sim.task.bile_spilled and sim.bile_spill_mm
    finally:
        sim.close()
