"""`portcas status` on loopback: services of one box, and the instructor view of every box."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from lab.router import portcas_status
from portcas import wire
from portcas.session import Node, ZenohSettings

pytestmark = pytest.mark.zenoh


def _status(router: str, *extra: str) -> dict[str, Any]:
    return portcas_status("--connect", router, *extra)


def test_status_lists_services_cameras_and_trainee_progress(router: str) -> None:
    """Two boxes: box1's triangulator and its camera view; box2's simulator progress with --all."""
    s = ZenohSettings(connect=(router,))
    stop = threading.Event()
    with Node("triangulator", "box1", s) as tri, Node("simulator", "box2", s) as sim:
        tri.details.update({"cam0": "left,right", "cam1": "-", "method": "lsq"})
        tri.reject("Markers.uv_px: outside the image", "portcas/box1/cam/cam1/markers")
        pub = sim.publisher(wire.key_sim_state("box2"))
        state = wire.SimState(
            "box2",
            1,
            1,
            12.5,
            "dissection",
            {"triangle_cleared": True, "lower_third_off_plate": False, "two_structures": False},
            95.0,
            1,
            0,
            {"left": wire.ToolState("grasper", np.zeros(3), False, False, False)},
        )

        def publish() -> None:
            while not stop.is_set():
                sim.put(pub, state)
                time.sleep(0.03)

        t = threading.Thread(target=publish)
        t.start()
        try:
            one = _status(router, "--box-id", "box1")
            every = _status(router, "--all")
        finally:
            stop.set()
            t.join()
    box1 = one["boxes"]["box1"]
    assert [e["service"] for e in box1["services"]] == ["triangulator"]
    assert box1["cameras"] == {"cam0": "left,right", "cam1": "-"}
    assert "outside the image" in box1["services"][0]["last_error"]
    assert box1["services"][0]["counters"]["rejected"] == 1
    assert "box2" not in one["boxes"]
    assert set(every["boxes"]) == {"box1", "box2"}
    prog = every["boxes"]["box2"]["progress"]
    assert prog["phase"] == "dissection" and prog["score"] == 95.0
    assert prog["criteria"]["triangle_cleared"] is True
