"""Live extrinsics over zenoh: the CLI prompts, a simulated trainee's markers arrive, poses are written."""

from __future__ import annotations

import json
import re
import subprocess
import threading
import time

import numpy as np
import pytest

from lab.router import PORTCAS
from libs.virtualscene.build_errors import BuildErrors, perturb_box
from portcas import wire
from portcas.box import load_box, write_box
from portcas.session import ZenohSettings, session_scope
from services.calibration.geometry import grid_points, project_points

pytestmark = pytest.mark.zenoh


def test_live_extrinsics_records_each_prompted_point_and_writes_the_box(
    router: str, tmp_path
) -> None:
    """8 points at two heights; markers follow the prompts; the written box matches the truth."""
    nominal = load_box()
    truth = perturb_box(nominal, BuildErrors(2.0, 5.0), seed=12)
    box_file = tmp_path / "box.toml"
    write_box(nominal, box_file)
    g = grid_points((0.0, 20.0))
    pts = g[[0, 4, 12, 20, 24, 25 + 2, 25 + 14, 25 + 22]]
    pts_file = tmp_path / "points.csv"
    pts_file.write_text(
        "point_id,x_mm,y_mm,z_mm\n"
        + "".join(f"q{i},{p[0]},{p[1]},{p[2]}\n" for i, p in enumerate(pts))
    )
    uv = project_points(truth, pts)
    proc = subprocess.Popen(
        [
            *PORTCAS,
            "calibrate",
            "extrinsics",
            "--box",
            str(box_file),
            "--points",
            str(pts_file),
            "--holdout-every",
            "0",
            "--steady-s",
            "0.4",
            "--point-timeout-s",
            "20",
            "--connect",
            router,
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    current = {"j": -1}
    lines: list[str] = []

    def read_stderr() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            m = re.match(r"\[(\d+)/\d+\] put the tip on", line)
            if m:
                current["j"] = int(m.group(1)) - 1

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    rng = np.random.default_rng(0)
    try:
        with session_scope(ZenohSettings(connect=(router,))) as session:
            pubs = [
                session.declare_publisher(wire.key_markers(nominal.id, c))
                for c in nominal.camera_ids
            ]
            deadline = time.monotonic() + 60.0
            seq = 0
            while proc.poll() is None and time.monotonic() < deadline:
                j = current["j"]
                for i, cid in enumerate(nominal.camera_ids):
                    dets = ()
                    if j >= 0:
                        dets = (
                            wire.MarkerDetection("left", uv[i, j] + rng.normal(0, 0.2, 2), 40.0),
                        )
                    msg = wire.Markers(
                        box=nominal.id,
                        cam=cid,
                        t_ns=time.time_ns(),
                        seq=seq,
                        width_px=1280,
                        height_px=720,
                        detections=dets,
                    )
                    pubs[i].put(wire.encode(msg))
                pubs[0].put(b"not msgpack")  # a bad payload must not disturb anything
                seq += 1
                time.sleep(1 / 30)
            for p in pubs:
                p.undeclare()
    finally:
        if proc.poll() is None:
            proc.terminate()
        out, _ = proc.communicate(timeout=10)
        reader.join(2.0)
    assert proc.returncode == 0, "".join(lines)
    rep = json.loads(out)
    assert sum("recorded in cam0, cam1, cam2" in ln for ln in lines) == 8
    assert all(c["rms_px"] < 1.0 for c in rep["cameras"])
    calibrated = load_box(box_file)
    for t, c in zip(truth.cameras, calibrated.cameras, strict=True):
        assert np.linalg.norm(t.pose.position_mm - c.pose.position_mm) < 2.0
    assert (tmp_path / "box.toml.bak-1").exists()


def test_sigterm_while_waiting_for_a_point_exits_cleanly_without_writing(
    router: str, tmp_path
) -> None:
    """SIGTERM during live recording: exit within 2 s, box file untouched, no backup."""
    import signal

    box_file = tmp_path / "box.toml"
    write_box(load_box(), box_file)
    before = box_file.read_text()
    proc = subprocess.Popen(
        [*PORTCAS, "calibrate", "extrinsics", "--box", str(box_file), "--connect", router],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    deadline = time.monotonic() + 20.0
    line = ""
    while time.monotonic() < deadline and "put the tip on" not in line:
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            break
    assert "put the tip on" in line
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert box_file.read_text() == before
    assert not (tmp_path / "box.toml.bak-1").exists()
