"""Namespace devices: discovery by scouting and by the router, moving services, harness clean-up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lab import netlab
from lab.netlab import Lab
from lab.pipelinelab import build

pytestmark = [pytest.mark.multihost]

PY = sys.executable


def _ns_list() -> set[str]:
    out = subprocess.run(
        ["ip", "netns", "list"], capture_output=True, text=True, check=False
    ).stdout
    return {line.split()[0] for line in out.splitlines() if line.split()}


def test_skip_reason_names_root_when_not_root(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without root the harness says so instead of failing half-way."""
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    reason = netlab.unavailable_reason()
    assert reason is not None and "root" in reason


@pytest.mark.usefixtures("need_lab")
def test_lab_removes_its_namespaces_and_processes_when_a_test_fails(tmp_path: Path) -> None:
    """An exception inside the lab still kills its services and deletes every namespace."""
    names: list[str] = []
    pids: list[int] = []
    with pytest.raises(RuntimeError, match="boom"), Lab(tmp_path) as lab:
        lab.add_host("laptop")
        lab.add_host("pi")
        lab.install("laptop", "laptop")
        svc = lab.start("laptop", "portcas-router.service")
        pids.append(svc.main_pid())
        names.extend(lab.namespaces())
        raise RuntimeError("boom")
    assert len(names) == 3
    assert not (set(names) & _ns_list())
    assert not Path(f"/proc/{pids[0]}").exists()


@pytest.mark.usefixtures("need_lab")
def test_devices_find_each_other_through_the_router_and_by_scouting(tmp_path: Path) -> None:
    """Probes on two devices see each other's liveliness token via the router, then by multicast."""
    with Lab(tmp_path) as lab:
        for name in ("laptop", "pi", "phone1"):
            lab.add_host(name)
        lab.install("laptop", "laptop")
        lab.install("pi", "pi", "--router", lab.router_endpoint("laptop"))
        lab.install(
            "phone1",
            "camera",
            "--camera",
            "cam0",
            "--source",
            "0",
            "--router",
            lab.router_endpoint("laptop"),
        )
        lab.start("laptop", "portcas-router.service")
        seen: dict[str, set[str]] = {}
        for how, zargs in (
            ("router", ["--mode", "client", "--zenoh-config", "/etc/portcas/zenoh-client.json5"]),
            ("scouting", ["--scouting"]),
        ):
            outs = {h: tmp_path / f"{how}-{h}.jsonl" for h in ("pi", "phone1")}
            procs = [
                lab.spawn(
                    h,
                    [PY, "-m", "lab.probe", "--out", str(o), "--name", f"{how}-{h}", *zargs],
                    f"probe-{how}",
                )
                for h, o in outs.items()
            ]
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                seen = {
                    h: {json.loads(line).get("node_id", "") for line in o.read_text().splitlines()}
                    if o.exists()
                    else set()
                    for h, o in outs.items()
                }
                if all({f"{how}-pi", f"{how}-phone1"} <= s for s in seen.values()):
                    break
                time.sleep(0.1)
            for p in procs:
                lab.stop_process(p)
            for h in outs:
                assert {f"{how}-pi", f"{how}-phone1"} <= seen[h], f"{how}: {h} saw {seen[h]}"


@pytest.mark.slow
@pytest.mark.usefixtures("need_lab")
def test_pipeline_discovers_itself_by_scouting_without_endpoints(tmp_path: Path) -> None:
    """No router and no endpoint in any config: the five devices still track, found by multicast."""
    pl = build(tmp_path, zenoh="scouting", relay=False)
    try:
        import zenoh

        for key, svc in pl.services.items():
            argv = list(svc.command.argv)
            assert argv[argv.index("--zenoh-config") + 1] == "/etc/portcas/zenoh-scouting.json5", (
                key
            )
            assert "--connect" not in argv
        conf = zenoh.Config.from_file(str(pl.lab.hosts["pi"].etc / "zenoh-scouting.json5"))
        assert json.loads(conf.get_json("connect/endpoints")) == []
        assert "router" not in pl.services
        pl.wait_tracking(timeout_s=60.0)
        acc = pl.accuracy(duration_s=2.0)
        assert all(a["median_mm"] < 1.0 and a["poses"] >= 30 for a in acc.values()), acc
        where = {(s["service"], s.get("host")) for s in pl.status()["boxes"]["box1"]["services"]}
        assert {("triangulator", "pi"), ("filter", "pi"), ("segmenter", "phone3")} <= where
    finally:
        pl.close()


@pytest.mark.slow
@pytest.mark.usefixtures("need_lab")
def test_triangulator_and_filter_move_from_pi_to_laptop_with_nothing_else_changed(
    tmp_path: Path,
) -> None:
    """Stop them on the Pi, install and start them on the laptop: tracking resumes, phones untouched;
    then the laptop's simulator unit runs and shows up in status."""
    pl = build(tmp_path, relay=False)
    try:
        pl.wait_tracking(timeout_s=60.0)
        before = pl.device_files()
        phone_services = {
            k: len(s.starts) for k, s in pl.services.items() if k.startswith("segmenter")
        }
        r = pl.move_tracking("laptop")
        after = pl.device_files()
        changed = {h for h in before if before[h] != after[h]}
        assert changed == {"laptop"}
        added = set(after["laptop"]) - set(before["laptop"])
        assert added == {
            "etc/systemd/system/portcas-triangulator.service",
            "etc/systemd/system/portcas-filter.service",
            "etc/portcas/triangulator.env",
            "etc/portcas/filter.env",
        }
        assert 0.0 < r["back_after_start_s"] < 30.0
        where = {(s["service"], s.get("host")) for s in pl.status()["boxes"]["box1"]["services"]}
        assert {("triangulator", "laptop"), ("filter", "laptop")} <= where
        assert not {("triangulator", "pi"), ("filter", "pi")} & where
        assert {k: len(pl.services[k].starts) for k in phone_services} == phone_services
        acc = pl.accuracy(duration_s=2.0)
        assert all(a["median_mm"] < 1.0 and a["poses"] >= 30 for a in acc.values()), acc
        # The laptop's simulator unit joins the same box and reports the trainee's progress.
        pl.lab.start("laptop", "portcas-simulator.service")
        deadline = time.monotonic() + 60.0
        sim: dict[str, object] = {}
        box: dict[str, object] = {}
        while time.monotonic() < deadline and not sim:
            time.sleep(1.0)
            box = pl.status()["boxes"]["box1"]
            running = [s for s in box["services"] if s["service"] == "simulator"]  # type: ignore[index,union-attr]
            if running and box["progress"] and running[0]["counters"].get("published", 0) > 0:
                sim = running[0]
        assert sim, f"no simulator publishing in status: {box}"
        assert sim["host"] == "laptop"
        assert box["progress"]["phase"]  # type: ignore[index]
    finally:
        pl.close()
