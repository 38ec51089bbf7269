"""Scripted procedures end to end (headless) and the session report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from portcas.box import Box
from services.simulator.report import write_report
from services.simulator.scripts import build_script, run_script
from services.simulator.sim import SimConfig, Simulator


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
