"""The fault relay on loopback: delay, order, cuts and stalls, as the multi-host tests use it."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from portcas.session import free_port


@pytest.fixture
def echo_port() -> Iterator[int]:
    """A TCP echo server on 127.0.0.1 (the relay's upstream)."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    stop = threading.Event()

    def serve(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def accept() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield int(srv.getsockname()[1])
    stop.set()
    t.join()
    srv.close()


class Relay:
    def __init__(self, upstream: int) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lab.faultrelay",
                "--listen",
                f"127.0.0.1:{self.port}",
                "--upstream",
                f"127.0.0.1:{upstream}",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        ready = json.loads(self.proc.stdout.readline())
        assert ready["ready"] is True

    def command(self, cmd: dict[str, object]) -> dict[str, object]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        reply: dict[str, object] = json.loads(self.proc.stdout.readline())
        return reply

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=5)


@pytest.fixture
def relay(echo_port: int) -> Iterator[Relay]:
    r = Relay(echo_port)
    yield r
    r.close()


def _round_trip_s(sock: socket.socket, payload: bytes) -> float:
    t0 = time.monotonic()
    sock.sendall(payload)
    got = b""
    while len(got) < len(payload):
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError("closed")
        got += chunk
    assert got == payload
    return time.monotonic() - t0


def test_relay_forwards_untouched_without_faults(relay: Relay) -> None:
    """Bytes come back unchanged and fast when no fault is set."""
    with socket.create_connection(("127.0.0.1", relay.port)) as s:
        assert _round_trip_s(s, b"hello" * 100) < 0.5
    stats = relay.command({"stats": True})
    assert stats["connections"] == 1
    assert stats["bytes_up"] == 500


def test_delay_applies_each_way_and_keeps_order(relay: Relay) -> None:
    """40 ms each way gives >= 80 ms round trips; jittered chunks still arrive in order."""
    assert relay.command({"delay_ms": 40, "jitter_ms": 30})["ok"] is True
    with socket.create_connection(("127.0.0.1", relay.port)) as s:
        rtts = [_round_trip_s(s, f"msg{i:04d}".encode()) for i in range(5)]
        s.sendall(b"".join(f"[{i:04d}]".encode() for i in range(200)))
        expected = b"".join(f"[{i:04d}]".encode() for i in range(200))
        got = b""
        while len(got) < len(expected):
            got += s.recv(65536)
    assert min(rtts) >= 0.080
    assert got == expected


def test_cut_flap_resets_connections_and_counts_them(relay: Relay) -> None:
    """flap_mode cut closes the live connection at the first down phase."""
    relay.command({"flap_period_s": 0.4, "flap_down_s": 0.2, "flap_mode": "cut"})
    with socket.create_connection(("127.0.0.1", relay.port)) as s:
        s.settimeout(2.0)
        with pytest.raises((ConnectionError, OSError)):
            for _ in range(40):
                _round_trip_s(s, b"x")
                time.sleep(0.05)
    stats = relay.command({"stats": True})
    assert stats["cut"] >= 1
    assert stats["down_events"] >= 1


def test_stall_flap_holds_data_without_losing_it(relay: Relay) -> None:
    """flap_mode stall delays bytes through a down phase and loses none."""
    relay.command({"flap_period_s": 0.5, "flap_down_s": 0.3, "flap_mode": "stall"})
    with socket.create_connection(("127.0.0.1", relay.port)) as s:
        rtts = []
        for i in range(15):
            rtts.append(_round_trip_s(s, f"{i}".encode()))
            time.sleep(0.05)
    stats = relay.command({"stats": True})
    assert stats["cut"] == 0
    assert stats["down_events"] >= 1
    assert max(rtts) >= 0.1


def test_bad_fault_commands_are_refused(relay: Relay) -> None:
    """Unknown keys and negative values get an error reply; the relay keeps running."""
    assert relay.command({"delay_ms": -1})["ok"] is False
    assert relay.command({"loss": 0.5})["ok"] is False
    assert relay.command({"flap_mode": "drop"})["ok"] is False
    assert relay.proc.poll() is None
