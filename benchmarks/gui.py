"""``portcas bench gui``: what the instruments and the ``--gui`` window cost, per frame.

CPU time (``time.process_time``), so the figures hold on a loaded machine:

* ``instrument_pose_cpu_ms_per_frame``: drawing both hands' instruments in one physics frame (6
  sub-steps, visuals posed on the last; jaw aiming included);
* ``physics_frame_cpu_ms``: one physics frame of the expert run (its first seconds: traction and
  the hook at work), instruments included;
* ``render_cpu_ms`` per window image size, and ``window_show_cpu_ms`` (scale to the window, put
  it on screen) when a display is there;
* ``window_fps_one_core``: frames a second the window can show on one core while the physics
  keeps real time, (1 - physics share) / (render + show), per size: an estimate from the CPU
  figures, not a measurement of the window.

With a display (``DISPLAY``), also ``gui_run``: ``portcas simulator --gui --offline --script expert``
played for a few seconds, with its simulated / wall seconds and the frames it showed. That one is
wall-clock, so it depends on how loaded the machine is.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np

log = logging.getLogger("portcas.bench.gui")


def _cpu_ms(fn: Any, n: int) -> float:
    c0 = time.process_time()
    for _ in range(n):
        fn()
    return 1000.0 * (time.process_time() - c0) / n


def _gui_run(duration_s: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "apps.cli", "simulator", "--gui", "--offline", "--script"]
    cmd += ["expert", "--duration", str(duration_s), "--json"]
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300 + 4 * duration_s)
    wall_s = time.monotonic() - t0
    if out.returncode != 0:
        return {"error": out.stderr[-500:]}
    s = json.loads(out.stdout)
    c = s["counters"]
    return {
        "sim_s": s["sim_time_s"],
        "duration_s": duration_s,
        "process_wall_s": round(wall_s, 1),
        "real_time_factor": round(s["sim_time_s"] / duration_s, 3),
        "frames_shown": c["window_frames_shown"],
        "frames_shown_per_s": round(c["window_frames_shown"] / duration_s, 2),
        "physics_frames": c["window_physics_frames"],
        "render_cpu_ms_per_shown_frame": round(
            c["window_render_cpu_ms"] / max(c["window_frames_shown"], 1), 1
        ),
        "image_width_px_at_end": c["window_image_width_px"],
    }


def run(quick: bool = False) -> dict[str, Any]:
    from portcas.box import load_box
    from services.simulator.scripts import ScriptPlayer, build_script
    from services.simulator.sim import SimConfig, Simulator
    from services.simulator.window import RENDER_SIZES_PX

    box = load_box(None)
    sim = Simulator(box, SimConfig(scenario="normal", seed=1))
    out: dict[str, Any] = {"cpu_clock": "process_time"}
    try:
        script = build_script("expert", sim.anatomy, box)
        player = ScriptPlayer(script)
        frame_s = sim.config.steps_per_frame * sim.config.dt_s
        n_warm, n = (40, 40) if quick else (80, 160)
        log.info("gui bench: %d physics frames of the expert run", n_warm + n)
        for _ in range(n_warm):
            player.apply(sim, sim.t_s + frame_s)
            sim.frame()

        def step() -> None:
            player.apply(sim, sim.t_s + frame_s)
            sim.frame()

        out["physics_frame_cpu_ms"] = round(_cpu_ms(step, n), 2)
        ph, steps = sim.physics, sim.config.steps_per_frame

        def pose_all() -> None:
            sim._aim_jaws()
            for k in range(steps):
                for h in sim.hands.values():
                    ph.set_tool(
                        h.name,
                        h.inp.tool,
                        h.shown_tip_mm,
                        h.trocar_mm,
                        h.inp.jaw_closed,
                        draw=k == steps - 1,
                    )

        out["instrument_pose_cpu_ms_per_frame"] = round(_cpu_ms(pose_all, 300), 3)
        log.info("gui bench: rendering at %s", RENDER_SIZES_PX)
        sim.render()
        render = {}
        for w, h in RENDER_SIZES_PX:
            render[f"{w}x{h}"] = round(
                float(
                    np.median(
                        [
                            _cpu_ms(lambda w=w, h=h: sim.render(w, h), 1)
                            for _ in range(6 if quick else 12)
                        ]
                    )
                ),
                1,
            )
        out["render_cpu_ms"] = render
        show_ms = 0.0
        if os.environ.get("DISPLAY"):
            from services.simulator.window import SimWindow, status_line

            win = SimWindow("PortCAS bench")
            try:
                rgb = sim.render(*RENDER_SIZES_PX[0])
                show_ms = _cpu_ms(lambda: (win.show(rgb, status_line(sim, 0.0)), win.poll()), 20)
            finally:
                win.close()
            out["window_show_cpu_ms"] = round(show_ms, 2)
        share = out["physics_frame_cpu_ms"] / (1000.0 * frame_s)
        out["physics_core_share"] = round(share, 3)
        out["window_fps_one_core"] = {
            k: round(max(0.0, 1.0 - share) * 1000.0 / (v + show_ms), 1) for k, v in render.items()
        }
    finally:
        sim.close()
    if os.environ.get("DISPLAY"):
        log.info("gui bench: a %s s --gui run (wall clock)", 8 if quick else 20)
        out["gui_run"] = _gui_run(8.0 if quick else 20.0)
    else:
        out["gui_run"] = "skipped: no DISPLAY (run under xvfb-run for it)"
    return out
