"""Authenticated routers on loopback: who may inject and who may read, per identity.

A ``portcas router`` subprocess runs each shipped router template (mTLS and user/password, both
with the deny-by-default ACL), rendered with a free ``127.0.0.1`` port and temporary credentials.
Devices join with the shipped node templates. Receivers decode every sample with ``portcas.wire``
and count what they accepted.
"""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.security import new_password, render, write_dictionary
from portcas import wire
from portcas.commands.certs import DeviceSpec, make_certs
from portcas.errors import ConfigError, WireFormatError
from portcas.session import ZenohSettings, free_port, open_session

pytestmark = pytest.mark.zenoh

BOX = "lab1"
CAMS = ("cam0", "cam1", "cam2")
PHONES = ("phone-cam0", "phone-cam1", "phone-cam2")
SETTLE_S = 0.5
WAIT_S = 10.0


def _wait(cond: Any, timeout_s: float = WAIT_S) -> None:
    """Wait until ``cond()`` holds (deliveries on a loaded host can take a while), then a little
    longer so that anything that should not arrive has had its chance."""
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)


@dataclass
class Net:
    """A running router and how each identity joins it."""

    scheme: str
    endpoint: str
    tmp: Path
    node_configs: dict[str, Path] = field(default_factory=dict)

    def join(self, who: str, mode: str = "client", require_router: bool = True) -> Any:
        return open_session(
            ZenohSettings(
                mode=mode,
                connect=(),
                config_file=self.node_configs[who],
                require_router=require_router,
            )
        )


def _router(config: Path, endpoint: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "apps.cli", "-q", "router", "--zenoh-config", str(config)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    port = int(endpoint.rsplit(":", 1)[1])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return proc
        if proc.poll() is not None:
            raise RuntimeError(
                f"router exited: {proc.stderr.read().decode() if proc.stderr else ''}"
            )
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError("router did not start listening")


def _ids(scheme: str) -> dict[str, str]:
    return {
        "PHONE0": PHONES[0],
        "PHONE1": PHONES[1],
        "PHONE2": PHONES[2],
        "PI": "pi",
        "LAPTOP": "laptop",
        "BOX": BOX,
        "CAM0": CAMS[0],
        "CAM1": CAMS[1],
        "CAM2": CAMS[2],
    }


def _role(who: str) -> str:
    """Template role of an identity (a rogue uses the template of the identity it pretends to be)."""
    name = who.removeprefix("rogue-")
    return "phone" if name.startswith("phone") or name == "none" else name


@pytest.fixture(scope="module", params=["mtls", "usrpwd"])
def net(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Net]:
    scheme = request.param
    tmp = tmp_path_factory.mktemp(scheme)
    port = free_port()
    identities = [*PHONES, "pi", "laptop"]
    if scheme == "mtls":
        endpoint = f"tls/127.0.0.1:{port}"
        certs = tmp / "certs"
        devices = [DeviceSpec("router", "router")] + [DeviceSpec(n, _role(n)) for n in identities]
        make_certs(certs, "PortCAS test CA", devices, days=2)
        rogue = tmp / "rogue"  # same names, different CA
        make_certs(rogue, "Rogue CA", [DeviceSpec("pi", "pi")], days=2)
        render(
            "router-mtls-acl.json5",
            tmp / "router.json5",
            LISTEN=endpoint,
            CA=str(certs / "ca.pem"),
            CERT=str(certs / "router.pem"),
            KEY=str(certs / "router.key"),
            **_ids(scheme),
        )
        n = Net(scheme, endpoint, tmp)
        for who, cert_dir, name in [
            *((w, certs, w) for w in identities),
            ("rogue-pi", rogue, "pi"),
        ]:
            n.node_configs[who] = tmp / f"{who}.json5"
            render(
                f"peer-mtls-{_role(who)}.json5",
                n.node_configs[who],
                CONNECT=endpoint,
                CA=str(certs / "ca.pem"),
                CERT=str(cert_dir / f"{name}.pem"),
                KEY=str(cert_dir / f"{name}.key"),
            )
        # a rogue with no client certificate at all
        no_cert = render(
            "peer-mtls-phone.json5",
            None,
            CONNECT=endpoint,
            CA=str(certs / "ca.pem"),
            CERT="",
            KEY="",
        )
        no_cert = no_cert.replace('connect_certificate: "",', "").replace(
            'connect_private_key: "",', ""
        )
        (tmp / "rogue-none.json5").write_text(no_cert)
        n.node_configs["rogue-none"] = tmp / "rogue-none.json5"
    else:
        endpoint = f"tcp/127.0.0.1:{port}"
        passwords = {who: new_password() for who in identities}
        write_dictionary(tmp / "users.txt", passwords)
        render(
            "router-usrpwd-acl.json5",
            tmp / "router.json5",
            LISTEN=endpoint,
            DICTIONARY=str(tmp / "users.txt"),
            **_ids(scheme),
        )
        n = Net(scheme, endpoint, tmp)
        creds = {**{w: (w, p) for w, p in passwords.items()}, "rogue-pi": ("pi", "guessed")}
        for who, (user, password) in creds.items():
            n.node_configs[who] = tmp / f"{who}.json5"
            render(
                f"peer-usrpwd-{_role(who)}.json5",
                n.node_configs[who],
                CONNECT=endpoint,
                USER=user,
                PASSWORD=password,
            )
        plain = tmp / "rogue-none.json5"
        plain.write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [endpoint]},
                    "scouting": {"multicast": {"enabled": False}},
                }
            )
        )
        n.node_configs["rogue-none"] = plain
    proc = _router(tmp / "router.json5", endpoint)
    try:
        yield n
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Inbox:
    """A subscriber that decodes every sample as ``cls`` and keeps the accepted messages."""

    def __init__(self, session: Any, key: str, cls: type[wire.Message]) -> None:
        self.accepted: list[tuple[str, wire.Message]] = []
        self.cls = cls
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        with contextlib.suppress(WireFormatError):
            self.accepted.append(
                (str(sample.key_expr), wire.decode(sample.payload.to_bytes(), self.cls))
            )

    def keys(self) -> list[str]:
        return [k for k, _ in self.accepted]


def _markers(cam: str, seq: int) -> bytes:
    det = wire.MarkerDetection("left", np.array([640.0, 360.0]), 50.0)
    return wire.encode(wire.Markers(BOX, cam, time.time_ns(), seq, 1280, 720, (det,)))


def _pose(seq: int) -> bytes:
    return wire.encode(
        wire.Pose(
            BOX,
            "left",
            time.time_ns(),
            seq,
            np.array([1.0, 2.0, 3.0]),
            np.zeros(3),
            np.eye(3),
            np.array([0.0, 0.0, 1.0]),
            "tracking",
        )
    )


def _sim(seq: int) -> bytes:
    return wire.encode(
        wire.SimState(BOX, time.time_ns(), seq, 0.1 * seq, "dissection", {}, 0.0, 0, 0)
    )


@contextlib.contextmanager
def _sessions(n: Net, *who: str) -> Iterator[list[Any]]:
    opened: list[Any] = []
    try:
        for w in who:
            opened.append(n.join(w))
        yield opened
    finally:
        for s in reversed(opened):
            s.close()


def test_authorised_identities_deliver_their_own_topics(net: Net) -> None:
    """A phone's own markers reach the Pi and the laptop; the Pi's poses and laptop's sim state arrive."""
    with _sessions(net, "phone-cam0", "pi", "laptop", "laptop") as (phone, pi, laptop, laptop2):
        pi_markers = Inbox(pi, wire.key_markers(BOX), wire.Markers)
        lap_markers = Inbox(laptop, wire.key_markers(BOX), wire.Markers)
        lap_poses = Inbox(laptop, wire.key_pose(BOX), wire.Pose)
        lap_sim = Inbox(laptop2, wire.key_sim_state(BOX), wire.SimState)
        time.sleep(SETTLE_S)
        for i in range(5):
            phone.put(wire.key_markers(BOX, "cam0"), _markers("cam0", i))
            pi.put(wire.key_pose(BOX, "left"), _pose(i))
            laptop.put(wire.key_sim_state(BOX), _sim(i))
        _wait(
            lambda: min(len(x.accepted) for x in (pi_markers, lap_markers, lap_poses, lap_sim)) >= 5
        )
        assert len(pi_markers.accepted) == 5
        assert len(lap_markers.accepted) == 5
        assert len(lap_poses.accepted) == 5
        assert len(lap_sim.accepted) == 5


def test_phone_cannot_publish_another_cameras_markers_or_tracks(net: Net) -> None:
    """phone-cam0 putting cam1 markers, a pose or a sim state is dropped by the router."""
    with _sessions(net, "phone-cam0", "pi", "laptop") as (phone, pi, laptop):
        pi_markers = Inbox(pi, wire.key_markers(BOX), wire.Markers)
        lap_poses = Inbox(laptop, wire.key_pose(BOX), wire.Pose)
        lap_sim = Inbox(laptop, wire.key_sim_state(BOX), wire.SimState)
        lap_markers = Inbox(laptop, wire.key_markers(BOX), wire.Markers)
        time.sleep(SETTLE_S)
        for i in range(5):
            for cam in ("cam1", "cam2"):
                phone.put(wire.key_markers(BOX, cam), _markers(cam, i))
            phone.put(wire.key_pose(BOX, "left"), _pose(i))
            phone.put(wire.key_sim_state(BOX), _sim(i))
        phone.put(wire.key_markers(BOX, "cam0"), _markers("cam0", 99))  # control: allowed
        _wait(lambda: len(pi_markers.accepted) >= 1 and len(lap_markers.accepted) >= 1)
        assert pi_markers.keys() == [wire.key_markers(BOX, "cam0")]
        assert lap_markers.keys() == [wire.key_markers(BOX, "cam0")]
        assert lap_poses.accepted == []
        assert lap_sim.accepted == []


def test_only_pi_publishes_track_and_only_laptop_publishes_sim(net: Net) -> None:
    """The Pi's sim/markers puts and the laptop's track puts are dropped (their allowed ones pass)."""
    with _sessions(net, "pi", "laptop", "laptop") as (pi, laptop, laptop2):
        lap_sim = Inbox(laptop2, wire.key_sim_state(BOX), wire.SimState)
        lap_poses = Inbox(laptop2, wire.key_pose(BOX), wire.Pose)
        lap_markers = Inbox(laptop2, wire.key_markers(BOX), wire.Markers)
        time.sleep(SETTLE_S)
        for i in range(5):
            pi.put(wire.key_sim_state(BOX), _sim(i))
            pi.put(wire.key_markers(BOX, "cam0"), _markers("cam0", i))
            laptop.put(wire.key_pose(BOX, "left"), _pose(i))
        pi.put(wire.key_pose(BOX, "right"), _pose(99))  # control: allowed, sent last
        laptop.put(wire.key_sim_state(BOX), _sim(99))  # control: allowed, sent last
        _wait(lambda: len(lap_poses.accepted) >= 1 and len(lap_sim.accepted) >= 1)
        assert [m.seq for _, m in lap_sim.accepted] == [99]
        assert [m.seq for _, m in lap_poses.accepted] == [99]
        assert lap_markers.accepted == []


def test_phone_identity_cannot_read_poses(net: Net) -> None:
    """A phone subscribing to track/** or sim/** receives nothing while the laptop does."""
    with _sessions(net, "phone-cam1", "pi", "laptop") as (phone, pi, laptop):
        phone_poses = Inbox(phone, wire.key_pose(BOX), wire.Pose)
        phone_markers = Inbox(phone, wire.key_markers(BOX), wire.Markers)
        lap_poses = Inbox(laptop, wire.key_pose(BOX), wire.Pose)
        time.sleep(SETTLE_S)
        for i in range(5):
            pi.put(wire.key_pose(BOX, "left"), _pose(i))
        _wait(lambda: len(lap_poses.accepted) >= 5)
        assert len(lap_poses.accepted) == 5
        assert phone_poses.accepted == []
        assert phone_markers.accepted == []


@pytest.mark.parametrize("rogue", ["rogue-none", "rogue-pi"])
def test_rogue_fails_at_start_up_with_a_reason(net: Net, rogue: str) -> None:
    """No credentials or wrong ones (other CA / wrong password): opening fails and says why."""
    for mode in ("client", "peer"):
        with pytest.raises(ConfigError, match="router|credentials"):
            net.join(rogue, mode=mode).close()


@pytest.mark.parametrize("rogue", ["rogue-none", "rogue-pi"])
def test_rogue_peer_can_neither_inject_nor_read(net: Net, rogue: str) -> None:
    """A rogue peer that opens anyway (no router check) reaches no one and hears nothing."""
    with _sessions(net, "pi", "laptop") as (pi, laptop):
        rogue_session = net.join(rogue, mode="peer", require_router=False)
        try:
            assert list(rogue_session.info.routers_zid()) == []
            lap_poses = Inbox(laptop, wire.key_pose(BOX), wire.Pose)
            lap_markers = Inbox(laptop, wire.key_markers(BOX), wire.Markers)
            rogue_poses = Inbox(rogue_session, wire.key_all(BOX), wire.Pose)
            time.sleep(SETTLE_S)
            for i in range(5):
                rogue_session.put(wire.key_pose(BOX, "left"), _pose(100 + i))
                rogue_session.put(wire.key_markers(BOX, "cam0"), _markers("cam0", 100 + i))
                pi.put(wire.key_pose(BOX, "right"), _pose(i))
            _wait(lambda: len(lap_poses.accepted) >= 5)
            assert [m.seq for _, m in lap_poses.accepted] == [0, 1, 2, 3, 4]  # only the Pi's
            assert lap_markers.accepted == []
            # the rogue hears only its own local puts, never the Pi's
            assert all(m.seq >= 100 for _, m in rogue_poses.accepted)
        finally:
            rogue_session.close()
