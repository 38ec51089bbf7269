"""``portcas bench sim``: simulator speed and scripted-run outcomes (JSON).

* ``real_time_factor``: simulated / wall time for the full scene (FEM gallbladder, every strand,
  tube and attachment) at 240 Hz physics sub-steps, with both tools in contact: the left grasper
  holding and pulling the fundus (anchored nodes), the right hook energised along the cystic-plate
  line (dividing attachments as it goes). One process, one core (pybullet is single-threaded).
* ``real_time_factor_tool_colliders`` and ``tool_colliders_max_node_jump_mm``: both tips with
  kinematic colliders (``Materials(tool_collision=True)``) resting on the gallbladder, for
  comparison -- pybullet's rigid-deformable contact is slow and jumpy, which is why tools act
  through anchors and the task layer by default.
* ``sim_state_hz``: ``sim/state`` messages per second received over zenoh from a
  ``portcas simulator`` process (loopback router).
* ``pose_to_render_frames``: frames between a pose arriving at the node and the tool body being at
  that pose (the maximum over random poses); 1 means "drawn at the next frame".
* ``expert_criteria_met`` (of 3), ``expert_critical_errors``, ``careless_flags``,
  ``cbd_cut_critical`` from the scripted procedures.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("portcas.bench.sim")


def _rtf(box: Any, frames: int, tool_collision: bool) -> float:
    from portcas.errors import PortcasError
    from services.simulator.physics import Materials
    from services.simulator.scripts import TOWARD_CAMERA, attachment_targets_mm, patient_to_box
    from services.simulator.sim import SimConfig, Simulator

    sim = Simulator(box, SimConfig(seed=1, materials=Materials(tool_collision=tool_collision)))
    try:
        a = sim.anatomy
        grip = a.gallbladder.shape.point(
            np.array([0.86]), np.array([np.pi]), 1.0 if tool_collision else 1.05
        )[0]
        targets = attachment_targets_mm(a, np.arange(len(a.attachments)))
        to_box = lambda p: patient_to_box(box.patient, p)  # noqa: E731
        sim.set_pose("left", to_box(grip))
        sim.set_pose("right", to_box(targets[0]))
        sim.frame()
        sim.set_input("left", "grasper", True, False)
        sim.set_input("right", "hook", False, True)
        t0 = time.perf_counter()
        for k in range(frames):
            u = k / frames
            sim.set_pose("left", to_box(grip + np.array([0.0, -3.0, -4.0]) * math.sin(np.pi * u)))
            q = targets[int(u * (len(targets) - 1))] - 0.5 * TOWARD_CAMERA
            sim.set_pose("right", to_box(q))
            sim.frame()
        wall = time.perf_counter() - t0
        sim_s = frames * sim.config.steps_per_frame * sim.config.dt_s
        log.info(
            "rtf (colliders %s): %.0f frames, %.2f s sim in %.2f s wall",
            tool_collision,
            frames,
            sim_s,
            wall,
        )
        return sim_s / wall
    except PortcasError as exc:
        log.warning("tool colliders: %s", exc)
        return float("nan")
    finally:
        sim.close()


def _rtf_colliders(box: Any, frames: int) -> tuple[float, float]:
    """Both tool tips (with colliders) resting on the gallbladder surface: RTF and max node jump (mm)."""
    from portcas.errors import PortcasError
    from services.simulator.physics import Materials
    from services.simulator.scripts import patient_to_box
    from services.simulator.sim import SimConfig, Simulator

    sim = Simulator(box, SimConfig(seed=1, materials=Materials(tool_collision=True)))
    try:
        shape = sim.anatomy.gallbladder.shape
        r_tip = sim.config.materials.tool_tip_radius_mm
        spots = {"left": (0.8, np.pi), "right": (0.3, 0.6 * np.pi)}
        for k in range(40):
            for inst, (t, ang) in spots.items():
                on = shape.point(np.array([t]), np.array([ang]), 1.0)[0]
                normal = on - shape.point(np.array([t]), np.array([ang]), 0.0)[0]
                normal /= np.linalg.norm(normal)
                sim.set_pose(
                    inst,
                    patient_to_box(box.patient, on + normal * (r_tip + 5.0 * max(0.0, 1 - k / 30))),
                )
            sim.frame()
        t0 = time.perf_counter()
        for _ in range(frames):
            sim.frame()
        wall = time.perf_counter() - t0
        jump = float(np.max(np.linalg.norm(sim.nodes_mm - sim.initial_nodes_mm, axis=1)))
        return frames * sim.config.steps_per_frame * sim.config.dt_s / wall, jump
    except PortcasError as exc:
        log.warning("tool colliders: %s", exc)
        return float("nan"), float("nan")
    finally:
        sim.close()


def _pose_frames(box: Any, trials: int) -> int:
    from portcas import wire
    from services.simulator.node import SimulatorNode
    from services.simulator.sim import SimConfig, Simulator

    sim = Simulator(box, SimConfig(seed=1))
    rng = np.random.default_rng(0)
    worst = 0
    try:
        node = SimulatorNode(sim, box.id)
        for i in range(trials):
            inst = box.instrument_names[i % 2]
            p = box.workspace.centre_mm + rng.uniform(-40, 40, 3)
            msg = wire.Pose(
                box.id,
                inst,
                time.time_ns(),
                i,
                p,
                np.zeros(3),
                np.eye(3),
                np.array([0, 0, -1.0]),
                "tracking",
            )
            node.on_payload(wire.key_pose(box.id, inst), wire.encode(msg))
            want = box.patient.to_patient(p)
            for n in range(1, 5):
                node.tick()
                if np.allclose(sim.physics.tool_tip_mm(inst), want, atol=1e-6):
                    worst = max(worst, n)
                    break
            else:
                worst = max(worst, 99)
    finally:
        sim.close()
    return worst


def _state_hz(window_s: float) -> float:
    from lab.router import router_in_process
    from portcas import wire

    times: list[float] = []
    with router_in_process() as (endpoint, session):
        sub = session.declare_subscriber(
            wire.key_sim_state("box1"), lambda s: times.append(time.monotonic())
        )
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "apps.cli",
                "-q",
                "simulator",
                "--connect",
                endpoint,
                "--duration",
                str(window_s + 6.0),
            ],
            stdout=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 20
            while not times and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)
            n0, t0 = len(times), time.monotonic()
            time.sleep(window_s)
            rate = (len(times) - n0) / (time.monotonic() - t0)
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
            sub.undeclare()
    return rate


def _render_fps(box: Any, frames: int) -> dict[str, float]:
    """The trainee's laparoscope image at 960x540, headless (EGL), full scene, tools in view.

    Physics frames run between the renders (untimed); the timed part is ``Simulator.render``
    (pybullet's OpenGL pass + our shading) on a moving scene with smoke from an energised hook.
    ``render_seg_ms``: the same with the segmentation pass the visual CVS uses (time-outs only).
    """
    from services.simulator.scripts import patient_to_box
    from services.simulator.sim import SimConfig, Simulator

    sim = Simulator(box, SimConfig(seed=1))
    try:
        a = sim.anatomy
        neck = a.gallbladder.shape.neck_mm
        target = a.view_target_mm
        sim.render(960, 540)  # warm-up: textures, GL buffers
        times = []
        for k in range(frames):
            u = 2 * np.pi * k / max(frames, 1)
            sim.set_pose(
                "right",
                patient_to_box(box.patient, neck + 8 * np.array([np.cos(u), -1.0, np.sin(u)])),
            )
            sim.set_pose("left", patient_to_box(box.patient, target + np.array([30.0, 0.0, 5.0])))
            sim.set_input("right", "hook", False, k % 20 < 10)
            sim.frame()
            if k % 20 < 10:
                sim.renderer.effects.energy_at(sim.hands["right"].tip_mm, sim.t_s)
            t0 = time.perf_counter()
            sim.render(960, 540)
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(max(3, frames // 10)):
            sim.render_frame(960, 540, segmentation=True)
        seg_ms = 1e3 * (time.perf_counter() - t0) / max(3, frames // 10)
        ms = 1e3 * np.asarray(times)
        return {
            "render_fps": round(1e3 / float(np.mean(ms)), 1),
            "render_ms_mean": round(float(np.mean(ms)), 1),
            "render_ms_p95": round(float(np.percentile(ms, 95)), 1),
            "render_seg_ms": round(seg_ms, 1),
            "render_egl": bool(sim.physics.egl),
        }
    finally:
        sim.close()


def _outcomes(box: Any) -> dict[str, Any]:
    from services.simulator.scripts import build_script, run_script
    from services.simulator.sim import SimConfig, Simulator

    out: dict[str, Any] = {}
    for name, scenario, seed in (
        ("expert", "normal", 1),
        ("careless", "normal", 1),
        ("cbd_cut", "short_duct", 3),
    ):
        sim = Simulator(box, SimConfig(scenario=scenario, seed=seed))
        try:
            t0 = time.perf_counter()
            run_script(sim, build_script(name, sim.anatomy, box))
            wall = time.perf_counter() - t0
            task = sim.task
            if name == "expert":
                out["expert_criteria_met"] = sum(task.criteria.values())
                out["expert_critical_errors"] = task.n_critical
                out["expert_errors"] = [e.name for e in task.errors]
                out["expert_complete"] = task.complete
                out["expert_score"] = task.score
                out["expert_sim_s"] = round(sim.t_s, 2)
                out["expert_real_time_factor"] = round(sim.t_s / wall, 2)
            elif name == "careless":
                out["careless_flags"] = sorted({e.name for e in task.errors})
            else:
                out["cbd_cut_critical"] = any(
                    e.name == "bile_duct_injury" and e.severity == "critical" for e in task.errors
                )
        finally:
            sim.close()
    return out


def run(out_dir: Path | None = None, quick: bool = False) -> dict[str, Any]:
    from portcas.box import load_box

    box = load_box(None)
    frames = 150 if quick else 600
    result: dict[str, Any] = {
        "physics_hz": 240,
        "gallbladder_nodes": None,
        "real_time_factor": round(_rtf(box, frames, False), 2),
        "pose_to_render_frames": _pose_frames(box, 20 if quick else 100),
        "sim_state_hz": round(_state_hz(2.0 if quick else 5.0), 1),
        "cpu_count": os.cpu_count(),
    }
    from services.simulator.anatomy import build_anatomy

    result["gallbladder_nodes"] = build_anatomy("normal", 1).gallbladder.mesh.n_nodes
    rtf_c, jump = _rtf_colliders(box, frames // 4)
    result["real_time_factor_tool_colliders"] = round(rtf_c, 2)
    result["tool_colliders_max_node_jump_mm"] = round(jump, 1)
    result.update(_render_fps(box, 40 if quick else 150))
    result.update(_outcomes(box))
    return result


if __name__ == "__main__":
    import json

    logging.basicConfig(level=logging.INFO)
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2, default=float))
