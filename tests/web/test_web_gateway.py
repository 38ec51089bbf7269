"""The gateway over HTTPS and zenoh: tokens, QR codes, markers published, rejects counted."""

from __future__ import annotations

import asyncio
import base64
import json
import ssl
import time
from typing import Any

import pytest

from lab.security import wait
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
        wait(lambda: got, timeout_s=3.0)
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


def test_jpeg_fallback_is_segmented_by_the_python_segmenter(gateway: Any) -> None:
    """A page without an in-page segmenter sends JPEG frames; the gateway's markers match the
    Python segmenter on the same decoded frame."""
    import aiohttp
    import cv2
    import numpy as np

    from libs.segmentation.core import Segmenter
    from libs.virtualscene.render import VirtualCamera
    from portcas.box import load_box

    box = load_box(None)
    cam = box.camera("cam0")
    frame = VirtualCamera(cam, box, seed=1).render(
        {"left": np.array([-15.0, 0.0, 20.0]), "right": np.array([15.0, 0.0, 20.0])}
    )
    ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    decoded = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
    ref = {
        d.inst: d.uv_px
        for d in Segmenter.for_instruments(box.instruments, camera_model=cam.model).process(decoded)
    }
    gw = gateway.gw
    got: list[wire.Markers] = []
    with session_scope(ZenohSettings(connect=(gateway.endpoint,))) as session:
        sub = session.declare_subscriber(
            wire.key_markers("box1", "cam0"),
            lambda s: got.append(wire.decode(s.payload.to_bytes(), wire.Markers)),
        )
        time.sleep(0.5)

        async def talk() -> dict[str, Any]:
            url = f"{gateway.url}/ws/camera/cam0?t={gw.token('cam0')}".replace("https", "wss")
            async with aiohttp.ClientSession() as s, s.ws_connect(url, ssl=_ssl()) as ws:
                await ws.receive()  # config
                t_ns = time.time_ns()
                await ws.send_bytes(core.JPEG_HEADER.pack(t_ns, 5) + jpeg.tobytes())
                reply: dict[str, Any] = json.loads((await ws.receive(timeout=10)).data)
                return reply

        reply = asyncio.run(talk())
        wait(lambda: got, timeout_s=3.0)
        sub.undeclare()
    assert reply["type"] == "detections" and reply["seq"] == 5
    assert len(got) == 1 and {d.inst for d in got[0].detections} == set(ref) == {"left", "right"}
    for d in got[0].detections:
        assert np.allclose(d.uv_px, ref[d.inst], atol=1e-9)


def test_dashboard_password(router: str, tmp_path: Any) -> None:
    import aiohttp

    from tests.web.conftest import start_gateway

    g, stop, t = start_gateway(router, tmp_path / "s", password="s3cret")
    try:

        async def go() -> tuple[int, int, int, int]:
            async with aiohttp.ClientSession() as s:
                async with s.get(f"{g.url}/", ssl=_ssl()) as r:
                    no_pw = r.status
                async with s.get(f"{g.url}/api/snapshot", ssl=_ssl()) as r:
                    no_pw_api = r.status
                bad = {"Authorization": "Basic " + base64.b64encode(b"instructor:wrong").decode()}
                async with s.get(f"{g.url}/", ssl=_ssl(), headers=bad) as r:
                    wrong = r.status
                good = {"Authorization": "Basic " + base64.b64encode(b"instructor:s3cret").decode()}
                async with s.get(f"{g.url}/api/snapshot", ssl=_ssl(), headers=good) as r:
                    right = r.status
                return no_pw, no_pw_api, wrong, right

        assert asyncio.run(go()) == (401, 401, 401, 200)
        # with a password, the QR codes (they carry the tokens) need it too
        assert asyncio.run(_get(f"{g.url}/qr/cam0.png"))[0] == 401
    finally:
        stop.set()
        t.join(10)


def test_gateway_serves_https_with_a_portcas_certs_certificate(router: str, tmp_path: Any) -> None:
    """``--cert/--key`` from ``portcas certs`` instead of the self-signed one."""
    from portcas.commands.certs import DeviceSpec, make_certs
    from tests.web.conftest import start_gateway

    make_certs(tmp_path / "certs", "PortCAS test CA", [DeviceSpec("web", "laptop")])
    g, stop, t = start_gateway(
        router,
        tmp_path / "s",
        cert=tmp_path / "certs" / "web.pem",
        key=tmp_path / "certs" / "web.key",
    )
    try:
        ctx = ssl.create_default_context(cafile=str(tmp_path / "certs" / "ca.pem"))

        async def go() -> int:
            import aiohttp

            async with aiohttp.ClientSession() as s, s.get(f"{g.url}/qr/cam0.png", ssl=ctx) as r:
                return r.status

        assert asyncio.run(go()) == 200  # verified against the portcas CA (SAN IP:127.0.0.1)
        assert not (tmp_path / "s" / "web-selfsigned.pem").exists()
    finally:
        stop.set()
        t.join(10)


def test_a_flood_of_markers_is_rate_limited_and_counted(gateway: Any) -> None:
    import aiohttp

    gw = gateway.gw

    async def flood() -> None:
        url = f"{gateway.url}/ws/camera/cam0?t={gw.token('cam0')}".replace("https", "wss")
        async with aiohttp.ClientSession() as s, s.ws_connect(url, ssl=_ssl()) as ws:
            await ws.receive()
            msg = {
                "type": "markers", "seq": 0, "t_ns": time.time_ns(), "width_px": 1280,
                "height_px": 720, "markers": [],
            }  # fmt: skip
            for k in range(300):  # far faster than 90 Hz
                await ws.send_str(json.dumps({**msg, "seq": k}))
            await asyncio.sleep(0.5)

    asyncio.run(flood())
    published = gw.node.counters.get("markers_cam0", 0)
    assert gw.rejects.counts["rate"] >= 200
    assert 25 <= published <= 100  # the burst of 30 plus what the rate allows in the meantime
