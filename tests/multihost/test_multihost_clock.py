"""The box's clock across namespace devices: a phone measures its offset to the laptop's router."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from lab.netlab import Lab

pytestmark = [pytest.mark.multihost]


@pytest.mark.usefixtures("need_lab")
def test_clock_offset_within_1ms_across_namespace_devices(tmp_path: Path) -> None:
    """phone1 pretends its clock is 37 ms behind; through the switch it measures 37 +- 1 ms."""
    with Lab(tmp_path) as lab:
        lab.add_host("laptop")
        lab.add_host("phone1")
        lab.install("laptop", "laptop")
        lab.start("laptop", "portcas-router.service")
        argv = [
            str(lab.portcas_exec),
            "-q",
            "clock",
            "--connect",
            lab.router_endpoint("laptop"),
            "--bursts",
            "4",
            "--interval",
            "0.2",
            "--simulate-offset-ms",
            "-37",
            "--json",
        ]
        out = None
        for _ in range(3):  # the router may still be starting
            p = lab.spawn("phone1", argv, "clock")
            p.wait(timeout=60)
            log = (tmp_path / "logs" / "phone1-clock.log").read_text()
            lines = [ln for ln in log.splitlines() if ln.startswith("{")]
            if p.returncode == 0 and lines:
                out = json.loads(lines[-1])
                break
            time.sleep(1.0)
        assert out is not None, log
    assert out["status"] == "ok"
    assert abs(out["offset_ms"] - 37.0) < 1.0, out
    assert out["uncertainty_ms"] < 1.0
