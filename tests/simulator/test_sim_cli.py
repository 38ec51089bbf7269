"""`portcas simulator` flags reach the run: scenario, seed, script, report, export."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from portcas.box import load_box
from services.simulator.anatomy import build_anatomy
from services.simulator.scripts import build_script


def _portcas(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "apps.cli", "-q", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_offline_scripted_run_writes_report_and_prints_json(tmp_path: Path) -> None:
    r = _portcas(
        "simulator",
        "--offline",
        "--script",
        "cbd_cut",
        "--scenario",
        "short_duct",
        "--seed",
        "3",
        "--report",
        str(tmp_path / "rep"),
        "--json",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    assert (summary["scenario"], summary["seed"]) == ("short_duct", 3)
    assert (
        summary["error_names"] == ["bile_duct_injury", "cut_before_cvs"]
        and summary["n_critical"] == 1
    )
    for name in ("report.json", "report.html", "paths.png", "view_start.png", "view_end.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 100, name


def test_export_script_writes_the_virtual_box_trajectory(tmp_path: Path) -> None:
    r = _portcas(
        "simulator",
        "--export-script",
        str(tmp_path),
        "--script",
        "expert",
        "--scenario",
        "crossing_artery",
        "--seed",
        "2",
        "--script-time-scale",
        "2",
        "--json",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    box = load_box(None)
    want = build_script("expert", build_anatomy("crossing_artery", 2), box).scaled(2.0)
    assert abs(out["duration_s"] - want.duration_s) < 1e-6
    rows = Path(out["trajectory"]).read_text().splitlines()
    assert rows[0] == "t_s,inst,x_mm,y_mm,z_mm"
    t, inst, *p = rows[-1].split(",")
    np.testing.assert_allclose([float(x) for x in p], want.pose_at(inst, float(t)), atol=2e-3)
    inputs = Path(out["inputs"]).read_text().splitlines()
    assert any(line.endswith(",cvs_timeout") for line in inputs)


def test_bad_flags_fail_with_a_message() -> None:
    r = _portcas("simulator", "--offline")
    assert r.returncode == 2 and "--offline needs --script" in r.stderr
    r = _portcas("simulator", "--scenario", "situs_inversus")
    assert r.returncode == 2
