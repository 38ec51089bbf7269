"""Scripted procedures end to end (headless) and the session report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from portcas.box import Box
from services.simulator.anatomy import VARIANTS, build_anatomy
from services.simulator.contact import TIP_RADIUS_MM
from services.simulator.report import write_report
from services.simulator.scripts import (
    STRAND_REACH_SPARE_MM,
    STRUCTURE_SPARE_MM,
    STRUCTURE_TOUCH_MM,
    build_script,
    clearance_mm,
    opening_traction_mm,
    run_script,
    strand_targets_mm,
)
from services.simulator.sim import SimConfig, Simulator
from services.simulator.tissue import build_skin


def _run(box: Box, script: str, scenario: str = "normal", seed: int = 1) -> Simulator:
    sim = Simulator(box, SimConfig(scenario=scenario, seed=seed))
    run_script(sim, build_script(script, sim.anatomy, box))
    return sim


@pytest.mark.parametrize("scenario,seed", [("normal", 1), ("crossing_artery", 2)])
def test_expert_run_reaches_cvs_and_completes_without_critical_error(
    box: Box, scenario: str, seed: int
) -> None:
    sim = _run(box, "expert", scenario, seed)
    try:
        assert all(sim.task.criteria.values())
        assert sim.task.cvs_confirmed and sim.task.complete
        assert sim.task.n_critical == 0
        assert [e.name for e in sim.task.errors if e.severity != "minor"] == []
        assert sim.task.clips("cystic_duct") and len(sim.task.clips("cystic_artery")) == 3
        steps = [e.name for e in sim.task.events if e.kind == "step"]
        assert (
            steps.index("cvs_confirmed")
            < steps.index("clip_applied")
            < steps.index("procedure_complete")
        )
    finally:
        sim.close()


@pytest.mark.parametrize("scenario", sorted(VARIANTS))
def test_the_experts_hook_reaches_every_strand_clear_of_every_structure(scenario: str) -> None:
    """On every seed the hook's point on each strand, as the traction holds the anatomy, is in
    the hook's reach of the strand and clear of burning any duct or artery with room to spare
    (crossing_artery seed 0 aimed 0.24 mm from the cystic duct: energy on the duct, twice)."""
    for seed in range(4):
        rest = build_anatomy(scenario, seed)
        held = build_skin(rest).displaced(rest, opening_traction_mm(rest))
        targets = strand_targets_mm(held)
        st = held.strands
        ab = st.p1_mm - st.p0_mm
        t = np.clip(np.einsum("ij,ij->i", targets - st.p0_mm, ab) / np.sum(ab * ab, axis=1), 0, 1)
        off_strand_mm = np.linalg.norm(targets - (st.p0_mm + t[:, None] * ab), axis=1)
        reach_mm = st.radius_mm + TIP_RADIUS_MM["hook"] - STRAND_REACH_SPARE_MM
        assert np.all(off_strand_mm <= reach_mm + 1e-9), (scenario, seed)
        clear_mm = clearance_mm(held, targets)
        assert clear_mm.min() >= STRUCTURE_TOUCH_MM + STRUCTURE_SPARE_MM - 0.05, (scenario, seed)


def test_careless_run_is_flagged_clip_before_cvs_and_reported(box: Box, tmp_path: Path) -> None:
    sim = _run(box, "careless")
    try:
        names = [e.name for e in sim.task.errors]
        assert names[0] == "clip_before_cvs" and "cut_before_cvs" in names
        assert not sim.task.cvs_confirmed and sim.task.score < 80
        summary = write_report(sim, tmp_path / "rep")
    finally:
        sim.close()
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert (
        data["error_names"] == summary["error_names"] and "clip_before_cvs" in data["error_names"]
    )
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "clip_before_cvs" in page and "paths.png" in page and "view_end.png" in page
    assert (tmp_path / "rep" / "paths.png").stat().st_size > 5000
    assert data["motion"]["right"]["path_length_mm"] > 100


def test_cut_of_the_common_bile_duct_is_critical(box: Box) -> None:
    sim = _run(box, "cbd_cut", "short_duct", 3)
    try:
        crit = [e for e in sim.task.errors if e.severity == "critical"]
        assert [e.name for e in crit] == ["bile_duct_injury"]
    finally:
        sim.close()
