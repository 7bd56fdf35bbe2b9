// allphotons live view: reads /api/events (server-sent events `status`, `snapshot` and, where the
// daemon has scans, `scan`), draws on canvases, starts and aborts acquisitions. No libraries,
// no network beyond the daemon. Drawing is coalesced into one animation frame, so 10-20
// updates per second cost one redraw each of the panels that changed.
"use strict";

const token = new URLSearchParams(location.search).get("token");
const withToken = (path) =>
  token ? path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : path;
const headers = (extra) => {
  const h = Object.assign({}, extra || {});
  if (token) h["Authorization"] = "Bearer " + token;
  return h;
};
const $ = (id) => document.getElementById(id);

const view = { status: null, snapshot: null, scan: null, dirty: new Set(), frame: 0 };
let snapshotsSeen = 0;
let lastRunsKey = "";

// A value with its 1-sigma interval, when the estimate has one.
function withSigma(v, sigma, digits) {
  const tail = Number.isFinite(sigma) ? " \u00b1 " + fmt(sigma, digits) : "";
  return fmt(v, digits) + tail + " /mm";
}

// The precision an `until` acquisition has reached against its target, e.g.
// "1.73 % of 2 % (mu-s-prime)", and what ended it once it has.
function precision(a) {
  const until = a && a.request && a.request.until;
  if (!until) return "-";
  const m = /^(mu-s-prime|mu-a):([0-9.eE+-]+)%$/.exec(until);
  if (!m) return until;
  const live = a.live || {};
  const [v, sd] = m[1] === "mu-a"
    ? [live.mu_a_per_mm, live.mu_a_sigma_per_mm]
    : [live.mu_s_prime_per_mm, live.mu_s_prime_sigma_per_mm];
  const now = Number.isFinite(sd) && v ? fmt((100 * sd) / Math.abs(v), 2) + " %" : "-";
  const end = a.stopped_by ? " (stopped by " + a.stopped_by.replace("_", " ") + ")" : "";
  return now + " of " + m[2] + " % (" + m[1] + ")" + end;
}

function fmt(v, digits) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "-";
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e6 || a < 1e-3)) return v.toExponential(digits === undefined ? 3 : digits);
  return v.toFixed(digits === undefined ? 3 : digits);
}
// Three significant digits, exponent form outside [0.01, 1e5).
function short(v) {
  if (!Number.isFinite(v)) return "-";
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e5 || a < 0.01)) return v.toExponential(2).replace("e+", "e");
  return String(Number(v.toPrecision(3)));
}
function fmtInt(v) {
  return Number.isFinite(v) ? Math.round(v).toLocaleString("en-US") : "-";
}

function markDirty(...panels) {
  panels.forEach((p) => view.dirty.add(p));
  if (!view.frame) view.frame = requestAnimationFrame(draw);
}

// ---- status ---------------------------------------------------------------------------------
function renderStatus(s) {
  const e = $("emission");
  const on = s.laser_emitting;
  const word = on === true ? "true" : on === false ? "false" : "unknown";
  e.dataset.emitting = word;
  e.className = "emission " + (on === true ? "on" : on === false ? "off" : "unknown");
  const lost = s.laser && s.laser.link === "lost";
  $("emission-text").textContent =
    on === true ? "LASER EMITTING" : on === false ? "LASER OFF" :
      lost ? "LASER LINK LOST (reconnecting)" : "LASER STATE UNKNOWN";
  const il = s.laser && s.laser.interlock ? s.laser.interlock : "unknown";
  $("interlock").textContent = il;
  $("interlock").dataset.interlock = il;
  $("reported-by").textContent = (s.laser && s.laser.reported_by) || "-";
  $("rig").textContent = s.rig || "-";
  $("service").textContent = s.service;
  const devs = $("devices");
  devs.textContent = "";
  (s.devices || []).forEach((d) => {
    const span = document.createElement("span");
    span.className = "dev";
    span.textContent = d.role + ": " + d.state;
    span.title = d.identity;
    devs.appendChild(span);
  });
  const a = s.acquisition;
  $("run-id").textContent = a && a.run_id ? a.run_id : "-";
  $("state").textContent = a ? a.state + (a.reason ? " (" + a.reason + ")" : "") : "-";
  $("state").dataset.state = a ? a.state : "none";
  $("elapsed").textContent = a ? fmt(a.elapsed_s, 2) + " s" : "-";
  $("photons").textContent = a ? fmtInt(a.photons) : "-";
  $("photons").dataset.photons = a ? String(a.photons) : "0";
  $("rate").textContent = a ? fmtInt(a.photons_per_s) : "-";
  $("frames").textContent = a ? fmtInt(a.frames) : "-";
  $("dropped").textContent = a ? fmtInt(a.dropped_frames) : "-";
  $("outside").textContent = a ? fmtInt(a.photons_outside_window) : "-";
  if (a && a.live) {
    $("mus").textContent = withSigma(a.live.mu_s_prime_per_mm, a.live.mu_s_prime_sigma_per_mm, 4);
    $("mua").textContent = withSigma(a.live.mu_a_per_mm, a.live.mu_a_sigma_per_mm, 5);
    $("misfit").textContent = fmt(a.live.misfit, 4);
  }
  $("precision").textContent = precision(a);
  $("start").disabled = s.acquiring || s.scanning || s.service !== "running";
  // Stop emission works on whatever emits: an acquisition, a scan, or a laser left on. It is
  // disabled only when the laser is known to be off and nothing runs.
  $("abort").disabled = !s.acquiring && !s.scanning && s.laser_emitting === false;
  const lat = s.totals && s.totals.recon_latency_s;
  $("latency").textContent = Number.isFinite(lat) ? fmt(lat * 1e3, 1) + " ms" : "-";
  // The run list changes when an acquisition starts or ends.
  const key = (a ? a.run_id + a.state : "") + s.acquiring;
  if (key !== lastRunsKey) {
    lastRunsKey = key;
    loadRuns();
  }
}

// ---- plots ----------------------------------------------------------------------------------
function ctx2d(id) {
  const c = $(id);
  // Draw at the size the canvas is shown at, so text stays sharp.
  const w = Math.round(c.clientWidth);
  if (w > 0 && c.width !== w) {
    const aspect = c.height / c.width;
    c.width = w;
    c.height = Math.round(w * aspect);
  }
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  return [c, g];
}

function niceRange(lo, hi) {
  if (!(hi > lo)) { hi = lo + 1; }
  return [lo, hi];
}

// Axes box with the ranges written at the ends; returns the mapping functions.
function axes(g, c, xr, yr, xlabel, ylabel, ylog, xlog) {
  const L = 58, R = 12, T = 10, B = 30;
  const w = c.width - L - R, h = c.height - T - B;
  g.strokeStyle = "#999";
  g.lineWidth = 1;
  g.strokeRect(L, T, w, h);
  g.fillStyle = "#333";
  g.font = "11px sans-serif";
  const lab = (v, log) => short(log ? Math.pow(10, v) : v);
  g.textAlign = "left";
  g.fillText(lab(xr[0], xlog), L, c.height - 16);
  g.textAlign = "right";
  g.fillText(lab(xr[1], xlog), L + w, c.height - 16);
  g.textAlign = "center";
  g.fillText(xlabel, L + w / 2, c.height - 4);
  g.textAlign = "right";
  g.fillText(lab(yr[1], ylog), L - 4, T + 10);
  g.fillText(lab(yr[0], ylog), L - 4, T + h);
  g.save();
  g.translate(12, T + h / 2);
  g.rotate(-Math.PI / 2);
  g.textAlign = "center";
  g.fillText(ylabel, 0, 0);
  g.restore();
  return {
    x: (v) => L + ((v - xr[0]) / (xr[1] - xr[0])) * w,
    y: (v) => T + h - ((v - yr[0]) / (yr[1] - yr[0])) * h,
    L, T, w, h,
  };
}

function line(g, m, xs, ys, colour, width) {
  g.strokeStyle = colour;
  g.lineWidth = width || 1.5;
  g.beginPath();
  let pen = false;
  for (let i = 0; i < xs.length && i < ys.length; i++) {
    const x = xs[i], y = ys[i];
    if (!Number.isFinite(x) || !Number.isFinite(y)) { pen = false; continue; }
    if (pen) g.lineTo(m.x(x), m.y(y)); else g.moveTo(m.x(x), m.y(y));
    pen = true;
  }
  g.stroke();
}

function legend(g, m, items) {
  g.font = "11px sans-serif";
  g.textAlign = "left";
  items.forEach(([name, colour], i) => {
    const y = m.T + 14 + i * 14;
    g.fillStyle = colour;
    g.fillRect(m.L + m.w - 210, y - 7, 14, 3);
    g.fillStyle = "#222";
    g.fillText(name, m.L + m.w - 192, y - 2);
  });
}

function drawCurve() {
  const [c, g] = ctx2d("curve");
  const s = view.snapshot;
  if (!s || !s.curve || !s.curve.length) { placeholder(g, c, "waiting for a TCSPC acquisition"); return; }
  const t = s.time_ps.map((v) => v / 1000);
  const log = (v) => (v > 0 ? Math.log10(v) : NaN);
  const data = s.curve.map(log), model = s.model_curve.map(log);
  const finite = data.concat(model).filter(Number.isFinite);
  const top = Math.max(...finite);
  const yr = niceRange(Math.max(Math.min(...finite), top - 5), top + 0.1);
  const m = axes(g, c, niceRange(t[0], t[t.length - 1]), yr, "time, ns", "photons per bin (log axis)", true, false);
  const clip = (v) => (Number.isFinite(v) && v >= yr[0] ? v : NaN);
  g.fillStyle = "#222";
  for (let i = 0; i < t.length; i++) {
    const v = clip(data[i]);
    if (Number.isFinite(v)) g.fillRect(m.x(t[i]) - 1.5, m.y(v) - 1.5, 3, 3);
  }
  line(g, m, t, model.map(clip), "#d02828", 2);
  legend(g, m, [["data", "#222"], ["model fit", "#d02828"]]);
}

function heat(id, rows, label) {
  const [c, g] = ctx2d(id);
  if (!rows || !rows.length) { placeholder(g, c, "waiting for " + label); return; }
  const ny = rows.length, nx = rows[0].length;
  let lo = Infinity, hi = -Infinity;
  rows.forEach((r) => r.forEach((v) => { if (Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); } }));
  const span = hi > lo ? hi - lo : 1;
  const img = g.createImageData(nx, ny);
  for (let y = 0; y < ny; y++) {
    for (let x = 0; x < nx; x++) {
      const v = rows[y][x];
      const q = Number.isFinite(v) ? (v - lo) / span : 0;
      const k = 4 * (y * nx + x);
      // A perceptually ordered dark-blue -> yellow ramp.
      img.data[k] = Math.round(255 * Math.min(1, 1.6 * q * q + 0.05));
      img.data[k + 1] = Math.round(255 * Math.min(1, q * 0.95 + 0.02));
      img.data[k + 2] = Math.round(255 * Math.max(0, 0.45 - 0.45 * q + 0.25 * q * (1 - q)));
      img.data[k + 3] = 255;
    }
  }
  if (!heat.scratch) heat.scratch = document.createElement("canvas");
  const sc = heat.scratch;
  sc.width = nx; sc.height = ny;
  sc.getContext("2d").putImageData(img, 0, 0);
  g.imageSmoothingEnabled = false;
  g.drawImage(sc, 0, 0, c.width, c.height);
}

function placeholder(g, c, text) {
  g.fillStyle = "#f6f6f6";
  g.fillRect(0, 0, c.width, c.height);
  g.fillStyle = "#888";
  g.font = "13px sans-serif";
  g.textAlign = "center";
  g.fillText(text, c.width / 2, c.height / 2);
}

function drawHistory() {
  const [c, g] = ctx2d("history");
  const s = view.snapshot;
  const h = s && s.history;
  if (!h || !h.photons.length) { placeholder(g, c, "waiting for live estimates"); return; }
  const x = h.photons.map((p) => Math.log10(Math.max(p, 1)));
  const xr = niceRange(Math.min(...x), Math.max(...x));
  // mu_s' on the left scale; mu_a scaled onto it (its own range written in the legend).
  const mus = h.mu_s_prime_per_mm, mua = h.mu_a_per_mm;
  const yr = niceRange(Math.min(...mus) * 0.95, Math.max(...mus) * 1.05);
  const m = axes(g, c, xr, yr, "photons (log axis)", "mu_s', 1/mm", false, true);
  line(g, m, x, mus, "#2860b8", 2);
  const alo = Math.min(...mua), ahi = Math.max(...mua);
  const aspan = ahi > alo ? ahi - alo : Math.abs(ahi) || 1;
  const mapped = mua.map((v) => yr[0] + ((v - alo) / aspan) * 0.9 * (yr[1] - yr[0]) + 0.05 * (yr[1] - yr[0]));
  line(g, m, x, mapped, "#1d8a3a", 1.5);
  legend(g, m, [["mu_s' " + fmt(mus[mus.length - 1], 4), "#2860b8"],
    ["mu_a " + fmt(mua[mua.length - 1], 5) + " (scaled: " + short(alo) + " .. " + short(ahi) + ")", "#1d8a3a"]]);
}

// The scan panel consumes the JSON shape documented in the README (scan events or
// GET /api/scans/current): {state, done, total, points: [{point, commanded_mm: [x, z],
// estimate_mm: [x, z] | null, uncertainty_mm: [sx, sz] | null, low_confidence}]}.
function drawScan() {
  const [c, g] = ctx2d("scan");
  const s = view.scan;
  if (!s || !s.points || !s.points.length) { placeholder(g, c, "no scan"); return; }
  const xs = [], zs = [];
  s.points.forEach((p) => {
    xs.push(p.commanded_mm[0]); zs.push(p.commanded_mm[1]);
    if (p.estimate_mm) { xs.push(p.estimate_mm[0]); zs.push(p.estimate_mm[1]); }
  });
  const pad = 0.08 * Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...zs) - Math.min(...zs), 1);
  const m = axes(g, c, [Math.min(...xs) - pad, Math.max(...xs) + pad], [Math.min(...zs) - pad, Math.max(...zs) + pad],
    "stage x, mm", "stage z, mm", false, false);
  s.points.forEach((p) => {
    const cx = m.x(p.commanded_mm[0]), cz = m.y(p.commanded_mm[1]);
    g.strokeStyle = "#666";
    g.lineWidth = 1;
    g.strokeRect(cx - 4, cz - 4, 8, 8);
    if (p.estimate_mm) {
      const ex = m.x(p.estimate_mm[0]), ez = m.y(p.estimate_mm[1]);
      g.strokeStyle = p.low_confidence ? "#c07000" : "#d02828";
      g.beginPath(); g.moveTo(cx, cz); g.lineTo(ex, ez); g.stroke();
      if (p.uncertainty_mm) {
        const rx = Math.abs(m.x(p.estimate_mm[0] + p.uncertainty_mm[0]) - ex);
        const rz = Math.abs(m.y(p.estimate_mm[1] + p.uncertainty_mm[1]) - ez);
        g.beginPath(); g.ellipse(ex, ez, Math.max(rx, 1), Math.max(rz, 1), 0, 0, 2 * Math.PI); g.stroke();
      }
      g.fillStyle = g.strokeStyle;
      g.fillRect(ex - 2, ez - 2, 4, 4);
    }
  });
  $("scan-text").textContent = (s.state || "") + " " + (s.done !== undefined ? s.done + " / " + s.total + " points" : "");
}

function draw() {
  view.frame = 0;
  const d = view.dirty;
  view.dirty = new Set();
  if (d.has("snapshot")) {
    drawCurve();
    heat("tavg", view.snapshot && view.snapshot.time_averaged, "the time-averaged frame");
    heat("target", view.snapshot && view.snapshot.target, "the reconstruction");
    drawHistory();
    const s = view.snapshot;
    if (s) {
      $("mus").textContent = withSigma(s.mu_s_prime_per_mm, s.mu_s_prime_sigma_per_mm, 4);
      $("mua").textContent = withSigma(s.mu_a_per_mm, s.mu_a_sigma_per_mm, 5);
      $("misfit").textContent = fmt(s.misfit, 4);
      $("low-confidence").textContent = (s.low_confidence || []).join("; ");
    }
  }
  if (d.has("scan")) drawScan();
  if (d.has("status") && view.status) renderStatus(view.status);
}

// ---- commands -------------------------------------------------------------------------------
function say(text, ok) {
  const m = $("message");
  m.textContent = text;
  m.style.color = ok ? "#1d6b2a" : "#a00";
}

async function call(method, path, body) {
  const init = { method, headers: headers(body ? { "Content-Type": "application/json" } : {}) };
  if (body) init.body = JSON.stringify(body);
  const r = await fetch(path, init);
  const text = await r.text();
  let json = null;
  try { json = text ? JSON.parse(text) : null; } catch (_) { json = null; }
  return { ok: r.ok, status: r.status, json, text };
}

$("start-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const body = {
    duration_s: Number($("duration").value),
    wavelength_nm: Number($("wavelength").value),
    power_percent: Number($("power").value),
  };
  say("starting...", true);
  const r = await call("POST", "/api/acquisitions", body);
  if (r.ok) say("started run " + r.json.run_id, true);
  else say((r.json && r.json.error) || "start refused: HTTP " + r.status, false);
});

$("abort").addEventListener("click", async () => {
  say("stopping emission...", true);
  const r = await call("POST", "/api/stop", {});
  if (r.ok) {
    const what = [];
    if (r.json.acquisition) what.push("aborted run " + r.json.acquisition.run_id);
    if (r.json.scan) what.push("cancelled scan " + r.json.scan.id);
    if (what.length === 0) what.push("nothing was running");
    const after = r.json.laser_emitting_after === false ? "off" : String(r.json.laser_emitting_after);
    const problems = (r.json.problems || []).join("; ");
    say(what.join(", ") + "; laser after: " + after + (problems ? "; " + problems : ""),
      r.json.laser_emitting_after === false && !problems);
  } else say((r.json && r.json.error) || "stop refused: HTTP " + r.status, false);
});

async function loadRuns() {
  let r;
  try { r = await call("GET", "/api/runs"); } catch (_) { return; }
  if (!r.ok || !r.json) return;
  const body = $("runs").querySelector("tbody");
  body.textContent = "";
  const runs = r.json.runs.slice().sort((a, b) => (a.run_id < b.run_id ? 1 : -1)).slice(0, 30);
  runs.forEach((m) => {
    const tr = document.createElement("tr");
    const photons = m.counters && Number.isFinite(m.counters.photons) ? fmtInt(m.counters.photons) : "-";
    [m.run_id, m.state, photons].forEach((v) => {
      const td = document.createElement("td");
      td.textContent = v;
      tr.appendChild(td);
    });
    const run = "/api/runs/" + encodeURIComponent(m.run_id);
    const links = document.createElement("td");
    const items = [["manifest", run]];
    // A report is made on first request once the run has ended (a full reconstruction).
    if (m.state !== "running") {
      items.push(["report", run + "/report/result.json"], ["fit", run + "/report/curve.png"],
        ["mu_s'", run + "/report/convergence.png"], ["target", run + "/report/comparison.png"],
        ["export", run + "/report/histogram.npy"]);
    }
    items.forEach(([name, href]) => {
      const a = document.createElement("a");
      a.href = withToken(href);
      a.textContent = name;
      a.style.marginRight = "6px";
      links.appendChild(a);
    });
    tr.appendChild(links);
    body.appendChild(tr);
  });
}

// ---- the event stream -----------------------------------------------------------------------
function connect() {
  const es = new EventSource(withToken("/api/events"));
  es.onopen = () => { $("link").textContent = "live"; $("link").className = "link up"; };
  es.onerror = () => { $("link").textContent = "reconnecting"; $("link").className = "link down"; };
  es.addEventListener("status", (e) => {
    view.status = JSON.parse(e.data);
    if (!scanAsked && view.status.scan !== undefined) loadScan();
    markDirty("status");
  });
  es.addEventListener("snapshot", (e) => {
    view.snapshot = JSON.parse(e.data);
    snapshotsSeen += 1;
    $("updates").dataset.count = String(snapshotsSeen);
    $("updates").textContent = String(snapshotsSeen);
    markDirty("snapshot");
  });
  es.addEventListener("scan", (e) => onScan(JSON.parse(e.data)));
}

// One scan update. The panel's shape (see drawScan) is taken as is; the service's scan object
// (README: `id`, `state`, `done`, `total`, `last_point` with wall-frame tag positions in metres)
// is accumulated point by point, each estimate drawn as the displacement of the tag from its
// first estimate, placed at the first commanded point, so the estimated grid lies over the
// commanded one without the stage -> wall calibration.
const scanAcc = { id: null, points: new Map(), origin: null };
function onScan(scan) {
  if (!scan.points && scan.last_point !== undefined) {
    if (scanAcc.id !== scan.id) { scanAcc.id = scan.id; scanAcc.points = new Map(); scanAcc.origin = null; }
    const p = scan.last_point;
    if (p && p.commanded_mm) {
      const t = p.tags && p.tags[0];
      let est = null, unc = null;
      if (t) {
        if (!scanAcc.origin) scanAcc.origin = { cmd: p.commanded_mm, pos: t.position_m };
        const o = scanAcc.origin;
        est = [o.cmd[0] + 1e3 * (t.position_m[0] - o.pos[0]), o.cmd[1] + 1e3 * (t.position_m[2] - o.pos[2])];
        unc = [1e3 * t.uncertainty_m[0], 1e3 * t.uncertainty_m[2]];
      }
      scanAcc.points.set(p.point, { point: p.point, commanded_mm: p.commanded_mm, estimate_mm: est,
        uncertainty_mm: unc, low_confidence: !!(t && t.low_confidence) });
    }
    scan = { state: scan.state, done: scan.done, total: scan.total, points: [...scanAcc.points.values()] };
  }
  view.scan = scan;
  markDirty("scan");
}

// Only a daemon that says it runs scans (a `scan` key in its status) is asked for the current
// one, so a daemon without scans is never sent a request that would 404 in the console.
let scanAsked = false;
async function loadScan() {
  scanAsked = true;
  try {
    const r = await call("GET", "/api/scans/current");
    if (r.ok && r.json) onScan(r.json);
  } catch (_) { /* the scan endpoint went away; the event stream still feeds the panel */ }
}

markDirty("snapshot", "scan");
connect();
