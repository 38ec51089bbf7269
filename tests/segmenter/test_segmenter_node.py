"""Segmenter node over zenoh on loopback, and the command-line entry points."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lab.router import start_router
from libs.virtualscene.trajectory import parse_trajectory
from portcas import wire
from portcas.box import dump_box, load_box
from portcas.session import ZenohSettings, free_port, open_session
from services.segmenter.node import SegmenterNode, SegmenterSettings
from tests.fakes import serving

PORTCAS = [sys.executable, "-m", "apps.cli"]

# Both tips move back and forth in their own half of the box: cam0 sees them unoccluded.
TRAJECTORY_CSV = (
    "t_s,inst,x_mm,y_mm,z_mm\n"
    "0.0,left,-30,0,10\n0.5,left,-10,10,20\n"
    "0.0,right,20,-10,30\n0.5,right,35,10,15\n"
)


@contextlib.contextmanager
def _router() -> Iterator[str]:
    with start_router() as router:
        yield router.endpoint


@pytest.mark.zenoh
def test_segmenter_node_publishes_markers_at_the_projected_truth(tmp_path: Path) -> None:
    """With the box from config/box, ~1.5 s of the virtual phone cam0 gives Markers at the
    truth of each marker's row time (within 1.2 px, median 0.7 px)."""
    csv = tmp_path / "traj.csv"
    csv.write_text(TRAJECTORY_CSV)
    spec = f"file:{csv}"
    box = load_box()
    cam = box.camera("cam0")
    traj = parse_trajectory(spec, box)
    epoch_ns = time.time_ns()
    payloads: list[bytes] = []
    with _router() as endpoint:
        zs = ZenohSettings(connect=(endpoint,))
        session = open_session(zs)
        try:
            # Stand in for the triangulator's config/box queryable: the node has no --box.
            def serve_box(query: object) -> None:
                reply = wire.BoxConfig(box=box.id, toml=dump_box(box))
                query.reply(wire.key_config_box(box.id), wire.encode(reply))  # type: ignore[attr-defined]

            queryable = session.declare_queryable(wire.key_config_box(box.id), serve_box)
            sub = session.declare_subscriber(
                wire.key_markers(box.id, "cam0"), lambda s: payloads.append(s.payload.to_bytes())
            )
            settings = SegmenterSettings(
                camera_id="cam0", source="virtual", trajectory=spec, epoch_ns=epoch_ns, zenoh=zs
            )
            node = SegmenterNode(settings)
            with serving(node.run) as worker:
                # Until enough frames arrived (a loaded machine renders phones slowly), at most 20 s.
                deadline = time.monotonic() + 20.0
                while len(payloads) < 8 and time.monotonic() < deadline:
                    time.sleep(0.2)
            assert not worker.is_alive()
            sub.undeclare()
            queryable.undeclare()
        finally:
            session.close()
    msgs = [wire.decode(p, wire.Markers) for p in payloads]
    assert len(msgs) >= 8, f"only {len(msgs)} Markers in 20 s"
    seqs = [m.seq for m in msgs]
    assert seqs == sorted(seqs)
    errors = []
    cap = cam.capture
    for m in msgs:
        assert (m.box, m.cam, m.width_px, m.height_px) == (box.id, "cam0", 1280, 720)
        # A free-running phone: frame k at epoch + phase + k / fps (its host clock is exact here).
        k = (m.t_ns - epoch_ns - cap.phase_ms * 1e6) * cam.fps / 1e9
        assert abs(k - round(k)) < 1e-4
        assert m.t_ns <= m.t_pub_ns
        assert {d.inst for d in m.detections} == {"left", "right"}
        for d in m.detections:
            # Rolling shutter: each marker at its own row's time.
            t_row = m.t_ns + (d.uv_px[1] / (m.height_px - 1) - 0.5) * cap.readout_ms * 1e6
            tips = traj.tips_at((t_row - epoch_ns) / 1e9)
            truth = cam.project_box(tips[d.inst][None, :])[0]
            errors.append(float(np.hypot(*(d.uv_px - truth))))
    # JPEG (4:2:0 chroma at quality 85), blur and torch highlights: a few tenths of a pixel.
    assert max(errors) < 1.2 and float(np.median(errors)) < 0.7
    assert node.stats()["frames"] >= len(msgs)


def test_help_of_both_commands_exits_zero() -> None:
    """portcas segmenter --help and portcas virtualbox --help work."""
    for cmd in ("segmenter", "virtualbox"):
        out = subprocess.run([*PORTCAS, cmd, "--help"], capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        assert "--trajectory" in out.stdout


@pytest.mark.zenoh
def test_sigterm_ends_a_running_segmenter_cleanly(tmp_path: Path) -> None:
    """A segmenter on the virtual source exits 0 within 2 s of SIGTERM and prints its JSON stats."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    box_file = Path(load_box().source)
    proc = subprocess.Popen(
        [
            *PORTCAS,
            "segmenter",
            "--camera",
            "cam1",
            "--source",
            "virtual",
            "--box",
            str(box_file),
            "--connect",
            endpoint,
            "--json-stats",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(8.0)  # start-up (imports, zenoh, clock exchange, phone renderer) on a busy host
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=5)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert elapsed < 2.0
    import json

    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["camera"] == "cam1" and stats["frames"] > 0


def test_missing_source_on_the_command_line_exits_2_naming_it(tmp_path: Path) -> None:
    """A source that does not exist is a clear error, not a traceback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    missing = tmp_path / "no_such_video.mp4"
    out = subprocess.run(
        [
            *PORTCAS,
            "segmenter",
            "--camera",
            "cam0",
            "--source",
            str(missing),
            "--box",
            load_box().source,
            "--connect",
            endpoint,
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    assert "no_such_video.mp4" in out.stderr
    assert "Traceback" not in out.stderr
