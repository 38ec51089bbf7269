"""``portcas web``: phones as cameras with nothing to install, and a live dashboard in any browser.

Module map:

- ``core``: pure parts, no I/O: camera tokens, validation of what pages send (bounded sizes, rate
  limits, counted reject reasons), the camera page's configuration, QR codes, the dashboard's
  aggregate of every box (``DashboardState``).
- ``tls``: the HTTPS certificate: ``portcas certs`` output, or a self-signed one made on first run.
- ``node``: the gateway, one process: an aiohttp HTTPS server (pages, WebSockets, QR PNGs) and an
  ordinary zenoh ``Node`` (liveliness, stats) that publishes ``cam/<cam>/markers`` and feeds the
  dashboard.
- ``cli``: ``portcas web`` arguments.
- ``static/``: the camera page (``camera.body.html``, ``camera.js``, ``seg.js``: the in-page
  segmenter, the Python segmenter's algorithm) and the dashboard (``dashboard.body.html``,
  ``dashboard.js``); ``page.html`` is the head every page shares (``node.html_page``).
"""
