"""``portcas bench faults``: recovery times and losses of the five-device pipeline under faults.

Builds the namespace lab of ``lab.pipelinelab`` (laptop, Pi, three phones, each service run
with its installed unit's command line under a ``Restart=always`` supervisor) and measures:

- ``kill``: ``kill -9`` of each service; recovery = kill until every instrument is again
  triangulated from its usual cameras and tracked, as seen by a probe on the laptop;
- ``router``: ``kill -9`` of the router, restarted by the supervisor;
- ``link_down``: one phone's cable pulled for 5 s and plugged back;
- ``link_faults``: phone3's link through the fault relay with delay and jitter, and flapping
  (connection resets, and stalls).

Headline numbers: ``kill_recovery_s`` (the slowest service), ``router_recovery_s``,
``lost_messages`` (poses and markers lost over all scenarios) against the 2 s target.
Needs root (network namespaces); without it the result says why and holds no numbers.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("portcas.bench.faults")

TARGET_S = 2.0
SERVICES = (
    "triangulator",
    "filter",
    "segmenter@cam0",
    "segmenter@cam1",
    "segmenter@cam2",
    "virtualbox",
)
LINK_FAULTS: dict[str, tuple[dict[str, Any], float]] = {
    "delay_40ms_jitter_20ms": ({"delay_ms": 40, "jitter_ms": 20}, 4.0),
    "delay_5ms_jitter_5ms": ({"delay_ms": 5, "jitter_ms": 5}, 4.0),
    "flap_cut_0.3s_every_1.5s": (
        {"flap_period_s": 1.5, "flap_down_s": 0.3, "flap_mode": "cut"},
        4.5,
    ),
    "flap_stall_0.3s_every_1.5s": (
        {"flap_period_s": 1.5, "flap_down_s": 0.3, "flap_mode": "stall"},
        4.5,
    ),
}


def run(out_dir: Path | None = None, quick: bool = False) -> dict[str, Any]:
    from lab.netlab import unavailable_reason
    from lab.pipelinelab import build

    reason = unavailable_reason()
    if reason is not None:
        return {"skipped": reason, "target_s": TARGET_S}
    repeats = 1 if quick else 2
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="portcas-faults-") as tmp:
        pl = build(Path(tmp))
        try:
            pl.wait_tracking(timeout_s=90.0)
            log.info("pipeline tracking after %.1f s", time.monotonic() - t0)
            accuracy = pl.accuracy(duration_s=2.0)
            kills: dict[str, list[dict[str, Any]]] = {}
            for _ in range(repeats):
                for key in SERVICES:
                    log.info("kill -9 %s", key)
                    kills.setdefault(key, []).append(pl.kill(key))
            routers = []
            for _ in range(repeats):
                log.info("kill -9 router")
                routers.append(pl.restart_router())
            log.info("link down phone2")
            link = pl.link_down_up("phone2", down_s=5.0)
            faults = {}
            for name, (spec, duration_s) in LINK_FAULTS.items():
                log.info("link faults %s", name)
                r = pl.relay_fault(spec, duration_s)
                r.pop("triangulator_counters", None)
                faults[name] = r
        finally:
            pl.close()
    kill_recovery = {k: max(r["recovery_s"] for r in v) for k, v in kills.items()}
    breakdown = {
        k: {
            part: max(r[part] for r in v)
            for part in ("restart_delay_s", "start_to_alive_s", "alive_to_output_s")
        }
        for k, v in kills.items()
    }
    lost = {
        "kill": sum(r["lost_poses"] for v in kills.values() for r in v),
        "router": sum(r["lost_poses"] for r in routers),
        "link_down_markers": link["markers"]["lost"],
        **{f"{name}_markers": r["markers"]["lost"] for name, r in faults.items()},
        **{f"{name}_poses": r["lost_poses"] for name, r in faults.items()},
    }
    router_recovery = max(r["recovery_s"] for r in routers)
    slow = sorted(k for k, v in kill_recovery.items() if v > TARGET_S)
    for s in ("status_down", "status_up"):
        link.pop(s, None)
    return {
        "kill_recovery_s": max(kill_recovery.values()),
        "router_recovery_s": router_recovery,
        "lost_messages": int(sum(lost.values())),
        "target_s": TARGET_S,
        "meets_target": not slow and router_recovery <= TARGET_S,
        "slower_than_target": slow,
        "kill_recovery_by_service_s": kill_recovery,
        "recovery_breakdown_s": breakdown,
        "lost_by_scenario": lost,
        "kill": kills,
        "router": routers,
        "link_down": link,
        "link_faults": faults,
        "accuracy_mm": {i: round(a["median_mm"], 3) for i, a in accuracy.items()},
        "repeats": repeats,
        "notes": "recovery = kill -9 until every instrument is again triangulated from its usual "
        "cameras and a tracking pose reaches the laptop; RestartSec=250ms as in the units; "
        "breakdown: kill -> respawn, respawn -> liveliness token (imports, session), token -> "
        "output (service initialisation, first frames)",
    }
