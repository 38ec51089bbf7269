"""The web gateway's own identity on a secured router (user/password, deny-by-default ACL).

It may publish its box's markers (for the camera pages it serves) and read every box, and
nothing else: its markers reach the Pi; a put on ``track/**`` under its identity does not.
"""

from __future__ import annotations

import asyncio
import json
import ssl
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from portcas import wire
from portcas.session import ZenohSettings
from tests.security.seclab import BOX, lab, wait

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_web_identity_publishes_markers_and_nothing_else(tmp_path: Path) -> None:
    from services.web.node import WebGateway, WebSettings

    with lab("usrpwd", tmp_path) as net:
        pi = net.join("pi")
        got_markers: list[wire.Markers] = []
        got_raw: list[bytes] = []
        subs = [
            pi.declare_subscriber(
                wire.key_markers(BOX),
                lambda s: got_markers.append(wire.decode(s.payload.to_bytes(), wire.Markers)),
            ),
            pi.declare_subscriber(
                wire.key_raw(BOX), lambda s: got_raw.append(s.payload.to_bytes())
            ),
        ]
        from portcas.box import loads_box

        default = (Path(__file__).parents[2] / "portcas" / "data" / "default_box.toml").read_text()
        box = loads_box(default.replace('id = "box1"', f'id = "{BOX}"'), "lab box")
        from portcas.session import free_port

        settings = WebSettings(
            host="127.0.0.1",
            port=free_port(),
            public_host="127.0.0.1",
            state_dir=tmp_path / "web",
            print_qr=False,
            all_boxes=False,
            zenoh=ZenohSettings(
                connect=(), config_file=net.node_configs["web"], require_router=True
            ),
        )
        gw = WebGateway(settings, box=box)
        holder: dict[str, Any] = {}
        ready = threading.Event()

        def main() -> None:
            async def go() -> None:
                holder["stop"] = asyncio.Event()
                holder["loop"] = asyncio.get_running_loop()
                await gw.run(holder["stop"], ready=lambda _u: ready.set())

            asyncio.run(go())

        t = threading.Thread(target=main, daemon=True)
        t.start()
        try:
            assert ready.wait(20)
            time.sleep(0.5)

            async def page() -> None:
                import aiohttp

                ctx = ssl.create_default_context()
                ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
                url = f"{gw.base_url}/ws/camera/cam2?t={gw.token('cam2')}".replace("https", "wss")
                async with aiohttp.ClientSession() as s, s.ws_connect(url, ssl=ctx) as ws:
                    await ws.receive()
                    for k in range(3):
                        await ws.send_str(
                            json.dumps(
                                {
                                    "type": "markers", "seq": k, "t_ns": time.time_ns(),
                                    "width_px": 1280, "height_px": 720,
                                    "markers": [{"inst": "left", "uv_px": [10.0, 20.0], "area_px": 5.0}],
                                }
                            )
                        )  # fmt: skip
                        await asyncio.sleep(0.05)

            asyncio.run(page())
            wait(lambda: len(got_markers) >= 3)
            assert [m.cam for m in got_markers] == ["cam2"] * 3
            # its dashboard sees its own box through the ACL (its markers, its services)
            time.sleep(0.3)
            snap = gw.dash.snapshot()["boxes"].get(BOX, {})
            assert snap.get("cams", {}).get("cam2", {}).get("sees") == ["left"], snap
            assert "web" in {s["service"] for s in snap.get("services", [])}
            # the same identity may not put anything else
            web = net.join("web")
            raw = wire.Raw(
                BOX, "left", time.time_ns(), 1, np.zeros(3), np.eye(3), 0.1, ("cam0", "cam1")
            )
            web.put(wire.key_raw(BOX, "left"), wire.encode(raw))
            wait(lambda: bool(got_raw), 1.5)
            web.close()
            assert got_raw == []
        finally:
            holder["loop"].call_soon_threadsafe(holder["stop"].set)
            t.join(10)
            for s in subs:
                s.undeclare()
            pi.close()
