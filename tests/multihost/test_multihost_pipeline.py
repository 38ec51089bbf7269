"""Five devices (laptop, Pi, three phones) as namespaces running the installed units: tracking and faults.

One lab for the module (``pipeline`` fixture): every test leaves the pipeline back at its
baseline (each instrument triangulated from the same cameras as before, poses tracking).
Recovery times are measured and checked for happening at all here; the 2 s goal is reported by
``portcas bench faults``.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from lab.pipelinelab import PHONES, RELAYED_PHONE, PipelineLab

pytestmark = [pytest.mark.multihost, pytest.mark.slow]

# A recovery that takes longer than this did not happen by itself.
RECOVERED_S = 10.0


def _services(snapshot: dict[str, object]) -> list[dict[str, object]]:
    boxes = snapshot["boxes"]
    assert isinstance(boxes, dict) and "box1" in boxes, f"status shows no box1: {snapshot}"
    services = boxes["box1"]["services"]
    assert isinstance(services, list)
    return services


def test_pipeline_across_hosts_tracks_the_virtual_box_within_1_mm(pipeline: PipelineLab) -> None:
    """Phones' segmenters -> Pi's triangulator and filter -> laptop: every tip within 1 mm of truth."""
    acc = pipeline.accuracy(duration_s=3.0)
    for inst, a in acc.items():
        assert a["poses"] >= 45, f"{inst}: {a['poses']} tracking poses in 3 s"
        assert a["median_mm"] < 1.0, f"{inst}: {a}"
        assert a["p95_mm"] < 1.0, f"{inst}: {a}"
        # The laptop's truth publisher agrees with the phones' renderers (same trajectory, clock).
        assert a["truth_samples"] >= 45
        assert a["truth_vs_trajectory_max_mm"] < 1e-6


def test_status_shows_each_service_with_its_host_rates_and_cameras(pipeline: PipelineLab) -> None:
    """portcas status on the laptop lists every service on its device, with rates and cameras."""
    for _ in range(3):
        # Rates are over the last seconds: on a busy host a phone can dip below 20 fps for a
        # moment (its renderer shares the cores), so a slow snapshot is asked for again.
        snap = pipeline.status()
        services = _services(snap)
        if all(
            s["service"] == "probe" or dict(s["rates_hz"]).get("published", 0.0) >= 20.0
            for s in services
        ):
            break
        time.sleep(1.0)
    where = {(s["service"], s.get("host")) for s in services}
    expected = {
        ("triangulator", "pi"),
        ("filter", "pi"),
        ("virtualbox", "laptop"),
        ("segmenter", "phone1"),
        ("segmenter", "phone2"),
        ("segmenter", "phone3"),
    }
    assert expected <= where
    for s in services:
        if s["service"] == "probe":
            continue
        assert str(s["uptime"]).endswith("s")
        assert s["last_error"] == ""
        rates = s["rates_hz"]
        assert isinstance(rates, dict)
        assert rates.get("published", 0.0) >= 20.0, f"{s['service']} on {s['host']}: {rates}"
    cameras = snap["boxes"]["box1"]["cameras"]  # type: ignore[index]
    baseline = pipeline.camera_sets(1.0)
    for inst, cams in baseline.items():
        for cam in cams:
            assert inst in cameras[cam].split(","), (
                f"status: {cam} sees {cameras[cam]}, expected {inst}"
            )


def test_services_run_with_their_units_protections(pipeline: PipelineLab) -> None:
    """Each service runs under its unit's NoNewPrivileges and MemoryDenyWriteExecute, and works."""
    for key, svc in pipeline.services.items():
        assert svc.command.no_new_privileges and svc.command.memory_deny_write_execute, key
        status = Path(f"/proc/{svc.main_pid()}/status").read_text()
        assert "NoNewPrivs:\t1" in status, key
        assert any(part.endswith("mdwe_exec.py") for part in svc.wrap), key
    assert min(pipeline.accuracy(duration_s=1.0)[i]["poses"] for i in pipeline.instruments()) >= 15


@pytest.mark.parametrize(
    "key",
    ["triangulator", "filter", "segmenter@cam0", "segmenter@cam1", "segmenter@cam2", "virtualbox"],
)
def test_kill_9_of_a_service_is_restarted_and_the_pipeline_resumes(
    pipeline: PipelineLab, key: str
) -> None:
    """kill -9; the supervisor restarts it after RestartSec; output returns to the baseline."""
    svc = pipeline.services[key]
    starts = len(svc.starts)
    r = pipeline.kill(key)
    assert len(svc.starts) == starts + 1
    assert svc.command.restart == "always"
    # Restarted the way systemd does: after RestartSec (250 ms), not before.
    assert svc.command.restart_sec_s <= r["restart_delay_s"] < svc.command.restart_sec_s + 1.0
    assert 0.0 < r["recovery_s"] < RECOVERED_S, r


def test_router_restart_everything_resumes(pipeline: PipelineLab) -> None:
    """kill -9 of the laptop's router: every camera, the truth and the poses come back."""
    r = pipeline.restart_router()
    assert set(r["markers_back_s"]) == set(PHONES.values())
    assert 0.0 < r["recovery_s"] < RECOVERED_S, r
    assert all(0.0 < t < RECOVERED_S for t in r["markers_back_s"].values()), r
    # The outage really stopped the data (everything goes through the router).
    assert max(r["pose_gap_s"].values()) >= r["restart_delay_s"]


def test_phone_link_down_tracking_continues_and_status_shows_the_missing_camera(
    pipeline: PipelineLab,
) -> None:
    """phone2's cable pulled for 5 s: no triangulation uses cam1, the rest goes on; then back."""
    r = pipeline.link_down_up("phone2", down_s=5.0)
    cam = r["camera"]
    assert r["with_camera_during"] == 0
    # Instruments that other cameras still see in pairs keep being triangulated at frame rate.
    survivors = [i for i, cams in r["baseline"].items() if len(set(cams) - {cam}) >= 2]
    assert survivors, f"no instrument keeps two cameras without {cam}: {r['baseline']}"
    for inst in survivors:
        assert r["raw_rate_during_hz"][inst] >= 20.0, r["raw_during"]
    down = r["status_down"]
    assert down["boxes"]["box1"]["cameras"][cam] == "-"
    assert "phone2" not in {s.get("host") for s in _services(down)}
    up = r["status_up"]
    assert up["boxes"]["box1"]["cameras"][cam] != "-"
    assert "phone2" in {s.get("host") for s in _services(up)}
    assert 0.0 < r["back_after_up_s"] < RECOVERED_S


def test_delay_and_jitter_on_a_phone_link_loses_nothing_in_transit(pipeline: PipelineLab) -> None:
    """40 ms +- 20 ms on phone3's link: markers all arrive late; the triangulator counts what it drops."""
    r = pipeline.relay_fault({"delay_ms": 40, "jitter_ms": 20}, duration_s=4.0)
    assert r["markers"]["lost"] == 0
    assert r["markers"]["received"] >= 90
    assert r["marker_latency_ms"]["median"] >= r["other_camera_latency_ms"]["median"] + 30.0
    # Instruments that two other cameras see carry on at frame rate without the late one.
    baseline = pipeline.camera_sets(1.0)
    for inst, cams in baseline.items():
        if len(set(cams) - {PHONES[RELAYED_PHONE]}) >= 2:
            assert r["pose_tracking_rate_hz"][inst] >= 20.0, r
    counters = r["triangulator_counters"]
    assert counters.get("dropped_stale", 0) > 0, counters
    assert 0.0 <= r["back_after_clear_s"] < RECOVERED_S


def test_small_jitter_keeps_every_instrument_tracking(pipeline: PipelineLab) -> None:
    """5 ms +- 5 ms on phone3's link: every instrument stays tracked, cam2 still used."""
    r = pipeline.relay_fault({"delay_ms": 5, "jitter_ms": 5}, duration_s=3.0)
    assert r["markers"]["lost"] == 0
    assert r["raw_with_camera"] > 0.5 * 30 * 3.0
    assert min(r["pose_tracking_rate_hz"].values()) >= 15.0, r


def test_flapping_link_cut_loses_markers_and_reports_them(pipeline: PipelineLab) -> None:
    """Connection reset every 1.5 s for 0.3 s: markers are lost and counted, tracking holds."""
    r = pipeline.relay_fault(
        {"flap_period_s": 1.5, "flap_down_s": 0.3, "flap_mode": "cut"}, duration_s=4.5
    )
    assert r["relay"]["cut"] >= 2
    assert r["relay"]["connections"] >= 2  # the phone reconnected by itself
    assert r["markers"]["lost"] > 0
    assert r["markers"]["restarts"] == 0  # the segmenter process survived
    assert min(r["pose_tracking_rate_hz"].values()) >= 10.0, r
    assert 0.0 <= r["back_after_clear_s"] < RECOVERED_S


def test_flapping_link_stall_delays_markers_without_loss(pipeline: PipelineLab) -> None:
    """0.3 s radio drop-outs under TCP: data is held and delivered late, nothing lost."""
    r = pipeline.relay_fault(
        {"flap_period_s": 1.5, "flap_down_s": 0.3, "flap_mode": "stall"}, duration_s=4.5
    )
    assert r["relay"]["down_events"] >= 2
    assert r["relay"]["cut"] == 0
    assert r["markers"]["lost"] == 0
    assert r["marker_latency_ms"]["max"] >= 200.0
    assert min(r["pose_tracking_rate_hz"].values()) >= 10.0, r
