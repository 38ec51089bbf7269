"""Zenoh session set-up and the Node life cycle on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from portcas import wire
from portcas.errors import ConfigError
from portcas.session import (
    Node,
    ZenohSettings,
    alive_tokens,
    build_config,
    fetch_box,
    free_port,
    query_stats,
    session_scope,
)
from tests.processes import run_text

pytestmark = pytest.mark.zenoh


def test_default_config_has_multicast_off_and_router_endpoint() -> None:
    conf = build_config(ZenohSettings())
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_peers_of_a_loopback_router_listen_on_loopback_only() -> None:
    """zenoh's own peer listener is every interface; beside a router on this host, a peer
    listens on loopback only. Given listeners, a config file or a remote router are kept."""

    def listen(s: ZenohSettings) -> list[str] | None:
        text = build_config(s).get_json("listen/endpoints")
        out = json.loads(text)
        return out if isinstance(out, list) else None

    for ep in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447", "tcp/127.0.0.2:1#x"):
        assert listen(ZenohSettings(connect=(ep,))) == ["tcp/127.0.0.1:0"], ep
    assert listen(ZenohSettings(connect=("tcp/127.0.0.1:1", "tcp/10.77.0.2:7447"))) != [
        "tcp/127.0.0.1:0"
    ]
    given = ZenohSettings(connect=("tcp/127.0.0.1:1",), listen=("tcp/127.0.0.1:7448",))
    assert listen(given) == ["tcp/127.0.0.1:7448"]
    assert listen(ZenohSettings(mode="client")) != ["tcp/127.0.0.1:0"]


def _listening_addresses() -> list[str]:
    """The local addresses of this process's listening TCP sockets (``/proc``)."""
    fds = Path("/proc/self/fd")
    inodes = set()
    for fd in fds.iterdir():
        try:
            target = fd.readlink().name
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                out.append(cols[1].rsplit(":", 1)[0])
    return out


def test_peer_nodes_beside_a_loopback_router_listen_nowhere_else(router: str) -> None:
    """Two nodes exchange data over their direct link, and every socket this process listens
    on (the router's and both peers') is bound to loopback, not to any interface."""
    s = ZenohSettings(connect=(router,))
    with Node("filter", "box1", s) as a, Node("triangulator", "box1", s) as b:
        sub = a.subscriber(wire.key_raw("box1"), fifo=16)
        pub = b.publisher(wire.key_raw("box1", "left"))
        time.sleep(0.3)
        b.put(pub, wire.Raw("box1", "left", 1, 1, np.ones(3), np.eye(3), 0.1, ("cam0", "cam1")))
        got = a.decode(sub.recv(), wire.Raw)
        assert got is not None and got.p_mm.tolist() == [1, 1, 1]
        addresses = _listening_addresses()
    assert len(addresses) >= 3, addresses  # the router and both peers
    # IPv4 127.0.0.1 is 0100007F in /proc; IPv6 ::1 is 0...01.
    assert all(a == "0100007F" or a == "0" * 31 + "1" for a in addresses), addresses


def test_bad_endpoint_and_bad_config_file_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="endpoint"):
        ZenohSettings(connect=("localhost",))
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="zenoh.json5"):
        build_config(ZenohSettings(config_file=bad))


def test_require_router_fails_clearly_when_nobody_answers() -> None:
    """A peer with no router opens silently in zenoh; require_router turns that into an error."""
    s = ZenohSettings(connect=(f"tcp/127.0.0.1:{free_port()}",), require_router=True)
    with pytest.raises(ConfigError, match="no zenoh router"), session_scope(s):
        pass


def test_nodes_count_rejects_and_answer_status(router: str) -> None:
    """Valid and malformed messages between two nodes; stats and liveliness show both nodes."""
    s = ZenohSettings(connect=(router,))
    with Node("filter", "box1", s) as a, Node("triangulator", "box1", s) as b:
        sub = a.subscriber(wire.key_raw("box1"), fifo=16)
        pub = b.publisher(wire.key_raw("box1", "left"))
        time.sleep(0.3)
        pub.put(b"\x00garbage")
        b.put(pub, wire.Raw("box1", "left", 1, 1, np.ones(3), np.eye(3), 0.1, ("cam0", "cam1")))
        got = [a.decode(sub.recv(), wire.Raw) for _ in range(2)]
        assert got[0] is None and got[1] is not None and got[1].p_mm.tolist() == [1, 1, 1]
        assert a.counters["rejected"] == 1 and a.counters["received"] == 2
        with session_scope(s) as probe:
            # Declarations reach a new session within a moment; on a loaded host, ask again.
            deadline = time.monotonic() + 10.0
            while True:
                time.sleep(0.3)
                services = sorted(t["service"] for t in alive_tokens(probe, "box1"))
                stats = {st.service: st for st in query_stats(probe, "box1")}
                if (len(stats) == 2 and len(services) == 2) or time.monotonic() > deadline:
                    break
        assert services == ["filter", "triangulator"]
        assert stats["filter"].counters["rejected"] == 1
        assert "msgpack" in stats["filter"].last_error
        assert stats["triangulator"].counters["published"] == 1


def test_fetch_box_reads_the_config_queryable(router: str) -> None:
    from portcas.box import dump_box, load_box

    box = load_box()
    s = ZenohSettings(connect=(router,))
    with Node("triangulator", "box1", s) as node:

        def serve(query: object) -> None:
            query.reply(
                wire.key_config_box("box1"), wire.encode(wire.BoxConfig("box1", dump_box(box)))
            )  # type: ignore[attr-defined]

        node.queryable(wire.key_config_box("box1"), serve)
        with session_scope(s) as probe:
            time.sleep(0.3)
            got = fetch_box(probe, "box1", timeout_s=3.0)
            with pytest.raises(ConfigError, match="start the triangulator"):
                fetch_box(probe, "nobox", timeout_s=0.5)
    assert got.camera_ids == box.camera_ids


def test_router_command_stops_cleanly_on_sigterm() -> None:
    """`portcas router` exits 0 within 2 s of SIGTERM."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "apps.cli", "router", "--listen", endpoint])
    try:
        time.sleep(1.0)
        assert p.poll() is None
        p.terminate()
        assert p.wait(timeout=2.0) == 0
    finally:
        if p.poll() is None:
            p.kill()


def test_every_command_has_help() -> None:
    """`portcas <cmd> --help` exits 0 for every registered command whose extra is installed."""
    from apps.cli import COMMANDS

    for name in COMMANDS:
        r = run_text([sys.executable, "-m", "apps.cli", name, "--help"], timeout=60)
        assert r.returncode == 0, f"portcas {name} --help: {r.stderr[-400:]}"
        assert "usage: portcas" in r.stdout
