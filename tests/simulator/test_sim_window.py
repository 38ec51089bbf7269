"""The --gui window's frame pacing without a display: the physics first, frames dropped when it is
behind, the image made smaller when the window shows too few frames (``window.LiveView``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from services.simulator.physics import SimulationError
from services.simulator.window import RENDER_SIZES_PX, LiveView, apply_keys, status_line


@dataclass
class FakeWindow:
    keys: list[set[str]] = field(default_factory=list)
    held: set[str] = field(default_factory=set)
    closed: bool = False
    shown: list[tuple[int, int]] = field(default_factory=list)

    def poll(self) -> set[str]:
        return self.keys.pop(0) if self.keys else set()

    def show(self, rgb: np.ndarray, status: str) -> None:
        self.shown.append(rgb.shape[:2])


class FakeSim:
    """Records commands and inputs; renders a blank image of the size asked."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.config = SimpleNamespace(steps_per_frame=6, dt_s=1 / 240, mode="training")
        self.task = SimpleNamespace(phase="dissection", criteria={}, events=[], score=100.0)
        inp = SimpleNamespace(tool="grasper", jaw_closed=False, energy=False)
        self.hands = {"left": SimpleNamespace(inp=inp), "right": SimpleNamespace(inp=inp)}
        self.commands: list[tuple[str, str, Any]] = []
        self.inputs: list[tuple[str, str, bool, bool]] = []

    def render(self, w: int, h: int) -> np.ndarray:
        return np.zeros((h, w, 3), np.uint8)

    def command(self, inst: str, name: str, delta: Any = None) -> None:
        self.commands.append((inst, name, delta))

    def set_input(self, inst: str, tool: str, jaw: bool, energy: bool) -> None:
        self.inputs.append((inst, tool, jaw, energy))
        self.hands[inst] = SimpleNamespace(
            inp=SimpleNamespace(tool=tool, jaw_closed=jaw, energy=energy)
        )


def test_frames_are_shown_on_time_and_dropped_when_the_physics_is_behind() -> None:
    wall = [0.0]
    win, sim = FakeWindow(), FakeSim()
    view = LiveView(win, "right", "left", clock=lambda: wall[0])  # type: ignore[arg-type]
    frame_s = 0.025
    for _ in range(40):  # on time: every frame is shown
        view(sim)
        sim.t_s += frame_s
        wall[0] += frame_s
    assert view.n_shown == 40
    # The wall clock runs 4x faster than the physics (0.1 s per frame): behind, so frames are
    # dropped; one is shown only every max_gap_s (1 s), to keep the window alive.
    n0 = view.n_shown
    for _ in range(40):
        view(sim)
        sim.t_s += frame_s
        wall[0] += 0.1
    shown = view.n_shown - n0
    assert shown == 4, shown
    assert view.n_frames == 80


def test_the_image_steps_down_when_the_window_is_slow() -> None:
    wall = [0.0]
    win, sim = FakeWindow(), FakeSim()
    view = LiveView(win, "right", "left", max_gap_s=10.0, clock=lambda: wall[0])  # type: ignore[arg-type]
    # The physics is on time at every 40th frame only (0.05 s behind otherwise): 1 frame a
    # second is shown, under MIN_FPS, so the image steps down to the smallest size.
    for i in range(400):
        sim.t_s = wall[0] - (0.0 if i % 40 == 0 else 0.05)
        view(sim)
        wall[0] += 0.025
    assert view.n_shown == 10
    assert view.size_index == len(RENDER_SIZES_PX) - 1
    h, w = win.shown[-1]
    assert (w, h) == RENDER_SIZES_PX[-1]
    assert (win.shown[0][1], win.shown[0][0]) == RENDER_SIZES_PX[0]


def test_window_keys_drive_the_simulator() -> None:
    sim = FakeSim()
    apply_keys(sim, "right", "left", {"2", "c", "f"}, {"Left", "k", "plus"})
    assert ("right", "cvs_timeout", None) in sim.commands
    cam = [c for c in sim.commands if c[1] == "camera"]
    assert cam and cam[0][2] == (-2.0, 0.0, 3.0)
    assert ("right", "hook", False, True) in sim.inputs  # 2 = hook, k held = energy
    assert ("left", "grasper", True, False) in sim.inputs  # f toggles the left jaw


def test_a_closed_window_stops_the_session() -> None:
    win = FakeWindow(closed=True)
    view = LiveView(win, "right", "left")  # type: ignore[arg-type]
    with pytest.raises(SimulationError, match="window was closed"):
        view(FakeSim())


def test_the_status_line_gives_nothing_away_in_assessment() -> None:
    sim = FakeSim()
    sim.task.criteria = {"triangle_cleared": True, "two_structures": False}
    sim.task.events = [SimpleNamespace(kind="hint", name="hint", message="fat over the window")]
    training = status_line(sim, 5.0)
    assert "triangle cleared ✓" in training and "fat over the window" in training
    sim.config.mode = "assessment"
    assessing = status_line(sim, 5.0)
    assert "triangle" not in assessing and "fat" not in assessing and "score" not in assessing


def test_gui_without_a_display_says_so_before_building_the_scene(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import argparse
    import sys

    from portcas.errors import ConfigError
    from services.simulator.cli import SimCommand, configure

    if not sys.platform.startswith("linux"):
        pytest.skip("the DISPLAY check is for X11 (Linux)")
    monkeypatch.delenv("DISPLAY", raising=False)
    p = argparse.ArgumentParser()
    configure(p)
    args = p.parse_args(["--gui", "--offline", "--script", "expert"])
    with pytest.raises(ConfigError, match="needs a display"):
        SimCommand.from_args(args)
