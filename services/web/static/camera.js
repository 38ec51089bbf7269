// PortCAS camera page: the phone's rear camera -> in-page segmentation -> markers over a WebSocket.
// The capture time of each frame comes from requestVideoFrameCallback metadata, moved onto the
// gateway's clock by an offset this page measures itself (NTP-style pings over the WebSocket).
// Fallback (no usable in-page segmenter, or ?mode=jpeg): JPEG frames go to the gateway, which
// segments them with the Python segmenter.
(function () {
  "use strict";
  const $ = (id) => document.getElementById(id);
  const cam = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop());
  const params = new URLSearchParams(location.search);
  const token = params.get("t") || "";
  const forceJpeg = params.get("mode") === "jpeg";
  const nowMs = () => performance.timeOrigin + performance.now();

  const state = {
    cam, link: "connecting", config: null, seg: null, mode: "starting", caps: {}, missing: [],
    frames: 0, sent: 0, fps: 0, markersHz: 0, offsetMs: null, rttMs: null, last: [],
    procMs: 0, timeSource: "", errors: [], reconnects: 0, gl: null, glError: "", threshold: "",
    yuv: null, ylut: null, yuvError: "",
    // per-frame milliseconds (moving averages): acquire = drawImage / VideoFrame, read = pixel
    // read-back (getImageData / copyTo), seg = segmentation, send = JSON + WebSocket send,
    // preview = drawing the preview; frame = all of it. n = frames measured.
    prof: { acquire: 0, read: 0, seg: 0, send: 0, preview: 0, frame: 0, n: 0 },
  };
  window.portcasCamera = state;
  $("title").textContent = `PortCAS camera ${cam}`;

  // ---------------------------------------------------------------- link
  let ws = null, backoff = 500, pingId = 0;
  const pings = new Map();
  const offsets = []; // [rtt, offset] samples; the smallest round trip wins

  function setLink(s) {
    state.link = s;
    const el = $("link");
    el.textContent = s;
    el.className = "link " + (s === "connected" ? "on" : "off");
  }

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws/camera/${encodeURIComponent(cam)}?t=${encodeURIComponent(token)}`);
    ws.binaryType = "arraybuffer";
    setLink("connecting");
    ws.onopen = () => { setLink("connected"); backoff = 500; for (let i = 0; i < 5; i++) setTimeout(ping, 100 * i); };
    ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
    ws.onclose = (ev) => {
      setLink(ev.code === 4000 ? "replaced by another page" : `reconnecting (${ev.code || "closed"})`);
      ws = null;
      if (ev.code === 4000) return;
      state.reconnects++;
      setTimeout(connect, backoff);
      backoff = Math.min(5000, backoff * 2);
    };
    ws.onerror = () => {};
  }

  function send(obj) {
    if (ws && ws.readyState === 1) { ws.send(typeof obj === "string" || obj instanceof ArrayBuffer ? obj : JSON.stringify(obj)); return true; }
    return false;
  }

  function ping() {
    const id = ++pingId, t = nowMs();
    pings.set(id, t);
    send({ type: "ping", id, t_page_ms: t });
  }
  setInterval(ping, 2000);

  function onMessage(d) {
    if (d.type === "pong") {
      const t0 = pings.get(d.id);
      if (t0 === undefined) return;
      pings.delete(d.id);
      const t3 = nowMs(), rtt = t3 - t0;
      offsets.push([rtt, d.t_gw_ns / 1e6 - (t0 + t3) / 2]);
      if (offsets.length > 16) offsets.shift();
      const best = offsets.reduce((a, b) => (b[0] < a[0] ? b : a));
      state.rttMs = best[0]; state.offsetMs = best[1];
      $("clock").textContent = `clock: offset ${best[1].toFixed(1)} ms, round trip ${best[0].toFixed(1)} ms`;
    } else if (d.type === "config") {
      state.config = d;
      if (!state.seg && !forceJpeg) {
        // The threshold on the GPU (WebGL2) when it agrees with the exact integer HSV; else a
        // lookup table in JS. Components and centroids run in JS either way.
        try {
          if (params.get("gl") !== "0") {
            const gl = new PortcasSeg.GlThreshold(d.colours);
            if (!PortcasSeg.glSelfTest(gl, d.colours)) throw new Error("WebGL2 threshold failed its self-test");
            // a software WebGL (no GPU) is slower than the lookup table; ?gl=1 forces it
            if (gl.software && params.get("gl") !== "1") throw new Error(`software renderer ${gl.renderer()}`);
            state.gl = gl;
          }
        } catch (e) {
          state.glError = String(e);
        }
        try {
          // the lookup table waits for the camera: its own YUV samples are tried first
          state.seg = new PortcasSeg.Segmenter(d, false);
          state.threshold = state.gl ? "WebGL2" : "";
          state.mode = "segmenting in page";
        } catch (e) {
          state.mode = "sending JPEG frames (in-page segmenter failed: " + e + ")";
        }
      } else if (forceJpeg) {
        state.mode = "sending JPEG frames";
      }
      $("mode").textContent = state.mode + (state.threshold ? ` (threshold: ${state.threshold})` : "");
      if (!started) startCamera();
    } else if (d.type === "detections") {
      // what the gateway published (fitted shaft-cut markers, or its JPEG segmentation)
      state.last = d.markers;
    }
  }

  // ---------------------------------------------------------------- camera
  const video = $("video");
  let started = false, track = null;
  const canvas = document.createElement("canvas");
  let ctx = null;

  async function startCamera() {
    started = true;
    const cfg = state.config;
    const missing = [];
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      note(["this browser has no camera API here (needs HTTPS and a current browser)"]);
      return;
    }
    let stream;
    try {
      stream = await navigator.mediaDevices.getUserMedia({
        audio: false,
        video: { facingMode: { ideal: "environment" }, width: { ideal: cfg.width_px },
          height: { ideal: cfg.height_px }, frameRate: { ideal: cfg.fps } },
      });
    } catch (e) {
      started = false;
      note([`camera refused: ${e.name}: ${e.message}`]);
      $("start").hidden = false;
      $("start").onclick = () => { $("start").hidden = true; startCamera(); };
      return;
    }
    track = stream.getVideoTracks()[0];
    video.srcObject = stream;
    await video.play().catch(() => {});
    const caps = track.getCapabilities ? track.getCapabilities() : {};
    const st = track.getSettings ? track.getSettings() : {};
    state.caps = { torch: !!caps.torch, focus_lock: false, exposure_lock: false,
      white_balance_lock: false, frame_callback: "requestVideoFrameCallback" in HTMLVideoElement.prototype,
      wake_lock: "wakeLock" in navigator, width: st.width || 0, height: st.height || 0, fps: st.frameRate || 0 };
    if (caps.torch) {
      try { await track.applyConstraints({ advanced: [{ torch: true }] }); } catch (e) { state.caps.torch = false; }
    }
    if (!state.caps.torch) missing.push("no torch control: light the box another way");
    if (!state.caps.frame_callback) missing.push("no video frame callbacks: capture times are estimated (less accurate)");
    if ((st.width && st.width !== cfg.width_px) || (st.height && st.height !== cfg.height_px))
      missing.push(`camera gives ${st.width}x${st.height}, the box expects ${cfg.width_px}x${cfg.height_px}`);
    // Lock focus, exposure and white balance once the camera has settled.
    setTimeout(async () => {
      const locks = [["focusMode", "focus_lock", "focus"], ["exposureMode", "exposure_lock", "exposure"],
        ["whiteBalanceMode", "white_balance_lock", "white balance"]];
      const lost = [];
      for (const [key, flag, label] of locks) {
        const modes = caps[key] || [];
        if (modes.includes("manual")) {
          try { await track.applyConstraints({ advanced: [{ [key]: "manual" }] }); state.caps[flag] = true; }
          catch (e) { lost.push(label); }
        } else lost.push(label);
      }
      if (lost.length) note([...missing, `cannot lock ${lost.join(", ")} in this browser`]);
      send({ type: "caps", caps: state.caps });
    }, 1500);
    wakeLock();
    if (state.seg) await chooseThreshold(missing);
    note(missing);
    send({ type: "caps", caps: state.caps });
    $("mode").textContent = state.mode + (state.threshold ? ` (threshold: ${state.threshold})` : "");
    loop();
  }

  // The camera's own YUV samples through a table built from this browser's conversion (checked
  // on real frames); else the WebGL2 threshold (a real GPU); else RGBA from a canvas through a
  // lookup table. All three give the exact integer HSV threshold.
  async function chooseThreshold(missing) {
    const cfg = state.config;
    try {
      if (params.get("yuv") === "0") throw new Error("turned off (?yuv=0)");
      if (!PortcasSeg.YuvFrames.supported()) throw new Error("no WebCodecs VideoFrame");
      await new Promise((r) => (video.readyState >= 2 ? r() : video.addEventListener("loadeddata", r, { once: true })));
      const frames = new PortcasSeg.YuvFrames();
      await frames.read(video);
      const ylut = await PortcasSeg.buildYuvLut(cfg.colours, frames.colorSpace);
      const ok = await PortcasSeg.YuvFrames.selfTest(video, ylut, cfg.colours);
      if (!ok) throw new Error("the YUV table disagrees with this browser's RGB");
      state.yuv = frames; state.ylut = ylut; state.gl = null;
      state.threshold = `camera ${frames.format} table`;
      if (frames.rotation) missing.push(`the browser turns this camera's frames ${frames.rotation}° for display: markers are reported in the sensor's orientation`);
      return;
    } catch (e) {
      state.yuvError = String(e);
    }
    missing.push(`camera frames not readable as YUV (${state.yuvError}): slower RGBA path`);
    if (state.gl) return;
    state.seg.lut = PortcasSeg.buildLut(state.seg.colours);
    state.threshold = "lookup table";
    if (state.glError) missing.push(`no usable WebGL2 (${state.glError}): the threshold runs in JavaScript`);
  }

  async function wakeLock() {
    if (!("wakeLock" in navigator)) { state.missing.push("no screen wake lock: keep the screen on by hand"); return; }
    try { await navigator.wakeLock.request("screen"); } catch (e) { /* needs a visible page */ }
  }
  document.addEventListener("visibilitychange", () => { if (document.visibilityState === "visible") wakeLock(); });

  function note(lines) {
    state.missing = lines.slice();
    $("missing").innerHTML = lines.map((l) => `<li>${l.replace(/[<&]/g, "")}</li>`).join("");
    $("caps").textContent = "camera: " + Object.entries(state.caps).filter(([, v]) => v === true).map(([k]) => k.replace(/_/g, " ")).join(", ");
  }

  // ---------------------------------------------------------------- frames
  let seq = 0, fpsCount = 0, mCount = 0, fpsT = performance.now();
  let busy = false;

  function loop() {
    if ("requestVideoFrameCallback" in video) {
      // captureTime / receiveTime are absent or null where the source has none
      const cb = (now, meta) => {
        onFrame(meta.captureTime ?? meta.receiveTime ?? now,
          meta.captureTime != null ? "capture" : meta.receiveTime != null ? "receive" : "callback");
        video.requestVideoFrameCallback(cb);
      };
      video.requestVideoFrameCallback(cb);
    } else {
      const cb = (now) => { onFrame(now, "animation frame"); requestAnimationFrame(cb); };
      requestAnimationFrame(cb);
    }
  }

  const ema = (k, v) => { state.prof[k] += (v - state.prof[k]) * (state.prof.n < 10 ? 0.5 : 0.1); };

  async function onFrame(tPerfMs, source) {
    state.timeSource = source;
    let w = video.videoWidth, h = video.videoHeight;
    if (!w || !h || busy) return;
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w; canvas.height = h;
      ctx = canvas.getContext("2d", { willReadFrequently: true });
    }
    state.frames++; fpsCount++;
    const tGwMs = performance.timeOrigin + tPerfMs + (state.offsetMs || 0);
    const tNs = Math.round(tGwMs * 1e6);
    const mySeq = seq++;
    const seg = state.seg;
    if (seg && state.offsetMs !== null && (state.yuv || state.gl || seg.lut)) {
      busy = true;
      const t0 = performance.now();
      let t1 = t0, t2, res;
      try {
        if (state.yuv) {
          const planes = await state.yuv.read(video);
          t2 = performance.now();
          // the frame's own size: a rotated phone shows the video turned, the planes are not
          w = state.yuv.width; h = state.yuv.height;
          res = seg.processYuv(planes, state.ylut, w, h);
        } else if (state.gl) {
          const bits = state.gl.run(video, w, h);
          t2 = performance.now();
          res = seg.processBits(bits, w, h);
        } else {
          ctx.drawImage(video, 0, 0, w, h);
          t1 = performance.now();
          const data = ctx.getImageData(0, 0, w, h).data;
          t2 = performance.now();
          res = seg.process(data, w, h);
        }
      } finally {
        busy = false;
      }
      const t3 = performance.now();
      state.procMs = 0.9 * state.procMs + 0.1 * (t3 - t0);
      // Shown: clean discs, and the largest candidate of instruments the gateway will fit.
      const shown = res.markers.slice();
      for (const b of res.blobs) if (!shown.some((d) => d.inst === b.inst)) shown.push(b);
      if (!res.blobs.length) state.last = shown; // else the gateway's fitted answer replaces it
      const ok = send({ type: "markers", seq: mySeq, t_ns: tNs, width_px: w, height_px: h,
        markers: res.markers.map((d) => ({ inst: d.inst, uv_px: d.uv_px, area_px: d.area_px, roundness: d.roundness })),
        blobs: res.blobs, proc_ms: state.procMs });
      if (ok) { state.sent++; mCount++; }
      const t4 = performance.now();
      ema("acquire", t1 - t0); ema("read", t2 - t1); ema("seg", t3 - t2); ema("send", t4 - t3);
      const tp = drawPreview(w, h);
      ema("preview", tp); ema("frame", performance.now() - t0);
      state.prof.n++;
    } else {
      if (state.config && state.offsetMs !== null && (forceJpeg || !seg)) {
        ctx.drawImage(video, 0, 0, w, h);
        busy = true;
        canvas.toBlob((blob) => {
          busy = false;
          if (!blob) return;
          blob.arrayBuffer().then((jpeg) => {
            const buf = new ArrayBuffer(12 + jpeg.byteLength);
            const dv = new DataView(buf);
            dv.setBigUint64(0, BigInt(tNs), true);
            dv.setUint32(8, mySeq, true);
            new Uint8Array(buf, 12).set(new Uint8Array(jpeg));
            if (send(buf)) { state.sent++; mCount++; }
          });
        }, "image/jpeg", 0.92);
      }
      drawPreview(w, h);
    }
    const t = performance.now();
    if (t - fpsT >= 1000) {
      state.fps = (1000 * fpsCount) / (t - fpsT);
      state.markersHz = (1000 * mCount) / (t - fpsT);
      fpsCount = 0; mCount = 0; fpsT = t;
      $("fps").textContent = state.fps.toFixed(1);
      $("mhz").textContent = state.markersHz.toFixed(1);
      $("seen").textContent = state.last.length
        ? "sees " + state.last.map((d) => `${d.inst} (${d.uv_px[0].toFixed(1)}, ${d.uv_px[1].toFixed(1)})`).join(", ")
        : "no markers in view";
    }
  }

  // The video element is the preview; each detection is a small ring + cross element above it,
  // moved only when the detections change. (A full-size transparent canvas over the video cost
  // ~3 ms of compositing per frame without a GPU; two small elements cost next to nothing.)
  const marks = $("marks");
  const pool = [];
  let drawn = "";
  function drawPreview(w, h) {
    const key = state.last.map((d) => `${d.inst}${d.uv_px[0].toFixed(0)},${d.uv_px[1].toFixed(0)}`).join(";");
    if (key === drawn) return 0;
    drawn = key;
    const t0 = performance.now();
    const colours = state.config ? state.config.colours : [];
    state.last.forEach((d, i) => {
      let el = pool[i];
      if (!el) { el = pool[i] = document.createElement("div"); el.className = "mark"; marks.appendChild(el); }
      const c = colours.find((c) => c.inst === d.inst);
      el.style.color = c ? `rgb(${c.rgb.join(",")})` : "#ff0";
      el.style.left = `${(100 * d.uv_px[0]) / w}%`;
      el.style.top = `${(100 * d.uv_px[1]) / h}%`;
      el.hidden = false;
      el.title = d.inst;
    });
    for (let i = state.last.length; i < pool.length; i++) pool[i].hidden = true;
    return performance.now() - t0;
  }

  connect();
})();
