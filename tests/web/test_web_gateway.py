"""The gateway over HTTPS and zenoh: tokens, QR codes, markers published, rejects counted."""

from __future__ import annotations

import asyncio
import json
import ssl
import time
from typing import Any

import pytest

from portcas import wire
from portcas.session import ZenohSettings, session_scope
from services.web import core

pytestmark = pytest.mark.zenoh


def _ssl() -> ssl.SSLContext:
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    return ctx


async def _get(url: str) -> tuple[int, bytes]:
    import aiohttp

    async with aiohttp.ClientSession() as s, s.get(url, ssl=_ssl()) as r:
        return r.status, await r.read()


def test_pages_need_their_token_and_qr_codes_are_pngs(gateway: Any) -> None:
    gw = gateway.gw
    tok = gw.token("cam0")
    assert asyncio.run(_get(f"{gateway.url}/camera/cam0"))[0] == 403
    assert asyncio.run(_get(f"{gateway.url}/camera/cam0?t={gw.token('cam1')}"))[0] == 403
    status, body = asyncio.run(_get(f"{gateway.url}/camera/cam0?t={tok}"))
    assert status == 200 and b"seg.js" in body
    assert asyncio.run(_get(f"{gateway.url}/camera/nope?t={tok}"))[0] == 404
    status, png = asyncio.run(_get(f"{gateway.url}/qr/cam1.png"))
    assert status == 200 and png[:4] == b"\x89PNG"
    status, html = asyncio.run(_get(f"{gateway.url}/qr"))
    assert status == 200 and gw.token("cam2").encode() in html
    assert gw.rejects.counts["bad_token"] == 2


def test_markers_over_the_websocket_reach_zenoh_and_bad_ones_are_counted(gateway: Any) -> None:
    import aiohttp

    gw = gateway.gw
    got: list[wire.Markers] = []
    with session_scope(ZenohSettings(connect=(gateway.endpoint,))) as session:
        sub = session.declare_subscriber(
            wire.key_markers("box1"),
            lambda s: got.append(wire.decode(s.payload.to_bytes(), wire.Markers)),
        )
        time.sleep(0.5)

        async def talk() -> dict[str, Any]:
            url = f"{gateway.url}/ws/camera/cam1?t={gw.token('cam1')}".replace("https", "wss")
            async with aiohttp.ClientSession() as s, s.ws_connect(url, ssl=_ssl()) as ws:
                config = json.loads((await ws.receive()).data)
                await ws.send_str(json.dumps({"type": "ping", "id": 1, "t_page_ms": 5.0}))
                pong = json.loads((await ws.receive()).data)
                assert pong["id"] == 1 and abs(pong["t_gw_ns"] - time.time_ns()) < 1e9
                good = {
                    "type": "markers",
                    "seq": 1,
                    "t_ns": time.time_ns(),
                    "width_px": 1280,
                    "height_px": 720,
                    "markers": [{"inst": "right", "uv_px": [100.5, 200.25], "area_px": 80.0}],
                }
                await ws.send_str(json.dumps(good))
                await ws.send_str(json.dumps({**good, "cam": "cam0"}))  # another camera's key
                await ws.send_str("{not json")
                await ws.send_str("x" * (core.MAX_TEXT_BYTES + 10))
                await asyncio.sleep(0.5)
                return config

        config = asyncio.run(talk())
        deadline = time.monotonic() + 3
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    assert config["cam"] == "cam1" and [c["inst"] for c in config["colours"]] == ["left", "right"]
    assert len(got) == 1 and got[0].cam == "cam1"
    assert got[0].detections[0].uv_px.tolist() == [100.5, 200.25]
    assert gw.rejects.counts["wrong_camera"] == 1
    assert gw.rejects.counts["malformed"] == 1
    assert gw.rejects.counts["too_big"] == 1

    # a WebSocket without the token gets no data at all
    async def no_token() -> int:
        try:
            async with (
                aiohttp.ClientSession() as s,
                s.ws_connect(f"{gateway.url}/ws/camera/cam1".replace("https", "wss"), ssl=_ssl()),
            ):
                return 101
        except aiohttp.WSServerHandshakeError as exc:
            return exc.status

    assert asyncio.run(no_token()) == 403
