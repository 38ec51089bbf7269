"""The web gateway: an aiohttp HTTPS server and an ordinary zenoh node in one process.

Routes:

- ``/camera/<cam>?t=<token>``: the camera page (403 without camera ``cam``'s token).
- ``/ws/camera/<cam>?t=<token>``: the page's WebSocket; markers in (JSON), JPEG frames in
  (fallback, segmented here with the Python segmenter), clock pings answered.
- ``/``, ``/ws/dashboard``, ``/api/snapshot``: the dashboard (password if ``--password``).
- ``/qr`` and ``/qr/<cam>.png``: the QR codes (they carry the tokens: with ``--password`` only
  after logging in, without one only to this machine's own browser).

zenoh runs on its own threads; its callbacks only append to a deque that the asyncio loop drains,
so no zenoh call or decode blocks the network thread and the loop decodes only the newest sample
of each key per dashboard tick.
"""

from __future__ import annotations

import asyncio
import base64
import collections
import contextlib
import functools
import hashlib
import hmac
import json
import logging
import socket
import string
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from portcas import wire
from portcas.box import Box, load_box
from portcas.errors import ConfigError, WireFormatError
from portcas.session import Node, ZenohSettings, alive_tokens, fetch_box, query_stats
from services.web import core
from services.web.tls import default_state_dir, load_secret, self_signed, ssl_context

log = logging.getLogger("portcas.web")

STATIC = Path(__file__).with_name("static")


def html_page(title: str, body_class: str, body: str) -> str:
    """``body`` in the head every gateway page shares (``static/page.html``)."""
    page = string.Template((STATIC / "page.html").read_text(encoding="utf-8"))
    return page.substitute(title=title, body_class=body_class, body=body.rstrip("\n"))


@functools.cache
def static_page(name: str, title: str, body_class: str) -> str:
    """The page around ``static/<name>.body.html`` (read once)."""
    return html_page(title, body_class, (STATIC / f"{name}.body.html").read_text(encoding="utf-8"))


COOKIE = "portcas_dash"
# The dashboard decodes each camera's newest markers at most this often (4 Hz).
MARKERS_DECODE_PERIOD_NS = 250_000_000


@dataclass(frozen=True)
class WebSettings:
    host: str = "0.0.0.0"
    port: int = 8443
    public_host: str = ""
    box_path: Path | None = None
    box_id: str | None = None
    cert: Path | None = None
    key: Path | None = None
    state_dir: Path = field(default_factory=default_state_dir)
    password: str = ""
    # False: the dashboard watches only this box (what the per-box web identity may read)
    all_boxes: bool = True
    dashboard_hz: float = 10.0
    markers_rate_hz: float = 90.0
    frames_rate_hz: float = 35.0
    print_qr: bool = True
    json_out: bool = False
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    box_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ConfigError(f"--port {self.port}: expected 1-65535")
        if (self.cert is None) != (self.key is None):
            raise ConfigError("give both --cert and --key, or neither (a self-signed one is made)")
        if not 0.5 <= self.dashboard_hz <= 60:
            raise ConfigError(f"--dashboard-hz {self.dashboard_hz}: expected 0.5-60")


def guess_public_host() -> str:
    """This machine's address on the LAN (what phones scanning the QR code will reach)."""
    with contextlib.suppress(OSError):
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            ip = str(info[4][0])
            if not ip.startswith("127."):
                return ip
    return "127.0.0.1"


@dataclass
class _Page:
    ws: Any
    cam: str
    state: str = "connected"
    caps: dict[str, Any] = field(default_factory=dict)
    markers: core.RateLimiter = field(default_factory=lambda: core.RateLimiter(90.0, 30.0))
    other: core.RateLimiter = field(default_factory=lambda: core.RateLimiter(30.0, 20.0))
    frames: core.RateLimiter = field(default_factory=lambda: core.RateLimiter(35.0, 10.0))


def _detections(msg: wire.Markers) -> dict[str, Any]:
    return {
        "type": "detections",
        "seq": msg.seq,
        "markers": [{"inst": m.inst, "uv_px": [float(x) for x in m.uv_px]} for m in msg.detections],
    }


class WebGateway:
    """``run()`` serves until ``stop`` is set (or SIGTERM / Ctrl-C); ``ready`` gets the base URL."""

    def __init__(self, settings: WebSettings, box: Box | None = None) -> None:
        self.s = settings
        self.box = (
            box if box is not None else (load_box(settings.box_path) if settings.box_path else None)
        )
        self.box_id = settings.box_id or (self.box.id if self.box else load_box(None).id)
        self.secret = load_secret(settings.state_dir)
        self.dash = core.DashboardState()
        self.rejects = core.RejectCounter()
        self.pages: dict[str, _Page] = {}
        self.dash_clients: set[Any] = set()
        self.node: Node | None = None
        self.pubs: dict[str, Any] = {}
        # zenoh threads write, the loop reads: the newest sample per key and a count per key (a
        # dashboard needs no backlog), plus a queue for events and liveliness changes (few).
        self._latest: dict[str, tuple[int, bytes]] = {}
        self._counts: dict[str, int] = {}
        self._counted: dict[str, int] = {}
        self._decoded_ns: dict[str, int] = {}
        self._inq: collections.deque[tuple[str, int, bytes | None, int]] = collections.deque(
            maxlen=10000
        )
        self._segmenters: dict[str, Any] = {}
        self._seg_lock = threading.Lock()
        self.base_url = ""
        self.dash_sent = 0

    # ------------------------------------------------------------------ tokens and auth
    def token(self, cam: str) -> str:
        return core.camera_token(self.secret, self.box_id, cam)

    def camera_urls(self) -> dict[str, str]:
        assert self.box is not None
        return {
            c.id: core.camera_url(self.base_url, c.id, self.token(c.id)) for c in self.box.cameras
        }

    def _cookie_value(self) -> str:
        return hmac.new(self.secret, f"dash/{self.s.password}".encode(), hashlib.sha256).hexdigest()

    def _dash_ok(self, request: Any) -> bool:
        if not self.s.password:
            return True
        if hmac.compare_digest(request.cookies.get(COOKIE, ""), self._cookie_value()):
            return True
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Basic "):
            with contextlib.suppress(ValueError, UnicodeDecodeError):
                _user, _, pw = base64.b64decode(auth[6:]).decode().partition(":")
                return hmac.compare_digest(pw.encode(), self.s.password.encode())
        return False

    def _qr_ok(self, request: Any) -> bool:
        if self.s.password:
            return self._dash_ok(request)
        peer = request.remote or ""
        return peer.startswith("127.") or peer == "::1"

    # ------------------------------------------------------------------ HTTP handlers
    def _deny(self, reason: str) -> Any:
        from aiohttp import web

        self.rejects.add(core.PageError(reason, "request refused"))
        if self.node:
            self.node.count(f"rejected_{reason}")
        return web.Response(status=403, text=f"forbidden: {reason}\n")

    def _need_login(self) -> Any:
        from aiohttp import web

        return web.Response(
            status=401,
            text="this dashboard needs its password\n",
            headers={"WWW-Authenticate": 'Basic realm="PortCAS dashboard"'},
        )

    def _camera_refusal(self, request: Any) -> Any | None:
        """For a camera's page and WebSocket: 404 for a camera the box does not have, a denial
        for a missing or wrong token, ``None`` when the request may go on."""
        from aiohttp import web

        cam = request.match_info["cam"]
        if self.box is None or cam not in {c.id for c in self.box.cameras}:
            return web.Response(status=404, text=f"no camera {cam!r} in box {self.box_id}\n")
        if not core.check_token(self.secret, self.box_id, cam, request.query.get("t")):
            return self._deny("bad_token")
        return None

    async def h_camera_page(self, request: Any) -> Any:
        from aiohttp import web

        refusal = self._camera_refusal(request)
        if refusal is not None:
            return refusal
        page = static_page("camera", "PortCAS camera", "camera")
        return web.Response(text=page, content_type="text/html")

    async def h_dashboard(self, request: Any) -> Any:
        from aiohttp import web

        if not self._dash_ok(request):
            return self._need_login()
        page = static_page("dashboard", "PortCAS dashboard", "dash")
        resp = web.Response(text=page, content_type="text/html")
        if self.s.password:
            resp.set_cookie(
                COOKIE, self._cookie_value(), secure=True, httponly=True, samesite="Strict"
            )
        return resp

    async def h_snapshot(self, request: Any) -> Any:
        from aiohttp import web

        if not self._dash_ok(request):
            return self._need_login()
        return web.json_response(self.dash.snapshot())

    async def h_qr_png(self, request: Any) -> Any:
        from aiohttp import web

        cam = request.match_info["cam"]
        if not self._qr_ok(request):
            return self._need_login() if self.s.password else self._deny("qr_remote")
        urls = self.camera_urls()
        if cam not in urls:
            return web.Response(status=404, text=f"no camera {cam!r}\n")
        return web.Response(body=core.qr_png(urls[cam]), content_type="image/png")

    async def h_qr_index(self, request: Any) -> Any:
        from aiohttp import web

        if not self._qr_ok(request):
            return self._need_login() if self.s.password else self._deny("qr_remote")
        rows = "".join(
            f'<figure><img src="/qr/{cam}.png" alt="QR code for {cam}"><figcaption>{cam}<br>'
            f'<a href="{url}">{url}</a></figcaption></figure>'
            for cam, url in self.camera_urls().items()
        )
        html = html_page(
            "PortCAS cameras", "qr", f"<h1>Box {self.box_id}: scan one code per phone</h1>{rows}"
        )
        return web.Response(text=html, content_type="text/html")

    # ------------------------------------------------------------------ camera WebSocket
    async def h_camera_ws(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        refusal = self._camera_refusal(request)
        if refusal is not None:
            return refusal
        assert self.box is not None  # a known camera of a loaded box
        cam = request.match_info["cam"]
        ws = web.WebSocketResponse(
            max_msg_size=core.MAX_JPEG_BYTES + core.JPEG_HEADER.size, heartbeat=10.0
        )
        await ws.prepare(request)
        old = self.pages.get(cam)
        page = _Page(
            ws,
            cam,
            markers=core.RateLimiter(self.s.markers_rate_hz, 30.0),
            frames=core.RateLimiter(self.s.frames_rate_hz, 10.0),
        )
        self.pages[cam] = page
        if old is not None:
            # A phone that reconnects replaces its old link; one page per camera.
            await old.ws.close(code=4000, message=b"replaced by a newer page for this camera")
        from libs.segmentation.core import SegmenterConfig

        await ws.send_json(
            core.page_config(self.box, cam, core.segmenter_settings(SegmenterConfig()))
        )
        log.info("camera page %s connected from %s", cam, request.remote)
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self._on_page_text(page, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    await self._on_page_frame(page, msg.data)
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            if self.pages.get(cam) is page:
                del self.pages[cam]
            log.info("camera page %s disconnected", cam)
        return ws

    def _reject(self, err: core.PageError, cam: str) -> None:
        self.rejects.add(err)
        if self.node is not None:
            self.node.count(f"rejected_{err.reason}")
            self.node.reject(err, f"camera page {cam}")

    async def _on_page_text(self, page: _Page, text: str) -> None:
        now_ns = time.time_ns()
        try:
            d = core.parse_page_text(text)
            kind = d["type"]
            if kind == "markers":
                if not page.markers.allow(now_ns / 1e9):
                    raise core.PageError("rate", f"markers faster than {self.s.markers_rate_hz} Hz")
                msg = core.markers_from_page(
                    d,
                    self.box_id,
                    page.cam,
                    now_ns,
                    insts=self._insts(),
                    fit=self._fitter(page.cam),
                )
                self._publish(msg)
                if d.get("blobs"):
                    # the page drew the unfitted blobs; tell it where the fitted markers are
                    with contextlib.suppress(ConnectionError, RuntimeError):
                        await page.ws.send_json(_detections(msg))
                page.state = "segmenting in page"
                return
            if not page.other.allow(now_ns / 1e9):
                raise core.PageError("rate", "control messages faster than 30 Hz")
            if kind == "ping":
                await page.ws.send_json(core.pong(d, time.time_ns()))
            elif kind == "caps":
                caps = d.get("caps")
                if not isinstance(caps, dict) or len(caps) > 32:
                    raise core.PageError("malformed", "caps must be a small map")
                page.caps = {
                    str(k)[:32]: v
                    for k, v in caps.items()
                    if isinstance(v, bool | str | int | float)
                }
            else:
                raise core.PageError("malformed", f"unknown message type {kind!r:.40}")
        except core.PageError as err:
            self._reject(err, page.cam)

    async def _on_page_frame(self, page: _Page, data: bytes) -> None:
        now_ns = time.time_ns()
        try:
            if not page.frames.allow(now_ns / 1e9):
                raise core.PageError("rate", f"frames faster than {self.s.frames_rate_hz} Hz")
            t_ns, seq, jpeg = core.parse_jpeg_frame(data)
            if abs(t_ns - now_ns) > core.MAX_CLOCK_SKEW_S * 1e9:
                raise core.PageError("clock", "frame capture time far from the gateway's clock")
            loop = asyncio.get_running_loop()
            msg = await loop.run_in_executor(None, self._segment_jpeg, page.cam, t_ns, seq, jpeg)
            self._publish(msg)
            page.state = "sending frames"
            with contextlib.suppress(ConnectionError, RuntimeError):
                await page.ws.send_json(_detections(msg))
        except core.PageError as err:
            self._reject(err, page.cam)

    def _segment_jpeg(self, cam: str, t_ns: int, seq: int, jpeg: bytes) -> wire.Markers:
        import cv2
        import numpy as np

        from libs.segmentation.core import Segmenter

        assert self.box is not None
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.ndim != 3:
            raise core.PageError("malformed", "JPEG did not decode")
        h, w = img.shape[:2]
        if w * h > 4096 * 4096:
            raise core.PageError("too_big", f"{w}x{h} frame")
        with self._seg_lock:
            seg = self._segmenters.get(cam)
            if seg is None:
                camera = self.box.camera(cam)
                seg = self._segmenters[cam] = Segmenter.for_instruments(
                    self.box.instruments, camera_model=camera.model
                )
            dets = seg.process(img)
        return wire.Markers(
            self.box_id,
            cam,
            t_ns,
            seq,
            w,
            h,
            tuple(wire.MarkerDetection(d.inst, d.uv_px, d.area_px, d.roundness) for d in dets),
            time.time_ns(),
        )

    def _publish(self, msg: wire.Markers) -> None:
        if self.node is None:
            return
        self.node.put(self.pubs[msg.cam], msg)
        self.node.count(f"markers_{msg.cam}")

    # ------------------------------------------------------------------ dashboard
    async def h_dashboard_ws(self, request: Any) -> Any:
        from aiohttp import web

        if not self._dash_ok(request):
            return self._need_login()
        ws = web.WebSocketResponse(max_msg_size=4096, heartbeat=10.0)
        await ws.prepare(request)
        self.dash_clients.add(ws)
        try:
            await ws.send_str(json.dumps(self.dash.snapshot()))
            async for msg in ws:
                # Dashboards only listen; a ping lets them measure their clock offset.
                with contextlib.suppress(core.PageError):
                    d = core.parse_page_text(msg.data) if isinstance(msg.data, str) else {}
                    if d.get("type") == "ping":
                        await ws.send_json(core.pong(d, time.time_ns()))
        finally:
            self.dash_clients.discard(ws)
        return ws

    def _on_sample(self, sample: Any) -> None:
        # zenoh thread: keep it trivial (dict stores and deque appends are atomic under the GIL)
        key = str(sample.key_expr)
        if key.endswith("/sim/event"):
            self._inq.append((key, time.time_ns(), sample.payload.to_bytes(), 0))
            return
        self._latest[key] = (time.time_ns(), sample.payload.to_bytes())
        self._counts[key] = self._counts.get(key, 0) + 1

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        alive = 1 if sample.kind == zenoh.SampleKind.PUT else -1
        self._inq.append((str(sample.key_expr), time.time_ns(), None, alive))

    def _drain(self) -> None:
        for _ in range(len(self._inq)):
            key, t_ns, payload, alive = self._inq.popleft()
            if payload is None:
                with contextlib.suppress(WireFormatError):
                    p = wire.parse_key(key)
                    self.dash.on_alive(p["box"], p["service"], p["node_id"], alive > 0)
            else:
                self._decode_into(key, payload, t_ns)
        now_ns = time.time_ns()
        for key, n in list(self._counts.items()):
            new = n - self._counted.get(key, 0)
            if new:
                self._counted[key] = n
                self.dash.tick(key, now_ns, new)
        latest, self._latest = self._latest, {}
        for key, item in latest.items():
            if key.endswith("/markers"):
                # which markers a camera sees changes slowly: decoded a few times a second (the
                # newest waits for its turn), every sample still counted for the rates
                if now_ns - self._decoded_ns.get(key, 0) < MARKERS_DECODE_PERIOD_NS:
                    self._latest.setdefault(key, item)  # unless a newer one has arrived
                    continue
                self._decoded_ns[key] = now_ns
            self._decode_into(key, item[1], item[0])

    def _decode_into(self, key: str, payload: bytes, t_ns: int) -> None:
        try:
            kind = wire.parse_key(key)["kind"]
            if kind == "markers":
                self.dash.on_markers(wire.decode(payload, wire.Markers), t_ns)
            elif kind == "pose":
                self.dash.on_pose(wire.decode(payload, wire.Pose), t_ns)
            elif kind == "truth":
                self.dash.on_truth(wire.decode(payload, wire.Truth))
            elif kind == "sim/state":
                self.dash.on_sim_state(wire.decode(payload, wire.SimState), t_ns)
            elif kind == "sim/event":
                self.dash.on_sim_event(wire.decode(payload, wire.SimEvent))
        except WireFormatError as exc:
            if self.node is not None:
                self.node.reject(exc, key)

    async def _dashboard_loop(self, stop: asyncio.Event) -> None:
        period = 1.0 / self.s.dashboard_hz
        next_t = time.monotonic()
        while not stop.is_set():
            self._drain()
            if self.dash_clients:
                text = json.dumps(self.dash.snapshot())
                for ws in list(self.dash_clients):
                    try:
                        await ws.send_str(text)
                    except (ConnectionError, RuntimeError):
                        self.dash_clients.discard(ws)
                self.dash_sent += 1
            if self.node is not None:
                self.node.details.update(
                    core.stats_details(self._cams(), self._page_info(), self.rejects)
                )
                self.node.details["dashboards"] = str(len(self.dash_clients))
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), max(0.0, delay))

    def _scope(self) -> str:
        return "*" if self.s.all_boxes else self.box_id

    def _insts(self) -> tuple[str, ...]:
        return tuple(i.name for i in self.box.instruments) if self.box else ()

    def _fitter(self, cam: str) -> Any:
        from libs.segmentation.core import fit_partial_marker

        assert self.box is not None
        model = self.box.camera(cam).model
        return lambda outline, area: fit_partial_marker(outline, area, model)

    def _page_info(self) -> dict[str, dict[str, Any]]:
        return {cam: {"state": p.state, "caps": p.caps} for cam, p in self.pages.items()}

    def _cams(self) -> list[str]:
        return [c.id for c in self.box.cameras] if self.box else []

    async def _stats_loop(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        assert self.node is not None
        session = self.node.session
        while not stop.is_set():
            try:
                stats = await loop.run_in_executor(None, query_stats, session, self._scope(), 1.0)
                for st in stats:
                    self.dash.on_stats(st)
            except Exception as exc:  # a failed query must not stop the dashboard
                log.debug("stats query failed: %s", exc)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 2.0)

    # ------------------------------------------------------------------ run
    def _app(self) -> Any:
        from aiohttp import web

        app = web.Application(client_max_size=64 * 1024)
        app.router.add_get("/", self.h_dashboard)
        app.router.add_get("/api/snapshot", self.h_snapshot)
        app.router.add_get("/camera/{cam}", self.h_camera_page)
        app.router.add_get("/ws/camera/{cam}", self.h_camera_ws)
        app.router.add_get("/ws/dashboard", self.h_dashboard_ws)
        app.router.add_get("/qr", self.h_qr_index)
        app.router.add_get("/qr/{cam}.png", self.h_qr_png)
        app.router.add_static("/static/", STATIC, show_index=False)
        return app

    def _announce(self) -> None:
        urls = self.camera_urls()
        if self.s.json_out:
            print(
                json.dumps({"box": self.box_id, "dashboard": self.base_url + "/", "cameras": urls}),
                flush=True,
            )
            return
        print(f"PortCAS web gateway for box {self.box_id}: dashboard {self.base_url}/", flush=True)
        for cam, url in urls.items():
            print(f"\ncamera {cam}: {url}", flush=True)
            if self.s.print_qr:
                print(core.qr_text(url), flush=True)

    async def run(
        self, stop: asyncio.Event | None = None, ready: Callable[[str], None] | None = None
    ) -> None:
        from aiohttp import web

        stop = stop or asyncio.Event()
        public = self.s.public_host or guess_public_host()
        hosts = sorted({public, "localhost", "127.0.0.1"})
        if self.s.cert is not None and self.s.key is not None:
            cert, key = self.s.cert, self.s.key
        else:
            cert, key = self_signed(self.s.state_dir, hosts)
        ctx = ssl_context(cert, key)
        with Node("web", self.box_id, self.s.zenoh) as node:
            self.node = node
            loop = asyncio.get_running_loop()
            if self.box is None:
                self.box = await loop.run_in_executor(
                    None, fetch_box, node.session, self.box_id, self.s.box_timeout_s
                )
            for c in self.box.cameras:
                self.pubs[c.id] = node.publisher(wire.key_markers(self.box_id, c.id))
            b = self._scope()
            for key in (
                f"portcas/{b}/cam/*/markers",
                f"portcas/{b}/track/*/pose",
                f"portcas/{b}/truth/*",
                f"portcas/{b}/sim/state",
                f"portcas/{b}/sim/event",
            ):
                node.subscriber(key, self._on_sample)
            node._declared(
                node.session.liveliness().declare_subscriber(
                    f"portcas/{b}/alive/**", self._on_alive, history=True
                )
            )
            for tok in alive_tokens(node.session, b, 0.5):
                self.dash.on_alive(tok["box"], tok["service"], tok["node_id"], True)
            runner = web.AppRunner(self._app(), access_log=None)
            await runner.setup()
            site = web.TCPSite(runner, self.s.host, self.s.port, ssl_context=ctx)
            await site.start()
            self.base_url = f"https://{public}:{self.s.port}"
            node.details["url"] = self.base_url
            self._announce()
            if ready is not None:
                ready(self.base_url)
            tasks = [
                asyncio.create_task(self._dashboard_loop(stop)),
                asyncio.create_task(self._stats_loop(stop)),
            ]
            try:
                await stop.wait()
            finally:
                stop.set()
                for t in tasks:
                    t.cancel()
                for ws in [*list(self.dash_clients), *[p.ws for p in self.pages.values()]]:
                    with contextlib.suppress(Exception):
                        await ws.close()
                await runner.cleanup()
                self.node = None
