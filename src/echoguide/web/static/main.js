// echoguide live viewer: connects to /ws/volumes (binary, newest-first with acks) and /ws/state (JSON),
// ray-casts the newest volume with WebGL2 in mono, red-cyan anaglyph or side-by-side stereo, draws the
// instrument / target / port overlays with the same camera, three slices through the tip (WebGL2, or Canvas 2D
// without it), a legend of the overlay colours, a rate / latency readout and a notice when WebGL is software
// only. Settings are the server's (POST /api/settings) and apply live in every open viewer.
//
// URL parameters: ?size=WxH fixes the render size in pixels (tests, screenshots); otherwise the canvas
// fills the stage at the device pixel ratio (at most 2).
//
// Test hook: window.echoguide (see the bottom of this file).

import { Camera, stereoCameras, volumeGeometry } from "./camera.js";
import { VolumeRenderer, buildOverlays } from "./renderer.js";
import { LABEL_PX, SliceViews } from "./slices.js";
import { SliceViews2D } from "./slices2d.js";
import { ReconnectingSocket, decodeVolume } from "./net.js";
import { glRendererInfo } from "./gpuinfo.js";
import { buildLegend, updateLegend } from "./legend.js";

const $ = (sel) => document.querySelector(sel);
const params = new URLSearchParams(location.search);
const fixedSize = /^(\d{2,4})x(\d{2,4})$/.exec(params.get("size") || "");
const STATE_WAIT_MS = 30; // wait this long at most for the state of a new volume before drawing it

const app = {
  settings: null, geom: null, shownHeader: null, pending: null, states: new Map(), latestState: null,
  status: null, view: { azimuthDeg: 20, elevationDeg: 10, zoom: 1 }, needsRender: true,
  frames: 0, received: 0, lastFrameIndex: null, renderCount: 0, lastCameras: null, errors: [],
  clockOffsetS: 0, bestRtt: Infinity, latencies: [], renderTimes: [], frameTimes: [], webgl2: false,
  gpu: null, depthMaxMm: null,
};

// ---------------------------------------------------------------- WebGL2 setup
const canvas = $("#volume");
const stage = $("#stage");
let gl = null, renderer = null, slices = null;

function showMessage(title, html) {
  const m = $("#message");
  m.innerHTML = `<h2>${title}</h2>${html}`;
  m.hidden = false;
}

function initGL() {
  gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true, premultipliedAlpha: false,
                                     alpha: false, depth: false, stencil: false });
  if (!gl) {
    app.webgl2 = false;
    showMessage("WebGL2 is not available",
      "<p>This viewer ray-casts the ultrasound volume on the GPU with WebGL2, which this browser does not " +
      "provide (or hardware acceleration is switched off). Use a current Chrome, Edge, Firefox or Safari " +
      "(15+) and enable hardware acceleration.</p><p>The slices through the tip below, the connection, " +
      "tracking status and metrics still work.</p>");
    return false;
  }
  try {
    renderer = new VolumeRenderer(gl);
  } catch (err) {
    app.errors.push(String(err));
    showMessage("The viewer could not start", `<pre>${String(err)}</pre>`);
    return false;
  }
  app.webgl2 = true;
  app.gpu = glRendererInfo(gl);
  showGpuNotice(app.gpu);
  if (app.settings) renderer.setTransfer(app.settings.transfer_lut);
  return true;
}

/** The slices through the tip: WebGL2, or the same picture with Canvas 2D where WebGL2 is unavailable. */
function initSlices() {
  const c = $("#slices");
  try {
    slices = new SliceViews(c);
  } catch (err) {
    try { slices = new SliceViews2D(c); } catch (err2) { app.errors.push(String(err2)); slices = null; }
  }
}

/** A banner when WebGL runs in software (SwiftShader, llvmpipe, ...): live rates need a GPU. */
function showGpuNotice(info) {
  const n = $("#gpu-notice");
  if (!info || !info.software) { n.hidden = true; return; }
  const t = $("#gpu-notice-text");
  t.textContent = `Software rendering (${info.name}): the 3-D view runs on the CPU, about one frame a second, and ` +
    "clicks can take seconds to show. Live rates need a GPU: enable hardware acceleration in the browser, or use " +
    "a machine with a graphics card.";
  t.title = `WebGL renderer: ${info.renderer}${info.vendor ? ` (${info.vendor})` : ""}`;
  n.hidden = false;
}
$("#gpu-notice-close").addEventListener("click", () => { $("#gpu-notice").hidden = true; resize(); });

canvas.addEventListener("webglcontextlost", (ev) => {
  ev.preventDefault();
  renderer = null;
  showMessage("GPU context lost", "<p>Waiting for the browser to restore it…</p>");
});
canvas.addEventListener("webglcontextrestored", () => {
  $("#message").hidden = true;
  initGL();
  if (app.shownHeader && app.lastVoxels) renderer.setVolume(app.geom, app.lastVoxels);
  app.needsRender = true;
});

// ---------------------------------------------------------------- sizing
function resize() {
  let w, h;
  if (fixedSize) {
    w = +fixedSize[1]; h = +fixedSize[2];
    canvas.style.width = `${w}px`; canvas.style.height = `${h}px`;
    stage.classList.remove("fill");
  } else {
    stage.classList.add("fill");
    const dpr = Math.min(window.devicePixelRatio || 1, 2);
    const r = stage.getBoundingClientRect();
    w = Math.max(64, Math.round(r.width * dpr)); h = Math.max(64, Math.round(r.height * dpr));
  }
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; app.needsRender = true; }
  const sc = $("#slices"); // drawn at CSS pixels: the slice layout and its labels share one coordinate system
  const sr = sc.getBoundingClientRect();
  const sw = Math.max(64, Math.round(sr.width)), sh = Math.max(32, Math.round(sr.height));
  if (sc.width !== sw || sc.height !== sh) { sc.width = sw; sc.height = sh; app.needsRender = true; }
}
new ResizeObserver(resize).observe(stage);
new ResizeObserver(resize).observe($("#slices-wrap"));
window.addEventListener("resize", resize);

// ---------------------------------------------------------------- cameras
function baseCamera(width, height) {
  const v = app.view;
  let cam = Camera.forVolume(app.geom, { azimuthDeg: v.azimuthDeg, elevationDeg: v.elevationDeg, width, height });
  if (v.zoom !== 1) {
    const eye = cam.lookAt.map((c, i) => c + (cam.eye[i] - c) / v.zoom);
    cam = cam.with({ eye });
  }
  return cam;
}

/** The eyes of the current mode: [{cam, viewport: [x, y, w, h] GL coords, offset: [dx, dy] canvas px, mask}]. */
function eyes() {
  const W = canvas.width, H = canvas.height, s = app.settings;
  const stereo = { viewingDistanceM: s.viewing_distance_m, eyeSeparationMm: s.eye_separation_mm };
  if (s.stereo_mode === "side-by-side") {
    const w2 = Math.floor(W / 2);
    const [l, r] = stereoCameras(baseCamera(w2, H), stereo);
    return [{ name: "left", cam: l, viewport: [0, 0, w2, H], offset: [0, 0], mask: [true, true, true] },
            { name: "right", cam: r, viewport: [W - w2, 0, w2, H], offset: [W - w2, 0], mask: [true, true, true] }];
  }
  if (s.stereo_mode === "anaglyph") {
    const [l, r] = stereoCameras(baseCamera(W, H), stereo);
    return [{ name: "left", cam: l, viewport: [0, 0, W, H], offset: [0, 0], mask: [true, false, false] },
            { name: "right", cam: r, viewport: [0, 0, W, H], offset: [0, 0], mask: [false, true, true] }];
  }
  return [{ name: "mono", cam: baseCamera(W, H), viewport: [0, 0, W, H], offset: [0, 0], mask: [true, true, true] }];
}

function stateFor(frameIndex) {
  return app.states.get(frameIndex) || app.latestState;
}

// ---------------------------------------------------------------- rendering
function draw() {
  if (!app.settings || !app.geom) return;
  const frame = app.shownHeader ? app.shownHeader.frame_index : null;
  const state = stateFor(frame);
  if (renderer) {
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.colorMask(true, true, true, true);
    gl.clearColor(0, 0, 0, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    renderer.setDepthRange(app.settings.depth_range_mm);
    const overlays = buildOverlays(state, app.settings.overlays);
    const list = eyes();
    for (const e of list) renderer.renderEye(e.cam, e.viewport, { colorMask: e.mask, overlays });
    app.lastCameras = list;
    app.renderCount += 1;
  }
  if (app.settings.overlays.slices !== false && slices) {
    slices.render(state, app.settings.depth_range_mm);
    placeSliceLabels();
  }
}

/** Each slice's label in the row above its panel, never wider than the panel (so labels cannot overlap). */
function placeSliceLabels() {
  const labels = document.querySelectorAll("#slice-labels span");
  slices.layout.forEach((b, n) => {
    const l = labels[n];
    if (!l) return;
    l.style.left = `${b.x}px`;
    l.style.top = `${Math.max(0, b.top - LABEL_PX + 2)}px`;
    l.style.maxWidth = `${b.w}px`;
    l.style.visibility = "visible";
  });
}

function tick() {
  requestAnimationFrame(tick);
  const now = performance.now();
  let newFrame = false;
  if (app.pending) {
    const p = app.pending;
    const fi = p.msg.header.frame_index;
    const haveState = app.states.has(fi) || !app.latestState || typeof app.latestState.frame_index !== "number";
    if (haveState || now - p.receivedAt > STATE_WAIT_MS) {
      app.pending = null;
      const g = volumeGeometry(p.msg.header);
      if (!app.geom || app.geom.key !== g.key) { app.geom = g; setDepthSliderRange(g); }
      if (renderer) renderer.setVolume(app.geom, p.msg.voxels);
      if (slices) slices.setVolume(app.geom, p.msg.voxels);
      app.lastVoxels = p.msg.voxels;
      app.shownHeader = p.msg.header;
      app.needsRender = true;
      newFrame = true;
    }
  }
  if (app.needsRender && app.settings) {
    app.needsRender = false;
    draw();
    app.renderTimes.push(now);
  }
  if (newFrame) {
    const h = app.shownHeader;
    app.frames += 1;
    app.lastFrameIndex = h.frame_index;
    app.frameTimes.push(now);
    volumes.send({ type: "ack", seq: h.seq });
    const latency = Date.now() / 1000 + app.clockOffsetS - h.acquired_unix_s;
    app.latencies.push(latency);
    if (app.latencies.length > 100) app.latencies.shift();
    state.send({ type: "display", frame_index: h.frame_index, latency_s: latency, fps: rate(app.renderTimes) ?? 0 });
  }
  // keep 2 s of timestamps, but at least the last 3 so slow renderers still get a rate
  for (const arr of [app.renderTimes, app.frameTimes]) while (arr.length > 3 && now - arr[0] > 2000) arr.shift();
}

/** Events per second over the last (up to 5 s of) timestamps; null until there are two. */
function rate(times) {
  if (times.length < 2) return null;
  const last = times[times.length - 1];
  if (performance.now() - last > 5000) return 0;
  return (times.length - 1) / ((last - times[0]) / 1000);
}

// ---------------------------------------------------------------- streams
function updateBadge() {
  const b = $("#connection");
  const up = volumes.connected && state.connected;
  if (up) { b.className = "badge live"; b.textContent = "live"; return; }
  const s = !volumes.connected ? volumes : state;
  const wait = s.nextRetryAt ? Math.max(0, (s.nextRetryAt - performance.now()) / 1000) : 0;
  b.className = app.everConnected ? "badge reconnecting" : "badge connecting";
  b.textContent = app.everConnected ? `server lost, reconnecting${wait > 0.05 ? ` in ${wait.toFixed(1)} s` : "…"}` : "connecting…";
}

const volumes = new ReconnectingSocket("/ws/volumes", {
  binary: true,
  onMessage(data) {
    let msg;
    try { msg = decodeVolume(data); } catch (err) { app.errors.push(String(err)); return; }
    app.received += 1;
    if (app.pending) volumes.send({ type: "ack", seq: app.pending.msg.header.seq }); // replaced before drawn
    app.pending = { msg, receivedAt: performance.now() };
  },
  onOpen() { app.everConnected = true; updateBadge(); },
  onClose() { app.pending = null; updateBadge(); },
});

function ping() { state.send({ type: "ping", t_client: Date.now() / 1000 }); }

const state = new ReconnectingSocket("/ws/state", {
  onMessage(text) {
    let m;
    try { m = JSON.parse(text); } catch (err) { return; }
    if (m.type === "settings") applySettings(m.settings, typeof m.seq === "number" ? m.seq : null);
    else if (m.type === "state") {
      const s = m.state;
      app.latestState = s;
      if (typeof s.frame_index === "number") {
        app.states.set(s.frame_index, s);
        while (app.states.size > 64) app.states.delete(app.states.keys().next().value);
      }
      if (!app.shownHeader || s.frame_index === app.shownHeader.frame_index || typeof s.frame_index !== "number") {
        app.needsRender = true;
      }
      showTracking(s);
    } else if (m.type === "status") { app.status = m.status; }
    else if (m.type === "pong") {
      const now = Date.now() / 1000, rtt = now - m.t_client;
      if (rtt >= 0 && rtt <= app.bestRtt * 1.5 + 0.002) {
        app.bestRtt = Math.min(app.bestRtt, rtt);
        app.clockOffsetS = m.t_server - (m.t_client + rtt / 2);
      }
    } else if (m.type === "error") { showSettingsError(m.message); }
  },
  onOpen() {
    // a (re)connected server may be another run: forget its predecessor's states
    app.states.clear();
    app.latestState = null;
    app.everConnected = true; app.bestRtt = Infinity; ping(); setTimeout(ping, 300); updateBadge();
  },
  onClose() { updateBadge(); },
});
setInterval(ping, 10000);
setInterval(() => { updateBadge(); updateReadout(); }, 250);

// ---------------------------------------------------------------- settings panel
const form = $("#settings");

function getPath(obj, path) { return path.split(".").reduce((o, k) => (o == null ? o : o[k]), obj); }

/** A control's value as its output shows it; an unbounded slider (far clip) at its end shows the end. */
function formatValue(el, v) {
  let x = +v;
  if (el.dataset.unbounded && x >= +el.max) x = +el.max;
  return x.toFixed(el.step && +el.step < 0.01 ? 3 : 2).replace(/\.?0+$/, "");
}

/** The depth sliders span the volume's depths (0 .. its deepest point, mm). */
function setDepthSliderRange(geom) {
  const deepest = Math.max(...geom.cornersMm.map((c) => c[2]));
  const max = Math.max(1, Math.ceil(deepest * 2) / 2);
  if (max === app.depthMaxMm) return;
  app.depthMaxMm = max;
  for (const el of form.querySelectorAll("input[name^='depth_range_mm.']")) el.max = String(max);
  if (app.settings) applySettings(app.settings);
}

// The page's own changes that no pushed settings message has confirmed yet: in `unsent`, then in `inflight`
// ({changes, seq}: seq, from the POST reply, is the server's settings number that includes them). The controls
// show them over the server's settings, so a push that left the server before a change reached it cannot
// flip that control back, and a slider pair is completed from them, never from a stale pair.
let inflight = [];
let settingsSeq = -1; // the number of the newest pushed settings

/** Settings with `changes` applied as the server applies them (overlays merge key by key). */
function merged(s, changes) {
  const out = { ...s };
  for (const [k, v] of Object.entries(changes)) out[k] = k === "overlays" ? { ...s.overlays, ...v } : v;
  return out;
}

/** The server's settings with the page's unconfirmed changes on top: what the controls show. */
function shownSettings(s = app.settings) {
  return [...inflight.map((e) => e.changes), unsent].reduce(merged, s);
}

function applySettings(s, seq = null) {
  if (seq !== null) {
    settingsSeq = Math.max(settingsSeq, seq);
    inflight = inflight.filter((e) => e.seq === null || e.seq > seq);
  }
  app.settings = s;
  if (renderer) renderer.setTransfer(s.transfer_lut);
  showSettings(shownSettings(s));
  app.needsRender = true;
}

function showSettings(s) {
  for (const el of form.elements) {
    if (!el.name) continue;
    const v = getPath(s, el.name);
    if (v === undefined) continue;
    if (el.type === "radio") el.checked = el.value === v;
    else if (el.type === "checkbox") el.checked = !!v;
    else if (el.type === "range" && document.activeElement !== el) el.value = v;
    const out = form.querySelector(`output[data-for="${el.name}"]`);
    if (out) out.textContent = formatValue(el, v);
  }
  $("#slices-wrap").classList.toggle("off", s.overlays.slices === false);
  updateLegend($("#legend"), s.overlays);
  $("#readout").hidden = s.overlays.readout === false;
  resize();
}

function showSettingsError(text) {
  const e = $("#settings-error");
  e.textContent = text;
  e.hidden = !text;
  if (text) setTimeout(() => { if (e.textContent === text) e.hidden = true; }, 6000);
}

let postsSent = 0;

async function postSettings(changes) {
  const n = ++postsSent;
  const entry = { changes, seq: null };
  inflight.push(entry);
  const drop = () => { inflight = inflight.filter((e) => e !== entry); };
  try {
    const r = await fetch("/api/settings", { method: "POST", headers: { "Content-Type": "application/json" },
                                             body: JSON.stringify(changes) });
    const body = await r.json();
    if (!r.ok) { drop(); showSettingsError(body.error || `HTTP ${r.status}`); if (app.settings) applySettings(app.settings); return null; }
    showSettingsError("");
    // The reply holds the settings just after this change. While /ws/state is up it pushes every change in
    // order, newest last, and is the one source: a reply comes on another connection and can land after a
    // newer push (two quick changes, or another viewer's), and applying it then would leave the page stale.
    // The change stays on the controls until a push numbered at least the reply's (X-Settings-Seq) arrives.
    const seq = Number(r.headers.get("X-Settings-Seq"));
    entry.seq = Number.isFinite(seq) ? seq : -1;
    if (!state.connected) { drop(); if (n === postsSent) applySettings(body); }
    else if (entry.seq <= settingsSeq) { drop(); applySettings(app.settings); }
    return body;
  } catch (err) {
    drop();
    showSettingsError(`settings not sent: ${err}`);
    if (app.settings) applySettings(app.settings);
    return null;
  }
}

// Changes from the panel accumulate in `unsent` until the timer sends them all in one POST (a slider waits
// 60 ms for its next step, anything else goes at once): a control changed before an earlier one's change
// went out is sent with it, never instead of it.
let unsent = {};
let sendTimer = null;
form.addEventListener("input", (ev) => {
  const el = ev.target;
  if (!el.name || !app.settings) return;
  const [a, b] = el.name.split(".");
  if (el.type === "radio") unsent[el.name] = el.value;
  else if (el.type === "checkbox") unsent[a] = { ...unsent[a], [b]: el.checked };
  else if (b !== undefined) {
    const pair = shownSettings()[a].slice();
    // an unbounded slider at its end (the far clip at the volume's deepest point) means "no limit"
    pair[+b] = el.dataset.unbounded && +el.value >= +el.max ? +el.dataset.unbounded : +el.value;
    unsent[a] = pair;
  } else unsent[el.name] = +el.value;
  const out = form.querySelector(`output[data-for="${el.name}"]`);
  if (out) out.textContent = formatValue(el, el.value);
  clearTimeout(sendTimer);
  sendTimer = setTimeout(() => {
    const changes = unsent;
    unsent = {};
    postSettings(changes);
  }, el.type === "range" ? 60 : 0);
});

$("#reset-view").addEventListener("click", () => setView({ azimuthDeg: 20, elevationDeg: 10, zoom: 1 }));

function setView(v) {
  Object.assign(app.view, v);
  app.view.elevationDeg = Math.max(-85, Math.min(85, app.view.elevationDeg));
  app.view.zoom = Math.max(0.3, Math.min(5, app.view.zoom));
  app.needsRender = true;
}

let drag = null;
canvas.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY }; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  setView({ azimuthDeg: app.view.azimuthDeg - (e.clientX - drag.x) * 0.3, elevationDeg: app.view.elevationDeg + (e.clientY - drag.y) * 0.3 });
  drag = { x: e.clientX, y: e.clientY };
});
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("wheel", (e) => { e.preventDefault(); setView({ zoom: app.view.zoom * Math.exp(-e.deltaY * 0.001) }); }, { passive: false });
canvas.addEventListener("dblclick", () => setView({ azimuthDeg: 20, elevationDeg: 10, zoom: 1 }));

// ---------------------------------------------------------------- readouts
function pct(arr, q) {
  if (!arr.length) return null;
  const s = [...arr].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.floor(q * s.length))];
}

function updateReadout() {
  if (app.settings && app.settings.overlays.readout === false) return;
  const f = (x, d = 0) => (x == null || !Number.isFinite(x) ? "–" : x.toFixed(d));
  const lat = app.latencies.slice(-50);
  const st = app.status;
  const skipped = st && st.viewer ? st.viewer.skipped : null;
  const m = (st && st.metrics) || {};
  const esc = (t) => String(t).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);
  // the live loop's real-time health (echoguide.health): its reasons as the tooltip
  const degraded = m.degraded === true
    ? `<b class="degraded" title="${esc((m.degraded_reasons || []).join("; "))}">below real time</b> · ` : "";
  $("#readout").innerHTML = degraded +
    `volumes <b>${f(rate(app.frameTimes), 1)}</b>/s · render <b>${f(rate(app.renderTimes), (rate(app.renderTimes) ?? 99) < 10 ? 1 : 0)}</b> fps · ` +
    `latency <b>${f(lat.length ? 1000 * lat[lat.length - 1] : null)}</b> ms (p50 ${f(1000 * pct(lat, 0.5))}, p95 ${f(1000 * pct(lat, 0.95))}) · ` +
    `frame ${app.lastFrameIndex ?? "–"} · skipped ${skipped ?? "–"}` +
    (m.latency_ms ? ` · source latency p95 ${f(m.latency_ms.p95)} ms` : "");
}

function showTracking(s) {
  const rows = [];
  const v = (x) => (Array.isArray(x) ? x.map((c) => c.toFixed(1)).join(", ") : "–");
  rows.push(["instrument", (s.instrument && s.instrument.status) || "–"]);
  rows.push(["tip (mm)", v(s.instrument && s.instrument.tip_mm)]);
  rows.push(["target", (s.target && s.target.status) || "–"]);
  rows.push(["target (mm)", v(s.target && s.target.position_mm)]);
  rows.push(["robot", (s.robot && s.robot.status) || "–"]);
  const err = s.robot && s.robot.error_mm;
  rows.push(["robot error", typeof err === "number" ? `${err.toFixed(2)} mm` : "–"]);
  $("#tracking").innerHTML = rows.map(([k, x]) => `<dt>${k}</dt><dd>${x}</dd>`).join("");
}

// ---------------------------------------------------------------- WebXR (where the browser offers it)
async function initXR() {
  if (!navigator.xr || !navigator.xr.isSessionSupported) return;
  try {
    if (await navigator.xr.isSessionSupported("immersive-vr")) {
      const b = $("#xr");
      b.hidden = false;
      b.title = "Shows the current stereo pair on the headset's two eyes, the volume fixed in front of you";
      b.addEventListener("click", startXR);
    }
  } catch (err) { /* no XR */ }
}

async function startXR() {
  if (!gl || !renderer) return;
  const session = await navigator.xr.requestSession("immersive-vr");
  await gl.makeXRCompatible();
  session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl) });
  const ref = await session.requestReferenceSpace("local");
  const frame = (t, xrFrame) => {
    session.requestAnimationFrame(frame);
    const pose = xrFrame.getViewerPose(ref);
    if (!pose || !app.geom) return;
    const layer = session.renderState.baseLayer;
    gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
    gl.clearColor(0, 0, 0, 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    // Each XR view gets the corresponding eye of our stereo pair (same cameras as the anaglyph),
    // sized to the view's viewport: the volume stays at the viewing distance in front of the user.
    pose.views.forEach((view, n) => {
      const vp = layer.getViewport(view);
      const [l, r] = stereoCameras(baseCamera(vp.width, vp.height),
        { viewingDistanceM: app.settings.viewing_distance_m, eyeSeparationMm: app.settings.eye_separation_mm });
      const cam = view.eye === "right" || n === 1 ? r : l;
      renderer.renderEye(cam, [vp.x, vp.y, vp.width, vp.height],
        { overlays: buildOverlays(stateFor(app.lastFrameIndex), app.settings.overlays) });
    });
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  };
  session.requestAnimationFrame(frame);
}

// ---------------------------------------------------------------- start
buildLegend($("#legend"));
showTracking({});
resize();
initSlices();
initGL();
initXR();
fetch("/api/settings").then((r) => r.json()).then((s) => { if (!app.settings) applySettings(s); }).catch(() => {});
requestAnimationFrame(tick);

function toCanvasPixel(e, p) {
  // eye image [col, row] -> canvas [x, y] (CSS px from the canvas' top-left; same as pixels at size=WxH)
  const H = canvas.height;
  return [p[0] + e.offset[0], p[1] + (H - e.viewport[1] - e.viewport[3])];
}

// ---------------------------------------------------------------- test hook
window.echoguide = {
  get webgl2() { return app.webgl2; },
  get frames() { return app.frames; },
  get received() { return app.received; },
  get lastFrameIndex() { return app.lastFrameIndex; },
  get renderCount() { return app.renderCount; },
  get connected() { return { volumes: volumes.connected, state: state.connected }; },
  get connects() { return { volumes: volumes.connects, state: state.connects }; },
  get settings() { return app.settings; },
  get mode() { return app.settings && app.settings.stereo_mode; },
  get status() { return app.status; },
  get errors() { return app.errors.slice(); },
  get latencyS() { return app.latencies.slice(); },
  get size() { return [canvas.width, canvas.height]; },
  /** The GL implementation: {renderer, vendor, software}; null without WebGL2. */
  get gpu() { return app.gpu; },
  get sliceKind() { return slices ? slices.kind : null; },
  get sliceRenders() { return slices ? slices.renders : 0; },
  /** Each slice panel's box in page (CSS) pixels: [{x, y, width, height}]. */
  sliceRects() {
    const r = $("#slices").getBoundingClientRect();
    return (slices ? slices.layout : []).map((b) => ({ x: r.left + b.x, y: r.top + b.top, width: b.w, height: b.h }));
  },
  get idle() { return !app.needsRender && !app.pending; },
  /** The cameras of the last render: [{name, camera (Python Camera fields), viewport, offset}]. */
  cameras() { return (app.lastCameras || []).map((e) => ({ name: e.name, camera: e.cam.toJSON(), viewport: e.viewport, offset: e.offset })); },
  /** Project a point (mm, us) with each eye's camera: [{name, pixel: [x, y] canvas px, depth_mm}] . */
  project(p) {
    return (app.lastCameras || []).map((e) => {
      const q = e.cam.project(p);
      return { name: e.name, pixel: q ? toCanvasPixel(e, q) : null, depth_mm: q ? q[2] : null };
    });
  },
  projectTip() {
    const s = stateFor(app.lastFrameIndex);
    const tip = s && s.instrument && s.instrument.tip_mm;
    return tip ? this.project(tip) : null;
  },
  setMode(mode) { return postSettings({ stereo_mode: mode }); },
  setSettings(changes) { return postSettings(changes); },
  setView,
  /** RGBA pixels of the volume canvas, top row first, base64. */
  capture() {
    if (!gl) return null;
    const w = canvas.width, h = canvas.height, px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const flipped = new Uint8Array(w * h * 4);
    for (let r = 0; r < h; r++) flipped.set(px.subarray((h - 1 - r) * w * 4, (h - r) * w * 4), r * w * 4);
    let bin = "";
    for (let i = 0; i < flipped.length; i += 0x8000) bin += String.fromCharCode.apply(null, flipped.subarray(i, i + 0x8000));
    return { width: w, height: h, rgba: btoa(bin) };
  },
};
