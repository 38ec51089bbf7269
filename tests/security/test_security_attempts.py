"""What an authorised device may still try, and the router's answer (issue: a camera that lies or
floods; identity all the way down; audit; the instructor's view), under mTLS and user/password.

Each attempt runs against the shipped router template in the loopback security lab (``lab.security``).
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from lab.router import portcas_status
from lab.security import (
    BOX,
    RATE_S,
    SETTLE_S,
    Inbox,
    Net,
    markers,
    plain_tcp,
    pose,
    sessions,
    sim,
    tls_without_certificate,
    wait,
)
from portcas import wire
from portcas.errors import ConfigError
from portcas.session import Node, ZenohSettings, alive_tokens, query_stats

pytestmark = pytest.mark.zenoh


def _settings(net: Net, who: str) -> ZenohSettings:
    return ZenohSettings(
        mode="client", connect=(), config_file=net.node_configs[who], require_router=True
    )


def test_flood_from_an_authorised_phone_is_capped_at_the_router(net: Net) -> None:
    """phone-cam0 putting valid markers on its own key as fast as it can for 1 s: other
    subscribers get at most the router's 100 Hz cap, the honest camera's markers still arrive."""
    with sessions(net, "phone-cam0", "phone-cam1", "pi") as (flooder, honest, pi):
        got = Inbox(pi, wire.key_markers(BOX), wire.Markers)
        pub = flooder.declare_publisher(wire.key_markers(BOX, "cam0"))
        # BLOCK: both phones share this test process's zenoh runtime, which the flood saturates
        # (on two devices the honest phone's own link is idle)
        honest_pub = honest.declare_publisher(
            wire.key_markers(BOX, "cam1"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(SETTLE_S)
        payload = markers("cam0", 1)
        sent = 0
        t_end = time.monotonic() + 1.0
        next_honest = 0.0
        n_honest = 0
        while (now := time.monotonic()) < t_end:
            pub.put(payload)
            sent += 1
            if now >= next_honest:  # the honest camera at 30 fps
                honest_pub.put(markers("cam1", n_honest))
                n_honest += 1
                next_honest = now + 1 / 30
        wait(lambda: sum(k.endswith("cam1/markers") for k in got.received_keys()) >= n_honest)
        pub.undeclare()
        honest_pub.undeclare()
    keys = got.received_keys()
    n_flood = sum(k.endswith("cam0/markers") for k in keys)
    assert sent >= 2000  # it really was a flood
    assert 30 <= n_flood <= 120  # ~100 in 1 s pass; the rest never leave the router
    assert sum(k.endswith("cam1/markers") for k in keys) == n_honest


def test_oversize_payload_never_reaches_other_subscribers(net: Net) -> None:
    """10 MB and 100 kB payloads on the phone's own key are dropped by the router; a normal
    marker message sent after them arrives."""
    with sessions(net, "phone-cam0", "pi", "laptop") as (phone, pi, laptop):
        sizes: dict[str, list[int]] = {"pi": [], "laptop": []}

        def keep(into: list[int]) -> Any:
            return lambda sample: into.append(len(sample.payload.to_bytes()))

        subs = [
            pi.declare_subscriber(wire.key_markers(BOX), keep(sizes["pi"])),
            laptop.declare_subscriber(wire.key_all(BOX), keep(sizes["laptop"])),
        ]
        time.sleep(SETTLE_S)
        for n in (10_000_000, 100_000, 10_000_000):
            phone.put(wire.key_markers(BOX, "cam0"), b"\x00" * n)
            time.sleep(0.1)
        small = markers("cam0", 7)
        phone.put(wire.key_markers(BOX, "cam0"), small)
        wait(lambda: len(sizes["pi"]) >= 1 and len(sizes["laptop"]) >= 1)
        for s in subs:
            s.undeclare()
    assert sizes["pi"] == [len(small)]
    assert sizes["laptop"] == [len(small)]


def _fake_stats(cam: str) -> bytes:
    return wire.encode(
        wire.Stats(BOX, "segmenter", cam, "fake", 1, time.time_ns(), {"published": 999999}, {})
    )


def test_no_device_can_pose_as_another_camera_or_service(net: Net) -> None:
    """phone-cam0 announcing and answering stats for cam1, the laptop for cam2 and the Pi for a
    simulator: none of it reaches the instructor; phone-cam0's own entry does, named by camera."""
    with sessions(net, "phone-cam0", "laptop", "pi", "instructor") as (phone, laptop, pi, inst):
        decl: list[Any] = []
        for s, cam in ((phone, "cam0"), (phone, "cam1"), (laptop, "cam2")):
            decl.append(s.liveliness().declare_token(wire.key_alive(BOX, "segmenter", cam)))
            decl.append(
                s.declare_queryable(
                    wire.key_stats(BOX, "segmenter", cam),
                    lambda q, cam=cam: q.reply(
                        wire.key_stats(BOX, "segmenter", cam), _fake_stats(cam)
                    ),
                )
            )
        decl.append(pi.liveliness().declare_token(wire.key_alive(BOX, "simulator", "fake")))
        time.sleep(SETTLE_S)
        deadline = time.monotonic() + 10
        tokens: list[dict[str, str]] = []
        while time.monotonic() < deadline and not tokens:
            tokens = alive_tokens(inst, BOX, 1.0)
        stats = query_stats(inst, BOX, 1.0)
        for d in reversed(decl):
            d.undeclare()
    assert [(t["service"], t["node_id"]) for t in tokens] == [("segmenter", "cam0")]
    assert [(s.service, s.node_id) for s in stats] == [("segmenter", "cam0")]


def test_instructor_reads_every_key_and_publishes_nothing(net: Net) -> None:
    """The instructor's ``portcas/**`` subscriber gets markers, poses and sim state; its own puts
    reach no one."""
    with sessions(net, "phone-cam0", "pi", "laptop", "instructor") as (phone, pi, laptop, inst):
        everything = Inbox(inst, "portcas/**", wire.Markers)
        kinds: list[str] = []
        inst_sub = inst.declare_subscriber(
            "portcas/**", lambda s: kinds.append(wire.parse_key(str(s.key_expr))["kind"])
        )
        lap_poses = Inbox(laptop, wire.key_pose(BOX), wire.Pose)
        time.sleep(SETTLE_S)
        phone.put(wire.key_markers(BOX, "cam0"), markers("cam0", 1))
        pi.put(wire.key_pose(BOX, "left"), pose(1))
        laptop.put(wire.key_sim_state(BOX), sim(1))
        inst.put(wire.key_pose(BOX, "left"), pose(666))  # the instructor may not publish
        wait(lambda: {"markers", "pose", "sim/state"} <= set(kinds) and lap_poses.accepted != [])
        inst_sub.undeclare()
    assert sorted(set(kinds)) == ["markers", "pose", "sim/state"]
    assert len(everything.accepted) == 1
    assert [m.seq for _, m in lap_poses.accepted] == [1]


def _status_all(net: Net, who: str) -> dict[str, Any]:
    return portcas_status(
        "--all",
        "--denials",
        "--mode",
        "client",
        "--require-router",
        "--zenoh-config",
        str(net.node_configs[who]),
    )


def test_status_all_shows_the_box_with_identities(net: Net) -> None:
    """``portcas status --all`` as the instructor: every service of the box, each with its
    identity and stats, and the router's audit; as the laptop: no audit."""
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        tri = stack.enter_context(Node("triangulator", BOX, _settings(net, "pi")))
        seg = stack.enter_context(
            Node("segmenter", BOX, _settings(net, "phone-cam1"), node_id="cam1")
        )
        simn = stack.enter_context(Node("simulator", BOX, _settings(net, "laptop")))
        seg.count("published", 5)
        tri.details.update({"cam1": "left", "method": "lsq"})
        pub = simn.publisher(wire.key_sim_state(BOX))

        def publish() -> None:
            while not stop.is_set():
                simn.put(pub, wire.decode(sim(3), wire.SimState))
                time.sleep(0.1)

        th = threading.Thread(target=publish)
        th.start()
        try:
            snap = _status_all(net, "instructor")
            lap = _status_all(net, "laptop")
        finally:
            stop.set()
            th.join()
    box = snap["boxes"][BOX]
    entries = {(e["service"], e["node_id"]): e for e in box["services"]}
    assert ("segmenter", "cam1") in entries
    assert entries[("segmenter", "cam1")]["identity"] == "camera cam1"
    assert entries[("segmenter", "cam1")]["counters"]["published"] == 5
    assert {e["service"] for e in box["services"]} == {"segmenter", "triangulator", "simulator"}
    assert all("host" in e for e in box["services"])  # every service's stats answered
    assert box["cameras"] == {"cam1": "left"}
    assert box["progress"]["phase"] == "dissection"
    assert snap["audit"] is not None and "denials" in snap["audit"]
    assert lap["audit"] is None  # the box's laptop may not read the router's audit


def test_denials_and_refusals_are_logged_with_identity_and_key(net: Net) -> None:
    """Every denied attempt kind appears in the router's audit with the device identity and key,
    and its stderr log says so once per key however often it was tried."""
    with sessions(net, "phone-cam0", "phone-cam1") as (phone0, phone1):
        for i in range(50):
            phone0.put(wire.key_markers(BOX, "cam1"), markers("cam1", i))  # another camera
            time.sleep(RATE_S / 4)
        phone0.put(wire.key_pose(BOX, "left"), pose(1))  # track/**
        sub = phone1.declare_subscriber(wire.key_pose(BOX), lambda s: None)  # read poses
        tok = phone0.liveliness().declare_token(wire.key_alive(BOX, "segmenter", "cam1"))
        q = phone0.declare_queryable(wire.key_stats(BOX, "segmenter", "cam1"), lambda q: None)
        time.sleep(SETTLE_S)
        for d in (q, tok, sub):
            d.undeclare()
    for rogue in ("rogue-pi", "rogue-none"):
        with pytest.raises(ConfigError):
            net.join(rogue).close()
    if net.scheme == "mtls":
        tls_without_certificate(net)
        plain_tcp(net)
    time.sleep(SETTLE_S)
    audit = net.audit("instructor")
    assert audit is not None
    denied = {(d["identity"], d["action"], d["key"]): d["count"] for d in audit["denials"]}
    assert denied.get(("phone-cam0", "Put", wire.key_markers(BOX, "cam1")), 0) >= 1
    assert denied.get(("phone-cam0", "Put", wire.key_pose(BOX, "left")), 0) >= 1
    assert any(
        ident == "phone-cam1" and "Subscriber" in action and key == wire.key_pose(BOX)
        for ident, action, key in denied
    )
    assert any(
        ident == "phone-cam0" and action == "Liveliness Token" and "segmenter/cam1" in key
        for ident, action, key in denied
    )
    assert any(
        ident == "phone-cam0" and "Queryable" in action and "stats/segmenter/cam1" in key
        for ident, action, key in denied
    )
    reasons = " | ".join(r["reason"] for r in audit["refused"])
    if net.scheme == "mtls":
        assert "invalid peer certificate" in reasons  # another CA
        assert "no certificate" in reasons or "NoCertificates" in reasons.replace(" ", "")
        assert "corrupt message" in reasons  # plain TCP on the TLS port
    else:
        assert "invalid password" in reasons  # a guessed password
        assert "no credentials" in reasons  # a client with no user at all
    log = net.router_log()
    line = f"ACL denied phone-cam0: Put on {wire.key_markers(BOX, 'cam1')}"
    assert 1 <= log.count(line) <= 2  # rate-limited: the first at once, then a summary per 10 s
    assert net.audit("laptop") is None
    assert np.isfinite(audit["t_ns"])
