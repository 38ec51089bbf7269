"""A phone-style HTTP MJPEG stream on loopback: frames arrive, and a dropped stream reconnects."""

from __future__ import annotations

import http.server
import socketserver
import threading
import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from portcas.errors import SourceError
from services.segmenter.sources import LiveSource, open_source


class _MjpegHandler(http.server.BaseHTTPRequestHandler):
    server: _MjpegServer

    def do_GET(self) -> None:
        srv = self.server
        if time.monotonic() < srv.down_until:
            self.send_error(503, "camera app restarting")
            return
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        for i in range(srv.frames_per_connection):
            img = np.full((48, 64, 3), 30, np.uint8)
            cv2.circle(img, (10 + 2 * i, 24), 6, (0, 200, 0), -1)
            data = cv2.imencode(".jpg", img)[1].tobytes()
            head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}\r\n\r\n"
            try:
                self.wfile.write(head.encode() + data + b"\r\n")
                self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                return
            time.sleep(0.01)
        srv.connections += 1
        srv.down_until = time.monotonic() + srv.down_s  # the app "crashes" for a while

    def log_message(self, format: str, *args: object) -> None:
        return None


class _MjpegServer(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    frames_per_connection = 12
    down_s = 0.4
    down_until = 0.0
    connections = 0


@pytest.fixture
def mjpeg_url() -> Iterator[tuple[str, _MjpegServer]]:
    srv = _MjpegServer(("127.0.0.1", 0), _MjpegHandler)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}/video", srv
    finally:
        srv.shutdown()
        srv.server_close()


def test_mjpeg_stream_gives_bgr_frames_and_survives_drops(
    mjpeg_url: tuple[str, _MjpegServer],
) -> None:
    """Frames keep coming across two stream drops (with a refused reconnect in between)."""
    url, srv = mjpeg_url
    src = open_source(url)
    assert isinstance(src, LiveSource)
    times = []
    with src:
        for frame, t_ns in src:
            assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
            times.append(t_ns)
            if len(times) >= 30:
                break
    assert src.reconnects >= 2
    assert srv.connections >= 2
    assert times == sorted(times)
    assert (times[-1] - times[0]) / 1e9 > 2 * srv.down_s  # it waited out the refused periods


def test_unreachable_stream_is_a_source_error_naming_the_url() -> None:
    """Nothing listening on the URL: SourceError with the URL."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/video"
    with pytest.raises(SourceError, match=f"127.0.0.1:{port}"):
        open_source(url)
