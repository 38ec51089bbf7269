"""A session recorded during a test replays to the same poses and the same score.

The session: a scripted procedure (the simulator's ``cbd_cut`` script on the default box) is
turned into marker centroids (the script's tips projected into the three cameras), which go through
the real triangulator, filter and simulator nodes; every message of every topic is recorded to MCAP
as it is produced. Then

- offline: the recorded markers and inputs are fed, in file order, into fresh nodes (the
  simulator ticking where the recording has a ``sim/state``): every pose equals the recorded one
  within 1e-6 mm, and every state (score, criteria, errors) equals the recorded one;
- over zenoh: ``portcas replay --topics markers`` republishes the recording with its timing into a
  fresh ``portcas triangulator`` and ``portcas filter``; the poses they publish, recorded again,
  equal the recorded poses within 1e-6 mm.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from lab.router import start_router, stop_processes
from portcas import wire
from portcas.box import load_box
from portcas.session import Node, ZenohSettings
from services.recorder.core import McapRecorder, read_recording
from services.recorder.node import RecordConfig, ReplayConfig, record, replay
from tests.fakes import FakeClock

BOX = load_box(None)
BOX_ID = BOX.id
T0_NS = 1_800_000_000_000_000_000
FRAME_NS = 33_333_333
POSE_TOL_MM = 1e-6


@dataclass
class Pipeline:
    """Fresh triangulator -> filter -> simulator nodes, wired in-process (no zenoh)."""

    tri: object
    flt: object
    sim_node: object
    sim: object
    raws: list[wire.Raw] = field(default_factory=list)
    poses: list[wire.Pose] = field(default_factory=list)


@contextlib.contextmanager
def _pipeline(on_raw: object = None, on_pose: object = None) -> Iterator[Pipeline]:
    from services.filter.node import FilterNode, FilterNodeConfig
    from services.simulator.node import SimulatorNode
    from services.simulator.sim import SimConfig, Simulator
    from services.triangulator.node import TriangulatorConfig, TriangulatorNode

    sim = Simulator(BOX, SimConfig(scenario="normal", seed=1))
    try:
        sim_node = SimulatorNode(sim, BOX_ID)
        pipe = Pipeline(None, None, sim_node, sim)

        def pose_out(inst: str, pose: wire.Pose) -> None:
            pipe.poses.append(pose)
            if callable(on_pose):
                on_pose(pose)
            sim_node.on_payload(wire.key_pose(BOX_ID, inst), wire.encode(pose))

        flt = FilterNode(
            BOX,
            FilterNodeConfig(box="default"),
            Node("filter", BOX_ID, ZenohSettings()),
            pose_out,
            FakeClock(step_ns=1000),
        )

        def raw_out(inst: str, raw: wire.Raw) -> None:
            pipe.raws.append(raw)
            if callable(on_raw):
                on_raw(raw)
            flt.on_payload(wire.key_raw(BOX_ID, inst), wire.encode(raw))

        # 1 us per call: no group times out; idle() jumps like a quiet start-up
        clock = FakeClock(step_ns=1000)
        pipe.tri = TriangulatorNode(
            BOX, TriangulatorConfig(), Node("triangulator", BOX_ID, ZenohSettings()), raw_out, clock
        )
        # A service waits idle before the first frame (its flush timer runs, no camera has spoken
        # for longer than the camera timeout): exactly what a freshly started triangulator sees.
        pipe.tri.flush()  # type: ignore[attr-defined]
        clock.idle(2.0)
        pipe.flt = flt
        yield pipe
    finally:
        sim.close()


def _markers(script: object, frame: int) -> list[tuple[str, bytes]]:
    t_s = frame / 30.0
    tips = {inst: script.pose_at(inst, t_s) for inst in script.times_s}  # type: ignore[attr-defined]
    out = []
    for c in BOX.cameras:
        dets = []
        for inst, p in tips.items():
            uv = c.project_box(p[None, :])
            if c.in_image(uv)[0]:
                dets.append(wire.MarkerDetection(inst, uv[0], 60.0, 0.95))
        t_ns = T0_NS + frame * FRAME_NS
        msg = wire.Markers(
            BOX_ID, c.id, t_ns, frame, c.width_px, c.height_px, tuple(dets), t_ns + 2_000_000
        )
        out.append((wire.key_markers(BOX_ID, c.id), wire.encode(msg)))
    return out


@pytest.fixture(scope="module")
def session(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, list[wire.Pose], list[wire.SimState]]:
    """Run the scripted session through the real nodes, recording every message."""
    from services.simulator.scripts import build_script

    path = tmp_path_factory.mktemp("session") / "session.mcap"
    states: list[wire.SimState] = []
    with McapRecorder(path, BOX_ID) as rec:
        t_log = [T0_NS]

        def log(key: str, msg: wire.Message) -> None:
            t_log[0] += 1000  # file order = production order
            rec.add(key, wire.encode(msg), t_log[0])

        with _pipeline(
            lambda r: log(wire.key_raw(BOX_ID, r.inst), r),
            lambda p: log(wire.key_pose(BOX_ID, p.inst), p),
        ) as pipe:
            script = build_script("cbd_cut", pipe.sim.anatomy, BOX)  # type: ignore[attr-defined]
            inputs = list(script.inputs)
            n_frames = int(np.ceil((script.duration_s + 0.5) * 30))
            for f in range(n_frames):
                t_log[0] = T0_NS + f * FRAME_NS
                while inputs and inputs[0].t_s <= f / 30.0 + 1e-9:
                    e = inputs.pop(0)
                    msg = wire.Input(
                        BOX_ID,
                        e.inst,
                        T0_NS + f * FRAME_NS,
                        f,
                        e.tool,
                        e.jaw_closed,
                        e.energy,
                        e.command,
                    )
                    log(wire.key_input(BOX_ID, e.inst), msg)
                    pipe.sim_node.on_payload(wire.key_input(BOX_ID, e.inst), wire.encode(msg))  # type: ignore[attr-defined]
                for key, payload in _markers(script, f):
                    t_log[0] += 1000
                    rec.add(key, payload, t_log[0])
                    pipe.tri.on_payload(key, payload)  # type: ignore[attr-defined]
                state, events = pipe.sim_node.tick()  # type: ignore[attr-defined]
                log(wire.key_sim_state(BOX_ID), state)
                for e in events:
                    log(wire.key_sim_event(BOX_ID), e)
                states.append(state)
            poses = list(pipe.poses)
    # every frame triangulated and filtered, both tools, except the first: after a silence
    # longer than the camera timeout the first camera's frame is not waited on with the others
    assert len(poses) == 2 * (n_frames - 1)
    return path, poses, states


def _by_key(poses: list[wire.Pose]) -> dict[tuple[str, int], wire.Pose]:
    return {(p.inst, p.t_ns): p for p in poses}


def test_offline_replay_gives_the_same_poses_and_the_same_score(
    session: tuple[Path, list[wire.Pose], list[wire.SimState]],
) -> None:
    """Recorded markers + inputs into fresh nodes: poses within 1e-6 mm, identical states and score."""
    path, poses, states = session
    recorded, info = read_recording(path)
    assert info.complete
    rec_states = [
        wire.decode(m.payload, wire.SimState) for m in recorded if m.key.endswith("/sim/state")
    ]
    assert [s.score for s in rec_states] == [s.score for s in states]
    with _pipeline() as pipe:
        new_states = []
        for m in recorded:
            if m.key.endswith("/markers"):
                pipe.tri.on_payload(m.key, m.payload)  # type: ignore[attr-defined]
            elif "/input/" in m.key:
                pipe.sim_node.on_payload(m.key, m.payload)  # type: ignore[attr-defined]
            elif m.key.endswith("/sim/state"):
                new_states.append(pipe.sim_node.tick()[0])  # type: ignore[attr-defined]
        replayed = list(pipe.poses)
    assert len(replayed) == len(poses)
    old, new = _by_key(poses), _by_key(replayed)
    assert old.keys() == new.keys()
    err = max(float(np.max(np.abs(old[k].p_mm - new[k].p_mm))) for k in old)
    assert err <= POSE_TOL_MM
    assert len(new_states) == len(rec_states)
    for a, b in zip(rec_states, new_states, strict=True):
        assert (a.score, a.phase, a.criteria, a.n_errors, a.n_critical) == (
            b.score,
            b.phase,
            b.criteria,
            b.n_errors,
            b.n_critical,
        )
    final = rec_states[-1]
    print(
        f"replay: {len(new)} poses, max |dp| {err:.1e} mm, final score {final.score} "
        f"({final.n_errors} errors, {final.n_critical} critical)"
    )
    assert final.n_errors >= 1  # the session did something worth scoring (the CBD cut)


@pytest.mark.zenoh
def test_replay_over_zenoh_retracks_to_the_same_poses(
    session: tuple[Path, list[wire.Pose], list[wire.SimState]], tmp_path: Path
) -> None:
    """portcas replay (markers only) into a fresh triangulator + filter: the same poses."""
    path, poses, _ = session
    cmd = [sys.executable, "-m", "apps.cli", "-q"]
    procs: list[subprocess.Popen[bytes]] = []
    with start_router() as router:
        ep = router.endpoint
        try:
            # Recorded stamps are not in today's box clock: replay them as they are.
            procs.append(
                subprocess.Popen([*cmd, "triangulator", "--no-stamp-checks", "--connect", ep])
            )
            procs.append(
                subprocess.Popen(
                    [*cmd, "filter", "--box", "default", "--fusion", "off", "--connect", ep]
                )
            )
            settings = ZenohSettings(connect=(ep,))
            # wait until both services are up (their liveliness tokens)
            from portcas.session import alive_tokens, session_scope

            with session_scope(settings) as s:
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    services = {t.get("service") for t in alive_tokens(s, BOX_ID, 0.5)}
                    if {"triangulator", "filter"} <= services:
                        break
                    time.sleep(0.2)
                assert {"triangulator", "filter"} <= services
            out = tmp_path / "retracked.mcap"
            stop = threading.Event()
            th = threading.Thread(target=record, args=(RecordConfig(BOX_ID, out), settings, stop))
            th.start()
            try:
                time.sleep(1.0)
                summary = replay(
                    ReplayConfig(path, speed=1.0, topics=("portcas/*/cam/*/markers",)), settings
                )
                time.sleep(1.5)  # the last poses reach the recorder
            finally:
                stop.set()
                th.join(10)
        finally:
            stop_processes(procs)
    assert summary["published"] == 3 * (len(poses) // 2 + 1)
    got, _ = read_recording(out, ["portcas/*/track/*/pose"])
    measured = [p for p in (wire.decode(m.payload, wire.Pose) for m in got) if p.t_obs_pub_ns != 0]
    old, new = _by_key(poses), _by_key(measured)
    assert new.keys() == old.keys()
    err = max(float(np.max(np.abs(old[k].p_mm - new[k].p_mm))) for k in old)
    assert err <= POSE_TOL_MM, f"max |dp| {err:.2e} mm"
    print(f"zenoh replay: {len(new)} poses re-tracked, max |dp| {err:.1e} mm")


def test_portcas_replay_rescore_reproduces_the_recorded_score(
    session: tuple[Path, list[wire.Pose], list[wire.SimState]], capsys: pytest.CaptureFixture[str]
) -> None:
    """`portcas replay FILE --rescore --seed 1 --json`: every frame's score matches, exit 0."""
    import json

    from apps.cli import main

    path, _, states = session
    rc = main(["replay", str(path), "--rescore", "--scenario", "normal", "--seed", "1", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert result["mismatched_frames"] == 0 and result["frames"] == result[
        "recorded_frames"
    ] == len(states)
    assert result["final_score"] == result["recorded_final_score"] == states[-1].score
    assert any(e["severity"] == "critical" for e in result["events"])
