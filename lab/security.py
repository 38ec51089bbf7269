"""The loopback security lab (tests/security and ``portcas bench security``): a ``portcas router`` subprocess running a shipped router template
(mTLS or user/password, deny-by-default ACL), rendered with a free ``127.0.0.1`` port and temporary
credentials, and the shipped node templates for every identity (three phones, the Pi, the laptop,
the instructor) plus rogues (``rogue-pi``: another CA / a guessed password; ``rogue-none``: no
certificate / no credentials).
"""

from __future__ import annotations

import contextlib
import json
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy.security import new_password, render, write_dictionary
from lab.router import stop_process
from portcas import wire
from portcas.commands.certs import DeviceSpec, make_certs
from portcas.errors import ConfigError, WireFormatError
from portcas.session import ZenohSettings, free_port, open_session

BOX = "lab1"
CAMS = ("cam0", "cam1", "cam2")
PHONES = ("phone-cam0", "phone-cam1", "phone-cam2")
SETTLE_S = 0.5
RATE_S = 0.02  # between two markers of one phone: the router forwards at most 100/s
WAIT_S = 10.0


def paced(n: int) -> Iterator[int]:
    """0 .. n-1, ``RATE_S`` apart: rounds of puts that stay under the router's rate cap."""
    for i in range(n):
        yield i
        time.sleep(RATE_S)


def wait(cond: Any, timeout_s: float = WAIT_S) -> None:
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
    router: subprocess.Popen[bytes] | None = None

    def router_log(self) -> str:
        return (self.tmp / "router.log").read_text(errors="replace")

    def audit(self, who: str = "instructor") -> dict[str, Any] | None:
        """The router's audit trail as ``who`` sees it (None: not served to ``who``)."""
        from portcas.commands.status import collect_denials

        s = self.join(who)
        try:
            return collect_denials(s, 2.0)
        finally:
            s.close()

    def join(self, who: str, mode: str = "client", require_router: bool = True) -> Any:
        return open_session(
            ZenohSettings(
                mode=mode,
                connect=(),
                config_file=self.node_configs[who],
                require_router=require_router,
            )
        )


def start_router(config: Path, log_path: Path) -> subprocess.Popen[bytes]:
    """``portcas router`` on ``config``, its stderr (the audit log) in ``log_path``; returns once
    it listens."""
    with log_path.open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "apps.cli", "router", "--zenoh-config", str(config)],
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if "listening on" in log_path.read_text(errors="replace"):
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"router exited: {log_path.read_text(errors='replace')}")
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    raise RuntimeError("router did not start listening")


def ids(box: str = BOX) -> dict[str, str]:
    return {
        "PHONE0": PHONES[0],
        "PHONE1": PHONES[1],
        "PHONE2": PHONES[2],
        "PI": "pi",
        "LAPTOP": "laptop",
        "WEB": "web",
        "INSTRUCTOR": "instructor",
        "BOX": box,
        "CAM0": CAMS[0],
        "CAM1": CAMS[1],
        "CAM2": CAMS[2],
    }


def role(who: str) -> str:
    """Template role of an identity (a rogue uses the template of the identity it pretends to be)."""
    name = who.removeprefix("rogue-")
    if name.startswith("phone") or name == "none":
        return "phone"
    return "laptop" if name in ("instructor", "web") else name


@contextlib.contextmanager
def lab(scheme: str, tmp: Path, box: str = BOX) -> Iterator[Net]:
    """A running secured router for ``scheme`` ("mtls" or "usrpwd") and every identity's config,
    the ACL written for ``box`` (its cameras cam0-cam2, as the default box's)."""
    port = free_port()
    identities = [*PHONES, "pi", "laptop", "web", "instructor"]
    if scheme == "mtls":
        endpoint = f"tls/127.0.0.1:{port}"
        certs = tmp / "certs"
        devices = [DeviceSpec("router", "router")] + [DeviceSpec(n, role(n)) for n in identities]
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
            **ids(box),
        )
        n = Net(scheme, endpoint, tmp)
        for who, cert_dir, name in [
            *((w, certs, w) for w in identities),
            ("rogue-pi", rogue, "pi"),
        ]:
            n.node_configs[who] = tmp / f"{who}.json5"
            render(
                f"peer-mtls-{role(who)}.json5",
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
            **ids(box),
        )
        n = Net(scheme, endpoint, tmp)
        creds = {**{w: (w, p) for w, p in passwords.items()}, "rogue-pi": ("pi", "guessed")}
        for who, (user, password) in creds.items():
            n.node_configs[who] = tmp / f"{who}.json5"
            render(
                f"peer-usrpwd-{role(who)}.json5",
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
    proc = start_router(tmp / "router.json5", tmp / "router.log")
    n.router = proc
    try:
        yield n
    finally:
        stop_process(proc)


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

    def received_keys(self) -> list[str]:
        return [k for k, _ in self.accepted]


# What a test listens to, by name: the key (all of BOX's) and the message its samples decode as.
_TOPICS: dict[str, tuple[Callable[[str], str], type[wire.Message]]] = {
    "markers": (wire.key_markers, wire.Markers),
    "pose": (wire.key_pose, wire.Pose),
    "sim": (wire.key_sim_state, wire.SimState),
}


def listening(*subscriptions: tuple[Any, str]) -> list[Inbox]:
    """An ``Inbox`` per ``(session, topic)`` (``"markers"``, ``"pose"`` or ``"sim"`` of ``BOX``),
    returned after ``SETTLE_S`` so that every subscription has reached the router."""
    inboxes = [Inbox(s, _TOPICS[t][0](BOX), _TOPICS[t][1]) for s, t in subscriptions]
    time.sleep(SETTLE_S)
    return inboxes


def markers(cam: str, seq: int) -> bytes:
    det = wire.MarkerDetection("left", np.array([640.0, 360.0]), 50.0)
    return wire.encode(wire.Markers(BOX, cam, time.time_ns(), seq, 1280, 720, (det,)))


def pose(seq: int) -> bytes:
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


def sim(seq: int) -> bytes:
    return wire.encode(
        wire.SimState(BOX, time.time_ns(), seq, 0.1 * seq, "dissection", {}, 0.0, 0, 0)
    )


@contextlib.contextmanager
def sessions(n: Net, *who: str) -> Iterator[list[Any]]:
    opened: list[Any] = []
    try:
        for w in who:
            opened.append(n.join(w))
        yield opened
    finally:
        for s in reversed(opened):
            s.close()


def tls_without_certificate(net: Net) -> None:
    """A TLS client that trusts the CA but presents no certificate."""
    host, port = net.endpoint.split("/", 1)[1].rsplit(":", 1)
    ctx = ssl.create_default_context(cafile=str(net.tmp / "certs" / "ca.pem"))
    ctx.check_hostname = False
    with (
        contextlib.suppress(OSError),
        socket.create_connection((host, int(port)), 2) as raw,
        ctx.wrap_socket(raw, server_hostname=host) as tls,
    ):
        tls.settimeout(1.0)
        tls.recv(1)  # the server's verdict on our empty certificate arrives here


def plain_tcp(net: Net) -> None:
    """A zenoh client speaking plain TCP to the router's port."""
    port = net.endpoint.rsplit(":", 1)[1]
    plain = net.tmp / "plain.json5"
    plain.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    with contextlib.suppress(ConfigError):
        open_session(
            ZenohSettings(mode="client", connect=(), config_file=plain, require_router=True)
        ).close()
