"""The real services under mTLS + ACL: phones' markers become poses the laptop sees; a service
with a certificate from another CA stops at start-up and says why."""

from __future__ import annotations

import contextlib
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lab.router import PORTCAS, running_processes
from lab.security import lab
from portcas import wire
from portcas.box import load_box
from portcas.errors import WireFormatError
from portcas.session import (
    ZenohSettings,
    alive_tokens,
    fetch_box,
    query_stats,
)
from services.recorder.core import read_recording
from services.recorder.node import RecordConfig, record

pytestmark = pytest.mark.zenoh

BOX = load_box(None)
BOX_ID = BOX.id


def test_services_track_under_mtls_and_acl(tmp_path: Path) -> None:
    """Triangulator and filter as the Pi, three phones, the laptop: poses arrive, status works."""
    sec = ["--mode", "client", "--require-router"]
    with lab("mtls", tmp_path, BOX_ID) as net, running_processes() as procs:
        files = net.node_configs
        procs.append(
            subprocess.Popen(
                [*PORTCAS, "-q", "triangulator", *sec, "--zenoh-config", str(files["pi"])]
            )
        )
        filt = subprocess.Popen(
            [
                *PORTCAS,
                "filter",
                *sec,
                "--zenoh-config",
                str(files["pi"]),
                "--fetch-timeout-s",
                "10",
            ],
            stderr=subprocess.PIPE,
        )
        procs.append(filt)
        laptop = net.join("laptop")
        phones = {c: net.join(f"phone-{c}") for c in BOX.camera_ids}
        try:
            poses: list[wire.Pose] = []

            def on_pose(sample: Any) -> None:
                with contextlib.suppress(WireFormatError):
                    poses.append(wire.decode(sample.payload.to_bytes(), wire.Pose))

            sub = laptop.declare_subscriber(wire.key_pose(BOX_ID), on_pose)
            # the laptop's recorder, under the laptop's identity
            lap_settings = ZenohSettings(
                mode="client", connect=(), config_file=files["laptop"], require_router=True
            )
            stop = threading.Event()
            recording = tmp_path / "secure.mcap"
            rec = threading.Thread(
                target=record, args=(RecordConfig(BOX_ID, recording), lap_settings, stop)
            )
            rec.start()
            deadline = time.monotonic() + 30
            services: set[str | None] = set()
            while time.monotonic() < deadline and not {"triangulator", "filter"} <= services:
                services = {t.get("service") for t in alive_tokens(laptop, BOX_ID, 0.5)}
            assert {"triangulator", "filter"} <= services  # liveliness passes the ACL
            assert fetch_box(laptop, BOX_ID, 5.0).camera_ids == BOX.camera_ids  # config/box too
            time.sleep(1.5)  # let the filter finish fetching its box
            p_true = np.array([10.0, -5.0, 40.0])
            pubs = {c: s.declare_publisher(wire.key_markers(BOX_ID, c)) for c, s in phones.items()}
            time.sleep(0.5)
            for k in range(60):
                t_ns = time.time_ns()
                for cam in BOX.cameras:
                    uv = cam.project_box(p_true[None, :])[0]
                    det = (wire.MarkerDetection("left", uv, 60.0, 0.9),)
                    pubs[cam.id].put(
                        wire.encode(
                            wire.Markers(
                                BOX_ID, cam.id, t_ns, k, cam.width_px, cam.height_px, det, t_ns
                            )
                        )
                    )
                time.sleep(1 / 30)
            time.sleep(0.5)
            stats = {s.service: s for s in query_stats(laptop, BOX_ID, 1.0)}
            sub.undeclare()
            for p in pubs.values():
                p.undeclare()
        finally:
            stop.set()
            rec.join(10)
            laptop.close()
            for s in phones.values():
                s.close()
        filt.terminate()
        _, err = filt.communicate(timeout=5)
    tracked = [p for p in poses if p.inst == "left" and p.status == "tracking"]
    assert len(tracked) >= 50
    assert np.linalg.norm(tracked[-1].p_mm - p_true) < 0.1
    assert {"triangulator", "filter"} <= set(stats)  # portcas status can read the Pi's counters
    assert stats["triangulator"].counters["received"] >= 170
    assert b"using the built-in default box" not in err  # the Pi's filter got config/box
    kinds = {wire.parse_key(m.key)["kind"] for m in read_recording(recording)[0]}
    assert {"markers", "raw", "pose", "config/box"} <= kinds  # the recorder reads the whole box


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_service_with_a_foreign_certificate_stops_and_says_why(tmp_path: Path, mode: str) -> None:
    """A triangulator whose certificate comes from another CA exits 2 at start-up with a reason."""
    with lab("mtls", tmp_path, BOX_ID) as net:
        rogue = subprocess.run(
            [
                *PORTCAS,
                "triangulator",
                "--mode",
                mode,
                "--require-router",
                "--zenoh-config",
                str(net.node_configs["rogue-pi"]),
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert rogue.returncode == 2
    assert "error:" in rogue.stderr
    assert ("credentials" in rogue.stderr) or ("certificate" in rogue.stderr)
