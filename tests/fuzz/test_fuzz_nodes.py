"""Every subscriber's ``on_payload`` fed 100 000 hostile messages with valid ones interleaved.

In-process, no network: the node objects get a ``session.Node`` that is never entered (it only
counts) and a publish callable that keeps what they publish, plus a fake clock. The hostile part
of each stream is garbage the node must refuse: payloads that ``wire.decode`` rejects (random and
mutated bytes, hostile values, size bombs, deep nesting), keys that are not the node's (random,
other box, other kind) and schema-valid messages that break the node's own rules (unknown camera
or instrument, key/message mismatch, wrong image size). Asserted: no exception escapes, no hang
(watchdog), every hostile message is counted as rejected exactly once, and every valid message
was processed correctly (the published positions match the truth). A second, smaller stream adds
unconstrained mutants (some schema-valid) and only asserts survival.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
from fuzz_inputs import (
    BOX,
    BOX_ID,
    CAMS,
    PayloadFuzzer,
    is_wire_valid,
    random_key,
    watchdog,
)

from portcas import wire
from portcas.session import Node, ZenohSettings
from tests.fakes import FakeClock, offline_filter, offline_triangulator

N_MESSAGES = 100_000
# one valid unit (a frame triple / one Raw / one pose) per this many messages
VALID_BLOCK_EVERY = 20

M = TypeVar("M", wire.Raw, wire.Pose)


def _valid_stream_kept(
    node: Node, out: Sequence[M], truth: list[np.ndarray], n_total: int, n_hostile: int
) -> list[M]:
    """Every message counted, exactly the hostile ones rejected, one output per valid unit."""
    left = [m for m in out if m.inst == "left"]
    assert node.counters["received"] == n_total
    assert node.counters["rejected"] == n_hostile
    assert len(left) == len(truth) > 3000
    return left


def _tip(k: int) -> np.ndarray:
    """A slow, smooth trajectory inside the workspace (mm)."""
    return np.array(
        [20.0 * np.sin(0.01 * k), 15.0 * np.cos(0.013 * k), 30.0 + 10.0 * np.sin(0.007 * k)]
    )


def _hostile_stream(
    rng: random.Random,
    fz: PayloadFuzzer,
    valid_key: str,
    node_invalid: list[Callable[[], tuple[str, bytes]]],
) -> Callable[[], tuple[str, bytes]]:
    """A maker of (key, payload) pairs the node must reject."""

    def make() -> tuple[str, bytes]:
        r = rng.random()
        if r < 0.75:
            while True:
                payload = fz.garbage()
                if not is_wire_valid(payload, fz.cls):
                    return valid_key, payload
        if r < 0.85:
            return random_key(rng), rng.choice(fz.base)
        return rng.choice(node_invalid)()

    return make


# ---------------------------------------------------------------- triangulator


def _markers_payload(
    cam: str,
    t_ns: int,
    seq: int,
    dets: dict[str, np.ndarray],
    w: int = 1280,
    h: int = 720,
    box: str = BOX_ID,
) -> bytes:
    return wire.encode(
        wire.Markers(
            box,
            cam,
            t_ns,
            seq,
            w,
            h,
            tuple(wire.MarkerDetection(i, uv, 50.0, 0.9) for i, uv in dets.items()),
            t_ns + 1000,
        )
    )


def _fuzz_clock() -> FakeClock:
    """Starts at 1 s and steps 0.1 ms a call: the nodes' rate limits never throttle the stream."""
    return FakeClock(1_000_000_000, 100_000)


def test_triangulator_survives_100k_hostile_markers() -> None:
    """Garbage is rejected one for one; every valid frame triple is triangulated to the truth."""
    tri, out, node = offline_triangulator(BOX, clock=_fuzz_clock())
    rng = random.Random(11)
    fz = PayloadFuzzer(wire.Markers, seed=12)
    uv_ok = {"left": np.array([640.0, 360.0])}
    det = wire.MarkerDetection("left", uv_ok["left"], 5.0)
    twice = wire.encode(wire.Markers(BOX_ID, "cam0", 5, 0, 1280, 720, (det, det)))
    node_invalid = [
        lambda: (
            wire.key_markers("other", "cam0"),
            _markers_payload("cam0", 5, 0, uv_ok, box="other"),
        ),
        lambda: (
            wire.key_markers(BOX_ID, "cam1"),
            _markers_payload("cam0", 5, 0, uv_ok),
        ),  # key/msg cam
        lambda: (
            wire.key_markers(BOX_ID, "cam9"),
            _markers_payload("cam9", 5, 0, uv_ok),
        ),  # unknown cam
        lambda: (wire.key_markers(BOX_ID, "cam2"), _markers_payload("cam2", 5, 0, uv_ok, 640, 480)),
        lambda: (wire.key_raw(BOX_ID, "left"), _markers_payload("cam0", 5, 0, uv_ok)),  # wrong kind
        lambda: (wire.key_markers(BOX_ID, "cam0"), twice),  # an instrument reported twice
    ]
    hostile = _hostile_stream(rng, fz, wire.key_markers(BOX_ID, "cam0"), node_invalid)
    truth: list[np.ndarray] = []
    n_hostile = n_total = 0
    k = 0
    with watchdog(60.0):
        while n_total < N_MESSAGES:
            if n_total % VALID_BLOCK_EVERY == 0:
                p = _tip(k)
                t_ns = 2_000_000_000 + k * 33_333_333
                cams = list(range(len(CAMS)))
                rng.shuffle(cams)
                for ci in cams:  # one frame per camera, garbage in between
                    uv = BOX.cameras[ci].project_box(p[None, :])[0]
                    tri.on_payload(
                        wire.key_markers(BOX_ID, CAMS[ci]),
                        _markers_payload(CAMS[ci], t_ns, k, {"left": uv}),
                    )
                    n_total += 1
                    key, payload = hostile()
                    tri.on_payload(key, payload)
                    n_hostile += 1
                    n_total += 1
                truth.append(p)
                k += 1
                continue
            key, payload = hostile()
            tri.on_payload(key, payload)
            n_hostile += 1
            n_total += 1
    left = _valid_stream_kept(node, out, truth, n_total, n_hostile)
    err = np.linalg.norm(np.stack([r.p_mm for r in left]) - np.stack(truth), axis=1)
    assert err.max() < 1e-3, f"max error {err.max():.2e} mm"
    print(
        f"triangulator: {n_total} messages, {n_hostile} rejected, {len(left)} valid groups triangulated"
    )


# ---------------------------------------------------------------- filter


def _raw_payload(inst: str, t_ns: int, seq: int, p: np.ndarray, box: str = BOX_ID) -> bytes:
    return wire.encode(
        wire.Raw(box, inst, t_ns, seq, p, 0.04 * np.eye(3), 0.1, CAMS, "lsq", t_ns + 10)
    )


def test_filter_survives_100k_hostile_raws() -> None:
    """Garbage is rejected one for one; every valid Raw yields a pose that tracks the truth."""
    f, out, node = offline_filter(BOX, clock=_fuzz_clock())
    rng = random.Random(21)
    fz = PayloadFuzzer(wire.Raw, seed=22)
    p0 = np.array([1.0, 2.0, 3.0])
    node_invalid = [
        lambda: (wire.key_raw("other", "left"), _raw_payload("left", 5, 0, p0, box="other")),
        lambda: (wire.key_raw(BOX_ID, "right"), _raw_payload("left", 5, 0, p0)),  # key/msg inst
        lambda: (wire.key_raw(BOX_ID, "middle"), _raw_payload("middle", 5, 0, p0)),  # unknown inst
        lambda: (wire.key_pose(BOX_ID, "left"), _raw_payload("left", 5, 0, p0)),  # wrong kind
    ]
    hostile = _hostile_stream(rng, fz, wire.key_raw(BOX_ID, "left"), node_invalid)
    truth: list[np.ndarray] = []
    n_hostile = n_total = 0
    with watchdog(60.0):
        while n_total < N_MESSAGES:
            if n_total % VALID_BLOCK_EVERY == 0:
                k = len(truth)
                p = _tip(k)
                f.on_payload(
                    wire.key_raw(BOX_ID, "left"),
                    _raw_payload("left", 2_000_000_000 + k * 33_333_333, k, p),
                )
                truth.append(p)
            else:
                key, payload = hostile()
                f.on_payload(key, payload)
                n_hostile += 1
            n_total += 1
    left = _valid_stream_kept(node, out, truth, n_total, n_hostile)
    assert [p.seq for p in left] == list(range(len(left)))
    err = np.linalg.norm(np.stack([p.p_mm for p in left[100:]]) - np.stack(truth[100:]), axis=1)
    assert np.median(err) < 0.5 and err.max() < 3.0, (
        f"median {np.median(err):.3f} max {err.max():.3f} mm"
    )
    print(
        f"filter: {n_total} messages, {n_hostile} rejected, {len(left)} poses for the valid stream"
    )


# ---------------------------------------------------------------- recorder


def test_recorder_survives_100k_hostile_samples(tmp_path: Path) -> None:
    """In-box samples are kept byte for byte, garbage payloads included; foreign keys and
    oversized payloads are rejected one for one."""
    from services.recorder.core import McapRecorder, read_recording
    from services.recorder.node import RecorderNode

    rng = random.Random(31)
    fz = PayloadFuzzer(wire.Markers, seed=32)
    node = Node("recorder", BOX_ID, ZenohSettings())
    kept: list[tuple[str, bytes]] = []
    n_rejected = 0
    with watchdog(60.0), McapRecorder(tmp_path / "fuzz.mcap", BOX_ID, flush_interval_s=5.0) as rec:
        rn = RecorderNode(BOX_ID, rec, node, _fuzz_clock())
        for _ in range(N_MESSAGES):
            r = rng.random()
            if r < 0.5:
                key, payload = wire.key_markers(BOX_ID, rng.choice(CAMS)), fz.garbage()
                if len(payload) > 1024 * 1024:
                    n_rejected += 1
                else:
                    kept.append((key, payload))
            elif r < 0.9:
                key = random_key(rng)
                payload = rng.choice(fz.base)
                if key.startswith(f"portcas/{BOX_ID}/"):
                    kept.append((key, payload))
                else:
                    n_rejected += 1
            else:
                key, payload = (
                    wire.key_pose(BOX_ID, "left"),
                    b"\x00" * (1024 * 1024 + rng.randrange(1, 99)),
                )
                n_rejected += 1
            rn.on_payload(key, payload)
    got, info = read_recording(tmp_path / "fuzz.mcap")
    assert info.complete
    assert node.counters["rejected"] == n_rejected
    assert [(m.key, m.payload) for m in got] == kept
    print(f"recorder: {N_MESSAGES} messages, {n_rejected} rejected, {len(kept)} recorded")


# ---------------------------------------------------------------- anything goes


@pytest.mark.parametrize("which", ["triangulator", "filter"])
def test_unconstrained_mutants_never_escape_on_payload(which: str) -> None:
    """20 000 mutants, schema-valid ones included, on the node's own keys: nothing raises."""
    offline = offline_triangulator if which == "triangulator" else offline_filter
    node_obj, _, node = offline(BOX, clock=_fuzz_clock())
    cls = wire.Markers if which == "triangulator" else wire.Raw
    fz = PayloadFuzzer(cls, seed=41)
    rng = random.Random(42)
    keys = (
        [wire.key_markers(BOX_ID, c) for c in CAMS]
        if which == "triangulator"
        else [wire.key_raw(BOX_ID, i) for i in BOX.instrument_names]
    )
    with watchdog(60.0):
        for _ in range(20_000):
            node_obj.on_payload(rng.choice(keys), fz.garbage())
    assert node.counters["received"] == 20_000
    assert 0 < node.counters["rejected"] <= 20_000


# ---------------------------------------------------------------- simulator


def _pose_payload(
    inst: str, seq: int, p: np.ndarray, box: str = BOX_ID, status: str = "tracking"
) -> bytes:
    return wire.encode(
        wire.Pose(
            box,
            inst,
            2_000_000_000 + seq * 33_333_333,
            seq,
            p,
            np.zeros(3),
            np.eye(3),
            np.array([0.0, 0.0, -1.0]),
            status,
        )
    )


def _input_payload(inst: str, seq: int, tool: str, box: str = BOX_ID) -> bytes:
    return wire.encode(wire.Input(box, inst, 2_000_000_000 + seq, seq, tool, seq % 2 == 0, False))


def test_simulator_survives_100k_hostile_poses_and_inputs() -> None:
    """Garbage poses and inputs are rejected one for one; every valid one is taken; frames go on."""
    from services.simulator.node import SimulatorNode
    from services.simulator.sim import SimConfig, Simulator

    sim = Simulator(BOX, SimConfig(scenario="normal", seed=1))
    try:
        node = SimulatorNode(sim, BOX_ID)
        rng = random.Random(51)
        fz_pose, fz_input = PayloadFuzzer(wire.Pose, seed=52), PayloadFuzzer(wire.Input, seed=53)
        p0 = np.array([0.0, 0.0, 40.0])
        node_invalid = [
            lambda: (wire.key_pose("other", "left"), _pose_payload("left", 1, p0, box="other")),
            lambda: (wire.key_pose(BOX_ID, "right"), _pose_payload("left", 1, p0)),  # key/msg inst
            lambda: (wire.key_pose(BOX_ID, "third"), _pose_payload("third", 1, p0)),  # unknown inst
            lambda: (
                wire.key_pose(BOX_ID, "left"),
                _pose_payload("left", 1, np.array([5000.0, 0, 0])),
            ),
            lambda: (
                wire.key_sim_state(BOX_ID),
                _pose_payload("left", 1, p0),
            ),  # not an input topic
            lambda: (wire.key_input(BOX_ID, "left"), _input_payload("right", 1, "hook")),
        ]
        hostile_pose = _hostile_stream(rng, fz_pose, wire.key_pose(BOX_ID, "left"), node_invalid)
        hostile_input = _hostile_stream(
            rng, fz_input, wire.key_input(BOX_ID, "right"), node_invalid
        )
        n_hostile = n_total = n_pose = n_input = frames = 0
        last_p = p0
        with watchdog(80.0):
            while n_total < N_MESSAGES:
                if n_total % VALID_BLOCK_EVERY == 0:
                    last_p = _tip(n_pose) + np.array([0.0, 0.0, 20.0])
                    node.on_payload(
                        wire.key_pose(BOX_ID, "left"), _pose_payload("left", n_pose, last_p)
                    )
                    n_pose += 1
                elif n_total % VALID_BLOCK_EVERY == 6:
                    node.on_payload(
                        wire.key_input(BOX_ID, "right"), _input_payload("right", n_input, "grasper")
                    )
                    n_input += 1
                else:
                    key, payload = (hostile_pose if rng.random() < 0.5 else hostile_input)()
                    node.on_payload(key, payload)
                    n_hostile += 1
                n_total += 1
                if n_total % 2000 == 0:  # the simulation keeps running on what was valid
                    state, _ = node.tick()
                    frames += 1
                    expected = sim.box.patient.to_patient(last_p)
                    np.testing.assert_allclose(sim.hands["left"].tip_mm, expected, atol=1e-9)
        assert node.counters["received"] == n_total
        assert node.counters["rejected"] == n_hostile
        assert node.counters["poses"] == n_pose and node.counters["inputs"] == n_input
        assert frames == N_MESSAGES // 2000 and state.seq == frames
        print(
            f"simulator: {n_total} messages, {n_hostile} rejected, {n_pose} poses + {n_input} inputs taken"
        )
    finally:
        sim.close()


# ---------------------------------------------------------------- calibration listener


def test_calibration_listener_survives_100k_hostile_markers() -> None:
    """Garbage is rejected one for one; the valid frames of a held-still marker are still recorded."""
    from services.calibration.live import MarkerListener, PointRecorder

    t = [0.0]

    def clock() -> float:
        t[0] += 0.003
        return t[0]

    rec = PointRecorder(CAMS)
    listener = MarkerListener(rec, BOX_ID, "left", clock)
    rng = random.Random(61)
    fz = PayloadFuzzer(wire.Markers, seed=62)
    p = np.array([5.0, -10.0, 20.0])
    uv_true = {c.id: c.project_box(p[None, :])[0] for c in BOX.cameras}
    n_hostile = 0
    with watchdog(60.0):
        for i in range(N_MESSAGES):
            if i % VALID_BLOCK_EVERY < 3:
                cam = CAMS[i % VALID_BLOCK_EVERY]
                listener.on_payload(
                    wire.key_markers(BOX_ID, cam),
                    _markers_payload(cam, i, i, {"left": uv_true[cam]}),
                )
                continue
            payload = fz.garbage()
            while is_wire_valid(payload, wire.Markers):
                payload = fz.garbage()
            listener.on_payload(
                random_key(rng) if rng.random() < 0.2 else wire.key_markers(BOX_ID, "cam0"), payload
            )
            n_hostile += 1
    assert listener.received == N_MESSAGES and listener.rejected == n_hostile
    steady = rec.poll(t[0])
    assert steady is not None
    np.testing.assert_allclose(steady, np.stack([uv_true[c] for c in CAMS]), atol=1e-9)
    print(
        f"calibration listener: {N_MESSAGES} messages, {n_hostile} rejected, point recorded in 3 cameras"
    )
