// Terrain properties from images (doc 001, issue 16): the terrain panel of the session page.
//
// * predicted class / ground reaction score / confidence overlay on the camera image (toggle, opacity);
// * the ground reaction score of the run's stances (computed on demand, drawn under the timeline);
// * the sec. III-E cost grid (a job), shown as a layer of the 3D view; "plan path": the next two
//   clicks in the 3D view are start and goal, the Dijkstra path is drawn in 3D;
// * "train terrain model": the chosen sessions' current transitions -> propagate -> train (a job);
//   the new model appears in the model list.
// Sessions without camera images / without foot forces get a message instead of empty controls.
import { $, api, cameraOverlay, el, fmt, followJob as libFollowJob, page, sidPath } from "./lib.js";

const S = { base: "", status: null, overlay: false, kind: "class", opacity: 0.6, model: "", planning: null, start: null,
            cameras: [], lastClickSeen: null };

function frameNow() { return page.get().frame || 0; }

function say(msg, err = false) {
  const s = $("#tr-status");
  if (s) { s.textContent = msg; s.classList.toggle("error", !!err); }
}

function followJob(id, label) {
  return libFollowJob(id, label, (j) => say(`${label}: ${j.status}${j.progress !== undefined && j.progress !== null ? ` ${Math.round(100 * j.progress)} %` : ""}`));
}

// ------------------------------------------------------------------ overlay on the camera image
function updateOverlay() {
  cameraOverlay("tr-overlay", S.cameras, frameNow(), S.overlay && !!S.model, (cam, m) =>
    `${S.base}/terrain/overlay/${encodeURIComponent(cam.name)}/${m}.png?${new URLSearchParams({ kind: S.kind, model: S.model, opacity: String(S.opacity) })}`);
}

// ------------------------------------------------------------------ ground reaction score signal
function strip() {
  // the score under the timeline (after the label bands): click = go to that frame
  let cv = $("#tr-grs-plot");
  if (!cv) {
    const anchor = $("#timeline-bands");
    if (!anchor) return null;
    cv = el("canvas", { id: "tr-grs-plot", title: "ground reaction score per frame (click: go there)", style: "width:100%;height:70px;display:block" });
    cv.addEventListener("click", (e) => {
      const r = cv.getBoundingClientRect();
      page.seek(Math.floor(((e.clientX - r.left) / r.width) * (page.get().nFrames || 1)));
    });
    anchor.after(cv);
  }
  return cv;
}

function drawSignal(sig) {
  const cv = strip();
  if (!cv) return;
  cv.hidden = false;
  const w = (cv.width = cv.clientWidth || 300), h = (cv.height = 70);
  const g = cv.getContext("2d");
  g.clearRect(0, 0, w, h);
  const t = sig.t, s = sig.score, T = t[t.length - 1] || 1;
  g.strokeStyle = "#8fd18f"; g.beginPath();
  let pen = false;
  for (let i = 0; i < t.length; i++) {
    if (s[i] === null) { pen = false; continue; }
    const x = (t[i] / T) * w, y = h / 2 - (s[i] / 3) * (h / 2);
    if (pen) g.lineTo(x, y); else g.moveTo(x, y);
    pen = true;
  }
  g.stroke();
  const k = frameNow(), n = page.get().nFrames || 1;
  g.strokeStyle = "#fff"; g.beginPath(); g.moveTo((k / n) * w, 0); g.lineTo((k / n) * w, h); g.stroke();
  $("#tr-grs-info").textContent = `ground reaction score of ${sig.stances.length} stances, drawn under the timeline (standardised per leg and direction; high = rigid)`;
  S.signal = sig;
}

async function loadSignal(compute) {
  try {
    if (compute) {
      const j = await api(`${S.base}/terrain/ground-reaction`, { method: "POST" });
      const done = await followJob(j.job_id, "ground reaction score");
      const sep = done.result && done.result.separation;
      if (sep) say(`ground reaction score: η² = ${fmt(sep.eta2, 3)} between the true materials (${sep.order.join(" < ")})`);
    }
    drawSignal(await api(`${S.base}/terrain/ground-reaction`));
  } catch (e) { if (compute) say(e.message, true); }
}

// ------------------------------------------------------------------ cost grid and planning
async function buildCostmap() {
  try {
    const j = await api(`${S.base}/terrain/costmap`, { method: "POST", body: { model: S.model || null } });
    const done = await followJob(j.job_id, "cost grid");
    say(`cost grid: ${done.result.observed_cells} observed cells of ${done.result.shape.join(" x ")} (${fmt(done.result.seconds, 1)} s)`);
    $("#tr-show-grid").checked = true;
    await showGrid(true);
  } catch (e) { say(e.message, true); }
}

async function showGrid(visible) {
  try {
    const r = await api(`${S.base}/terrain/costmap/show`, { method: "POST", body: { tab_id: page.get().tabId, model: S.model || null, visible } });
    if (visible) say(`cost grid in the 3D view: ${r.costgrid} cells (green cheap .. red costly)`);
  } catch (e) { say(e.message, true); $("#tr-show-grid").checked = false; }
}

function startPlanning() {
  S.planning = "start"; S.start = null;
  say("plan path: click the start point in the 3D view");
}

async function onClick(rep) {
  if (!S.planning || !rep || !rep.hit) return;
  const p = rep.hit.point;
  if (S.planning === "start") {
    S.start = p; S.planning = "goal";
    say(`plan path: start (${fmt(p[0], 2)}, ${fmt(p[1], 2)}); now click the goal`);
    return;
  }
  S.planning = null;
  try {
    const r = await api(`${S.base}/terrain/plan`, { method: "POST", body: { start: S.start.slice(0, 2), goal: p.slice(0, 2), model: S.model || null, tab_id: page.get().tabId } });
    $("#tr-path").textContent = `path: ${r.path.length} cells, ${fmt(r.length_m, 2)} m, cost ${fmt(r.cost, 2)} (drawn in the 3D view)`;
    say("path planned");
  } catch (e) { say(e.message, true); }
}

// ------------------------------------------------------------------ models and training
function fillModels(models) {
  const sel = $("#tr-model");
  const keep = S.model;
  sel.replaceChildren(...models.map((m) => el("option", { value: m.id }, `${m.name} (${m.origin})`)));
  if (models.some((m) => m.id === keep)) sel.value = keep;
  S.model = sel.value || "";
  $("#tr-no-model").hidden = models.length > 0;
}

async function train() {
  const names = ($("#tr-train-sessions").value || "").split(",").map((s) => s.trim()).filter(Boolean);
  try {
    const j = await api("/api/terrain/train", { method: "POST", body: { sessions: names, max_steps: Number($("#tr-train-steps").value) || 200 } });
    await followJob(j.job_id, "train terrain model");
    const st = await api(`${S.base}/terrain`);
    fillModels(st.models);
    const made = st.models.find((m) => j.out.endsWith(m.name));
    if (made) { $("#tr-model").value = made.id; S.model = made.id; updateOverlay(); }
    say(`trained ${made ? made.name : j.out}: it is in the model list`);
  } catch (e) { say(e.message, true); }
}

// ------------------------------------------------------------------ mount
async function init(pg) {
  const root = $("#terrain-panel");
  if (!root) return;
  S.base = `/api/sessions/${sidPath(pg.sessionId)}`;
  S.cameras = pg.session.cameras || [];
  let st;
  try { st = await api(`${S.base}/terrain`); } catch (e) { root.replaceChildren(el("p", { class: "error" }, e.message)); return; }
  S.status = st;
  const msgs = st.messages.map((m) => el("p", { class: "tr-message muted" }, m));
  const kids = [el("h3", {}, "terrain properties (doc 001)"), ...msgs];
  if (st.has_images) {
    kids.push(
      el("div", {}, "model ", el("select", { id: "tr-model", onchange: (e) => { S.model = e.target.value; updateOverlay(); } })),
      el("p", { id: "tr-no-model", class: "muted", hidden: true }, "no terrain model yet: train one below (or scripts/train_models.sh)"),
      el("div", {},
        el("label", {}, el("input", { type: "checkbox", id: "tr-overlay-on", onchange: (e) => { S.overlay = e.target.checked; updateOverlay(); } }), " overlay"),
        " ", el("select", { id: "tr-kind", onchange: (e) => { S.kind = e.target.value; updateOverlay(); } },
          el("option", { value: "class" }, "class"), el("option", { value: "score" }, "ground reaction score"),
          el("option", { value: "confidence" }, "confidence")),
        " opacity ", el("input", { type: "range", id: "tr-opacity", min: "0", max: "1", step: "0.05", value: String(S.opacity),
          onchange: (e) => { S.opacity = Number(e.target.value); updateOverlay(); } })),
      el("div", {},
        el("button", { id: "tr-costmap", onclick: buildCostmap }, "build cost grid"),
        el("label", {}, el("input", { type: "checkbox", id: "tr-show-grid", onchange: (e) => showGrid(e.target.checked) }), " cost grid in 3D"),
        " ", el("button", { id: "tr-plan", onclick: startPlanning }, "plan path (click start, goal)")),
      el("div", { id: "tr-path", class: "muted" }),
      el("details", {}, el("summary", {}, "train terrain model"),
        el("div", {}, "sessions ", el("input", { id: "tr-train-sessions", value: pg.sessionId, size: 30 })),
        el("div", {}, "steps ", el("input", { id: "tr-train-steps", type: "number", value: "200", min: "1" }),
          " ", el("button", { id: "tr-train", onclick: train }, "train terrain model")),
        el("div", { class: "muted" }, "uses the sessions' current transitions: propagate -> ground reaction score -> train")));
  }
  if (st.has_forces) {
    kids.push(el("div", {}, el("button", { id: "tr-grs", onclick: () => loadSignal(true) }, "ground reaction score"),
      " ", el("span", { id: "tr-grs-info", class: "muted" })));
  }
  kids.push(el("div", { id: "tr-status", class: "muted" }));
  root.replaceChildren(...kids);
  if (st.has_images) fillModels(st.models);
  if (st.has_forces && st.ground_reaction) loadSignal(false);
  page.watch("frame", () => { updateOverlay(); if (S.signal) drawSignal(S.signal); });
  page.watch("lastClick", (rep) => onClick(rep));
  const cs = $("#camera-select"); if (cs) cs.addEventListener("change", updateOverlay);
  const ck = $("#camera-kind"); if (ck) ck.addEventListener("change", updateOverlay);
  root.dataset.ready = "1";
}

page.when((pg) => pg.session, init);
