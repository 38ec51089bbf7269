"""``portcas simulator --gui`` on a virtual screen: the window shows the shared renderer's view.

Starts Xvfb on a free display, plays the expert script in the window, grabs the screen with
ImageMagick's ``import`` and checks that where the headless renderer's segmentation of the same
scene says liver, gallbladder and fat, the window shows their colours (and the black outside the
scope's round field), then presses the time-out key through XTest and finds its verdict in the
session summary.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.simulator.window import HEIGHT_PX, IMAGE_HEIGHT_PX, WIDTH_PX
from tests.simulator.tissue_colours import assert_tissue_colour

pytestmark = pytest.mark.slow

XVFB = shutil.which("Xvfb")
IMPORT = shutil.which("import")
PORTCAS = Path(sys.executable).with_name("portcas")


def _free_display() -> int:
    for n in range(140, 400):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise RuntimeError("no free X display number in :140-:399")


@pytest.fixture
def display() -> Iterator[str]:
    if XVFB is None or shutil.which("xvfb-run") is None:
        pytest.skip("Xvfb / xvfb-run not installed (apt-get install xvfb)")
    if IMPORT is None:
        pytest.skip("ImageMagick's import not installed (apt-get install imagemagick)")
    try:
        import tkinter  # noqa: F401  (the window is tkinter's)

        from PIL import ImageTk  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"no tkinter / ImageTk for the window ({exc}; apt-get install python3-tk)")
    n = _free_display()
    screen = f"{WIDTH_PX}x{HEIGHT_PX}x24"
    proc = subprocess.Popen(
        [XVFB, f":{n}", "-screen", "0", screen, "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(100):
            if Path(f"/tmp/.X11-unix/X{n}").exists():
                break
            if proc.poll() is not None:
                pytest.skip(f"Xvfb :{n} exited with {proc.returncode}")
            time.sleep(0.05)
        yield f":{n}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _press_key(display: str, keysym: str, hold_s: float = 0.3) -> bool:
    """Press and release a key on ``display`` through the XTest extension; False without libXtst."""
    x11_name, xtst_name = ctypes.util.find_library("X11"), ctypes.util.find_library("Xtst")
    if x11_name is None or xtst_name is None:
        return False
    x11, xtst = ctypes.CDLL(x11_name), ctypes.CDLL(xtst_name)
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XStringToKeysym.restype = ctypes.c_ulong
    x11.XStringToKeysym.argtypes = [ctypes.c_char_p]
    x11.XKeysymToKeycode.restype = ctypes.c_ubyte
    x11.XKeysymToKeycode.argtypes = [ctypes.c_void_p, ctypes.c_ulong]
    x11.XFlush.argtypes = [ctypes.c_void_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    xtst.XTestFakeKeyEvent.argtypes = [ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_ulong]
    d = x11.XOpenDisplay(display.encode())
    if not d:
        return False
    try:
        code = x11.XKeysymToKeycode(d, x11.XStringToKeysym(keysym.encode()))
        xtst.XTestFakeKeyEvent(d, code, 1, 0)
        x11.XFlush(d)
        time.sleep(hold_s)
        xtst.XTestFakeKeyEvent(d, code, 0, 0)
        x11.XFlush(d)
    finally:
        x11.XCloseDisplay(d)
    return True


def _expected_classes() -> tuple[np.ndarray, np.ndarray]:
    """The class ids and the round field of the CLI's default scene at the window's image size,
    from the headless renderer (the one the window shows), with the expert script's first
    frame played (the window plays it 20 times slower, so the scene barely moves)."""
    from portcas.box import load_box
    from services.simulator.scripts import ScriptPlayer, build_script
    from services.simulator.sim import SimConfig, Simulator

    box = load_box(None)
    sim = Simulator(box, SimConfig(scenario="normal", seed=0))
    try:
        ScriptPlayer(build_script("expert", sim.anatomy, box)).apply(sim, 0.0)
        sim.frame()
        f = sim.render_frame(WIDTH_PX, IMAGE_HEIGHT_PX, segmentation=True)
    finally:
        sim.close()
    assert f.classes is not None
    return f.classes, f.field


def test_gui_window_shows_the_laparoscope_view(display: str, tmp_path: Path) -> None:
    from PIL import Image

    env = dict(os.environ, DISPLAY=display)
    env.pop("XAUTHORITY", None)
    err_path = tmp_path / "stderr.txt"
    with err_path.open("wb") as err:
        proc = subprocess.Popen(
            [
                str(PORTCAS),
                "simulator",
                "--gui",
                "--offline",
                "--script",
                "expert",
                # Slowed down so that the scene in the window stays the one the headless
                # renderer draws at the script's start (traction moves the gallbladder).
                "--script-time-scale",
                "20",
                "--duration",
                "10",
                "--json",
            ],
            stdout=subprocess.PIPE,
            stderr=err,
            env=env,
        )
        try:
            t_start = time.monotonic()
            # The key help goes to stderr once the window is up; give the script a moment to run.
            while "laparoscope:" not in err_path.read_text(errors="replace"):
                if proc.poll() is not None or time.monotonic() - t_start > 90:
                    pytest.fail("no GUI help on stderr:\n" + err_path.read_text(errors="replace"))
                time.sleep(0.1)
            time.sleep(3.0)
            shot = tmp_path / "gui.png"
            subprocess.run(
                [IMPORT, "-display", display, "-window", "root", str(shot)],
                check=True,
                env=env,
                timeout=20,
            )
            # "c" in the window declares the CVS time-out: this early it is premature. The run
            # ends by itself at --duration (wall clock), after the frame that took the key.
            pressed = _press_key(display, "c")
            out, _ = proc.communicate(timeout=120)
            t_end = time.monotonic()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    wall_s = t_end - t_start
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (HEIGHT_PX, WIDTH_PX, 3)
    view = img[:IMAGE_HEIGHT_PX].astype(float)
    classes, field = _expected_classes()
    import cv2

    from services.simulator.render import CLASS_ID

    # Where the headless segmentation of the same scene has liver, gallbladder and fat (eroded:
    # the instruments and the tissue move a little in the half second of script played), the window shows
    # their colours, with the thresholds of the headless screenshot test.
    # (The fat web in the triangle lies behind the translucent peritoneal leaf, which takes its
    # pixels' class: less of it is fat by class than of the organs.)
    for name, min_px in (("liver", 2000), ("gallbladder", 2000), ("fat", 500)):
        m = cv2.erode((classes == CLASS_ID[name]).astype(np.uint8), np.ones((9, 9), np.uint8))
        assert m.sum() > min_px, (name, m.sum())
        assert_tissue_colour(name, view[m > 0])
    # The liver is at the top of the view; outside the scope's round field the image is black.
    liver_rows = np.nonzero(classes == CLASS_ID["liver"])[0]
    assert liver_rows.mean() < 0.4 * IMAGE_HEIGHT_PX
    assert view[~field].mean() < 6.0
    assert proc.returncode == 0, err_path.read_text(errors="replace")[-2000:]
    # stdout carries only the JSON summary; the run ended at --duration, long before the
    # script's end, after playing no faster than the wall clock.
    summary = json.loads(out)
    assert 0.0 < summary["sim_time_s"] < wall_s + 1.0, (summary["sim_time_s"], wall_s)
    assert not summary["complete"]
    # The window showed frames of the physics' own run and kept the physics going between them.
    counters = summary["counters"]
    assert counters["window_frames_shown"] >= 2, counters
    assert counters["window_physics_frames"] >= counters["window_frames_shown"], counters
    if not pressed:
        pytest.skip("libXtst is not installed: the time-out key could not be pressed")
    # "c" in the window declared the CVS time-out: this early it is premature.
    assert "premature_cvs" in summary["error_names"], summary["error_names"]
