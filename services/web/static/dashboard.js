// PortCAS dashboard: every box on the network, live over one WebSocket (snapshots at ~10 Hz).
// Each box card: services alive, which camera sees which marker (rate, latency), the filtered
// tips (status, rate, latency) in a top-down and a side view, simulator phase, CVS progress
// (training mode only), errors and score. Cards are built once and updated in place.
(function () {
  "use strict";
  const $ = (id) => document.getElementById(id);
  const COLOURS = { left: "#28c83c", right: "#285adc" };
  const PALETTE = ["#e8a317", "#d13fd1", "#17c3e8", "#e84a17"];
  const colour = (inst, i) => COLOURS[inst] || PALETTE[i % PALETTE.length];
  const nowMs = () => performance.timeOrigin + performance.now();
  // ages_ms: age of the newest pose once an update is painted; render_ms: time to apply one
  // update to the page; lag_ms: gateway push -> update starts (network, parse, waiting a frame).
  const stats = { updates: 0, received: 0, ages_ms: [], render_ms: [], lag_ms: [], offsetMs: 0,
    rttMs: null, boxes: 0 };
  window.portcasDash = stats;
  const cards = new Map();
  const esc = (s) => String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));

  let ws = null, backoff = 500, pingId = 0, pending = null, scheduled = false;
  const pings = new Map();
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws/dashboard`);
    ws.onopen = () => { $("link").textContent = "live"; $("link").className = "link on"; backoff = 500; ping(); };
    ws.onclose = () => {
      $("link").textContent = "reconnecting"; $("link").className = "link off";
      setTimeout(connect, backoff); backoff = Math.min(5000, backoff * 2);
    };
    ws.onmessage = (ev) => {
      const d = JSON.parse(ev.data);
      stats.received++;
      if (d.type === "snapshot") {
        // Draw only the newest snapshot, once per display frame: a slow screen skips updates
        // instead of falling behind.
        pending = d;
        if (!scheduled) {
          scheduled = true;
          requestAnimationFrame(() => { scheduled = false; const s = pending; pending = null; if (s) render(s); });
        }
      }
      else if (d.type === "pong") {
        const t0 = pings.get(d.id); pings.delete(d.id);
        const t3 = nowMs(), rtt = t3 - t0;
        if (stats.rttMs === null || rtt < stats.rttMs) { stats.rttMs = rtt; stats.offsetMs = d.t_gw_ns / 1e6 - (t0 + t3) / 2; }
      }
    };
  }
  function ping() {
    if (!ws || ws.readyState !== 1) return;
    const id = ++pingId; pings.set(id, nowMs());
    ws.send(JSON.stringify({ type: "ping", id, t_page_ms: nowMs() }));
  }
  setInterval(ping, 3000);

  function card(name) {
    let c = cards.get(name);
    if (c) return c;
    const el = document.createElement("section");
    el.className = "box";
    el.dataset.box = name;
    el.innerHTML = `<h2><span>${esc(name)}</span><span class="score"></span></h2>
      <div class="svc"></div><div class="views">
      <canvas class="top" width="72" height="72" title="top-down (x right, y away)"></canvas>
      <canvas class="side" width="72" height="72" title="side (x right, z up)"></canvas>
      <div class="tips"></div></div><table><tbody class="cams"></tbody></table>
      <div class="sim"></div><div class="errs"></div>`;
    $("grid").appendChild(el);
    c = { el, parts: {} };
    for (const k of ["score", "svc", "tips", "cams", "sim", "errs"]) c.parts[k] = el.querySelector("." + k);
    c.top = el.querySelector(".top").getContext("2d");
    c.side = el.querySelector(".side").getContext("2d");
    c.last = {};
    c.cells = {};
    c.drawn = "";
    cards.set(name, c);
    return c;
  }

  function set(c, key, html) {
    if (c.last[key] !== html) { c.parts[key].innerHTML = html; c.last[key] = html; }
  }

  // Text and class of one element, touched only when they change (no layout work otherwise).
  function txt(el, text, cls) {
    if (el._t !== text) { el.textContent = text; el._t = text; }
    if (cls !== undefined && el._c !== cls) { el.className = cls; el._c = cls; }
  }

  // Rows of a part built once per set of names (instruments, cameras); then only their text
  // changes. make(name, i) returns [html of the row]; the row's elements with data-f are cells.
  function rows(c, key, names, make) {
    const sig = names.join("\u0000");
    if (c.last[key] !== sig) {
      c.parts[key].innerHTML = names.map(make).join("");
      c.last[key] = sig;
      c.cells[key] = Array.from(c.parts[key].children).map((row) => {
        const cells = {};
        for (const el of row.querySelectorAll("[data-f]")) cells[el.dataset.f] = el;
        return cells;
      });
    }
    return c.cells[key];
  }

  function view(ctx, tips, truth, ax, range) {
    const W = ctx.canvas.width, H = ctx.canvas.height;
    ctx.fillStyle = "#0b0e11"; ctx.fillRect(0, 0, W, H);
    ctx.strokeStyle = "#2d333b"; ctx.lineWidth = 1;
    ctx.strokeRect(0.5, 0.5, W - 1, H - 1);
    ctx.beginPath(); ctx.moveTo(W / 2, 0); ctx.lineTo(W / 2, H); ctx.stroke();
    const px = (p) => [(p[ax[0]] - range[0][0]) / (range[0][1] - range[0][0]) * W,
      H - (p[ax[1]] - range[1][0]) / (range[1][1] - range[1][0]) * H];
    let i = 0;
    for (const [inst, p] of Object.entries(truth || {})) {
      const [x, y] = px(p); ctx.strokeStyle = "#888"; ctx.beginPath(); ctx.arc(x, y, 5, 0, 7); ctx.stroke();
    }
    for (const [inst, p] of Object.entries(tips)) {
      const [x, y] = px(p.p_mm);
      ctx.fillStyle = p.stale || p.status === "lost" ? "#555" : colour(inst, i);
      ctx.beginPath(); ctx.arc(x, y, 4, 0, 7); ctx.fill(); i++;
    }
  }

  let lastSlow = 0;
  function render(snap) {
    const t0 = performance.now();
    stats.lagMs = nowMs() + stats.offsetMs - snap.t_gw_ns / 1e6; // gateway push -> drawing starts
    const names = Object.keys(snap.boxes);
    stats.boxes = names.length;
    $("summary").textContent = `${names.length} box${names.length === 1 ? "" : "es"}`;
    let newest = 0;
    // Rates, latencies and the simulation clock are read, not watched: 2 updates a second is
    // plenty and spares the browser re-laying-out and repainting every card 10 times a second.
    const slow = performance.now() - lastSlow >= 500;
    if (slow) lastSlow = performance.now();
    for (const name of names) {
      const b = snap.boxes[name], c = card(name);
      set(c, "svc", b.services.map((s) => {
        const err = s.last_error ? ` title="${esc(s.last_error)}"` : "";
        return `<span class="chip up${s.last_error ? " bad" : ""}"${err}>${esc(s.service)}</span>`;
      }).join(""));
      const sim = b.sim;
      set(c, "score", sim ? `score ${sim.score}` : "");
      const insts = Object.keys(b.poses);
      if (!insts.length) set(c, "tips", `<span class="dim">no poses</span>`);
      else {
        const tipRows = rows(c, "tips", insts, (inst, i) =>
          `<div><b style="color:${colour(inst, i)}">${esc(inst)}</b> <span data-f="st"></span> <span class="dim" data-f="rate"></span><br>
          <span data-f="p"></span> <span class="dim" data-f="sd"></span></div>`);
        insts.forEach((inst, i) => {
          const p = b.poses[inst], r = tipRows[i];
          txt(r.st, p.status, p.status === "tracking" ? "ok" : "bad");
          if (slow || !r.rate._t) txt(r.rate, `${p.hz} Hz · ${p.latency_ms} ms`);
          txt(r.p, `(${p.p_mm.map((x) => x.toFixed(1)).join(", ")}) mm`);
          txt(r.sd, `σ ${p.sd_mm}`);
        });
      }
      const camNames = Object.keys(b.cams);
      const camRows = rows(c, "cams", camNames, (cam) =>
        `<tr><td>${esc(cam)}</td><td data-f="sees"></td><td class="dim" data-f="hz"></td><td class="dim" data-f="lat"></td></tr>`);
      camNames.forEach((cam, i) => {
        const v = b.cams[cam], r = camRows[i];
        txt(r.sees, v.sees.length ? "sees " + v.sees.join(", ") : "sees nothing", v.stale ? "bad" : "");
        if (slow || !r.hz._t) { txt(r.hz, `${v.hz} Hz`); txt(r.lat, `${v.latency_ms} ms`); }
      });
      let simHtml = "";
      if (sim) {
        simHtml = `phase <b>${esc(sim.phase)}</b> · ${esc(sim.mode)} · t <span class="t"></span> s · errors ${sim.n_errors} (${sim.n_critical} critical)`;
        if (sim.criteria) {
          const crit = Object.entries(sim.criteria);
          simHtml += `<div class="cvs">CVS ${crit.filter(([, v]) => v).length}/${crit.length}: ` +
            crit.map(([k, v]) => `<span title="${esc(k)}" class="${v ? "ok" : "dim"}">${v ? "✔" : "○"}</span>`).join("") + "</div>";
        }
      }
      // the simulation time ticks every update: its own text node, the rest only on change
      if (c.last.sim !== simHtml) { set(c, "sim", simHtml); c.simT = c.parts.sim.querySelector(".t"); }
      if (sim && c.simT && (slow || !c.simT._t)) txt(c.simT, String(sim.sim_time_s));
      set(c, "errs", b.errors.slice(-3).map((e) => `<div class="bad">${esc(e.severity)}: ${esc(e.name)} ${esc(e.message)}</div>`).join(""));
      // redrawn only when a drawn tip moved by a pixel or changed state
      const drawKey = JSON.stringify([insts.map((k) => { const p = b.poses[k];
        return [p.p_mm.map((x) => Math.round(x / 2.5)), p.stale, p.status]; }), b.truth]);
      if (drawKey !== c.drawn) {
        c.drawn = drawKey;
        view(c.top, b.poses, b.truth, [0, 1], [[-100, 100], [-100, 100]]);
        view(c.side, b.poses, b.truth, [0, 2], [[-100, 100], [-20, 180]]);
      }
      for (const p of Object.values(b.poses)) if (!p.stale && p.t_ns / 1e6 > newest) newest = p.t_ns / 1e6;
    }
    for (const [name, c] of cards) if (!(name in snap.boxes)) { c.el.remove(); cards.delete(name); }
    stats.updates++;
    stats.renderMs = performance.now() - t0;
    stats.render_ms.push(stats.renderMs); stats.lag_ms.push(stats.lagMs);
    if (stats.render_ms.length > 5000) { stats.render_ms.shift(); stats.lag_ms.shift(); }
    if (newest) {
      // age of the newest pose when this update is on screen (after the browser paints)
      requestAnimationFrame(() => {
        stats.ages_ms.push(nowMs() + stats.offsetMs - newest);
        if (stats.ages_ms.length > 5000) stats.ages_ms.shift();
      });
    }
  }
  connect();
})();
