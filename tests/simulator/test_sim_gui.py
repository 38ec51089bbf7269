"""``portcas simulator --gui`` on a virtual screen: the window shows the laparoscope view.

Starts Xvfb on a free display, plays the expert script in the GUI, grabs the screen with
ImageMagick's ``import`` and checks that the organ colours of the headless screenshot test fill it
(not pybullet's far-away default camera: a small scene on a lavender background), then presses
a GUI key through XTest and finds its effect in the session summary.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.simulator.physics import GUI_HEIGHT_PX, GUI_WIDTH_PX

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
    n = _free_display()
    screen = f"{GUI_WIDTH_PX}x{GUI_HEIGHT_PX}x24"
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


def _organ_fractions(img: np.ndarray) -> dict[str, float]:
    """Pixel fractions of the GUI's own flat body colours (dark-red liver, dark-green gallbladder,
    yellow fat): the window has none of the headless renderer's lighting and textures."""
    px = img.astype(int)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    n = r.size
    return {
        "liver": float(((r > 45) & (r > 2.2 * g) & (r > 2.2 * b)).sum() / n),
        "gallbladder": float(((g > 25) & (g > r + 8) & (g > b + 12)).sum() / n),
        "fat": float(((r > 150) & (g > 110) & (b < 0.6 * g) & (r > b + 80)).sum() / n),
        # pybullet's default GUI background (0.7, 0.7, 0.8)
        "lavender": float(((abs(r - 179) < 25) & (abs(g - 179) < 25) & (b > 190)).sum() / n),
    }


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
                "--duration",
                "8",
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
                if proc.poll() is not None or time.monotonic() - t_start > 20:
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
            # "c" in the window declares the CVS time-out: this early it is premature.
            pressed = _press_key(display, "c")
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            t_term = time.monotonic()
            out, _ = proc.communicate(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    wall_s = t_term - t_start
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (GUI_HEIGHT_PX, GUI_WIDTH_PX, 3)
    f = _organ_fractions(img)
    # The laparoscope view fills the window (the headless test asks 5 / 2 / 1 % of its image).
    # The liver fills the top of the view; the grasper's shaft hides much of the gallbladder.
    assert f["liver"] > 0.10, f
    assert f["gallbladder"] > 0.005, f
    assert f["fat"] > 0.01, f
    assert f["lavender"] < 0.05, f
    assert proc.returncode == 0, err_path.read_text(errors="replace")[-2000:]
    # stdout carries only the JSON summary; stopped by SIGTERM before the script's end, after
    # playing at wall-clock speed (the expert script lasts far longer than this test).
    summary = json.loads(out)
    assert 0.0 < summary["sim_time_s"] < wall_s + 1.0, (summary["sim_time_s"], wall_s)
    assert not summary["complete"]
    if pressed and "premature_cvs" not in summary["error_names"]:
        # Known defect, open in issue 11: with the connected patient the window runs about 15x
        # slower than real time on a software GL (Xvfb, llvmpipe) and the time-out key is not
        # taken before SIGTERM. The headless tests cover the premature time-out itself.
        pytest.xfail(f"GUI too slow here to take the time-out key (sim {summary['sim_time_s']} s)")
