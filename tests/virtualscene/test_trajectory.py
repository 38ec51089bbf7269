"""Virtual-box trajectories: periodic, on the paper's grid, and read from CSV files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from libs.virtualscene.trajectory import parse_trajectory
from portcas.box import Box, load_box
from portcas.errors import ConfigError


@pytest.fixture(scope="module")
def box() -> Box:
    return load_box()


@pytest.mark.parametrize("spec", ["grid", "reach", "reach:seed=4,n=6", "circle", "static"])
def test_trajectory_repeats_with_its_period(box: Box, spec: str) -> None:
    """tips_at(t) == tips_at(t + k * period), also for negative and huge t."""
    traj = parse_trajectory(spec, box)
    assert set(traj.instruments) == {"left", "right"}
    for t in (0.0, 0.37, 3.9, -2.2, 1.7e9 + 0.123):
        a = traj.tips_at(t)
        for k in (1, 3, -2):
            b = traj.tips_at(t + k * traj.period_s)
            for inst in a:
                np.testing.assert_allclose(a[inst], b[inst], atol=1e-5)


def test_grid_visits_the_paper_grid_and_keeps_instruments_apart(box: Box) -> None:
    """Left holds the 25 points of a 15 mm grid on z = 0; right never comes within 15 mm."""
    traj = parse_trajectory("grid", box)
    assert traj.period_s == pytest.approx(25.0)
    held = np.array([traj.tips_at(k + 0.3)["left"] for k in range(25)])
    coords = (np.arange(5) - 2) * 15.0
    want = {(x, y, 0.0) for x in coords for y in coords}
    assert {tuple(np.round(p, 6)) for p in held} == want
    ts = np.linspace(0, traj.period_s, 1000, endpoint=False)
    gaps = [np.linalg.norm(traj.tips_at(t)["left"] - traj.tips_at(t)["right"]) for t in ts]
    assert min(gaps) > 15.0


def test_reach_stays_in_the_workspace_and_moves_smoothly(box: Box) -> None:
    """Seeded reaches stay inside the workspace; speed stays below 4x the nominal mean."""
    traj = parse_trajectory("reach:seed=1", box)
    dt = 1.0 / 240.0
    ts = np.arange(0, traj.period_s, dt)
    p = np.array([traj.tips_at(t)["left"] for t in ts])
    assert box.workspace.contains(p).all()
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    assert speed.max() < 4 * 80.0
    assert np.ptp(p, axis=0).min() > 5.0  # it really moves in every axis
    assert not np.allclose(
        p, np.array([parse_trajectory("reach:seed=2", box).tips_at(t)["left"] for t in ts])
    )


def test_circle_has_constant_speed(box: Box) -> None:
    """The circle runs at 100 mm/s."""
    traj = parse_trajectory("circle", box)
    dt = 1e-4
    for t in (0.1, 0.9, 1.5):
        v = np.linalg.norm(traj.tips_at(t + dt)["left"] - traj.tips_at(t)["left"]) / dt
        assert v == pytest.approx(100.0, rel=1e-3)


def test_file_trajectory_interpolates_and_loops(box: Box, tmp_path: Path) -> None:
    """CSV samples are interpolated linearly and the track loops after the last sample."""
    csv = tmp_path / "traj.csv"
    csv.write_text(
        "t_s,inst,x_mm,y_mm,z_mm\n"
        "0.0,left,0,0,0\n1.0,left,10,0,0\n2.0,left,10,20,0\n"
        "0.0,right,5,5,5\n2.0,right,5,5,25\n"
    )
    traj = parse_trajectory(f"file:{csv}", box)
    assert traj.period_s == pytest.approx(3.0)
    np.testing.assert_allclose(traj.tips_at(0.5)["left"], [5, 0, 0])
    np.testing.assert_allclose(traj.tips_at(1.5)["left"], [10, 10, 0])
    np.testing.assert_allclose(traj.tips_at(2.5)["left"], [5, 10, 0])  # back towards the start
    np.testing.assert_allclose(traj.tips_at(3.5)["left"], [5, 0, 0])
    np.testing.assert_allclose(traj.tips_at(1.0)["right"], [5, 5, 15])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("time,inst,x,y,z\n0,left,0,0,0\n", "header"),
        ("t_s,inst,x_mm,y_mm,z_mm\n0,left,zero,0,0\n", r":2: t_s and x/y/z_mm must be numbers"),
        ("t_s,inst,x_mm,y_mm,z_mm\n0,middle,0,0,0\n", "middle"),
        ("t_s,inst,x_mm,y_mm,z_mm\n", "no samples"),
    ],
)
def test_bad_trajectory_files_name_the_problem(
    box: Box, tmp_path: Path, text: str, match: str
) -> None:
    """Malformed CSVs raise ConfigError saying what is wrong."""
    csv = tmp_path / "bad.csv"
    csv.write_text(text)
    with pytest.raises(ConfigError, match=match):
        parse_trajectory(f"file:{csv}", box)


def test_unknown_trajectory_and_option_are_config_errors(box: Box) -> None:
    """Unknown kinds and options are rejected with the accepted choices."""
    with pytest.raises(ConfigError, match="unknown kind 'spiral'"):
        parse_trajectory("spiral", box)
    with pytest.raises(ConfigError, match="speed"):
        parse_trajectory("circle:speed=3", box)
    with pytest.raises(ConfigError, match="missing.csv"):
        parse_trajectory("file:/nonexistent/missing.csv", box)
