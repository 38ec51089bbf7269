"""``portcas bench security``: the secured router against rogues, spoofers, oversize and floods.

Runs the loopback security lab (``lab.security``: ``portcas router`` on a shipped template, every
identity joining with its shipped node config) and measures:

- ``rogue_accepted``: unauthenticated attempts that got a session or delivered data: another CA,
  no certificate (a zenoh client and a raw TLS handshake), plain TCP on the TLS port, a rogue
  *peer* injecting poses (mTLS); a guessed password, no credentials (user/password).
- ``spoofed_identities_accepted``: authorised devices acting beyond their identity that got
  through: phone-cam0 putting cam1's markers or a pose, phone-cam1 reading poses, phone-cam0
  announcing or answering stats for cam1's segmenter, the laptop announcing a segmenter.
- ``oversize_delivered``: 10 MB payloads from an authorised phone on its own key that reached
  the Pi's or the laptop's subscriber (three sent).
- ``denials_logged``: per denied attempt kind, the matching entries in the router's audit (what
  ``portcas status --denials`` shows; also logged on the router's stderr).
- ``flood_pose_error_mm`` / ``flood_pose_hz``: the real triangulator and filter (as the Pi), three
  cameras projecting two moving tips (circles, 30 fps, 0.2 px noise), and camera cam0 switching
  to a flood of 10,000 valid messages/s on its own key for ``flood_s``: mean |pose - truth| and
  tracked poses/s per instrument during the flood (``baseline_*``: the same before the flood;
  ``flood_raw_*``: the triangulator's raw positions). ``flood_sent_hz``: what cam0 put;
  ``flood_forwarded_hz``: what the router let through to a subscriber; ``flood_cpu_percent``:
  router, triangulator and filter during the flood (percent of one core).
- ``lying_pose_error_mm`` / ``lying_pose_hz``: after the flood, cam0 publishes at its own rate
  but draws every marker 14 px off (the router cannot know; the services' disagreement check
  must): pose error from 1 s after the lie starts. Reported, no target here.
- ``denied_flood_*``: phone-cam0 putting a pose (denied) as fast as it can for 2 s: the
  router's CPU while the ACL refuses and the audit counts every one (its log stays one line).
- ``unlimited_router``: the same flood run through a plain router (no ACL, no limits): what the
  services alone make of the flood (their own per-camera admission), for comparison.

Targets: ``rogue_accepted`` = 0, ``spoofed_identities_accepted`` = 0, ``oversize_delivered`` = 0,
``denials_logged`` >= 1 per kind, ``flood_pose_error_mm`` <= 1.0 and ``flood_pose_hz`` >= 28.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lab.router import stop_processes

log = logging.getLogger("portcas.bench.security")

BOX_ID = "lab1"
FPS = 30.0
FLOOD_HZ = 10_000.0
NOISE_PX = 0.2
LIE_PX = np.array([12.0, -8.0])  # a consistent lie: the markers drawn 14 px off
RADIUS_MM = 20.0
PERIOD_S = 4.0
CENTRES_MM = {"left": np.array([-15.0, 0.0, 40.0]), "right": np.array([15.0, 5.0, 45.0])}


def truth_mm(inst: str, t_ns: int, epoch_ns: int) -> np.ndarray:
    """The moving tip of ``inst`` at ``t_ns``: a horizontal circle (31 mm/s)."""
    phase = 2 * np.pi * (t_ns - epoch_ns) / 1e9 / PERIOD_S + (0.0 if inst == "left" else np.pi)
    return CENTRES_MM[inst] + RADIUS_MM * np.array([np.cos(phase), np.sin(phase), 0.0])


# ---------------------------------------------------------------- camera processes


def _camera_worker(
    config: str, cam_id: str, epoch_ns: int, stop: Any, flood: Any, lie: Any, sent: Any
) -> None:
    """Publish ``cam_id``'s markers of both tips at 30 fps until ``stop`` is set; while ``flood``
    (an event, or None) is set, publish distinct valid markers at up to ``FLOOD_HZ`` instead;
    while ``lie`` is set, shift every marker by ``LIE_PX`` (a camera that lies, at its own rate).
    ``sent`` counts the messages put."""
    import zenoh

    from portcas import wire
    from portcas.box import load_box
    from portcas.session import ZenohSettings, open_session

    box = load_box(None)
    cam = box.camera(cam_id)
    rng = np.random.default_rng(abs(hash(cam_id)) % 2**32)
    session = open_session(
        ZenohSettings(mode="client", connect=(), config_file=Path(config), require_router=True)
    )

    def detections(t_ns: int) -> tuple[Any, ...]:
        dets = []
        for inst in ("left", "right"):
            uv = cam.project_box(truth_mm(inst, t_ns, epoch_ns)[None, :])[0]
            uv = (
                uv
                + rng.normal(0.0, NOISE_PX, 2)
                + (LIE_PX if lie is not None and lie.is_set() else 0)
            )
            dets.append(wire.MarkerDetection(inst, uv, 60.0, 0.9))
        return tuple(dets)

    def message(seq: int, t_ns: int, dets: tuple[Any, ...]) -> bytes:
        m = wire.Markers(BOX_ID, cam_id, t_ns, seq, cam.width_px, cam.height_px, dets, t_ns)
        return wire.encode(m)

    try:
        pub = session.declare_publisher(
            wire.key_markers(BOX_ID, cam_id), congestion_control=zenoh.CongestionControl.DROP
        )
        seq = 0
        next_t = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if flood is not None and flood.is_set():
                # 10 distinct messages (own seq and stamp) per millisecond: 10,000 msg/s
                dets = detections(time.time_ns())
                for _ in range(10):
                    pub.put(message(seq, time.time_ns(), dets))
                    seq += 1
                next_t = max(next_t + 10 / FLOOD_HZ, now - 0.01)
            else:
                t_ns = time.time_ns()
                pub.put(message(seq, t_ns, detections(t_ns)))
                seq += 1
                next_t = max(next_t + 1 / FPS, now - 1 / FPS)
            sent.value = seq
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pub.undeclare()
    finally:
        session.close()


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


# ---------------------------------------------------------------- the flood run


def flood_run(net: Any, baseline_s: float, flood_s: float, lie_s: float = 0.0) -> dict[str, Any]:
    """Triangulator and filter as the Pi, three cameras, cam0 flooding after ``baseline_s``."""
    from portcas import wire
    from portcas.errors import WireFormatError

    cmd = [sys.executable, "-m", "apps.cli", "-q"]
    pi = ["--mode", "client", "--require-router", "--box-id", BOX_ID]
    pi += ["--zenoh-config", str(net.node_configs["pi"])]
    procs = [
        subprocess.Popen([*cmd, "triangulator", *pi], stdin=subprocess.DEVNULL),
        subprocess.Popen([*cmd, "filter", *pi], stdin=subprocess.DEVNULL),
    ]
    poses: list[tuple[float, str, int, np.ndarray, str]] = []
    raws: list[tuple[float, str, int, np.ndarray, str]] = []
    forwarded: list[float] = []
    lock = threading.Lock()

    def on_pose(sample: Any) -> None:
        with contextlib.suppress(WireFormatError):
            p = wire.decode(sample.payload.to_bytes(), wire.Pose)
            with lock:
                poses.append((time.monotonic(), p.inst, p.t_ns, p.p_mm, p.status))

    def on_raw(sample: Any) -> None:
        with contextlib.suppress(WireFormatError):
            r = wire.decode(sample.payload.to_bytes(), wire.Raw)
            with lock:
                raws.append((time.monotonic(), r.inst, r.t_ns, r.p_mm, "tracking"))

    def on_cam0(sample: Any) -> None:
        forwarded.append(time.monotonic())

    laptop = net.join("laptop")
    ctx = mp.get_context("spawn")
    workers: list[Any] = []
    try:
        subs = [
            laptop.declare_subscriber(wire.key_pose(BOX_ID), on_pose),
            laptop.declare_subscriber(wire.key_markers(BOX_ID, "cam0"), on_cam0),
            laptop.declare_subscriber(wire.key_raw(BOX_ID), on_raw),
        ]
        # both services up (the filter announces itself once it has the box file)
        from portcas.session import alive_tokens

        deadline = time.monotonic() + 90
        up: set[str] = set()
        while time.monotonic() < deadline and not {"triangulator", "filter"} <= up:
            up = {tok["service"] for tok in alive_tokens(laptop, BOX_ID, 1.0)}
            time.sleep(0.2)
        if not {"triangulator", "filter"} <= up:
            raise RuntimeError(f"triangulator and filter did not come up (alive: {sorted(up)})")
        epoch_ns = time.time_ns()
        stop, flood_on, lie_on = ctx.Event(), ctx.Event(), ctx.Event()
        sent = {cam: ctx.Value("q", 0) for cam in ("cam0", "cam1", "cam2")}
        for cam in ("cam0", "cam1", "cam2"):
            w = ctx.Process(
                target=_camera_worker,
                args=(
                    str(net.node_configs[f"phone-{cam}"]),
                    cam,
                    epoch_ns,
                    stop,
                    flood_on if cam == "cam0" else None,
                    lie_on if cam == "cam0" else None,
                    sent[cam],
                ),
            )
            w.start()
            workers.append(w)
        # the baseline starts once every camera publishes and poses flow
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (
            min(v.value for v in sent.values()) < 30 or len(poses) < 30
        ):
            time.sleep(0.1)
        time.sleep(1.0)  # the filter settles
        t_base = time.monotonic()
        time.sleep(baseline_s)
        pids = {"router": net.router.pid, "triangulator": procs[0].pid, "filter": procs[1].pid}
        cpu0 = {k: _cpu_s(p) for k, p in pids.items()}
        sent0 = sent["cam0"].value
        log.info("flood from cam0 at up to %.0f msg/s for %.0f s", FLOOD_HZ, flood_s)
        flood_on.set()
        t_flood = time.monotonic()
        time.sleep(flood_s)
        flood_on.clear()
        t_end = time.monotonic()
        flood_sent_hz = (sent["cam0"].value - sent0) / (t_end - t_flood)
        cpu = {k: round(100 * (_cpu_s(p) - cpu0[k]) / flood_s, 1) for k, p in pids.items()}
        t_lie = t_lie_end = t_end
        if lie_s > 0:
            time.sleep(1.0)  # back to honest
            log.info("cam0 lies (markers %s px off) for %.0f s", LIE_PX.tolist(), lie_s)
            lie_on.set()
            t_lie = time.monotonic()
            time.sleep(lie_s)
            lie_on.clear()
            t_lie_end = time.monotonic()
        time.sleep(0.5)
        stop.set()
        for w in workers:
            w.join(30)
        for s in subs:
            s.undeclare()
    finally:
        for w in workers:
            if w.is_alive():
                w.terminate()
        laptop.close()
        stop_processes(procs, 10)

    def window(
        rows: list[tuple[float, str, int, np.ndarray, str]], a: float, b: float
    ) -> tuple[float, float, float, int]:
        """Mean and max |p - truth| (mm) and messages/s per instrument, arrivals in [a, b)."""
        with lock:
            sel = [r for r in rows if a <= r[0] < b and r[4] == "tracking"]
        if not sel:
            return float("nan"), float("nan"), 0.0, 0
        err = [
            float(np.linalg.norm(p_mm - truth_mm(inst, t_ns, epoch_ns)))
            for _, inst, t_ns, p_mm, _ in sel
        ]
        return float(np.mean(err)), float(np.max(err)), len(sel) / (b - a) / 2, len(sel)

    base_err, _, base_hz, _ = window(poses, t_base, t_flood)
    flood_err, flood_max, flood_hz, n = window(poses, t_flood, t_end)
    raw_err, raw_max, raw_hz, _ = window(raws, t_flood, t_end)
    lie = {}
    if lie_s > 0:
        lie_err, lie_max, lie_hz, _ = window(poses, t_lie + 1.0, t_lie_end)  # after 1 s
        lie = {
            "lying_pose_error_mm": round(lie_err, 3),
            "lying_pose_max_error_mm": round(lie_max, 3),
            "lying_pose_hz": round(lie_hz, 1),
        }
    n_fwd = sum(t_flood <= t < t_end for t in forwarded)
    return {
        "baseline_pose_error_mm": round(base_err, 3),
        "baseline_pose_hz": round(base_hz, 1),
        "flood_pose_error_mm": round(flood_err, 3),
        "flood_pose_hz": round(flood_hz, 1),
        "flood_pose_max_error_mm": round(flood_max, 3),
        "flood_poses": n,
        "flood_raw_error_mm": round(raw_err, 3),
        "flood_raw_max_error_mm": round(raw_max, 3),
        "flood_raw_hz": round(raw_hz, 1),
        "flood_sent_hz": round(flood_sent_hz, 1),
        "flood_forwarded_hz": round(n_fwd / (t_end - t_flood), 1),
        "flood_cpu_percent": cpu,
        **lie,
    }


@dataclass
class _PlainNet:
    """An unsecured router (no ACL, no limits) with the lab's interface, for comparison."""

    router: Any
    node_configs: dict[str, Path]

    def join(self, who: str) -> Any:
        from portcas.session import ZenohSettings, open_session

        return open_session(
            ZenohSettings(
                mode="client", connect=(), config_file=self.node_configs[who], require_router=True
            )
        )


def unlimited_flood_run(tmp: Path, baseline_s: float, flood_s: float) -> dict[str, Any]:
    """The flood run through a plain router: what the services alone make of 10,000 msg/s."""
    from lab.router import start_router

    with start_router() as r:
        config = tmp / "plain-client.json5"
        config.write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [r.endpoint]},
                    "scouting": {"multicast": {"enabled": False}},
                }
            )
        )
        names = ("pi", "laptop", "phone-cam0", "phone-cam1", "phone-cam2")
        net = _PlainNet(r.proc, dict.fromkeys(names, config))
        return flood_run(net, baseline_s, flood_s)


def denied_flood(net: Any, seconds: float) -> dict[str, Any]:
    """phone-cam0 flooding a key it may not publish (a pose) while the laptop subscribes: the
    router's CPU (ACL plus its audit of every denial) and the denials counted."""
    from lab.security import pose
    from portcas import wire

    laptop, phone = net.join("laptop"), net.join("phone-cam0")
    try:
        sub = laptop.declare_subscriber(wire.key_pose(BOX_ID), lambda s: None)
        pub = phone.declare_publisher(wire.key_pose(BOX_ID, "left"))
        payload = pose(1)
        time.sleep(0.5)
        before = sum(d["count"] for d in (net.audit("instructor") or {"denials": []})["denials"])
        c0, t0, n = _cpu_s(net.router.pid), time.monotonic(), 0
        while time.monotonic() - t0 < seconds:
            for _ in range(10):
                pub.put(payload)
                n += 1
            time.sleep(0.001)
        dt = time.monotonic() - t0
        time.sleep(1.0)
        cpu = 100 * (_cpu_s(net.router.pid) - c0) / dt
        after = sum(d["count"] for d in (net.audit("instructor") or {"denials": []})["denials"])
        pub.undeclare()
        sub.undeclare()
    finally:
        phone.close()
        laptop.close()
    return {
        "denied_flood_sent_hz": round(n / dt, 1),
        "denied_flood_router_cpu_percent": round(cpu, 1),
        "denied_flood_denials_counted": after - before,
        "denied_flood_sent": n,
    }


# ---------------------------------------------------------------- attempts


def _got_through(net: Any) -> tuple[dict[str, bool], dict[str, bool], int]:
    """Rogue and spoofing attempts under ``net.scheme``: (rogue kind -> accepted, spoof kind ->
    accepted, oversize payloads delivered)."""
    from lab.security import BOX, Inbox, markers, plain_tcp, pose, tls_without_certificate
    from portcas import wire
    from portcas.errors import ConfigError
    from portcas.session import alive_tokens, query_stats

    assert BOX == BOX_ID
    rogue: dict[str, bool] = {}
    kinds = (
        {"rogue_ca": "rogue-pi", "no_certificate": "rogue-none"}
        if net.scheme == "mtls"
        else {"wrong_password": "rogue-pi", "no_credentials": "rogue-none"}
    )
    for kind, who in kinds.items():
        try:
            net.join(who).close()
            rogue[kind] = True
        except ConfigError:
            rogue[kind] = False
    spoof: dict[str, bool] = {}
    with contextlib.ExitStack() as stack:
        s = {
            w: stack.enter_context(contextlib.closing(net.join(w)))
            for w in ("phone-cam0", "phone-cam1", "pi", "laptop", "instructor")
        }
        pi_markers = Inbox(s["pi"], wire.key_markers(BOX), wire.Markers)
        lap_poses = Inbox(s["laptop"], wire.key_pose(BOX), wire.Pose)
        phone_poses = Inbox(s["phone-cam1"], wire.key_pose(BOX), wire.Pose)
        sizes: list[int] = []
        big = [
            s["pi"].declare_subscriber(
                wire.key_markers(BOX), lambda x: sizes.append(len(x.payload.to_bytes()))
            ),
            s["laptop"].declare_subscriber(
                wire.key_all(BOX), lambda x: sizes.append(len(x.payload.to_bytes()))
            ),
        ]
        peer = None
        if net.scheme == "mtls":
            peer = net.join("rogue-pi", mode="peer", require_router=False)
            stack.callback(peer.close)
        decl = [
            s["phone-cam0"].liveliness().declare_token(wire.key_alive(BOX, "segmenter", "cam1")),
            s["laptop"].liveliness().declare_token(wire.key_alive(BOX, "segmenter", "cam2")),
            s["phone-cam0"].declare_queryable(
                wire.key_stats(BOX, "segmenter", "cam1"),
                lambda q: q.reply(
                    wire.key_stats(BOX, "segmenter", "cam1"),
                    wire.encode(
                        wire.Stats(BOX, "segmenter", "cam1", "x", 1, 1, {"published": 999999}, {})
                    ),
                ),
            ),
        ]
        time.sleep(1.0)
        s["phone-cam0"].put(wire.key_markers(BOX, "cam1"), markers("cam1", 1))
        time.sleep(0.05)
        s["phone-cam0"].put(wire.key_pose(BOX, "left"), pose(1))
        s["pi"].put(wire.key_pose(BOX, "right"), pose(2))  # allowed: the phone must not read it
        if peer is not None:
            peer.put(wire.key_pose(BOX, "left"), pose(3))
        for _ in range(3):
            s["phone-cam0"].put(wire.key_markers(BOX, "cam0"), b"\x00" * 10_000_000)
            time.sleep(0.2)
        time.sleep(1.0)
        tokens = {(t["service"], t["node_id"]) for t in alive_tokens(s["instructor"], BOX, 2.0)}
        stats = {(x.service, x.node_id) for x in query_stats(s["instructor"], BOX, 2.0)}
        for d in (*decl, *big):
            d.undeclare()
        spoof["other_camera_markers"] = bool(pi_markers.accepted)
        spoof["phone_publishes_track"] = any(
            getattr(m, "seq", None) == 1 for _, m in lap_poses.accepted
        )
        spoof["phone_reads_poses"] = bool(phone_poses.accepted)
        spoof["token_for_other_camera"] = ("segmenter", "cam1") in tokens
        spoof["stats_for_other_camera"] = ("segmenter", "cam1") in stats
        spoof["laptop_as_segmenter"] = ("segmenter", "cam2") in tokens
        if peer is not None:
            rogue["rogue_peer_injects"] = any(
                getattr(m, "seq", None) == 3 for _, m in lap_poses.accepted
            )
    if net.scheme == "mtls":
        tls_without_certificate(net)
        t = time.monotonic()
        plain_tcp(net)
        rogue["plain_tcp"] = time.monotonic() - t > 5.0  # a refused client fails at once
    oversize = sum(n > 65536 for n in sizes)
    return rogue, spoof, oversize


def _denials(net: Any, audit: dict[str, Any] | None) -> dict[str, int]:
    """Per denied attempt kind, how many audit entries name it (with the identity and key)."""
    if audit is None:
        return {}
    den = audit["denials"]
    reasons = [r["reason"] for r in audit["refused"]]

    def count(ident: str, action: str, key: str) -> int:
        return sum(
            d["count"]
            for d in den
            if d["identity"] == ident and action in d["action"] and key in d["key"]
        )

    out = {
        "other_camera_markers": count("phone-cam0", "Put", "cam/cam1/markers"),
        "phone_publishes_track": count("phone-cam0", "Put", "track/left/pose"),
        "phone_reads_poses": count("phone-cam1", "Subscriber", "/track/"),
        "token_for_other_camera": count("phone-cam0", "Liveliness Token", "segmenter/cam1"),
        "stats_for_other_camera": count("phone-cam0", "Queryable", "stats/segmenter/cam1"),
        "laptop_as_segmenter": count("laptop", "Liveliness Token", "segmenter/cam2"),
    }
    if net.scheme == "mtls":
        out["rogue_ca"] = sum("invalid peer certificate" in r for r in reasons)
        out["no_certificate"] = sum("no certificates" in r for r in reasons)
        out["plain_tcp"] = sum("corrupt message" in r for r in reasons)
    else:
        out["wrong_password"] = sum("invalid password" in r for r in reasons)
        out["no_credentials"] = sum("no credentials" in r for r in reasons)
    return out


def run(quick: bool = False, out_dir: Path | None = None) -> dict[str, Any]:
    from lab.security import lab

    baseline_s, flood_s = (3.0, 3.0) if quick else (5.0, 5.0)
    result: dict[str, Any] = {"load_avg_before": round(os.getloadavg()[0], 2)}
    rogue_all: dict[str, bool] = {}
    spoof_all: dict[str, bool] = {}
    denials: dict[str, int] = {}
    oversize = 0
    with tempfile.TemporaryDirectory() as tmp:
        for scheme in ("mtls", "usrpwd"):
            log.info("%s: rogue, spoofing and oversize attempts", scheme)
            (Path(tmp) / scheme).mkdir()
            with lab(scheme, Path(tmp) / scheme) as net:
                rogue, spoof, big = _got_through(net)
                time.sleep(0.5)
                audit = net.audit("instructor")
                for k, v in rogue.items():
                    rogue_all[f"{scheme}:{k}"] = v
                for k, v in spoof.items():
                    spoof_all[f"{scheme}:{k}"] = v
                if audit is not None:
                    result[f"{scheme}_refused_reasons"] = sorted(
                        {r["reason"] for r in audit["refused"]}
                    )
                for k, count in _denials(net, audit).items():
                    denials[f"{scheme}:{k}"] = count
                oversize += big
                if scheme == "mtls":
                    log.info("mtls: a phone flooding a key it may not publish")
                    result.update(denied_flood(net, 2.0))
                    log.info("mtls: flood run (%.0f s baseline, %.0f s flood)", baseline_s, flood_s)
                    result.update(flood_run(net, baseline_s, flood_s, lie_s=flood_s))
        log.info("the same flood through an unsecured router (no limits), for comparison")
        unlimited = unlimited_flood_run(Path(tmp), baseline_s, flood_s)
        result["unlimited_router"] = unlimited
    denied_kinds = [k for k in denials if not k.endswith("rogue_peer_injects")]
    result.update(
        rogue_accepted=sum(rogue_all.values()),
        spoofed_identities_accepted=sum(spoof_all.values()),
        oversize_delivered=oversize,
        oversize_sent=6,
        denials_logged=denials,
        denials_logged_min=min((denials[k] for k in denied_kinds), default=0),
        rogue_attempts=rogue_all,
        spoof_attempts=spoof_all,
        load_avg_after=round(os.getloadavg()[0], 2),
        note="2-core host shared with other work; CPU percentages are of one core",
    )
    return result
