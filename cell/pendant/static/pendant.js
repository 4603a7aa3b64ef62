// Teach pendant page. Talks only to the pendant server (/api/...), which is a Zenoh client of the
// cell service; state, progress and results arrive as server-sent events (/api/events).
// Every POST carries the session's CSRF token (X-CSRF-Token, from /api/session); a 401 goes
// back to the login page.
"use strict";

// The pipeline stages, from the server (/api/config "stages": cell/pipeline/stages.py STAGES).
let JOB_STATES = [];
const $ = (id) => document.getElementById(id);
const ui = {
  state: null, held: false, objects: [], demos: [], models: {}, draft: null,
  scene: null, grasp: null, contact: null, job: null, runBusy: false, nextJob: null,
  user: null, csrf: null, control: null,
};

function newJobId() {
  const r = (crypto.getRandomValues(new Uint32Array(2))).reduce((s, x) => s + x.toString(16).padStart(8, "0"), "");
  return "pendant-" + r.slice(0, 12);
}

function say(text, kind) {
  const m = $("message");
  m.textContent = text;
  m.className = "message " + (kind || "");
}

async function api(path, body) {
  const opt = body === undefined ? {credentials: "same-origin"} : {
    method: "POST", credentials: "same-origin", body: JSON.stringify(body),
    headers: {"Content-Type": "application/json", "X-CSRF-Token": ui.csrf || ""}};
  let r;
  try {
    r = await fetch(path, opt);
  } catch (e) {
    const err = new Error("The pendant server does not answer. Check the network and reload the page.");
    err.code = "offline";
    throw err;
  }
  const data = await r.json().catch(() => ({}));
  if (r.status === 401 && path !== "/api/login") {
    window.location.assign("/login");
    const err = new Error(data.message || "Log in first.");
    err.code = "login_required";
    throw err;
  }
  if (!r.ok) {
    const err = new Error(data.message || ("request failed (" + r.status + ")"));
    err.code = data.error;
    throw err;
  }
  return data;
}

// --- state, progress, results ------------------------------------------------------------
function showState(s) {
  ui.state = s.state; ui.held = !!s.held;
  const el = $("state");
  el.textContent = s.state;
  el.className = "state " + s.state;
  $("held").hidden = !s.held;
  const busy = JOB_STATES.includes(s.state);
  $("run").disabled = ui.runBusy || busy || s.state !== "idle";
  $("teach-hand").disabled = s.state !== "idle";
  $("preview-contact").disabled = false;
  if (s.state === "fault" && s.detail && s.detail.message) {
    say("The cell is in fault: " + s.detail.message + ". Abort, then reset.", "error");
  }
  if (s.previous === "teach" && s.state === "idle") loadDemos();
  showControl(s.control);
}

function showControl(c) {
  // the state payload's control: {mode, owner, since}; owner "pendant:<operator>" for a pendant login
  ui.control = c || null;
  const el = $("control");
  if (!c || !c.mode) {
    el.textContent = "not set";
    el.className = "control";
    return;
  }
  const mine = ui.user && (c.owner === "pendant:" + ui.user || c.owner === ui.user);
  const since = c.since ? " since " + new Date(1000 * c.since).toLocaleTimeString() : "";
  el.textContent = c.mode + " · " + (c.owner || "nobody") + since;
  el.className = "control " + (mine ? "mine" : "other");
  el.title = mine ? "This pendant (you) has control" : "Another station has control: only it may start motion";
}

function showProgress(p) {
  if (!ui.job || p.job !== ui.job) return;
  const pct = Math.round(p.percent);
  $("progress").value = pct;
  $("progress").textContent = pct + "%";
  $("progress-text").textContent = pct + "% · " + p.stage + (p.message ? " · " + p.message : "");
}

async function showResult(r) {
  if (!ui.job || r.job !== ui.job) return;
  ui.runBusy = false;
  ui.nextJob = newJobId();
  if (r.status === "succeeded") {
    $("progress").value = 100;
    $("progress-text").textContent = "100% · done";
  }
  say(r.plain || ("Job " + r.job + " " + r.status), r.status === "succeeded" ? "notice" : "error");
  $("job").textContent = "Job " + r.job + ": " + r.status +
    (r.timings && r.timings.total_ms ? " in " + (r.timings.total_ms / 1000).toFixed(1) + " s" : "");
  try {
    const j = await api("/api/jobs/" + encodeURIComponent(r.job));
    if (j.grasp) { ui.grasp = j.grasp; draw(); }
  } catch (e) { /* the result is shown already */ }
  if (ui.state) showState({state: ui.state, held: ui.held, control: ui.control});
}

function connectEvents() {
  const es = new EventSource("/api/events");
  es.addEventListener("state", (e) => showState(JSON.parse(e.data)));
  es.addEventListener("progress", (e) => showProgress(JSON.parse(e.data)));
  es.addEventListener("result", (e) => showResult(JSON.parse(e.data)));
  es.addEventListener("notice", (e) => {
    const n = JSON.parse(e.data);
    say(n.message, "error");
    if (n.logout) { es.close(); window.location.assign("/login"); }
  });
  es.onerror = () => {
    $("state").textContent = "disconnected"; $("state").className = "state fault";
    if (es.readyState === EventSource.CLOSED) {  // refused (e.g. the login expired): check, then retry
      api("/api/session").then(() => setTimeout(connectEvents, 2000)).catch(() => {});
    }
  };
}

// --- lists and camera --------------------------------------------------------------------
async function loadObjects() {
  ui.objects = await api("/api/objects");
  const sel = $("object");
  sel.innerHTML = "";
  for (const o of ui.objects) sel.add(new Option(o.id + (o.in_view ? " (in view)" : ""), o.id));
  const inView = ui.objects.find((o) => o.in_view);
  if (inView) sel.value = inView.id;
}

async function loadDemos(select) {
  ui.demos = await api("/api/demos");
  const sel = $("demo-select");
  const keep = select || sel.value;
  sel.innerHTML = "";
  sel.add(new Option("— choose a demonstration —", ""));
  for (const d of ui.demos) sel.add(new Option(d.id + " (" + d.kind + ", " + d.object + ")", d.id));
  if (keep && ui.demos.some((d) => d.id === keep)) sel.value = keep;
}

function refreshCamera() {
  $("camera").src = "/api/camera.png?t=" + Date.now();
}

function fitCameraOverlay() {
  // the hand's pixel coordinates are the camera's own: the overlay takes the picture's size
  const img = $("camera");
  if (!img.naturalWidth) return;
  $("camera-overlay").setAttribute("viewBox", "0 0 " + img.naturalWidth + " " + img.naturalHeight);
  img.parentElement.style.aspectRatio = img.naturalWidth + " / " + img.naturalHeight;
}

function drawHandOnCamera(px) {
  const svg = $("camera-overlay");
  svg.innerHTML = "";
  if (!px) return;
  const bones = [[0,1],[1,2],[2,3],[3,4],[0,5],[5,6],[6,7],[7,8],[5,9],[9,10],[10,11],[11,12],
                 [9,13],[13,14],[14,15],[15,16],[13,17],[0,17],[17,18],[18,19],[19,20]];
  let s = "";
  for (const [a, b] of bones) {
    s += `<line x1="${px[a][0]}" y1="${px[a][1]}" x2="${px[b][0]}" y2="${px[b][1]}" stroke="#2b6cb0" stroke-width="3"/>`;
  }
  for (const p of px) s += `<circle cx="${p[0]}" cy="${p[1]}" r="3.5" fill="#ebf8ff" stroke="#2b6cb0"/>`;
  svg.innerHTML = s;
}

// --- the 3-D view ---------------------------------------------------------------------------
async function model(oid) {
  if (!ui.models[oid]) ui.models[oid] = await api("/api/objects/" + encodeURIComponent(oid));
  return ui.models[oid];
}

function lineTrace(segs, name, color, width) {
  const x = [], y = [], z = [];
  for (const p of segs) { x.push(p ? p[0] : null); y.push(p ? p[1] : null); z.push(p ? p[2] : null); }
  return {type: "scatter3d", mode: "lines", name, x, y, z, line: {color, width}, hoverinfo: "skip"};
}

function pts(list, name, color, size) {
  return {type: "scatter3d", mode: "markers", name, x: list.map((p) => p[0]), y: list.map((p) => p[1]),
          z: list.map((p) => p[2]), marker: {color, size}, hoverinfo: "skip"};
}

async function draw() {
  const oid = (ui.scene && ui.scene.object) || $("object").value;
  if (!oid) return;
  const m = await model(oid);
  const traces = [{type: "scatter3d", mode: "markers", name: "object", x: m.points.map((p) => p[0]),
                   y: m.points.map((p) => p[1]), z: m.points.map((p) => p[2]),
                   marker: {color: "#a0aec0", size: 2.2}, hovertemplate: "click to mark<extra></extra>"}];
  const sc = ui.scene;
  const cap = [];
  if (sc) {
    if (sc.contact && sc.contact.length) traces.push(pts(sc.contact, "contact region", "#e53e3e", 3.5));
    if (sc.hand_plane) {
      const c = sc.hand_plane;
      traces.push({type: "mesh3d", name: "hand plane", x: c.map((p) => p[0]), y: c.map((p) => p[1]),
                   z: c.map((p) => p[2]), i: [0, 0], j: [1, 2], k: [2, 3], color: "#4299e1", opacity: 0.35,
                   hoverinfo: "skip"});
    }
    if (sc.hand) traces.push(lineTrace(sc.hand, "hand", "#2b6cb0", 4));
    if (sc.approach) {
      const a = sc.approach;
      traces.push(lineTrace([a.tail, a.tip], "approach", "#ecc94b", 10));
      traces.push({type: "cone", name: "approach", x: [a.tip[0]], y: [a.tip[1]], z: [a.tip[2]],
                   u: [a.direction[0]], v: [a.direction[1]], w: [a.direction[2]], sizemode: "absolute",
                   sizeref: 0.025, anchor: "tip", showscale: false, colorscale: [[0, "#ecc94b"], [1, "#ecc94b"]],
                   hoverinfo: "skip"});
    }
  }
  const g = ui.grasp || (sc && sc.grasp);
  if (g && g.segments && g.segments.length) {
    traces.push(lineTrace(g.segments, "grasp", "#2f855a", 5));
    cap.push(g.label);
  } else if (g && g.message) {
    cap.push("No grasp preview: " + g.message);
  }
  if (ui.contact) traces.push(pts([ui.contact], "marked point", "#000", 6));
  const L = Math.max(...m.extents) * 0.5 + 0.1;
  const ax = (t) => ({title: t, range: [-L, L], backgroundcolor: "#f7fafc", showspikes: false});
  const view = $("view3d");
  const cam = view.layout && view.layout.scene && view.layout.scene.camera;
  const layout = {margin: {l: 0, r: 0, t: 0, b: 0}, showlegend: false, uirevision: "keep",
                  scene: {xaxis: ax("x [m]"), yaxis: ax("y [m]"), zaxis: ax("z [m]"), aspectmode: "cube",
                          camera: cam || {eye: {x: 1.3, y: -1.3, z: 0.9}}}};
  await Plotly.react(view, traces, layout, {displaylogo: false, responsive: true});
  if (!view._pendantClick) {
    view.on("plotly_click", (ev) => {
      const p = ev.points && ev.points[0];
      if (!p || !p.data || p.data.name !== "object") return;
      ui.contact = [p.x, p.y, p.z];
      $("contact-point").value = ui.contact.map((v) => (1000 * v).toFixed(1)).join(", ");
      say("Contact point marked. Choose the radius and approach, then press Preview.", "notice");
      draw();
    });
    view._pendantClick = true;
  }
  $("view-caption").textContent = cap.join(" · ") || "Drag to rotate, scroll to zoom, click the object to mark a contact.";
}

function viewApproach() {
  // from the eye towards the centre of the view (the axes share one scale: aspectmode cube)
  const v = $("view3d");
  const eye = (v._fullLayout && v._fullLayout.scene && v._fullLayout.scene.camera.eye) || {x: 1.3, y: -1.3, z: 0.9};
  const n = Math.hypot(eye.x, eye.y, eye.z);
  return [-eye.x / n, -eye.y / n, -eye.z / n];
}

function parsePoint(text) {
  const v = text.split(/[ ,;]+/).filter((s) => s.length).map(Number);
  if (v.length !== 3 || v.some((x) => !Number.isFinite(x))) return null;
  return v.map((x) => x / 1000);
}

// --- teach ----------------------------------------------------------------------------------
function showReview(rep) {
  ui.draft = rep.draft;
  ui.scene = rep.scene;
  ui.grasp = null;
  const s = rep.scene.summary || {};
  const lines = [(rep.scene.kind === "hand" ? "Hand demonstration" : "Marked contact") + " on " + rep.object + ":",
                 s.contact_points + " contact points (red), approach " + JSON.stringify(s.approach) + " (yellow)"];
  if (s.aperture_mm) lines.push("hand opening " + s.aperture_mm + " mm; hand plane in blue");
  if (s.elevation_deg !== undefined) lines.push("approach " + s.elevation_deg + "° to the surface");
  if (rep.scene.grasp) lines.push(rep.scene.grasp.label + (rep.scene.grasp.message ? ": " + rep.scene.grasp.message : ""));
  lines.push("Accept to store it in the cell, or Redo.");
  $("review-summary").textContent = lines.join("\n");
  $("accept").disabled = false;
  $("redo").disabled = false;
  draw();
}

function clearReview(text) {
  ui.draft = null;
  $("accept").disabled = true;
  $("redo").disabled = true;
  $("review-summary").textContent = text || "Nothing to review yet.";
}

async function guarded(button, fn) {
  if (button.dataset.busy) return;
  button.dataset.busy = "1";
  const was = button.disabled;
  button.disabled = true;
  try { await fn(); } catch (e) { say(e.message, "error"); } finally {
    delete button.dataset.busy;
    button.disabled = was;
    if (ui.state) showState({state: ui.state, held: ui.held, control: ui.control});
    if (!ui.draft) { $("accept").disabled = true; $("redo").disabled = true; }
  }
}

async function teachHand() {
  say("Capturing the hand from the camera…", "");
  const rep = await api("/api/teach/hand", {object: $("object").value, grasp: $("hand-grasp").value});
  drawHandOnCamera(rep.hand_px);
  ui.contact = null;
  showReview(rep);
  say("Hand demonstration captured. Check the 3-D view, then Accept or Redo.", "notice");
}

async function previewContact() {
  const txt = $("contact-point").value.trim();
  const center = txt ? parsePoint(txt) : null;
  if (txt && !center) {
    // the example is a point of the object's own model, so it is valid to paste
    const m = await model($("object").value);
    const ex = m.points[0].map((v) => (1000 * v).toFixed(1)).join(", ");
    throw new Error("The contact point must be three numbers in mm, e.g. " + ex + ".");
  }
  const mode = $("approach").value;
  const approach = mode === "from_view" ? viewApproach() : mode;
  const radius = Number($("radius").value) / 1000;
  const rep = await api("/api/teach/contact", {object: $("object").value, center, radius, approach});
  if (center) ui.contact = center;
  drawHandOnCamera(null);
  showReview(rep);
  say("Contact region previewed. Check the 3-D view, then Accept or Redo.", "notice");
}

async function accept() {
  const rep = await api("/api/teach/accept", {draft: ui.draft, name: $("demo-name").value});
  clearReview("Stored as '" + rep.demo + "'. Select it below and run.");
  await loadDemos(rep.demo);
  ui.scene = rep.scene;
  draw();
  say(rep.notice, "notice");
}

async function redo() {
  const rep = await api("/api/teach/redo", {draft: ui.draft});
  clearReview();
  ui.scene = null; ui.contact = null; ui.grasp = null;
  $("contact-point").value = "";
  drawHandOnCamera(null);
  draw();
  say(rep.notice, "notice");
}

async function selectDemo() {
  const id = $("demo-select").value;
  if (!id) return;
  const rep = await api("/api/demos/" + encodeURIComponent(id));
  ui.scene = rep.scene; ui.grasp = null; ui.contact = null;
  draw();
}

// --- run and commands -------------------------------------------------------------------------
async function run() {
  // the page's own double-click guard; the server dedupes the job id as well
  if (ui.runBusy) return;
  ui.runBusy = true;
  $("run").disabled = true;
  const job = ui.nextJob || (ui.nextJob = newJobId());
  const demo = $("demo-select").value;
  const d = ui.demos.find((x) => x.id === demo);
  try {
    const rep = await api("/api/run", {demo, object: d ? d.object : "", job});
    ui.job = rep.job;
    $("progress").value = 0;
    $("progress-text").textContent = "0% · queued";
    $("job").textContent = "Job " + rep.job + ": " + rep.status;
    say(rep.notice, "notice");
  } catch (e) {
    ui.runBusy = false;
    if (e.code !== "job_already_running") ui.nextJob = newJobId();
    say(e.message, "error");
  } finally {
    if (ui.state) showState({state: ui.state, held: ui.held, control: ui.control});
  }
}

async function takeControl() {
  try {
    const rep = await api("/api/control", {mode: "local"});
    if (rep.control) showControl(rep.control);
    say(rep.notice, "notice");
  } catch (e) {
    say(e.message, "error");
  }
}

async function logout() {
  try { await api("/api/logout", {}); } catch (e) { /* going to the login page either way */ }
  window.location.assign("/login");
}

async function command(name) {
  try {
    const rep = await api("/api/cmd/" + name, {});
    say(rep.notice, "notice");
  } catch (e) {
    say(e.message, "error");
  }
}

// --- start ------------------------------------------------------------------------------------
window.addEventListener("DOMContentLoaded", async () => {
  ui.nextJob = newJobId();
  try {
    const sess = await api("/api/session");
    ui.user = sess.user; ui.csrf = sess.csrf;
    $("operator").textContent = sess.user ? "Operator " + sess.user : "no login (loopback only)";
    $("logout").hidden = !sess.login;
  } catch (e) {
    say(e.message, "error");
    return;
  }
  $("take-control").addEventListener("click", takeControl);
  $("logout").addEventListener("click", logout);
  for (const c of ["stop", "abort", "reset"]) $(c).addEventListener("click", () => command(c));
  $("run").addEventListener("click", run);
  $("teach-hand").addEventListener("click", () => guarded($("teach-hand"), teachHand));
  $("preview-contact").addEventListener("click", () => guarded($("preview-contact"), previewContact));
  $("accept").addEventListener("click", () => guarded($("accept"), accept));
  $("redo").addEventListener("click", () => guarded($("redo"), redo));
  $("demo-select").addEventListener("change", () => selectDemo().catch((e) => say(e.message, "error")));
  $("camera").addEventListener("load", fitCameraOverlay);
  $("object").addEventListener("change", () => { ui.scene = null; ui.grasp = null; ui.contact = null; draw(); });
  try {
    const cfg = await api("/api/config");
    JOB_STATES = cfg.stages.map((st) => st.name);
    connectEvents();  // after the stage list is known: the first state event needs it
    $("radius").value = Math.round(cfg.default_radius * 1000);
    await loadObjects();
    await loadDemos();
    refreshCamera();
    await draw();
    say("Ready. Teach a grasp, or choose a stored demonstration and run it.", "");
    document.body.dataset.ready = "1";
  } catch (e) {
    say(e.message, "error");
  }
});
