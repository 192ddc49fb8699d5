// sdfcsg edit: the page. Plain ES module, no build step, no network beyond this server.
// Every edit is a message to the server (the model applies it and broadcasts the new state);
// frames arrive as binary websocket messages and are drawn letterboxed on the viewport canvas.

const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.search).get("token") || "";
const withToken = (url) => url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);

// Shared with tests and benchmarks: counts and the input-to-frame measurements.
const ed = (window.sdfcsgEditor = {
  state: null, frames: 0, lastFrame: null, measures: [], errors: [], results: [], fit: [], connected: false,
});

let ws = null;
let seq = 0;
const pendingInputs = new Map(); // seq -> {t, kind}
let retry = 500;

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws` + (token ? `?token=${encodeURIComponent(token)}` : ""));
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {
    retry = 500; ed.connected = true; $("st-conn").textContent = "connected";
    if ($("resolution").value) sendResize(); // a size chosen before a reconnect
  };
  ws.onclose = () => {
    ed.connected = false;
    $("st-conn").textContent = "disconnected: retrying";
    setTimeout(connect, retry);
    retry = Math.min(retry * 2, 8000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onMessage(JSON.parse(ev.data));
    else onFrame(ev.data);
  };
}

// Send one message; `kind` names the input for the performance marks ("edit", "orbit", ...).
function send(op, fields = {}, kind = null) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return null;
  const s = ++seq;
  if (kind) {
    const t = performance.now();
    performance.mark("sdfcsg:input", { detail: { seq: s, kind } });
    pendingInputs.set(s, { t, kind });
    if (pendingInputs.size > 500) pendingInputs.delete(pendingInputs.keys().next().value);
  }
  ws.send(JSON.stringify({ op, seq: s, ...fields }));
  ed.sent = s;
  return s;
}

// ---------------------------------------------------------------- frames and the viewport

const canvas = $("viewport");
const ctx = canvas.getContext("2d");
let bitmap = null;
let imgRect = { x: 0, y: 0, w: 1, h: 1 }; // the image inside the canvas, CSS pixels
let decoding = false;
let queued = null;

function onFrame(buf) {
  // Ack on arrival: the renderer starts the next frame while this one decodes (still one frame in
  // flight on the wire); a frame that arrives while one decodes waits, newest wins.
  const dv = new DataView(buf);
  const n = dv.getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  send("ack", { frame: header.id });
  const item = { header, jpeg: new Uint8Array(buf, 4 + n), tRecv: performance.now() };
  if (decoding) { queued = item; return; }
  decodeFrame(item);
}

function decodeFrame({ header, jpeg, tRecv }) {
  decoding = true;
  createImageBitmap(new Blob([jpeg], { type: "image/jpeg" })).then((bmp) => {
    if (bitmap) bitmap.close();
    bitmap = bmp;
    draw();
    displayed(header, tRecv);
  }).catch(() => {}).finally(() => {
    decoding = false;
    if (queued) { const q = queued; queued = null; decodeFrame(q); }
  });
}

function displayed(h, tRecv) {
  const t = performance.now();
  if (!serverRes) serverRes = `${h.width}x${h.height}`;
  ed.frames += 1;
  ed.lastFrame = h;
  performance.mark("sdfcsg:frame", { detail: h });
  for (const [s, inp] of pendingInputs) {
    if (s > h.inputs) continue;
    pendingInputs.delete(s);
    const m = { seq: s, kind: inp.kind, ms: t - inp.t, compiled: !!h.compiled, spp: h.spp, frame: h.id, t,
      render_ms: h.render_ms, decode_ms: t - tRecv };
    ed.measures.push(m);
    if (ed.measures.length > 5000) ed.measures.shift();
    performance.measure("sdfcsg:" + inp.kind, { start: inp.t, end: t, detail: m });
    if (inp.kind !== "orbit") $("st-edit").textContent = `edit→frame ${m.ms.toFixed(0)} ms`;
  }
  $("st-res").textContent = `${h.width}×${h.height}`;
  $("st-spp").textContent = `${h.spp} spp${h.final ? "" : "…"}`;
  $("st-frame").textContent = `frame ${Number(h.render_ms).toFixed(1)} ms`;
  if (h.aov !== undefined) $("aov").value = h.aov || "shaded";
  if (h.error) setMsg(h.error);
}

function fitCanvas() {
  const r = canvas.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(r.width * dpr)), h = Math.max(1, Math.round(r.height * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}

function draw() {
  fitCanvas();
  const dpr = window.devicePixelRatio || 1;
  ctx.fillStyle = "#111";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!bitmap) return;
  // Keep the aspect: letterbox inside the canvas, never stretch.
  const s = Math.min(canvas.width / bitmap.width, canvas.height / bitmap.height);
  const w = bitmap.width * s, h = bitmap.height * s;
  const x = (canvas.width - w) / 2, y = (canvas.height - h) / 2;
  ctx.imageSmoothingQuality = "high";
  ctx.drawImage(bitmap, x, y, w, h);
  imgRect = { x: x / dpr, y: y / dpr, w: w / dpr, h: h / dpr, iw: bitmap.width, ih: bitmap.height };
  drawGizmo();
}
new ResizeObserver(() => draw()).observe(canvas);

let serverRes = null; // the first frame's size: the resolution the server was started with
function sendResize() {
  let v = $("resolution").value || serverRes;
  if (v === "window") {
    // The viewport's own pixels (multiples of 4, at most 2048 a side): no scaling, no letterbox.
    const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
    const w = Math.min(2048, Math.max(16, Math.floor((r.width * dpr) / 4) * 4));
    const h = Math.min(2048, Math.max(16, Math.floor((r.height * dpr) / 4) * 4));
    v = `${w}x${h}`;
  }
  if (!v) return;
  const [w, h] = v.split("x").map(Number);
  if (ed.lastFrame && ed.lastFrame.width === w && ed.lastFrame.height === h) return;
  send("resize", { width: w, height: h });
}
let resizeTimer = null;
window.addEventListener("resize", () => {
  if ($("resolution").value !== "window") return;
  clearTimeout(resizeTimer);
  resizeTimer = setTimeout(sendResize, 300); // a new size reloads the scene: once the window settles
});

// ---------------------------------------------------------------- camera (orbit state lives here)

let cam = null; // {origin, target, up, fov}
let initialCam = null;
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => { const n = norm(a) || 1; return mul(a, 1 / n); };

function rotate(v, axis, angle) { // Rodrigues
  const k = unit(axis), c = Math.cos(angle), s = Math.sin(angle);
  return add(add(mul(v, c), mul(cross(k, v), s)), mul(k, dot(k, v) * (1 - c)));
}

function basis(c = cam) {
  const fwd = unit(sub(c.target, c.origin));
  let right = cross(fwd, c.up);
  if (norm(right) < 1e-9) right = cross(fwd, [1, 0, 0]);
  right = unit(right);
  const up = cross(right, fwd);
  return { fwd, right, up, dist: norm(sub(c.target, c.origin)), tanh: Math.tan((c.fov * Math.PI) / 360) };
}

function orbit(dx, dy) {
  const up = unit(cam.up);
  let off = sub(cam.origin, cam.target);
  off = rotate(off, up, -dx * 0.008);
  const { right } = basis();
  const next = rotate(off, right, -dy * 0.008);
  // Stop short of the poles, where the view would flip.
  if (Math.abs(dot(unit(next), up)) < 0.995) off = next;
  cam.origin = add(cam.target, off);
}

function pan(dx, dy) {
  const b = basis();
  const perPx = (2 * b.dist * b.tanh) / Math.max(1, imgRect.w);
  const shift = add(mul(b.right, -dx * perPx), mul(b.up, dy * perPx));
  cam.origin = add(cam.origin, shift);
  cam.target = add(cam.target, shift);
}

function zoom(factor) {
  const off = sub(cam.origin, cam.target);
  const d = norm(off);
  const nd = Math.min(Math.max(d * factor, 1e-3), 1e5);
  cam.origin = add(cam.target, mul(off, nd / d));
}

let camQueued = false, camInteractive = false;
function sendCamera(interactive) {
  // One camera message per animation frame while dragging; the final one (interactive false) at once.
  camInteractive = interactive;
  if (!interactive) { camQueued = false; send("camera", { ...cam, interactive: false }, "camera"); drawGizmo(); return; }
  if (camQueued) return;
  camQueued = true;
  requestAnimationFrame(() => {
    if (!camQueued) return;
    camQueued = false;
    send("camera", { ...cam, interactive: camInteractive }, "orbit");
    drawGizmo();
  });
}

// World point -> CSS pixel on the page (null behind the camera).
function project(p) {
  const b = basis();
  const d = sub(p, cam.origin);
  const z = dot(d, b.fwd);
  if (z <= 1e-6) return null;
  const sx = dot(d, b.right) / (2 * z * b.tanh), sy = dot(d, b.up) / (2 * z * b.tanh);
  return [imgRect.x + (0.5 + sx) * imgRect.w, imgRect.y + imgRect.h / 2 - sy * imgRect.w];
}

// ---------------------------------------------------------------- pointer input on the viewport

let drag = null; // {mode, x, y, moved}
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointerdown", (e) => {
  canvas.focus();
  if (grab) { grab = null; return; } // a click confirms a grab
  if (!cam) return;
  const mode = e.button === 2 || e.shiftKey || e.button === 1 ? "pan" : "orbit";
  drag = { mode, x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY, moved: false, button: e.button };
  try { canvas.setPointerCapture(e.pointerId); } catch { /* a synthetic pointer (scripts) has none */ }
});
canvas.addEventListener("pointermove", (e) => {
  if (grab) { grabMove(e); return; }
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  if (!drag.moved && Math.hypot(e.clientX - drag.x0, e.clientY - drag.y0) < 3) return;
  drag.moved = true;
  canvas.classList.add("dragging");
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.mode === "orbit") orbit(dx, dy); else pan(dx, dy);
  sendCamera(true);
});
canvas.addEventListener("pointerup", (e) => {
  if (!drag) return;
  const d = drag; drag = null;
  canvas.classList.remove("dragging");
  if (d.moved) { sendCamera(false); return; }
  if (d.button !== 0) return;
  const r = canvas.getBoundingClientRect();
  const x = (e.clientX - r.left - imgRect.x) / imgRect.w, y = (e.clientY - r.top - imgRect.y) / imgRect.h;
  if (x >= 0 && x <= 1 && y >= 0 && y <= 1) send("pick", { x, y });
});

let wheelTimer = null;
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  if (!cam) return;
  if (e.altKey && mainParam()) { scaleMain(e.deltaY); return; }
  zoom(Math.exp(e.deltaY * 0.0015));
  sendCamera(true);
  clearTimeout(wheelTimer);
  wheelTimer = setTimeout(() => sendCamera(false), 200);
}, { passive: false });

// ---------------------------------------------------------------- gizmo and direct manipulation

const svg = $("gizmo");
const SVGNS = "http://www.w3.org/2000/svg";
let gizmoDrag = null, grab = null, groupId = 0;

const mat = (M, v) => M.map((r) => dot(r, v));
function inv3(m) {
  const [a, b, c] = m[0], [d, e, f] = m[1], [g, h, i] = m[2];
  const A = e * i - f * h, B = f * g - d * i, C = d * h - e * g;
  const det = a * A + b * B + c * C;
  if (Math.abs(det) < 1e-12) return null;
  return [[A / det, (c * h - b * i) / det, (b * f - c * e) / det],
          [B / det, (a * i - c * g) / det, (c * d - a * f) / det],
          [C / det, (b * g - a * h) / det, (a * e - b * d) / det]];
}
const I3 = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];

// What the translate gizmo moves: the model's state.gizmo (world centre of the selection, the
// world-from-local matrix of the transforms above it, and the key a drag edits).
function gizmoInfo() {
  const st = ed.state;
  if (!st || !st.params) return null;
  const g = st.gizmo;
  if (g && g.key) {
    const p = st.params.find((q) => q.key === g.key);
    const Minv = g.matrix ? inv3(g.matrix) : I3;
    if (p && Minv) return { key: g.key, param: p, origin: g.origin, M: g.matrix || I3, Minv };
    return null;
  }
  const p = st.params.find((q) => q.kind === "vec3" && q.name === "center");
  return p ? { key: p.key, param: p, origin: p.value, M: I3, Minv: I3 } : null;
}
function gizmoOrigin(gi) { // follows a drag the state has not confirmed yet
  if (!localValues.has(gi.key)) return gi.origin;
  return add(gi.origin, mat(gi.M, sub(localValues.get(gi.key), gi.param.value)));
}
function mainParam() {
  const st = ed.state;
  if (!st || !st.main) return null;
  return (st.params || []).find((p) => p.key === st.main) || null;
}
function currentValue(p) { return localValues.has(p.key) ? localValues.get(p.key) : p.value; }
const localValues = new Map(); // values sent during a drag, before the state confirms them

// The gizmo's elements are made once and moved: an element replaced under the pointer would lose
// its pointer capture (and the drag) at the next frame.
const gizmoParts = (() => {
  const mk = (tag, attrs) => {
    const el = document.createElementNS(SVGNS, tag);
    for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
    svg.append(el);
    return el;
  };
  const axes = [["x", [1, 0, 0], "#e0584f"], ["y", [0, 1, 0], "#6cc04a"], ["z", [0, 0, 1], "#4f8de0"]].map(([name, dir, color]) => {
    const line = mk("line", { stroke: color, "stroke-width": "2" });
    const handle = mk("circle", { r: "6", fill: color, class: "handle" });
    handle.dataset.axis = name;
    return { name, dir, line, handle };
  });
  const center = mk("circle", { r: "8", fill: "#ffffff55", stroke: "#fff", class: "handle" });
  center.dataset.axis = "view";
  return { axes, center };
})();

function drawGizmo() {
  const gi = gizmoInfo();
  const c = gi && cam && bitmap ? gizmoOrigin(gi) : null;
  const pc = c ? project(c) : null;
  svg.style.display = pc ? "" : "none";
  if (!pc) return;
  const b = basis();
  const z = dot(sub(c, cam.origin), b.fwd);
  const len = (60 * 2 * z * b.tanh) / Math.max(1, imgRect.w); // about 60 px long
  for (const a of gizmoParts.axes) {
    const pe = project(add(c, mul(a.dir, len))) || pc;
    a.line.setAttribute("x1", pc[0]); a.line.setAttribute("y1", pc[1]);
    a.line.setAttribute("x2", pe[0]); a.line.setAttribute("y2", pe[1]);
    a.handle.setAttribute("cx", pe[0]); a.handle.setAttribute("cy", pe[1]);
  }
  gizmoParts.center.setAttribute("cx", pc[0]); gizmoParts.center.setAttribute("cy", pc[1]);
}

function viewDelta(dx, dy, c) { // CSS pixel motion -> world motion in the view plane at c's depth
  const b = basis();
  const z = dot(sub(c, cam.origin), b.fwd);
  const perPx = (2 * z * b.tanh) / Math.max(1, imgRect.w);
  return add(mul(b.right, dx * perPx), mul(b.up, -dy * perPx));
}

// A pointer motion (dx, dy) from the drag's start -> the new value of the dragged key: the world
// motion (in the view plane, or along a world axis) mapped into the node's own frame.
function worldDelta(origin, axis, dx, dy) {
  if (axis === "view") return viewDelta(dx, dy, origin);
  const dir = { x: [1, 0, 0], y: [0, 1, 0], z: [0, 0, 1] }[axis];
  const p0 = project(origin), p1 = project(add(origin, dir));
  if (!p0 || !p1) return [0, 0, 0];
  const sx = p1[0] - p0[0], sy = p1[1] - p0[1];
  return mul(dir, (dx * sx + dy * sy) / Math.max(1e-9, sx * sx + sy * sy));
}
function dragValue(g, dx, dy) {
  return add(g.start, mat(g.Minv, worldDelta(g.origin, g.axis, dx, dy))).map((v) => Number(v.toPrecision(7)));
}
function startDrag(axis, x, y, prefix) {
  const gi = gizmoInfo();
  if (!gi || !cam) return null;
  return { axis, key: gi.key, start: currentValue(gi.param), origin: gizmoOrigin(gi), Minv: gi.Minv, x, y,
           group: `${prefix}-${++groupId}` };
}

let setQueued = null;
function sendSet(key, value, group) {
  // Drags send at most one set per animation frame; the last value always goes out.
  localValues.set(key, value);
  const first = !setQueued;
  setQueued = { key, value, group };
  if (first) requestAnimationFrame(() => {
    const q = setQueued; setQueued = null;
    if (q) send("set", { key: q.key, value: q.value, group: q.group }, "edit");
  });
  drawGizmo();
}

svg.addEventListener("pointerdown", (e) => {
  const axis = e.target.dataset && e.target.dataset.axis;
  const g = axis ? startDrag(axis, e.clientX, e.clientY, "gizmo") : null;
  if (!g) return;
  e.preventDefault(); e.stopPropagation();
  gizmoDrag = g;
  try { e.target.setPointerCapture(e.pointerId); } catch { /* synthetic pointer */ }
});
svg.addEventListener("pointermove", (e) => {
  if (!gizmoDrag) return;
  const g = gizmoDrag;
  sendSet(g.key, dragValue(g, e.clientX - g.x, e.clientY - g.y), g.group);
});
svg.addEventListener("pointerup", () => { gizmoDrag = null; });
svg.addEventListener("wheel", (e) => {
  if (e.target.dataset && e.target.dataset.axis === "view" && mainParam()) { e.preventDefault(); scaleMain(e.deltaY); }
}, { passive: false });

let mainGroup = null, mainTimer = null;
function scaleMain(deltaY) {
  // The main parameter: a size is scaled (a vector uniformly), an angle turned.
  const p = mainParam();
  if (!p || (p.kind !== "scalar" && p.kind !== "vec3")) return;
  if (!mainGroup) mainGroup = `main-${++groupId}`;
  const cur = currentValue(p);
  let v;
  if (p.kind === "vec3") v = cur.map((x) => Number((x * Math.exp(-deltaY * 0.001)).toPrecision(6)));
  else if (p.name === "angle") v = Number((cur - deltaY * 0.05).toPrecision(6));
  else {
    v = cur * Math.exp(-deltaY * 0.001);
    if (p.min !== undefined && p.min !== null) v = Math.max(v, p.min);
    v = Number(v.toPrecision(6));
  }
  sendSet(p.key, v, mainGroup);
  clearTimeout(mainTimer);
  mainTimer = setTimeout(() => { mainGroup = null; }, 600); // a pause ends the undo step
}

function startGrab() {
  grab = startDrag("view", null, null, "grab");
  if (!grab) return;
  setMsg("grab: move the mouse, click to place, Esc to cancel");
}
function grabMove(e) {
  if (grab.x === null) { grab.x = e.clientX; grab.y = e.clientY; return; }
  sendSet(grab.key, dragValue(grab, e.clientX - grab.x, e.clientY - grab.y), grab.group);
}

// ---------------------------------------------------------------- messages from the server

function onMessage(m) {
  switch (m.type) {
    case "state": { const t = performance.now(); onState(m); ed.stateMs = performance.now() - t; break; }
    case "camera": if (!drag && !gizmoDrag) { cam = { origin: m.origin, target: m.target, up: m.up, fov: m.fov }; if (!initialCam) initialCam = structuredClone(cam); drawGizmo(); } break;
    case "status": onStatus(m); break;
    case "error": onError(m); break;
    case "result": onResult(m); break;
    case "fit": onFit(m); break;
    case "aov": $("aov").value = m.aov; break;
  }
}

function setMsg(text) { $("st-msg").textContent = text || ""; }

function onStatus(m) {
  const busy = !!m.compiling;
  $("st-compiling").hidden = !busy;
  $("busy").hidden = !busy;
  $("st-job").textContent = m.job ? `${m.job}…` : "";
  if (m.error && m.error.message) setMsg(`renderer: ${m.error.message}`);
}

const fieldErrors = new Map(); // key -> message
function onError(m) {
  ed.errors.push(m);
  if (m.seq !== null && m.seq !== undefined) pendingInputs.delete(m.seq); // refused: no frame will show it
  // The lights' fields are named env / direction / irradiance in the model's messages.
  const key = ["env", "direction", "irradiance"].includes(m.key) ? `lights.${m.key}` : m.key;
  const slot = key ? document.querySelector(`[data-err-for="${CSS.escape(key)}"]`) : null;
  if (slot) { slot.textContent = m.message; fieldErrors.set(key, m.message); return; }
  if (["name", "path", "type", "parent", "index", "with", "k"].includes(key) || (!key && !m.op)) {
    if (m.op === "fit") { $("fit-err").textContent = m.message; return; }
    $("tree-err").textContent = m.message;
  }
  setMsg(m.message);
}

function clearError(key) {
  fieldErrors.delete(key);
  const slot = document.querySelector(`[data-err-for="${CSS.escape(key)}"]`);
  if (slot) slot.textContent = "";
}

function download(url, name) {
  const a = document.createElement("a");
  a.href = withToken(url); a.download = name || ""; a.hidden = true;
  document.body.append(a); a.click(); a.remove();
}

function onResult(m) {
  ed.results.push(m);
  if (m.op === "export" || m.op === "screenshot") { download(m.url, m.name); setMsg(`${m.name} ready`); }
  else if (m.op === "save" || m.op === "save_as") { setMsg(`saved ${m.file}`); $("saveas-box").hidden = true; }
  else if (m.op === "compare") showCompare(m);
  else if (m.op === "frame_all") frameAll(m.center, m.radius);
  else if (m.op === "fit") {
    const last = (m.loss || []).filter((x) => typeof x === "number").pop();
    setMsg(`fit done: loss ${last !== undefined ? last.toPrecision(3) : "-"}`);
  }
}

function frameAll(center, radius) {
  if (!cam) return;
  const dir = unit(sub(cam.origin, cam.target));
  const b = basis();
  const aspect = imgRect.h / Math.max(1, imgRect.w);
  const half = Math.atan(b.tanh * Math.min(1, aspect)); // the narrower half-angle
  cam.target = center;
  cam.origin = add(center, mul(dir, (radius / Math.sin(half)) * 1.05));
  sendCamera(false);
}

function showCompare(m) {
  const out = $("compare-out");
  out.replaceChildren();
  const table = document.createElement("table");
  const walk = (obj, prefix) => {
    for (const [k, v] of Object.entries(obj || {})) {
      if (v && typeof v === "object" && !Array.isArray(v)) { walk(v, prefix + k + "."); continue; }
      if (Array.isArray(v) && v.length > 6) continue;
      const tr = document.createElement("tr");
      const a = document.createElement("td"), b = document.createElement("td");
      a.textContent = prefix + k;
      b.textContent = typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toPrecision(4)) : JSON.stringify(v);
      tr.append(a, b); table.append(tr);
    }
  };
  walk(m.figures, "");
  out.append(table);
  if (m.sheet) {
    const img = document.createElement("img");
    img.src = withToken(m.sheet); img.alt = "compare sheet: SDF, mesh, difference";
    out.append(img);
  }
}

// ---------------------------------------------------------------- state: tree and panels

let lastCatalogue = "", panelSig = "", treeSig = "";
function onState(st) {
  ed.state = st;
  localValues.clear();
  $("file").textContent = (st.file || "new scene") + (st.dirty ? " *" : "");
  document.title = `${st.file || "new scene"}${st.dirty ? " *" : ""} — sdfcsg edit`;
  $("undo").disabled = !st.can_undo;
  $("redo").disabled = !st.can_redo;
  const cat = JSON.stringify(st.catalogue || {});
  if (cat !== lastCatalogue) { lastCatalogue = cat; fillCatalogue(st.catalogue || {}); }
  // Value edits (a drag: one state per frame) leave the tree and the panel's layout as they are.
  const tsig = JSON.stringify([st.tree, st.selection, cutPath]);
  if (tsig !== treeSig) { treeSig = tsig; renderTree(st); }
  const sig = JSON.stringify([st.selection, st.structure, (st.params || []).map((p) => p.key), (st.fields || []).map((f) => f.key)]);
  if (sig !== panelSig) { panelSig = sig; buildPanel(st); renderFitKeys(); } else updatePanel(st);
  renderLights(st.lights || {});
  const rec = st.recovery;
  $("recovery").hidden = !rec;
  if (rec) $("recovery-text").textContent = `Unsaved work from ${rec.saved || "an earlier session"} was found (${rec.sidecar || "autosave"}).`;
  $("paste").disabled = !cutPath;
  drawGizmo();
}

function fillCatalogue(c) {
  const opts = (sel, items) => { sel.replaceChildren(...items.map((t) => new Option(t, t))); };
  opts($("add-type"), c.primitives || []);
  const wraps = [...(c.booleans || []), ...(c.transforms || []), ...(c.modifiers || [])];
  opts($("wrap-type"), wraps);
}

const samePath = (a, b) => Array.isArray(a) && Array.isArray(b) && a.length === b.length && a.every((v, i) => v === b[i]);
let cutPath = null;

function findNode(node, path) {
  let n = node;
  for (const i of path || []) { if (!n || !n.children) return null; n = n.children[i]; }
  return n;
}
function isBoolean(node) {
  const b = (ed.state && ed.state.catalogue && ed.state.catalogue.booleans) || ["union", "intersection", "difference"];
  return !!node && b.includes(node.type);
}

function renderTree(st) {
  const root = $("tree");
  const focusedPath = document.activeElement && document.activeElement.dataset && document.activeElement.dataset.path;
  root.replaceChildren();
  if (st.tree) root.append(treeItem(st.tree, st));
  if (focusedPath) {
    const el = root.querySelector(`li[data-path="${CSS.escape(focusedPath)}"]`);
    if (el) el.focus();
  }
}

function treeItem(node, st) {
  const li = document.createElement("li");
  li.setAttribute("role", "treeitem");
  li.setAttribute("aria-label", node.label);
  const selected = samePath(node.path, st.selection);
  li.setAttribute("aria-selected", selected ? "true" : "false");
  li.dataset.path = JSON.stringify(node.path);
  li.tabIndex = selected ? 0 : -1;
  if (cutPath && samePath(cutPath, node.path)) li.classList.add("cut");
  const row = document.createElement("div");
  row.className = "item";
  const name = document.createElement("span");
  name.textContent = node.label;
  const type = document.createElement("span");
  type.className = "type";
  type.textContent = node.type + (node.smooth ? " (smooth)" : "");
  row.append(name);
  if (node.label !== node.type) row.append(type);
  if (node.shared) { const s = document.createElement("span"); s.className = "shared"; s.textContent = "shared"; row.append(s); }
  li.append(row);
  row.addEventListener("click", (e) => { e.stopPropagation(); send("select", { path: node.path }); });
  li.draggable = node.path.length > 0;
  li.addEventListener("dragstart", (e) => { e.stopPropagation(); e.dataTransfer.setData("application/x-sdfcsg-path", JSON.stringify(node.path)); });
  if (isBoolean(node)) {
    li.addEventListener("dragover", (e) => { e.preventDefault(); e.stopPropagation(); li.classList.add("drop"); });
    li.addEventListener("dragleave", () => li.classList.remove("drop"));
    li.addEventListener("drop", (e) => {
      e.preventDefault(); e.stopPropagation(); li.classList.remove("drop");
      const src = e.dataTransfer.getData("application/x-sdfcsg-path");
      if (src) send("move", { path: JSON.parse(src), parent: node.path, index: (node.children || []).length }, "edit");
    });
  }
  if (node.children && node.children.length) {
    li.setAttribute("aria-expanded", "true");
    const ul = document.createElement("ul");
    ul.setAttribute("role", "group");
    for (const ch of node.children) ul.append(treeItem(ch, st));
    li.append(ul);
  }
  return li;
}

$("tree").addEventListener("keydown", (e) => {
  const items = [...$("tree").querySelectorAll("li[role=treeitem]")];
  const i = items.indexOf(document.activeElement);
  if (i < 0) return;
  let j = null;
  if (e.key === "ArrowDown") j = Math.min(items.length - 1, i + 1);
  else if (e.key === "ArrowUp") j = Math.max(0, i - 1);
  if (j !== null) {
    e.preventDefault();
    items[j].focus();
    send("select", { path: JSON.parse(items[j].dataset.path) });
  }
});

// Parameter fields: text inputs (decimal keyboard) so that text reaches the model's own checks.
function parseNum(text) {
  const t = String(text).trim();
  const v = Number(t);
  return t !== "" && Number.isFinite(v) ? v : t;
}
const fmt = (v) => (typeof v === "number" ? String(Number(v.toPrecision(6))) : String(v));

function numberInput(label, value, onChange, step = 0.01) {
  const inp = document.createElement("input");
  inp.type = "text"; inp.inputMode = "decimal";
  inp.setAttribute("aria-label", label);
  inp.value = fmt(value);
  inp.dataset.key = label;
  inp.addEventListener("change", () => onChange(parseNum(inp.value)));
  inp.addEventListener("keydown", (e) => {
    if (e.key !== "ArrowUp" && e.key !== "ArrowDown") return;
    const v = Number(inp.value);
    if (!Number.isFinite(v)) return;
    e.preventDefault();
    inp.value = fmt(v + (e.key === "ArrowUp" ? step : -step) * (e.shiftKey ? 10 : 1));
    onChange(Number(inp.value));
  });
  return inp;
}

const srgbEnc = (x) => (x <= 0.0031308 ? 12.92 * x : 1.055 * Math.pow(x, 1 / 2.4) - 0.055);
const srgbDec = (x) => (x <= 0.04045 ? x / 12.92 : Math.pow((x + 0.055) / 1.055, 2.4));
function toHex(rgb) {
  return "#" + rgb.map((v) => Math.round(Math.min(1, Math.max(0, srgbEnc(v))) * 255).toString(16).padStart(2, "0")).join("");
}
function fromHex(hex) {
  return [1, 3, 5].map((i) => Number(srgbDec(parseInt(hex.slice(i, i + 2), 16) / 255).toFixed(4)));
}

// One parameter row. send(value, group) carries the edit; kinds: scalar, vec3, color.
function paramRow(p, sendValue) {
  const row = document.createElement("div");
  row.className = "param";
  const name = document.createElement("span");
  name.className = "name";
  name.textContent = p.name;
  if (ed.state && p.key === ed.state.main) {
    const m = document.createElement("span"); m.className = "main"; m.textContent = "  main size (Alt+wheel in the view)";
    name.append(m);
  }
  row.append(name);
  const err = document.createElement("div");
  err.className = "err"; err.dataset.errFor = p.key; err.setAttribute("role", "alert");
  if (fieldErrors.has(p.key)) err.textContent = fieldErrors.get(p.key);
  if (p.kind === "vec3") {
    const box = document.createElement("div");
    box.className = "vec";
    const inputs = ["x", "y", "z"].map((c, i) => numberInput(`${p.key}.${c}`, p.value[i], () => {
      sendValue(inputs.map((inp) => parseNum(inp.value)), null);
    }, p.step || 0.01));
    box.append(...inputs);
    row.append(box);
  } else if (p.kind === "color") {
    const inp = document.createElement("input");
    inp.type = "color"; inp.setAttribute("aria-label", p.key); inp.dataset.key = p.key;
    inp.value = toHex(p.value);
    let group = null;
    inp.addEventListener("input", () => { if (!group) group = `color-${++groupId}`; sendValue(fromHex(inp.value), group); });
    inp.addEventListener("change", () => { group = null; });
    row.append(inp);
  } else if (typeof p.value === "boolean" || p.kind === "bool") {
    const inp = document.createElement("input");
    inp.type = "checkbox"; inp.setAttribute("aria-label", p.key); inp.checked = !!p.value; inp.dataset.key = p.key;
    inp.addEventListener("change", () => sendValue(inp.checked, null));
    row.append(inp);
  } else if (typeof p.value === "string" || p.kind === "choice") {
    const inp = document.createElement("input");
    inp.type = "text"; inp.setAttribute("aria-label", p.key); inp.value = p.value; inp.dataset.key = p.key;
    inp.addEventListener("change", () => sendValue(inp.value, null));
    row.append(inp);
  } else {
    const inp = numberInput(p.key, p.value, (v) => sendValue(v, null), p.step || 0.01);
    row.append(inp);
    if (p.min !== undefined && p.max !== undefined && p.min !== null && p.max !== null) {
      const range = document.createElement("input");
      range.type = "range"; range.min = p.min; range.max = p.max; range.step = p.step || (p.max - p.min) / 400;
      range.value = p.value;
      range.setAttribute("aria-label", `${p.name} slider`);
      range.dataset.slider = p.key;
      let group = null;
      range.addEventListener("input", () => {
        if (!group) group = `drag-${++groupId}`; // the whole drag is one undo step
        inp.value = fmt(Number(range.value));
        sendValue(Number(range.value), group);
      });
      range.addEventListener("change", () => { group = null; });
      row.append(range);
    }
  }
  row.append(err);
  return row;
}

function buildPanel(st) {
  const params = $("params"), fields = $("fields");
  params.replaceChildren(); fields.replaceChildren();
  const node = st.tree && st.selection ? findNode(st.tree, st.selection) : null;
  $("node-title").textContent = node ? `${node.label} (${node.type})` : "nothing selected";
  $("rename-name").value = node && node.name ? node.name : "";
  for (const p of st.params || []) {
    params.append(paramRow(p, (value, group) => {
      clearError(p.key);
      if (group) sendSet(p.key, value, group);
      else send("set", { key: p.key, value }, "edit");
    }));
  }
  for (const f of st.fields || []) {
    fields.append(paramRow(f, (value) => {
      clearError(f.key);
      send("set_field", { path: st.selection, field: f.name, value }, "edit");
    }));
  }
}

function updatePanel(st) {
  // Same fields: refresh their values, except the one being typed in or dragged.
  for (const p of [...(st.params || []), ...(st.fields || [])]) {
    const set = (label, v) => {
      const el = document.querySelector(`[data-key="${CSS.escape(label)}"]`);
      if (!el || el === document.activeElement || fieldErrors.has(p.key)) return;
      if (el.type === "color") el.value = toHex(v);
      else if (el.type === "checkbox") el.checked = !!v;
      else el.value = fmt(v);
    };
    if (p.kind === "vec3") ["x", "y", "z"].forEach((c, i) => set(`${p.key}.${c}`, p.value[i]));
    else set(p.key, p.value);
    const range = document.querySelector(`[data-slider="${CSS.escape(p.key)}"]`);
    if (range && range !== document.activeElement) range.value = p.value;
  }
}

let lightsSig = "";
function renderLights(l) {
  const sig = JSON.stringify(l);
  if (sig === lightsSig) return;
  lightsSig = sig;
  const box = $("lights");
  if (box.contains(document.activeElement)) return;
  box.replaceChildren();
  const rows = [
    { key: "lights.env", name: "environment", kind: "scalar", value: l.env ?? 0.25, min: 0, max: 2, step: 0.01, field: "env" },
    { key: "lights.direction", name: "direction", kind: "vec3", value: l.direction ?? [-1, -1, -1], field: "direction" },
    { key: "lights.irradiance", name: "irradiance", kind: "scalar", value: l.irradiance ?? 3, min: 0, max: 10, step: 0.05, field: "irradiance" },
  ];
  for (const r of rows) {
    box.append(paramRow(r, (value) => { clearError(r.key); send("lights", { [r.field]: value }, "edit"); }));
  }
}

// ---------------------------------------------------------------- buttons and keys

const sel = () => (ed.state ? ed.state.selection : null);
$("save").onclick = () => {
  if (ed.state && !ed.state.file) { openSaveAs(); return; }
  send("save");
};
function openSaveAs() { $("saveas-box").hidden = false; $("saveas-err").textContent = ""; $("saveas-name").focus(); }
$("save-as").onclick = openSaveAs;
$("saveas-ok").onclick = () => send("save_as", { name: $("saveas-name").value.trim() });
$("saveas-name").addEventListener("keydown", (e) => { if (e.key === "Enter") $("saveas-ok").click(); });
$("saveas-cancel").onclick = () => { $("saveas-box").hidden = true; };
$("undo").onclick = () => send("undo", {}, "edit");
$("redo").onclick = () => send("redo", {}, "edit");
$("export").onclick = () => send("export", { format: $("export-format").value, edge_length: parseNum($("export-edge").value) });
$("screenshot").onclick = () => send("screenshot");
$("compare").onclick = () => { $("compare-out").textContent = "comparing…"; send("compare"); };
$("add").onclick = () => {
  const node = ed.state && sel() ? findNode(ed.state.tree, sel()) : null;
  send("add", { type: $("add-type").value, parent: isBoolean(node) ? sel() : null }, "add");
};
$("wrap").onclick = () => {
  if (!sel()) { $("tree-err").textContent = "select a node to wrap"; return; }
  $("tree-err").textContent = "";
  send("wrap", { path: sel(), type: $("wrap-type").value, k: parseNum($("wrap-k").value), with: "sphere" }, "add");
};
$("delete").onclick = () => { if (sel()) send("delete", { path: sel() }, "add"); };
$("duplicate").onclick = () => { if (sel()) send("duplicate", { path: sel() }, "add"); };
$("cut").onclick = () => { if (sel()) { cutPath = sel(); $("paste").disabled = false; renderTree(ed.state); } };
$("paste").onclick = () => {
  if (!cutPath || !sel()) return;
  const node = findNode(ed.state.tree, sel());
  if (!isBoolean(node)) { $("tree-err").textContent = "paste into a union, intersection or difference"; return; }
  send("move", { path: cutPath, parent: sel(), index: (node.children || []).length }, "add");
  cutPath = null; $("paste").disabled = true;
};
$("rename").onclick = () => { if (sel()) { $("tree-err").textContent = ""; send("rename", { path: sel(), name: $("rename-name").value.trim() }); } };
$("rename-name").addEventListener("keydown", (e) => { if (e.key === "Enter") $("rename").click(); });
$("restore").onclick = () => send("restore", {}, "add");
$("discard").onclick = () => send("discard_recovery");
$("aov").onchange = () => send("aov", { aov: $("aov").value }, "edit");
$("resolution").onchange = sendResize;

const typing = () => {
  const a = document.activeElement;
  return a && (a.tagName === "INPUT" || a.tagName === "SELECT" || a.tagName === "TEXTAREA") && a.type !== "range";
};
document.addEventListener("keydown", (e) => {
  const mod = e.ctrlKey || e.metaKey;
  const k = e.key.toLowerCase();
  if (mod && k === "s") { e.preventDefault(); $("save").click(); return; }
  if (typing()) return; // text fields keep their own undo and keys
  if (mod && k === "z") { e.preventDefault(); send(e.shiftKey ? "redo" : "undo", {}, "edit"); }
  else if (mod && k === "y") { e.preventDefault(); send("redo", {}, "edit"); }
  else if (mod && k === "x") { e.preventDefault(); $("cut").click(); }
  else if (mod && k === "v") { e.preventDefault(); $("paste").click(); }
  else if (mod) return;
  else if (e.key === "Delete" || e.key === "Backspace") { if (sel()) { e.preventDefault(); $("delete").click(); } }
  else if (k === "f") { e.preventDefault(); send("frame_all"); }
  else if (k === "g") { e.preventDefault(); startGrab(); }
  else if (e.key === "Escape") {
    if (grab) { sendSet(grab.key, grab.start, grab.group); grab = null; setMsg(""); }
    else if (sel()) send("select", { path: null });
  }
});

// ---------------------------------------------------------------- fit

const fitTargets = []; // {id, name, camera}
const fitKeys = new Set();
$("fit-files").addEventListener("change", async () => {
  $("fit-err").textContent = "";
  for (const f of $("fit-files").files) {
    try {
      const r = await fetch(withToken("/upload"), { method: "POST", body: f });
      const j = await r.json();
      if (!r.ok) throw new Error(j.error || r.statusText);
      fitTargets.push({ id: j.id, name: f.name, camera: "view" });
    } catch (err) { $("fit-err").textContent = `${f.name}: ${err.message}`; }
  }
  $("fit-files").value = "";
  renderTargets();
});
function renderTargets() {
  const ul = $("fit-targets");
  ul.replaceChildren(...fitTargets.map((t, i) => {
    const li = document.createElement("li");
    const s = document.createElement("select");
    s.setAttribute("aria-label", `camera of ${t.name}`);
    s.append(new Option("this view", "view"), new Option("scene camera", "scene"));
    s.value = t.camera;
    s.onchange = () => { t.camera = s.value; };
    const rm = document.createElement("button");
    rm.type = "button"; rm.textContent = "×"; rm.setAttribute("aria-label", `remove ${t.name}`);
    rm.onclick = () => { fitTargets.splice(i, 1); renderTargets(); };
    li.append(`${t.name} `, s, rm);
    return li;
  }));
}
function renderFitKeys() {
  const box = $("fit-keys");
  const st = ed.state;
  const keys = new Set([...fitKeys, ...((st && st.params) || []).filter((p) => p.kind !== "color").map((p) => p.key)]);
  box.replaceChildren(...[...keys].map((k) => {
    const lab = document.createElement("label");
    const cb = document.createElement("input");
    cb.type = "checkbox"; cb.checked = fitKeys.has(k); cb.setAttribute("aria-label", `fit ${k}`);
    cb.onchange = () => { if (cb.checked) fitKeys.add(k); else fitKeys.delete(k); };
    lab.append(cb, ` ${k}`);
    return lab;
  }));
}
$("fit").onclick = () => {
  $("fit-err").textContent = "";
  ed.fit = [];
  drawLoss();
  send("fit_start", {
    keys: [...fitKeys], iterations: parseNum($("fit-iterations").value), lr: parseNum($("fit-lr").value),
    targets: fitTargets.map((t) => ({ image: t.id, camera: t.camera })),
  });
};
$("stop").onclick = () => send("fit_stop");
function onFit(m) {
  if (m.running === true) { $("stop").disabled = false; $("fit").disabled = true; ed.fit = []; }
  if (m.running === false) { $("stop").disabled = true; $("fit").disabled = false; }
  if (typeof m.loss === "number") { ed.fit.push([m.iteration, m.loss]); drawLoss(); }
}
function drawLoss() {
  const c = $("loss"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  if (ed.fit.length < 2) return;
  const ls = ed.fit.map((p) => Math.log10(Math.max(p[1], 1e-12)));
  const lo = Math.min(...ls), hi = Math.max(...ls), n = ed.fit.length;
  g.strokeStyle = "#6aa0ff"; g.beginPath();
  ls.forEach((l, i) => {
    const x = (i / (n - 1)) * (c.width - 4) + 2, y = c.height - 2 - ((l - lo) / Math.max(1e-9, hi - lo)) * (c.height - 4);
    if (i) g.lineTo(x, y); else g.moveTo(x, y);
  });
  g.stroke();
}

ed.send = send; // for scripts: the same path as the page's own controls
connect();
