"""Live point recording: steadiness detection, the markers decoder and the prompt loop."""

from __future__ import annotations

import numpy as np

from portcas import wire
from portcas.box import load_box
from services.calibration.geometry import grid_points, project_points
from services.calibration.live import MarkerListener, PointRecorder, collect_points

BOX = load_box()


def _hold(
    rec: PointRecorder, uv: np.ndarray, t0: float, dur_s: float, rng, cams=(0, 1, 2)
) -> float:
    t = t0
    while t < t0 + dur_s:
        for i in cams:
            rec.feed(BOX.camera_ids[i], t, uv[i] + rng.normal(0, 0.2, 2))
        t += 1 / 30
    return t


def test_recorder_waits_for_a_steady_marker_then_for_it_to_move_away() -> None:
    """Recorded after ~1 s still; not again at the same place; again after the tip moved."""
    rng = np.random.default_rng(0)
    rec = PointRecorder(BOX.camera_ids, steady_s=1.0)
    uv = project_points(BOX, grid_points()[:2])
    t = _hold(rec, uv[:, 0], 0.0, 0.5, rng)
    assert rec.poll(t) is None  # only half a second
    t = _hold(rec, uv[:, 0], t, 0.7, rng)
    got = rec.poll(t)
    assert got is not None and np.allclose(got, uv[:, 0], atol=0.3)
    t = _hold(rec, uv[:, 0], t, 1.2, rng)
    assert rec.poll(t) is None  # same place: wait for the tip to be lifted
    t = _hold(rec, uv[:, 1], t, 1.2, rng)
    got = rec.poll(t)
    assert got is not None and np.allclose(got, uv[:, 1], atol=0.3)


def test_recorder_needs_two_cameras_and_ignores_a_shaky_marker() -> None:
    """One camera is not enough; a marker wandering by pixels is not steady."""
    rng = np.random.default_rng(1)
    uv = project_points(BOX, grid_points()[:1])[:, 0]
    rec = PointRecorder(BOX.camera_ids)
    t = _hold(rec, uv, 0.0, 1.5, rng, cams=(1,))
    assert rec.poll(t) is None
    rec = PointRecorder(BOX.camera_ids, steady_px=1.5)
    t = 0.0
    for k in range(60):
        for cid in BOX.camera_ids[:2]:
            rec.feed(cid, t, uv[0] + [3.0 * np.sin(k / 3), 0.0])
        t += 1 / 30
    assert rec.poll(t) is None


def test_listener_decodes_markers_and_drops_garbage() -> None:
    """on_payload feeds the named instrument's marker; bad bytes and other boxes are ignored."""
    now = [0.0]
    rec = PointRecorder(BOX.camera_ids, steady_s=0.5)
    lis = MarkerListener(rec, BOX.id, "left", clock=lambda: now[0])
    uv = project_points(BOX, grid_points()[:1])[:, 0]
    lis.on_payload("portcas/box1/cam/cam0/markers", b"\x93garbage")
    assert lis.rejected == 1
    for k in range(30):
        now[0] = k / 30
        for i, cid in enumerate(BOX.camera_ids):
            msg = wire.Markers(
                box=BOX.id,
                cam=cid,
                t_ns=k,
                seq=k,
                width_px=1280,
                height_px=720,
                detections=(
                    wire.MarkerDetection("right", uv[i] + 50, 30.0),
                    wire.MarkerDetection("left", uv[i], 30.0),
                ),
            )
            lis.on_payload(wire.key_markers(BOX.id, cid), wire.encode(msg))
    got = rec.poll(now[0])
    assert got is not None and np.allclose(got, uv, atol=1e-6)


def test_collect_points_prompts_point_by_point_and_records_each(capsys) -> None:
    """The prompt loop with a simulated trainee who moves to each point when prompted."""
    pts = grid_points()[[0, 6, 12, 18, 24]]
    uv = project_points(BOX, pts)
    rec = PointRecorder(BOX.camera_ids, steady_s=0.5)
    clock = [0.0]
    rng = np.random.default_rng(2)
    state = {"j": 0}
    out = []

    class Tee:
        def write(self, s: str) -> None:
            out.append(s)
            if "put the tip on" in s:
                state["j"] = int(s.split("[")[1].split("/")[0]) - 1

        def flush(self) -> None:
            pass

    def sleep(dt: float) -> None:
        clock[0] += dt
        for i, cid in enumerate(BOX.camera_ids):
            rec.feed(cid, clock[0], uv[i, state["j"]] + rng.normal(0, 0.2, 2))

    obs = collect_points(
        rec,
        [f"p{i}" for i in range(5)],
        pts,
        timeout_s=10.0,
        out=Tee(),  # type: ignore[arg-type]
        clock=lambda: clock[0],
        sleep=sleep,
    )
    assert np.allclose(obs.uv_px, uv, atol=0.3)
    assert sum("recorded in cam0, cam1, cam2" in s for s in out) == 5
