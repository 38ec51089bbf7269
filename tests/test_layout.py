"""`portcas layout`: condition number, optimum, JSON output and the Fig. 7 map."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from apps.cli import main
from portcas.commands.layout import SCENARIOS


def test_layout_json_reports_the_given_point_and_the_optimum(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--json prints the condition number at theta/phi and the refined optimum (54.74, 120, 1)."""
    assert main(["layout", "--theta", "80", "--phi", "120", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["theta_deg"] == 80.0 and out["phi_deg"] == 120.0
    assert out["condition_number"] == pytest.approx(1.372, abs=1e-3)
    opt = out["optimum"]
    assert opt["theta_deg"] == pytest.approx(54.7356, abs=1e-3)
    assert opt["phi_deg"] == pytest.approx(120.0, abs=1e-3)
    assert opt["condition_number"] < 1.0001
    assert set(out["scenarios"]) == set("ABCDEFGHI")
    assert out["scenarios"]["E"]["condition_number"] < 1.01


def test_layout_text_output_and_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Plain output names the optimum; --map writes a non-trivial PNG."""
    png = tmp_path / "fig7.png"
    assert main(["layout", "--map", str(png)]) == 0
    text = capsys.readouterr().out
    assert "optimum" in text and "54.7356" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 20_000


def test_layout_rejects_out_of_range_angles(capsys: pytest.CaptureFixture[str]) -> None:
    """theta outside 0-90 is a clear error with exit code 2."""
    assert main(["layout", "--theta", "120"]) == 2
    assert "--theta" in capsys.readouterr().err


def test_scenarios_follow_the_paper_captions() -> None:
    """Columns A,D,G / B,E,H / C,F,I at theta 80 / 54.8 / 85; rows phi 150 / 120 / 60."""
    assert {SCENARIOS[k][0] for k in "ADG"} == {80.0}
    assert {SCENARIOS[k][0] for k in "BEH"} == {54.8}
    assert {SCENARIOS[k][0] for k in "CFI"} == {85.0}
    assert {SCENARIOS[k][1] for k in "ABC"} == {150.0}
    assert {SCENARIOS[k][1] for k in "DEF"} == {120.0}
    assert {SCENARIOS[k][1] for k in "GHI"} == {60.0}
