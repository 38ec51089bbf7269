"""``portcas bench sim``: simulator speed and scripted-run outcomes (JSON).

* ``real_time_factor``: simulated / wall time over the whole expert run on the default variant,
  full scene, our contact on (tool tips and shafts push the gallbladder after every 160 Hz physics step),
  one process, one core (pybullet is single-threaded); ``real_time_factor_min_1s`` is the worst
  one-second window over every variant's expert run: over every run of consecutive frames that
  simulates one second (inputs, commands and the CVS time-out included), one second over the
  wall time those frames took; ``worst_1s_at_s`` (per variant) is where that window starts.
* ``real_time_factor_contact_stress``: both tools in contact all the time (grasper pulling, hook
  energised along the cystic plate).
* ``max_penetration_mm``: the deepest any gallbladder surface point was inside a tool shape after a
  physics step, over every variant's expert run (the liver is rigid and stops the tools:
  ``liver_asked_penetration_mm`` is how far a script asked a tool into it).
* ``real_time_factor_tool_colliders`` and ``tool_colliders_max_node_jump_mm``: pybullet's own
  deformable contact instead (kinematic tip colliders, our contact off) resting on the
  gallbladder, for comparison.
* ``variants`` (name, label, difficulty, teaching point), ``expert_by_variant`` (each run's
  completion, errors, score, speed), ``fault_scripts`` (name -> the errors it raised and whether
  they are exactly the one intended).
* ``sim_state_hz``: ``sim/state`` messages per second received over zenoh from a
  ``portcas simulator --script expert`` process (loopback router), over ``STATE_WINDOW_S`` of the
  expert's grasping and dissection (moving instruments, contact); ``sim_state_hz_min_1s`` is its
  worst one-second bin.
* Load-independent figures (the machine may be shared): ``sim_frame_cpu_ms`` (CPU per simulator
  frame over the expert run), ``real_time_factor_cpu`` and ``real_time_factor_cpu_min_1s``
  (simulated time per CPU second, whole run and worst one-second window), ``cvs_timeout_ms`` and
  ``cvs_timeout_cpu_ms`` (the frame that renders and judges the CVS doublet); ``load_avg_1min``
  at the start and the end of the benchmark.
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

    # pybullet's own contact at the settings it needs: 240 Hz and a 1.2 mm margin (at the
    # simulator's 160 Hz a node jumped 712 mm; with its 3 mm margin the solver diverged: measured).
    own = Materials(tool_collision=True, collision_margin_mm=1.2)
    sim = Simulator(
        box, SimConfig(seed=1, contact=False, dt_s=1 / 240, steps_per_frame=6, materials=own)
    )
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
            # A pose inside the liver puts the tool at the liver's surface (it is rigid there).
            want = sim._tool_tip_outside_liver(box.patient.to_patient(p), sim.hands[inst].inp.tool)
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


STATE_WINDOW_S = 10.0
STATE_SKIP_S = 4.0  # the scene is built and the grasper has taken the pouch


def _state_hz(window_s: float) -> tuple[float, float]:
    """``sim/state`` rate (Hz) received from ``portcas simulator --script expert`` over
    ``window_s`` once the procedure is under way, and the worst one-second bin."""
    from lab.router import PORTCAS, router_in_process
    from portcas import wire

    times: list[float] = []
    with router_in_process() as (endpoint, session):
        sub = session.declare_subscriber(
            wire.key_sim_state("box1"), lambda s: times.append(time.monotonic())
        )
        proc = subprocess.Popen(
            [
                *PORTCAS,
                "-q",
                "simulator",
                "--script",
                "expert",
                "--connect",
                endpoint,
                "--duration",
                str(STATE_SKIP_S + window_s + 6.0),
            ],
            stdout=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 30
            while not times and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(STATE_SKIP_S)
            n0, t0 = len(times), time.monotonic()
            time.sleep(window_s)
            t1 = time.monotonic()
            rate = (len(times) - n0) / (t1 - t0)
            got = np.asarray([t for t in times if t0 <= t < t1])
            bins = np.histogram(got, bins=np.arange(t0, t1 - 0.999, 1.0))[0] if len(got) else [0]
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
            sub.undeclare()
    return rate, float(np.min(bins))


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
        times: list[float] = []
        cpu: list[float] = []  # CPU seconds of this process (all threads: llvmpipe draws on both)
        gl: list[float] = []  # of the wall time, pybullet's OpenGL pass (llvmpipe)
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
            t0, c0 = time.perf_counter(), time.process_time()
            sim.render(960, 540)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            gl.append(sim.renderer.last_gl_s)
        t0 = time.perf_counter()
        for _ in range(max(3, frames // 10)):
            sim.render_frame(960, 540, segmentation=True)
        seg_ms = 1e3 * (time.perf_counter() - t0) / max(3, frames // 10)
        # For comparison (not the headline): pybullet draws at 2/3 size, the image is upscaled.
        sim.renderer.gl_scale = 2.0 / 3.0
        t0 = time.perf_counter()
        for _ in range(max(5, frames // 5)):
            sim.render(960, 540)
        scaled_ms = 1e3 * (time.perf_counter() - t0) / max(5, frames // 5)
        sim.renderer.gl_scale = 1.0
        ms = 1e3 * np.asarray(times)
        return {
            "render_fps_gl_640x360_upscaled": round(1e3 / scaled_ms, 1),
            "render_fps": round(1e3 / float(np.mean(ms)), 1),
            "render_ms_mean": round(float(np.mean(ms)), 1),
            "render_ms_p95": round(float(np.percentile(ms, 95)), 1),
            "render_seg_ms": round(seg_ms, 1),
            "render_cpu_ms_mean": round(1e3 * float(np.mean(cpu)), 1),
            "render_gl_ms_mean": round(1e3 * float(np.mean(gl)), 1),
            "render_egl": bool(sim.physics.egl),
        }
    finally:
        sim.close()


# Labelled CVS states per variant: (name, fraction of strands divided, fraction of lower-third
# attachments released, covering strands of this structure kept). Near misses sit just on the
# wrong side of a criterion.
CVS_STATES = (
    ("untouched", 0.0, 0.0, ""),
    ("half_dissected", 0.5, 0.0, ""),
    ("near_miss_fat_left", 0.85, 1.0, ""),
    ("near_miss_artery_covered", 1.0, 1.0, "cystic_artery"),
    ("near_miss_plate_attached", 1.0, 0.7, ""),
    ("plate_untouched", 1.0, 0.0, ""),
    ("cvs_just_met", 0.95, 0.9, ""),
    ("cvs", 1.0, 1.0, ""),
)
# double_artery: a third structure enters until the small branch is dealt with, so "two and
# only two" must fail in every one of its states (the bench's labels say so).
CVS_VARIANTS = (("normal", 1), ("short_duct", 3), ("crossing_artery", 2), ("double_artery", 1))


def set_cvs_state(
    sim: Any, strand_fraction: float, attached_released: float, keep_covering: str, seed: int
) -> None:
    """Put ``sim``'s scene into a dissection state (strands divided, lower third released),
    with the infundibulum held in the opening traction (the triangle shown, as at a time-out)."""
    from services.simulator.scripts import hold_traction

    hold_traction(sim)
    rng = np.random.default_rng(seed)
    a = sim.anatomy
    n = len(a.strands)
    keep = np.zeros(n, dtype=bool)
    if keep_covering:
        keep = a.strands.covers == a.structure_index(keep_covering)
    order = rng.permutation(np.flatnonzero(~keep))
    for i in order[: round(strand_fraction * n)]:
        sim.strands_divided[i] = True
        sim.physics.remove_strand(int(i))
    lower = rng.permutation(np.flatnonzero(a.attachment_lower_third))
    for k in lower[: int(np.ceil(attached_released * len(lower) - 1e-9))]:
        sim.attachments_released[k] = True
        sim.physics.release_attachment(int(k))
    for _ in range(10):  # let the freed neck settle
        sim.frame()
    sim.task.update(sim.t_s, sim.facts())


def _in_triangle(anatomy: Any, p_mm: np.ndarray, slab_mm: float = 12.0) -> np.ndarray:
    """Points (N, 3) inside the hepatocystic triangle (the duct-artery polygon, as a slab)."""
    from matplotlib.path import Path as Polygon

    from services.simulator.visual_cvs import _triangle_polygon_mm

    poly = _triangle_polygon_mm(anatomy)
    c = poly.mean(axis=0)
    _, _, vt = np.linalg.svd(poly - c)
    e1, e2, normal = vt
    inside = Polygon(np.stack([(poly - c) @ e1, (poly - c) @ e2], axis=1)).contains_points(
        np.stack([(p_mm - c) @ e1, (p_mm - c) @ e2], axis=1)
    )
    return inside & (np.abs((p_mm - c) @ normal) < slab_mm)  # type: ignore[no-any-return]


def scene_labels(sim: Any) -> dict[str, bool]:
    """What the scene *is*, as a surgeon labelling it would say (from geometry, not pixels).

    * triangle cleared: no fat or connective-tissue strand left inside the hepatocystic
      triangle (any of five points along a remaining strand inside the duct-artery slab);
    * lower third off the plate and two structures: the task model's criteria (fraction of the
      lower-third attachments still attached; every strand over the entering structures divided).
    """
    a = getattr(sim, "now", sim.anatomy)  # the scene as traction holds it now
    st = a.strands
    left = np.flatnonzero(~sim.strands_divided)
    fat_inside = False
    for i in left:
        pts = st.p0_mm[i] + np.linspace(0.1, 0.9, 5)[:, None] * (st.p1_mm[i] - st.p0_mm[i])
        fat_inside |= bool(_in_triangle(a, pts).any())
    crit = dict(sim.task.criteria)
    return {
        "triangle_cleared": not fat_inside,
        "lower_third_off_plate": crit["lower_third_off_plate"],
        "two_structures": crit["two_structures"],
    }


def _cvs_agreement(box: Any, out_dir: Path | None) -> dict[str, Any]:
    """Visual CVS judgement (segmentation images of the doublet) against the labelled states.

    Labels (``scene_labels``) say what the scene *is* (geometry of the strands left, attachments
    released, covering strands); the judgement is what the two photographs *show*. Agreement
    counts each (state, criterion) pair; ``..._states``: all three criteria agree.
    """
    from services.simulator import visual_cvs
    from services.simulator.anatomy import build_anatomy
    from services.simulator.sim import SimConfig, Simulator

    pairs = agree = states_ok = 0
    rows = []
    for scenario, seed in CVS_VARIANTS:
        anatomy = build_anatomy(scenario, seed)  # once per variant: every state starts from it
        for k, (name, fs, fa, keep) in enumerate(CVS_STATES):
            sim = Simulator(box, SimConfig(scenario=scenario, seed=seed, settle_s=0.3), anatomy)
            try:
                set_cvs_state(sim, fs, fa, keep, seed * 100 + k)
                label = scene_labels(sim)
                judged = visual_cvs.judge(sim).criteria
                same = [label[c] == judged[c] for c in label]
                pairs += len(same)
                agree += sum(same)
                states_ok += all(same)
                rows.append({"variant": scenario, "state": name, "label": label, "visual": judged})
                if not all(same):
                    log.info(
                        "cvs disagreement %s/%s: label %s visual %s", scenario, name, label, judged
                    )
            finally:
                sim.close()
    out: dict[str, Any] = {
        "cvs_visual_agreement": round(agree / max(pairs, 1), 3),
        "cvs_visual_agreement_states": round(states_ok / max(len(rows), 1), 3),
        "cvs_visual_states": len(rows),
    }
    if out_dir is not None:
        import json

        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "cvs_states.json").write_text(json.dumps(rows, indent=2), encoding="utf-8")
    return out


def _expert_run(box: Any, scenario: str, seed: int = 1) -> dict[str, Any]:
    """The expert procedure on one variant, timed frame by frame (contact on, full scene)."""
    from services.simulator.scripts import ScriptPlayer, build_script
    from services.simulator.sim import SimConfig, Simulator

    # Set up as the live simulator (``portcas simulator``) is: the renderer ready before the clock.
    sim = Simulator(box, SimConfig(scenario=scenario, seed=seed, prepare_render=True))
    try:
        script = build_script("expert", sim.anatomy, box)
        player = ScriptPlayer(script)
        frame_s = sim.config.steps_per_frame * sim.config.dt_s
        walls, cpus = [], []
        timeouts: list[int] = []  # frames that took a CVS time-out (the doublet is rendered)
        t_start = time.perf_counter()
        cpu_start = time.process_time()
        while sim.t_s < script.duration_s + 0.5:
            t0, c0 = time.perf_counter(), time.process_time()
            n_doublets = len(sim.cvs_doublets)
            player.apply(sim, sim.t_s + frame_s)
            sim.frame()
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            if len(sim.cvs_doublets) > n_doublets:
                timeouts.append(len(walls) - 1)
        total = time.perf_counter() - t_start
        cpu = time.process_time() - cpu_start
        w, c = np.asarray(walls), np.asarray(cpus)
        per_s = max(1, round(1.0 / frame_s))

        def windows(x: np.ndarray) -> np.ndarray:
            """Time taken by each run of ``per_s`` consecutive frames: every one-second window
            of simulated time, from the first frame on (the scene is built and settled before
            the clock starts)."""
            return np.convolve(x, np.ones(per_s), mode="valid") if len(x) >= per_s else x

        def worst_1s(x: np.ndarray) -> float:
            return float(windows(x).max())

        task = sim.task
        return {
            "complete": task.complete,
            "errors": [e.name for e in task.errors],
            "score": task.score,
            "criteria_met": sum(task.criteria.values()),
            "sim_s": round(sim.t_s, 2),
            "real_time_factor": round(sim.t_s / total, 2),
            # Simulated time per CPU second of this process: what one free core would give.
            "real_time_factor_cpu": round(sim.t_s / max(cpu, 1e-9), 2),
            "real_time_factor_min_1s": round(per_s * frame_s / worst_1s(w), 2),
            "real_time_factor_cpu_min_1s": round(per_s * frame_s / worst_1s(c), 2),
            # Where the worst window starts (simulated s), to tell a stall from a slow stretch.
            "worst_1s_at_s": round(float(np.argmax(windows(w))) * frame_s, 2),
            "worst_1s_cpu_at_s": round(float(np.argmax(windows(c))) * frame_s, 2),
            "frame_cpu_ms": round(1e3 * float(c.mean()), 2),
            "frame_cpu_ms_max": round(1e3 * float(c.max()), 1),
            "cvs_timeout_ms": round(1e3 * float(w[timeouts].max()), 1) if timeouts else None,
            "cvs_timeout_cpu_ms": round(1e3 * float(c[timeouts].max()), 1) if timeouts else None,
            "max_penetration_mm": round(sim.max_penetration_mm, 2),
            "liver_asked_penetration_mm": round(sim.max_liver_penetration_mm, 2),
        }
    finally:
        sim.close()


def triangle_window_mm(anatomy: Any) -> np.ndarray:
    """The hepatocystic triangle's outline: from the neck along the cystic duct to the junction,
    up the common hepatic duct to the liver's edge, and back along the liver to the neck."""
    cd = anatomy.structure("cystic_duct").points_mm
    chd = anatomy.structure("common_hepatic_duct").points_mm
    inside = anatomy.liver.depth_inside_mm(chd) > -2.0
    top = int(np.argmax(inside)) if inside.any() else len(chd) - 1
    up = chd[: max(top, 2)]
    edge = anatomy.liver_points_mm(np.array([up[-1], cd[0] + np.array([0.0, 0.0, 6.0])]))
    return np.vstack([cd, up, edge])  # type: ignore[no-any-return]


# What hides the triangle when it lies nearer the camera than the triangle's own plane: the
# organs and the instruments (fat, peritoneum and the structures are the triangle's contents).
OCCLUDERS = ("liver", "gallbladder", "tool", "wall")
PLANE_TOL_MM = 2.0  # nearer than the plane by more than this (the plane is a fit to the outline)


def _plane_depth_mm(cam: Any, outline_mm: np.ndarray, w: int, h: int) -> np.ndarray:
    """(H, W) depth along the view axis at which each pixel's ray meets the triangle's plane
    (the least-squares plane through its outline); inf where the ray runs parallel to it."""
    centre = outline_mm.mean(axis=0)
    normal = np.linalg.svd(outline_mm - centre)[2][-1]
    f = 0.5 * h / np.tan(np.radians(cam.fov_deg) / 2)
    u = (np.arange(w) - w / 2 + 0.5) / f
    v = -(np.arange(h) - h / 2 + 0.5) / f
    # A ray's direction scaled to unit depth along the view axis: view + u * right + v * up.
    d_n = (
        float(cam.view_dir @ normal)
        + u[None, :] * float(cam.right_dir @ normal)
        + v[:, None] * float(cam.up_dir @ normal)
    )
    with np.errstate(divide="ignore"):
        z = float((centre - cam.tip_mm) @ normal) / d_n
    return np.where(z > 0, z, np.inf)  # type: ignore[no-any-return]


def _visible_triangle_px(sim: Any, cam: Any, w: int, h: int, depth_tested: bool = True) -> int:
    """Pixels of the triangle's outline (current anatomy) that the segmentation image shows as
    neither gallbladder nor instrument (fat, structures and the window between them count).

    ``depth_tested`` (the default): also hidden is any organ or instrument (``OCCLUDERS``: the
    liver's edge, the bowel) nearer the camera than the triangle's plane. It only adds to what
    hides (the gallbladder and the instruments hide wherever they are), so it is never easier
    than the classes-only measure (``depth_tested=False``)."""
    from services.simulator.render import CLASS_ID
    from services.simulator.visual_cvs import _fill

    frame = sim.renderer.render(cam, w, h, segmentation=True)
    outline = triangle_window_mm(sim.now)
    px, z = cam.project(outline, w, h)
    if not np.all(z > 5):
        return 0
    window = _fill(px, (h, w), poly=True) & frame.field
    cls = frame.classes
    hidden = (cls == CLASS_ID["gallbladder"]) | (cls == CLASS_ID["tool"])
    if depth_tested:
        near = frame.depth_mm < _plane_depth_mm(cam, outline, w, h) - PLANE_TOL_MM
        hidden |= near & np.isin(cls, [CLASS_ID[c] for c in OCCLUDERS])
    return int((window & ~hidden).sum())


def play_to_dissection(sim: Any, box: Any) -> None:
    """Play the expert until the traction is held (its first hook input marks the dissection's
    start)."""
    from services.simulator.scripts import ScriptPlayer, build_script

    script = build_script("expert", sim.anatomy, box)
    player = ScriptPlayer(script)
    first_hook = next(e.t_s for e in script.inputs if e.tool == "hook")
    frame_s = sim.config.steps_per_frame * sim.config.dt_s
    while sim.t_s < first_hook:
        player.apply(sim, sim.t_s + frame_s)
        sim.frame()


def _triangle_exposure(box: Any) -> dict[str, Any]:
    """Visible hepatocystic-triangle area from a fixed view (the scope as it starts), at rest
    (the liver's free border hanging over the hilum, the pouch folded over the triangle) and
    after the expert's traction: the infundibulum drawn out and the assistant's fundus lift
    that rolls the border up (expert script, through its inputs, tracked by the simulator)."""
    from services.simulator.sim import SimConfig, Simulator

    sim = Simulator(box, SimConfig(seed=1))
    try:
        cam = sim.camera
        w, h = 480, 270
        before = _visible_triangle_px(sim, cam, w, h)
        before_cls = _visible_triangle_px(sim, cam, w, h, depth_tested=False)
        play_to_dissection(sim, box)
        after = _visible_triangle_px(sim, cam, w, h)
        after_cls = _visible_triangle_px(sim, cam, w, h, depth_tested=False)
        return {
            "triangle_px_before": before,
            "triangle_px_after": after,
            "triangle_exposure_gain": round(after / max(before, 1), 2),
            # The classes-only measure (gallbladder and instrument pixels hide, at any depth).
            "triangle_px_before_classes_only": before_cls,
            "triangle_px_after_classes_only": after_cls,
            "triangle_exposure_gain_classes_only": round(after_cls / max(before_cls, 1), 2),
            "neck_moved_mm": round(float(np.linalg.norm(sim.d_neck_mm)), 1),
        }
    finally:
        sim.close()


def _faults(box: Any) -> dict[str, Any]:
    """Each faulty script on its variant, played whole: the errors it raised, and whether they
    are exactly the one intended."""
    from services.simulator.scripts import FAULT_SCRIPTS, fault_script, run_script
    from services.simulator.sim import SimConfig, Simulator

    out: dict[str, Any] = {}
    for name, (variant, error) in FAULT_SCRIPTS.items():
        sim = Simulator(box, SimConfig(scenario=variant, seed=1))
        try:
            run_script(sim, fault_script(name, sim.anatomy, box))
            errors = [e.name for e in sim.task.errors]
            out[name] = {
                "variant": variant,
                "errors": errors,
                "intended": errors == [error],
                "score": sim.task.score,
                "failed": sim.task.failed,
            }
            log.info("fault %s on %s: %s", name, variant, errors)
        finally:
            sim.close()
    return out


def _experts(box: Any, quick: bool = False) -> dict[str, Any]:
    """The expert on every variant (timed frame by frame) and the headline real-time figures."""
    from services.simulator.anatomy import VARIANTS

    out: dict[str, Any] = {
        "variants": [
            {
                "name": v.name,
                "label": v.label,
                "difficulty": v.difficulty,
                "teaching_point": v.teaching_point,
            }
            for v in VARIANTS.values()
        ]
    }
    by_variant = {}
    for name in VARIANTS if not quick else ("normal",):
        by_variant[name] = _expert_run(box, name)
        log.info("expert on %s: %s", name, by_variant[name])
    out["expert_by_variant"] = by_variant
    normal = by_variant["normal"]
    # The headline real-time figures: the whole expert run on the default variant; the worst
    # one-second window over every variant.
    out["real_time_factor"] = normal["real_time_factor"]
    out["real_time_factor_cpu"] = normal["real_time_factor_cpu"]
    out["real_time_factor_min_1s"] = min(v["real_time_factor_min_1s"] for v in by_variant.values())
    out["real_time_factor_cpu_min_1s"] = min(
        v["real_time_factor_cpu_min_1s"] for v in by_variant.values()
    )
    out["sim_frame_cpu_ms"] = normal["frame_cpu_ms"]
    timeouts = [v for v in by_variant.values() if v["cvs_timeout_ms"] is not None]
    out["cvs_timeout_ms"] = max((v["cvs_timeout_ms"] for v in timeouts), default=None)
    out["cvs_timeout_cpu_ms"] = max((v["cvs_timeout_cpu_ms"] for v in timeouts), default=None)
    out["max_penetration_mm"] = max(v["max_penetration_mm"] for v in by_variant.values())
    out["expert_criteria_met"] = normal["criteria_met"]
    out["expert_errors"] = normal["errors"]
    out["expert_complete"] = normal["complete"]
    out["expert_score"] = normal["score"]
    return out


def _scripts(box: Any) -> dict[str, Any]:
    """The fault scripts, the careless procedure and the common-bile-duct cut."""
    from services.simulator.scripts import build_script, run_script
    from services.simulator.sim import SimConfig, Simulator

    out: dict[str, Any] = {"fault_scripts": _faults(box)}
    for name, scenario, seed in (("careless", "normal", 1), ("cbd_cut", "short_duct", 3)):
        sim = Simulator(box, SimConfig(scenario=scenario, seed=seed))
        try:
            run_script(sim, build_script(name, sim.anatomy, box))
            task = sim.task
            if name == "careless":
                out["careless_flags"] = sorted({e.name for e in task.errors})
            else:
                out["cbd_cut_critical"] = any(
                    e.name == "bile_duct_injury" and e.severity == "critical" for e in task.errors
                )
                out["cbd_cut_score"] = task.score
        finally:
            sim.close()
    return out


class _Progress:
    """Progress on stderr: each part of the benchmark with its wall and CPU seconds."""

    def __init__(self, parts: int) -> None:
        self.parts = parts
        self.done = 0
        self.t0 = time.perf_counter()

    def run(self, name: str, fn: Any, *args: Any) -> Any:
        t0, c0 = time.perf_counter(), time.process_time()
        log.info("sim bench [%d/%d] %s ...", self.done + 1, self.parts, name)
        out = fn(*args)
        self.done += 1
        log.info(
            "sim bench [%d/%d] %s: %.1f s (%.1f s CPU; %.0f s so far)",
            self.done,
            self.parts,
            name,
            time.perf_counter() - t0,
            time.process_time() - c0,
            time.perf_counter() - self.t0,
        )
        return out


def run(out_dir: Path | None = None, quick: bool = False) -> dict[str, Any]:
    from portcas.box import load_box
    from services.simulator.anatomy import build_anatomy
    from services.simulator.sim import SimConfig

    box = load_box(None)
    frames = 150 if quick else 600
    progress = _Progress(9)
    result: dict[str, Any] = {
        "physics_hz": round(1.0 / SimConfig().dt_s),
        "cpu_count": os.cpu_count(),
        "load_avg_1min_start": round(os.getloadavg()[0], 2),
        "gallbladder_nodes": build_anatomy("normal", 1).gallbladder.mesh.n_nodes,
    }
    result["real_time_factor_contact_stress"] = round(
        progress.run("contact stress", _rtf, box, frames, False), 2
    )
    result["pose_to_render_frames"] = progress.run(
        "pose to render", _pose_frames, box, 20 if quick else 100
    )
    hz, hz_min = progress.run("sim/state rate", _state_hz, 4.0 if quick else STATE_WINDOW_S)
    result["sim_state_hz"] = round(hz, 1)
    result["sim_state_hz_min_1s"] = round(hz_min, 1)
    rtf_c, jump = progress.run("pybullet's own contact", _rtf_colliders, box, frames // 4)
    result["real_time_factor_tool_colliders"] = round(rtf_c, 2)
    result["tool_colliders_max_node_jump_mm"] = round(jump, 1)
    result.update(progress.run("render fps", _render_fps, box, 40 if quick else 150))
    result.update(progress.run("CVS agreement", _cvs_agreement, box, out_dir))
    result.update(progress.run("triangle exposure", _triangle_exposure, box))
    result.update(progress.run("expert on every variant", _experts, box, quick))
    result.update(progress.run("fault and other scripts", _scripts, box))
    result["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    return result


if __name__ == "__main__":
    import json

    logging.basicConfig(level=logging.INFO)
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2, default=float))
