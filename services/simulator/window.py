"""``portcas simulator --gui``: a window that shows the shared renderer's laparoscope image.

The physics runs headless (pybullet DIRECT, the EGL renderer) exactly as for the reports and the
tests; the window (tkinter) only shows ``Simulator.render()``'s post-processed frames and takes
the keys. The physics keeps real time and the window drops frames: a frame is drawn only when the
simulation is not behind the wall clock (or when nothing was drawn for ``max_gap_s``, so the
window stays alive on a machine too slow for both), and its image gets smaller while it shows
fewer than ``MIN_FPS`` frames a second.

Keys (the same map as ever, ``GUI_HELP``): arrows pan/tilt, +/- zoom, , and . roll the 30°
optic, a the assistant, 1-4 / 5-8 the tools of the right / left hand, j / f their jaws, k energy
(held), c the CVS time-out. Closing the window stops the session (``SimulationError``).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from portcas.errors import ConfigError
from services.simulator.physics import SimulationError

log = logging.getLogger("portcas.simulator.window")

WIDTH_PX = 1280
IMAGE_HEIGHT_PX = 720  # 16:9, the renderer's frame scaled up
STATUS_HEIGHT_PX = 80
HEIGHT_PX = IMAGE_HEIGHT_PX + STATUS_HEIGHT_PX
# What the shared renderer draws for the window, largest first: the window steps down when it
# shows fewer than MIN_FPS frames a second (the physics keeps the CPU it needs), up above MAX_FPS.
RENDER_SIZES_PX = ((960, 540), (800, 450), (640, 360))
MIN_FPS, MAX_FPS = 8.0, 16.0
RELEASE_S = 0.03  # a key release followed this soon by a press is X's auto-repeat, not a release

GUI_HELP = (
    "laparoscope: arrows pan/tilt, +/- zoom, ,/. roll the 30° optic | a assistant lifts the "
    "fundus and the liver's edge | right hand: 1 grasper 2 hook 3 clipper 4 scissors, "
    "j jaw, k energy (hold) | left hand: 5-8 tools, f jaw | c CVS time-out"
)
TOOLS = ("grasper", "hook", "clipper", "scissors")


class SimWindow:
    """The tkinter window: an image, a status line, and the keyboard state."""

    def __init__(self, title: str = "PortCAS laparoscope") -> None:
        try:
            import tkinter as tk

            from PIL import Image, ImageTk
        except ImportError as exc:
            raise ConfigError(
                f"--gui needs tkinter and Pillow's ImageTk ({exc}); install python3-tk and "
                "pillow, or run without --gui (headless)"
            ) from None
        try:
            self.root = tk.Tk()
        except tk.TclError as exc:
            raise ConfigError(
                f"--gui needs a display ({exc}); set DISPLAY, or run without --gui (headless)"
            ) from None
        self.root.title(title)
        self.root.geometry(f"{WIDTH_PX}x{HEIGHT_PX}+0+0")
        self.root.configure(background="black")
        self._image = Image.new("RGB", (WIDTH_PX, IMAGE_HEIGHT_PX))
        self.photo = ImageTk.PhotoImage(self._image)
        self.view = tk.Label(self.root, image=self.photo, borderwidth=0, background="black")
        self.view.place(x=0, y=0, width=WIDTH_PX, height=IMAGE_HEIGHT_PX)
        self.status = tk.Label(
            self.root,
            text="",
            foreground="#d8d8d8",
            background="black",
            font=("TkFixedFont", 11),
            anchor="nw",
            justify="left",
        )
        self.status.place(x=8, y=IMAGE_HEIGHT_PX + 6, width=WIDTH_PX - 16, height=STATUS_HEIGHT_PX)
        self.closed = False
        self.held: set[str] = set()
        self._down: set[str] = set()
        self._released: dict[str, float] = {}
        self.root.bind("<KeyPress>", self._press)
        self.root.bind("<KeyRelease>", self._release)
        self.root.protocol("WM_DELETE_WINDOW", self._close)
        self.root.update()
        self.root.focus_force()
        self.n_shown = 0

    def _press(self, event: Any) -> None:
        key = str(event.keysym)
        if self._released.pop(key, None) is not None:
            return  # auto-repeat: the key never went up
        if key not in self.held:
            self._down.add(key)
            self.held.add(key)

    def _release(self, event: Any) -> None:
        self._released[str(event.keysym)] = time.monotonic()

    def _close(self) -> None:
        self.closed = True

    def poll(self) -> set[str]:
        """Handle the window's events; the keys pressed since the last poll (``held``: down now)."""
        import tkinter as tk

        try:
            self.root.update()
        except tk.TclError:  # the window is gone
            self.closed = True
        now = time.monotonic()
        for key, t in list(self._released.items()):
            if now - t > RELEASE_S:
                del self._released[key]
                self.held.discard(key)
        down, self._down = self._down, set()
        return down

    def show(self, rgb: np.ndarray, status: str) -> None:
        """Put an (H, W, 3) uint8 RGB frame on screen, scaled to the window, and the status."""
        import cv2
        from PIL import Image

        if rgb.shape[:2] != (IMAGE_HEIGHT_PX, WIDTH_PX):
            rgb = cv2.resize(rgb, (WIDTH_PX, IMAGE_HEIGHT_PX), interpolation=cv2.INTER_LINEAR)
        self.photo.paste(Image.fromarray(np.ascontiguousarray(rgb)))
        self.status.configure(text=status)
        self.n_shown += 1

    def close(self) -> None:
        import tkinter as tk

        with contextlib.suppress(tk.TclError):
            self.root.destroy()


def apply_keys(sim: Any, right: str, left: str, down: set[str], held: set[str]) -> None:
    """Map this poll's keys onto ``sim`` (a ``Simulator``; see ``GUI_HELP``)."""
    cam = [0.0, 0.0, 0.0]
    if "Left" in held:
        cam[0] -= 2.0
    if "Right" in held:
        cam[0] += 2.0
    if "Up" in held:
        cam[1] -= 1.5
    if "Down" in held:
        cam[1] += 1.5
    if held & {"plus", "equal", "KP_Add"}:
        cam[2] += 3.0
    if held & {"minus", "KP_Subtract"}:
        cam[2] -= 3.0
    if any(cam):
        sim.command(right, "camera", (cam[0], cam[1], cam[2]))
    for hand, base, jaw_key in ((right, 1, "j"), (left, 5, "f")):
        h = sim.hands[hand]
        tool, jaw, energy = h.inp.tool, h.inp.jaw_closed, h.inp.energy
        for i, t in enumerate(TOOLS):
            if str(base + i) in down:
                tool = t
        if jaw_key in down:
            jaw = not jaw
        if hand == right:
            energy = "k" in held
        if (tool, jaw, energy) != (h.inp.tool, h.inp.jaw_closed, h.inp.energy):
            sim.set_input(hand, tool, jaw, energy)
    if held & {"comma", "period"}:
        sim.command(right, "scope_roll", (3.0 if "period" in held else -3.0, 0.0, 0.0))
    if "a" in down:
        sim.command(right, "assistant")
    if "c" in down:
        sim.command(right, "cvs_timeout")


def status_line(sim: Any, fps: float, size_px: tuple[int, int] = RENDER_SIZES_PX[0]) -> str:
    """The window's status: time, phase, tools; in training the criteria and the last message."""
    task = sim.task
    tools = "  ".join(
        f"{name}: {h.inp.tool}{' (closed)' if h.inp.jaw_closed else ''}"
        f"{' ENERGY' if h.inp.energy else ''}"
        for name, h in sim.hands.items()
    )
    line = (
        f"t {sim.t_s:6.1f} s   {task.phase}   {tools}   "
        f"view {fps:4.1f} fps ({size_px[0]}x{size_px[1]})"
    )
    if sim.config.mode != "training":
        return line + "\nassessment mode: the results come in the report at the end"
    crit = "  ".join(f"{k.replace('_', ' ')} {'✓' if v else '·'}" for k, v in task.criteria.items())
    last = next((e for e in reversed(task.events) if e.kind in ("error", "hint", "step")), None)
    msg = f"{last.name}: {last.message}" if last is not None else ""
    return f"{line}   score {task.score:.0f}\n{crit}\n{msg[:150]}"


class LiveView:
    """Called once per physics frame: the window's keys into the simulator, and the shared
    renderer's frame onto the window whenever the physics is not behind the wall clock."""

    def __init__(
        self,
        window: SimWindow,
        right: str,
        left: str,
        max_gap_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.window = window
        self.clock = clock
        self.right, self.left = right, left
        self.max_gap_s = max_gap_s
        self._sim: Any = None
        self._t0_wall = 0.0
        self._t0_sim = 0.0
        self._last_show = -1e9
        self._shown_t: list[float] = []
        self.n_frames = 0
        self.n_shown = 0
        self.render_cpu_s = 0.0  # CPU spent drawing and showing frames
        self.size_index = 0  # into RENDER_SIZES_PX
        self._size_since = clock()
        self._n_at_size = 0

    def __call__(self, sim: Any) -> None:
        win = self.window
        down = win.poll()
        if win.closed:
            raise SimulationError("the simulator window was closed")
        apply_keys(sim, self.right, self.left, down, win.held)
        now = self.clock()
        frame_s = sim.config.steps_per_frame * sim.config.dt_s
        behind_s = (now - self._t0_wall) - (sim.t_s - self._t0_sim)
        if sim is not self._sim:  # the first frame, or a new simulator (reset): clock from here
            self._sim, self._t0_wall, self._t0_sim, behind_s = sim, now, sim.t_s, 0.0
            if self.n_shown == 0:
                self._size_since = now
        self.n_frames += 1
        if behind_s > frame_s and now - self._last_show < self.max_gap_s:
            return  # drop this frame: the physics comes first
        c0 = time.process_time()
        w, h = RENDER_SIZES_PX[self.size_index]
        rgb = sim.render(w, h)
        self._shown_t = [t for t in self._shown_t if now - t < 2.0] + [now]
        fps = (len(self._shown_t) - 1) / max(now - self._shown_t[0], 1e-3)
        win.show(rgb, status_line(sim, fps, (w, h)))
        self.render_cpu_s += time.process_time() - c0
        self._last_show = self.clock()
        self.n_shown += 1
        self._adapt(now)

    def _adapt(self, now: float) -> None:
        """A smaller image when the window falls under MIN_FPS, a larger one above MAX_FPS
        (judged over at least 2 s at one size)."""
        self._n_at_size += 1
        span_s = now - self._size_since
        if span_s < 2.0:
            return
        fps = self._n_at_size / span_s
        step = 1 if fps < MIN_FPS else -1 if fps > MAX_FPS else 0
        i = min(max(self.size_index + step, 0), len(RENDER_SIZES_PX) - 1)
        if i != self.size_index:
            log.info(
                "window image %s -> %s (%.1f fps)",
                RENDER_SIZES_PX[self.size_index],
                RENDER_SIZES_PX[i],
                fps,
            )
            self.size_index = i
        self._size_since, self._n_at_size = now, 0

    def counters(self) -> dict[str, int]:
        """For the session summary: frames the physics ran, frames shown, CPU ms drawing."""
        return {
            "window_physics_frames": self.n_frames,
            "window_frames_shown": self.n_shown,
            "window_render_cpu_ms": round(1000 * self.render_cpu_s),
            "window_image_width_px": RENDER_SIZES_PX[self.size_index][0],
        }


def live_view(right: str, left: str) -> tuple[SimWindow, LiveView]:
    """The window and its per-frame callable (for the real-time loops in ``cli``)."""
    window = SimWindow()
    return window, LiveView(window, right, left)
