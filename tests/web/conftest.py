"""A running web gateway (in a thread, its own asyncio loop) on a free port, for the web tests."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from portcas.session import ZenohSettings, free_port


@dataclass
class Gateway:
    url: str
    gw: object
    endpoint: str


def start_gateway(
    endpoint: str,
    state_dir: Path,
    password: str = "",
    box: Path | None = None,
    cert: Path | None = None,
    key: Path | None = None,
) -> tuple[Gateway, threading.Event, threading.Thread]:
    from services.web.node import WebGateway, WebSettings

    settings = WebSettings(
        host="127.0.0.1",
        port=free_port(),
        public_host="127.0.0.1",
        box_path=box or Path(__file__).parents[2] / "portcas" / "data" / "default_box.toml",
        state_dir=state_dir,
        password=password,
        cert=cert,
        key=key,
        print_qr=False,
        zenoh=ZenohSettings(connect=(endpoint,)),
    )
    gw = WebGateway(settings)
    ready = threading.Event()
    done = threading.Event()
    holder: dict[str, object] = {}

    def main() -> None:
        async def go() -> None:
            stop = asyncio.Event()
            holder["stop"] = stop
            holder["loop"] = asyncio.get_running_loop()
            await gw.run(stop, ready=lambda url: ready.set())

        try:
            asyncio.run(go())
        finally:
            done.set()

    t = threading.Thread(target=main, daemon=True)
    t.start()
    assert ready.wait(20), "web gateway did not start"
    stop_evt = threading.Event()

    def stopper() -> None:
        stop_evt.wait()
        loop = holder["loop"]
        loop.call_soon_threadsafe(holder["stop"].set)  # type: ignore[attr-defined]

    threading.Thread(target=stopper, daemon=True).start()
    return Gateway(gw.base_url, gw, endpoint), stop_evt, t


@pytest.fixture
def gateway(router: str, tmp_path: Path) -> Iterator[Gateway]:
    g, stop, t = start_gateway(router, tmp_path / "state")
    try:
        yield g
    finally:
        stop.set()
        t.join(10)
