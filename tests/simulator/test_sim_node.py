"""The simulator node: bytes in (bad ones rejected), state and events out; zenoh smoke test."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from lab.router import PORTCAS, start_router
from portcas import wire
from portcas.box import Box
from services.simulator.input_cli import InputState
from services.simulator.node import SimulatorNode
from services.simulator.scripts import patient_to_box
from services.simulator.sim import Simulator


def _pose(box_id: str, inst: str, p_mm: np.ndarray, seq: int = 1) -> bytes:
    return wire.encode(
        wire.Pose(
            box_id,
            inst,
            time.time_ns(),
            seq,
            np.asarray(p_mm, float),
            np.zeros(3),
            np.eye(3),
            np.array([0.0, 0.0, -1.0]),
            "tracking",
        )
    )


def _input(
    box_id: str, inst: str, tool: str, jaw: bool = False, energy: bool = False, command: str = ""
) -> bytes:
    return wire.encode(wire.Input(box_id, inst, time.time_ns(), 1, tool, jaw, energy, command))


def test_bad_pose_and_input_messages_are_rejected_without_stopping(sim: Simulator) -> None:
    node = SimulatorNode(sim, "box1")
    good_key = wire.key_pose("box1", "left")
    bad = [
        (good_key, b"\xc1 not msgpack"),
        (good_key, msgpack.packb({"v": 2, "box": "box1"})),
        (good_key, msgpack.packb([1, 2, 3])),
        (good_key, _pose("box1", "left", [0, 0, 0])[:-3]),
        (
            good_key,
            msgpack.packb(
                {
                    **wire.Pose(
                        "box1",
                        "left",
                        1,
                        1,
                        np.zeros(3),
                        np.zeros(3),
                        np.eye(3),
                        np.array([0, 0, 1.0]),
                        "tracking",
                    ).to_wire(),
                    "p_mm": [float("nan"), 0, 0],
                }
            ),
        ),
        (good_key, _pose("box1", "left", [5000.0, 0, 0])),
        (good_key, _pose("box1", "right", [0, 0, 0])),  # body says right, key says left
        (wire.key_pose("box2", "left"), _pose("box2", "left", [0, 0, 0])),
        (wire.key_pose("box1", "third"), _pose("box1", "third", [0, 0, 0])),
        (
            wire.key_input("box1", "left"),
            msgpack.packb({**wire.Input("box1", "left", 1, 1).to_wire(), "tool": "laser"}),
        ),
        (
            wire.key_input("box1", "left"),
            _input("box1", "left", "hook", command="selfdestruct")[:-1] + b"x",
        ),
        ("portcas/box1/sim/state", b""),
        ("not/a/portcas/key", b""),
    ]
    for key, payload in bad:
        node.on_payload(key, payload)
    assert node.counters["rejected"] == len(bad)
    assert node.counters["poses"] == 0 and node.counters["inputs"] == 0
    state, _ = node.tick()
    assert state.sim_time_s > 0
    # Good messages still work after all that.
    target_patient = sim.anatomy.view_target_mm + np.array([0.0, -20.0, 10.0])
    node.on_payload(
        good_key, _pose("box1", "left", patient_to_box(sim.box.patient, target_patient))
    )
    node.on_payload(wire.key_input("box1", "left"), _input("box1", "left", "hook", energy=True))
    state, _ = node.tick()
    assert state.tools["left"].tool == "hook" and state.tools["left"].energy
    np.testing.assert_allclose(state.tools["left"].tip_mm, target_patient, atol=1e-9)
    assert node.counters["rejected"] == len(bad)


def test_pose_in_moves_the_rendered_instrument_within_one_frame(sim: Simulator) -> None:
    """The pose received before a frame is where the tool body is drawn after that frame."""
    node = SimulatorNode(sim, "box1")
    target = sim.anatomy.view_target_mm + np.array([5.0, -25.0, 5.0])
    node.on_payload(
        wire.key_pose("box1", "right"),
        _pose("box1", "right", patient_to_box(sim.box.patient, target)),
    )
    state, _ = node.tick()
    np.testing.assert_allclose(sim.physics.tool_tip_mm("right"), target, atol=1e-6)
    np.testing.assert_allclose(state.tools["right"].tip_mm, target, atol=1e-6)
    assert wire.decode(wire.encode(state), wire.SimState).tools["right"].tool == "grasper"


def test_events_are_encoded_as_valid_wire_messages(sim: Simulator) -> None:
    node = SimulatorNode(sim, "box1")
    node.on_payload(
        wire.key_input("box1", "right"), _input("box1", "right", "grasper", command="cvs_timeout")
    )
    _, events = node.tick()
    decoded = [wire.decode(wire.encode(e), wire.SimEvent) for e in events]
    # Training mode: the time-out's verdict, then a hint saying what the photographs showed.
    assert [(e.kind, e.name, e.severity) for e in decoded] == [
        ("error", "premature_cvs", "major"),
        ("info", "hint", "info"),
    ]


def test_input_lines_map_to_tool_jaw_energy_and_commands() -> None:
    st = InputState(("left", "right"), "right")
    assert st.apply_line("left tool hook") == [("left", "", (0.0, 0.0, 0.0))]
    st.apply_line("left energy on")
    st.apply_line("jaw close")
    assert (st.hands["left"].tool, st.hands["left"].energy) == ("hook", True)
    assert st.hands["right"].jaw_closed
    assert st.apply_line("cvs") == [("right", "cvs_timeout", (0.0, 0.0, 0.0))]
    assert st.apply_line("reset") == [("right", "reset", (0.0, 0.0, 0.0))]
    assert st.apply_line("camera 5 -2 10") == [("right", "camera", (5.0, -2.0, 10.0))]
    st.apply_key("\t")
    assert st.current == "left"
    st.apply_key("3")
    assert st.hands["left"].tool == "clipper" and not st.hands["left"].energy
    with pytest.raises(ValueError, match="cannot read"):
        st.apply_line("left tool laser")


@pytest.mark.zenoh
def test_simulator_node_over_zenoh_publishes_state_and_takes_input_lines(box: Box) -> None:
    """Router + simulator + `portcas input` as processes: state arrives, an input line reaches it."""
    import zenoh

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with start_router(env=env) as router:
        endpoint = router.endpoint
        simp = None
        try:
            simp = subprocess.Popen(
                [*PORTCAS, "-q", "simulator", "--connect", endpoint, "--duration", "30"],
                env=env,
                stderr=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
            )
            conf = zenoh.Config()
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
            conf.insert_json5("scouting/multicast/enabled", "false")
            states: list[wire.SimState] = []
            with zenoh.open(conf) as session:
                sub = session.declare_subscriber(
                    wire.key_sim_state("box1"),
                    lambda s: states.append(wire.decode(s.payload.to_bytes(), wire.SimState)),
                )
                deadline = time.monotonic() + 20
                while len(states) < 20 and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert len(states) >= 20
                r = subprocess.run(
                    [sys.executable, "-m", "apps.cli", "-q", "input", "--connect", endpoint],
                    input="right tool scissors\n",
                    text=True,
                    timeout=20,
                    env=env,
                )
                assert r.returncode == 0
                deadline = time.monotonic() + 5
                while states[-1].tools["right"].tool != "scissors" and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert states[-1].tools["right"].tool == "scissors"
                seqs = [s.seq for s in states]
                assert seqs == sorted(seqs)
                sub.undeclare()
            simp.send_signal(signal.SIGTERM)
            assert simp.wait(timeout=5) == 0
        finally:
            for p in (simp,):
                if p is not None and p.poll() is None:
                    p.send_signal(signal.SIGTERM)
                    try:
                        p.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        p.kill()


def _feed_poses(node: SimulatorNode, t_ns: int) -> None:
    """A tracking pose of both instruments captured at ``t_ns``, and the frame that takes it."""
    for inst in ("left", "right"):
        msg = wire.Pose(
            "box1",
            inst,
            t_ns,
            1,
            np.zeros(3),
            np.zeros(3),
            np.eye(3),
            np.array([0.0, 0.0, -1.0]),
            "tracking",
        )
        node.on_payload(wire.key_pose("box1", inst), wire.encode(msg))
    node.tick()


def test_frames_that_catch_up_take_poses_and_inputs_at_their_own_time(sim: Simulator) -> None:
    """After a stall, frames run back to back: each takes only what was stamped by its own
    scheduled time, so a pedal held 0.5 s gives 0.5 s of energy, not 0.5 s plus the stall."""
    node = SimulatorNode(sim, "box1")
    mapping = sim.box.patient
    t0 = time.time_ns() - 2_000_000_000  # everything below arrived during a 2 s stall
    a = sim.anatomy.view_target_mm + np.array([0.0, -30.0, 0.0])
    b = a + np.array([10.0, 0.0, 0.0])
    for k, (t_s, p) in enumerate([(0.0, a), (0.5, b)]):
        msg = wire.Pose(
            "box1", "right", t0 + int(t_s * 1e9), k + 1, patient_to_box(mapping, p),
            np.zeros(3), np.eye(3), np.array([0.0, 0.0, -1.0]), "tracking",
        )  # fmt: skip
        node.on_payload(wire.key_pose("box1", "right"), wire.encode(msg))
    for k, (t_s, energy) in enumerate([(0.1, True), (0.6, False)]):
        msg_in = wire.Input("box1", "right", t0 + int(t_s * 1e9), k + 1, "hook", False, energy)
        node.on_payload(wire.key_input("box1", "right"), wire.encode(msg_in))
    seen = []
    for k in range(30):  # 25 ms frames scheduled from t0 on
        state, _ = node.tick(t0 + k * 25_000_000)
        seen.append((state.tools["right"].energy, state.tools["right"].tip_mm.copy()))
    energy = np.array([e for e, _ in seen])
    assert np.flatnonzero(energy).tolist() == list(range(4, 24))  # 0.1 s to 0.6 s: 20 frames
    np.testing.assert_allclose(seen[19][1], a, atol=1e-6)  # the later pose waits for its time
    np.testing.assert_allclose(seen[20][1], b, atol=1e-6)
    assert node.pose_t_ns["right"] == t0 + 500_000_000


def test_a_stamp_ahead_of_our_clock_is_taken_when_it_arrives(sim: Simulator) -> None:
    """A sender whose clock runs ahead does not hold its input back."""
    node = SimulatorNode(sim, "box1")
    ahead_ns = time.time_ns() + 5_000_000_000
    msg = wire.Input("box1", "right", ahead_ns, 1, "hook", False, False)
    node.on_payload(wire.key_input("box1", "right"), wire.encode(msg))
    state, _ = node.tick(time.time_ns())
    assert state.tools["right"].tool == "hook"


def test_pose_clock_follows_capture_time_and_waits_for_the_next_loop(sim: Simulator) -> None:
    """Inputs-only scripts run on the tracked poses' capture time; a late joiner waits a cycle."""
    node = SimulatorNode(sim, "box1")
    epoch = 1_000_000_000_000
    assert node.pose_clock(epoch, 10.0) == -1.0  # no poses yet

    _feed_poses(node, epoch + int(25.0 * 1e9))
    assert node.pose_clock(epoch, 10.0) == pytest.approx(-5.0)
    _feed_poses(node, epoch + int(30.4 * 1e9))
    assert node.pose_clock(epoch, 10.0) == pytest.approx(0.4)
    assert node.pose_clock(epoch) == pytest.approx(30.4)


def test_pose_clock_joins_a_cycle_while_no_input_has_come_due(sim: Simulator) -> None:
    """Tracking that starts 1.2 s into the procedure joins it when its first input is later."""
    node = SimulatorNode(sim, "box1")
    node.join_window_s = 2.0
    epoch = 1_000_000_000_000
    _feed_poses(node, epoch + int(21.2 * 1e9))
    assert node.pose_clock(epoch, 10.0) == pytest.approx(1.2)


def test_reset_input_starts_a_fresh_procedure(sim: Simulator) -> None:
    """A 'reset' command rebuilds the same scene; errors and time start again."""
    node = SimulatorNode(sim, "box1")
    node.on_payload(
        wire.key_input("box1", "right"), _input("box1", "right", "grasper", command="cvs_timeout")
    )
    node.tick()
    assert node.sim.task.errors
    node.on_payload(
        wire.key_input("box1", "right"), _input("box1", "right", "grasper", command="reset")
    )
    state, _ = node.tick()
    try:
        assert node.sim is not sim and node.counters["resets"] == 1
        assert state.n_errors == 0 and state.sim_time_s < 0.1
        assert node.sim.anatomy is sim.anatomy
    finally:
        node.sim.close()
