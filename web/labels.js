// Terrain labelling on the session page (doc 001 sec. II-B1): replay the run and press 1-9 to
// insert "from now on, class k" at the current frame (at any playback speed). The timeline shows
// the classes as coloured bands; click a boundary to select it, drag it, or nudge it with
// , / . (one frame) and < / > (one second); Delete removes it; the class menu changes it.
// ctrl+z / ctrl+shift+z undo / redo (server-side history: survives reloads).
// Every edit is sent with the version it was made against; the "saved" mark appears only after
// the server confirmed the commit. A 409 (another tab changed the labels) shows the other tab's
// labels and keeps the refused edits: "re-apply" sends them again on top, "discard" drops them.
// Changes made in another tab appear live: the server pushes each committed edit to every tab of
// the session over the tab's event WebSocket (page.liveEvent "labels_changed", with the labels);
// the CLI's changes (another process) by a poll of the version (every 10 s while the socket is up,
// 1.5 s without it).
//
// Reads the session page's store (lib.js `page`: session, frame, seek) and publishes the class
// vocabulary to it; renders into #labels-panel and #timeline-bands.

import { $, api, apiRaw, cameraOverlay, el, page, sidPath, testHandle, toast, withToken } from "./lib.js";

const S = {
  ready: false, sid: null, base: null, version: 0, transitions: [], classes: [], nFrames: 0, ts: [],
  canUndo: false, canRedo: false, selected: null, queue: Promise.resolve(), pending: 0, generation: 0,
  clientId: "tab-" + Math.random().toString(36).slice(2, 10), overlay: true, maskVersion: null, classesVersion: 0, cameras: [],
  rejected: [],  // edits refused by a 409 (and those queued behind them): [{ path, makeBody, what }]
};
const POLL_MS = 1500, POLL_LIVE_MS = 10000;  // how often the panel asks the labels' version (without / with the event socket)
testHandle.labels = S; // for the tests (read-only by convention)
const frameNow = () => page.get().frame || 0;
const useLabels = () => page.set({ activeTool: "labels" });

// ------------------------------------------------------------------ state
function applyServer(lab) {
  S.version = lab.version;
  S.transitions = lab.transitions.map((t) => ({ frame: t.frame, t_ns: t.t_ns, class_id: t.class_id }));
  S.canUndo = lab.can_undo; S.canRedo = lab.can_redo;
  if (lab.classes && JSON.stringify(lab.classes) !== JSON.stringify(S.classes)) S.classes = lab.classes;  // same vocabulary: same array (no re-render downstream)
  if (lab.classes_version !== undefined) S.classesVersion = lab.classes_version;
  if (S.selected !== null && !S.transitions.some((t) => t.frame === S.selected)) S.selected = null;
}

async function reload(msg) {
  const lab = await api(`${S.base}/labels`);
  applyServer(lab);
  S.pending = 0;
  setSaved("saved");
  if (msg) setMsg(msg, true);
  render();
}

function setSaved(state) {
  const m = $("#labels-saved");
  if (!m) return;
  m.dataset.state = state;
  m.dataset.version = String(S.version);
  m.textContent = state === "saved" ? `✓ saved (v${S.version})` : state === "saving" ? "saving…" : state;
  m.className = "lb-saved " + (state === "saved" ? "ok" : state === "saving" ? "muted" : "error");
}

function setMsg(text, bad = false) {
  const m = $("#labels-msg");
  if (m) { m.textContent = text || ""; m.className = bad ? "error" : "muted"; }
}

// Send edits one after another: each carries the version the previous one produced (the state
// this tab showed when the user made it). A 409 keeps the refused edit and those queued behind it
// (S.rejected) and shows the current labels; the user re-applies or discards them.
function enqueue(path, makeBody, what = path) {
  const gen = S.generation;
  const item = { path, makeBody, what };
  S.pending += 1; setSaved("saving");
  S.queue = S.queue.then(async () => {
    if (gen !== S.generation) { S.rejected.push(item); renderRejected(); return; }
    try {
      const lab = await api(`${S.base}/labels/${path}`, { method: "POST", body: { ...makeBody(), base_version: S.version, client_id: S.clientId } });
      if (gen !== S.generation) return;
      S.pending -= 1;
      if (S.pending === 0) { applyServer(lab); render(); setSaved("saved"); }
      else { S.version = lab.version; S.canUndo = lab.can_undo; S.canRedo = lab.can_redo; }
    } catch (e) {
      if (gen !== S.generation) return;
      S.generation += 1;
      const conflict = e.status === 409;
      try {
        if (conflict) {
          S.rejected.push(item);
          if (e.data && e.data.labels) { applyServer(e.data.labels); S.pending = 0; setSaved("saved"); render(); }
          else await reload();
          setMsg(`conflict: another tab changed these labels (now v${S.version}), shown here; your edit was not saved — re-apply it on top, or discard it`, true);
          renderRejected();
        } else await reload("not saved: " + e.message);
      } catch (e2) { setSaved("not saved"); setMsg("not saved: " + e2.message, true); }
    }
  });
  return S.queue;
}

// ------------------------------------------------------------------ edits (optimistic locally, then confirmed)
function insertAt(frame, classId, byKey = false) {
  const old = S.transitions.find((t) => t.frame === frame);
  if (byKey) {  // say what the key did (a second key on one frame replaces the first one's class)
    const name = classById(classId).name;
    if (old && old.class_id === classId) toast(`frame ${frame} is already ${name}`);
    else if (old) toast(`replaced ${classById(old.class_id).name} with ${name} at frame ${frame}`, "warn");
    else toast(`${name} from frame ${frame} on`);
    flashBands();
  }
  S.transitions = S.transitions.filter((t) => t.frame !== frame);
  S.transitions.push({ frame, t_ns: S.ts[frame], class_id: classId });
  S.transitions.sort((a, b) => a.frame - b.frame);
  S.selected = frame;
  render();
  return enqueue("edits", () => ({ op: "insert", frame, class_id: classId }), `${classById(classId).name} from frame ${frame}`);
}

function neighbours(frame) {
  const i = S.transitions.findIndex((t) => t.frame === frame);
  return [i > 0 ? S.transitions[i - 1].frame : -1, i + 1 < S.transitions.length ? S.transitions[i + 1].frame : S.nFrames];
}

function moveTo(frame, to) {
  const [lo, hi] = neighbours(frame);
  to = Math.max(lo + 1, Math.min(hi - 1, Math.round(to)));
  if (to === frame) return;
  const t = S.transitions.find((x) => x.frame === frame);
  t.frame = to; t.t_ns = S.ts[to];
  S.selected = to;
  render();
  return enqueue("edits", () => ({ op: "move", frame, to_frame: to }), `boundary ${frame} → ${to}`);
}

function framesPerSecondAt(frame) {
  // frames within one second after `frame` (timestamps are ns)
  const t1 = S.ts[frame] + 1e9;
  let k = frame;
  while (k + 1 < S.nFrames && S.ts[k + 1] <= t1) k++;
  return Math.max(1, k - frame);
}

function flashBands() {
  const tr = $("#lb-track");
  if (!tr) return;
  tr.classList.add("flash");
  clearTimeout(flashBands.t); flashBands.t = setTimeout(() => tr.classList.remove("flash"), 350);
}

function nudge(frames, seconds) {
  if (S.selected === null) { setMsg("select a boundary first (click it on the timeline)", true); toast("select a boundary first (click it on the timeline)", "warn"); return; }
  const step = seconds ? Math.sign(seconds) * framesPerSecondAt(S.selected) : frames;
  return moveTo(S.selected, S.selected + step);
}

function removeSelected() {
  if (S.selected === null) return;
  const frame = S.selected;
  S.transitions = S.transitions.filter((t) => t.frame !== frame);
  S.selected = null;
  render();
  return enqueue("edits", () => ({ op: "delete", frame }), `delete boundary ${frame}`);
}

function setClass(frame, classId) {
  const t = S.transitions.find((x) => x.frame === frame);
  if (!t || t.class_id === classId) return;
  t.class_id = classId;
  render();
  return enqueue("edits", () => ({ op: "set_class", frame, class_id: classId }), `boundary ${frame} → ${classById(classId).name}`);
}

function undo() { return enqueue("undo", () => ({})); }
function redo() { return enqueue("redo", () => ({})); }

// ------------------------------------------------------------------ refused edits, live changes
function renderRejected() {
  const box = $("#lb-rejected");
  if (!box) return;
  if (!S.rejected.length) { box.replaceChildren(); box.hidden = true; return; }
  box.hidden = false;
  box.replaceChildren(el("span", {}, `not saved (${S.rejected.length}): ${S.rejected.map((r) => r.what).join("; ")} `),
    el("button", { id: "lb-reapply", title: "send these edits again, on top of the current labels", onclick: reapply }, "re-apply"), " ",
    el("button", { id: "lb-discard", onclick: () => { S.rejected = []; renderRejected(); setMsg("discarded the edits that were not saved"); } }, "discard"));
}

function reapply() {
  const items = S.rejected; S.rejected = []; renderRejected();
  setMsg(`re-applying ${items.length} edit(s) on v${S.version}…`);
  for (const it of items) enqueue(it.path, it.makeBody, it.what);
  return S.queue.then(() => { if (!S.rejected.length) setMsg(`re-applied ${items.length} edit(s)`); });
}

// another tab's (or the CLI's) labels, while no edit of this tab is under way; S.live: how the
// latest one came ({by: "event" | "poll", version}, for the tests)
function takeLive(lab, by) {
  if (S.pending !== 0 || lab.version === S.version) return;
  const had = S.version;
  applyServer(lab); render(); setSaved("saved");
  S.live = { by, version: lab.version };
  if (lab.version > had) setMsg(`updated: labels changed ${by === "event" ? "in another tab" : "elsewhere"} (v${had} → v${lab.version})`);
}

function onLiveEvent(ev) {
  if (!ev || ev.session_id !== S.sid) return;
  if (ev.type === "labels_changed" && ev.labels && ev.labels.version > S.version) takeLive(ev.labels, "event");
  else if (ev.type === "labels") {  // a propagation / export (a job) wrote new masks: show them
    api(`${S.base}/labels/masks`).then((r) => { if (r.available) { S.maskVersion = Date.now(); updateOverlay(); } }).catch(() => {});
  }
}

async function pollLive() {
  try {
    if (S.pending === 0) takeLive(await api(`${S.base}/labels`), "poll");
  } catch (_) { /* offline for a moment: the next poll tries again */ }
  setTimeout(pollLive, page.get().liveEvents ? POLL_LIVE_MS : POLL_MS);
}

// ------------------------------------------------------------------ rendering
function classById(id) { return S.classes.find((c) => c.id === id) || { id, name: `class ${id}`, color: "#888888" }; }

// the timeline's zoom (app.js sets page.zoom = [first, last] frame shown, or null: the whole run)
function viewWindow() {
  const z = page.get().zoom;
  return z ? z : [0, Math.max(1, S.nFrames - 1)];
}
function xPct(f) { const [a, b] = viewWindow(); return 100 * (f - a) / Math.max(1, b - a); }

function renderBands() {
  const host = $("#timeline-bands");
  if (!host) return;
  let track = $("#lb-track");
  if (!track) {
    track = el("div", { id: "lb-track", style: "position:relative;height:18px;background:#2a2d33;border-radius:2px;cursor:pointer;user-select:none;touch-action:none;clip-path:inset(-6px 0 -6px 0)" });
    host.style.height = "auto";
    host.replaceChildren(track);
    track.addEventListener("pointerdown", onTrackDown);
  }
  const pct = (f) => xPct(f) + "%";
  const kids = [];
  S.transitions.forEach((t, i) => {
    const end = i + 1 < S.transitions.length ? S.transitions[i + 1].frame : S.nFrames - 1;
    const c = classById(t.class_id);
    kids.push(el("div", {
      class: "lb-band", "data-frame": t.frame, "data-class": c.name, title: `${c.name}: frames ${t.frame}–${end}`,
      style: `position:absolute;top:0;bottom:0;left:${pct(t.frame)};width:calc(${xPct(end) - xPct(t.frame)}% + 1px);background:${c.color};opacity:0.85`,
    }));
  });
  S.transitions.forEach((t) => {
    const sel = t.frame === S.selected;
    kids.push(el("div", {
      class: "lb-handle" + (sel ? " selected" : ""), "data-frame": t.frame, title: `boundary at frame ${t.frame} (drag, or , . < >)`,
      style: `position:absolute;top:-3px;bottom:-3px;width:7px;margin-left:-3px;left:${pct(t.frame)};cursor:ew-resize;` +
        `background:${sel ? "#ffffff" : "#111"};border:1px solid ${sel ? "#4fa3ff" : "#ddd"};border-radius:2px;z-index:2`,
    }));
  });
  kids.push(el("div", { id: "lb-cursor", style: `position:absolute;top:-4px;bottom:-4px;width:2px;left:${pct(frameNow())};background:#ffd34f;z-index:3;pointer-events:none` }));
  track.replaceChildren(...kids);
}

function updateCursor() {
  const c = $("#lb-cursor");
  if (c) c.style.left = xPct(frameNow()) + "%";
  const cur = $("#lb-current");
  if (cur) {
    const k = classAt(frameNow());
    cur.textContent = k ? `now: ${classById(k).name}` : "now: unlabelled";
  }
}

function classAt(frame) {
  let k = 0;
  for (const t of S.transitions) { if (t.frame <= frame) k = t.class_id; else break; }
  return k;
}

function frameFromX(track, clientX) {
  const r = track.getBoundingClientRect();
  const [a, b] = viewWindow();
  return Math.round(a + Math.max(0, Math.min(1, (clientX - r.left) / r.width)) * (b - a));
}

function onTrackDown(e) {
  const track = e.currentTarget;
  useLabels();
  const h = e.target.closest(".lb-handle");
  if (!h) {
    // a click on a band selects the boundary that starts it and seeks there
    const f = frameFromX(track, e.clientX);
    const b = e.target.closest(".lb-band");
    if (b) { S.selected = +b.dataset.frame; render(); }
    page.seek(f);
    return;
  }
  e.preventDefault();
  const frame = +h.dataset.frame;
  S.selected = frame; render();
  const handle = track.querySelector(`.lb-handle[data-frame="${frame}"]`);
  const [lo, hi] = neighbours(frame);
  let to = frame;
  track.setPointerCapture(e.pointerId);
  const move = (ev) => {
    to = Math.max(lo + 1, Math.min(hi - 1, frameFromX(track, ev.clientX)));
    if (handle) handle.style.left = xPct(to) + "%";
  };
  const up = () => {
    track.removeEventListener("pointermove", move);
    track.removeEventListener("pointerup", up);
    track.removeEventListener("pointercancel", up);
    if (to !== frame) moveTo(frame, to); else render();
  };
  track.addEventListener("pointermove", move);
  track.addEventListener("pointerup", up);
  track.addEventListener("pointercancel", up);
}

function renderPanel() {
  const panel = $("#labels-panel");
  if (!panel) return;
  if (!$("#lb-root")) {
    panel.classList.add("panel");
    panel.replaceChildren(el("div", { id: "lb-root" },
      el("h3", {}, "terrain labels"),
      el("div", {}, el("span", { id: "labels-saved", class: "lb-saved muted", "data-state": "saved" }, "…"), " ",
        el("span", { id: "lb-current", class: "muted" }), " ", el("span", { id: "labels-msg", class: "muted" })),
      el("div", { id: "lb-classes", style: "display:flex;flex-wrap:wrap;gap:4px;margin:4px 0" }),
      el("div", { id: "lb-selected", style: "margin:4px 0" }),
      el("div", { style: "display:flex;flex-wrap:wrap;gap:4px;margin:4px 0" },
        el("button", { id: "lb-undo", title: "ctrl+z", onclick: () => { useLabels(); undo(); } }, "↶ undo"),
        el("button", { id: "lb-redo", title: "ctrl+shift+z", onclick: () => { useLabels(); redo(); } }, "↷ redo"),
        el("button", { id: "lb-propagate", onclick: propagate, title: "project the labelled footholds into every image and the map" }, "propagate"),
        el("button", { id: "lb-export", onclick: exportAll, title: "write CSV, JSON, .npy and PNG masks into <session>/derived/labels" }, "export"),
        el("label", {}, el("input", { type: "checkbox", id: "lb-overlay", checked: S.overlay, onchange: (e) => { S.overlay = e.target.checked; updateOverlay(); } }), " mask overlay")),
      el("div", { id: "lb-downloads", class: "muted" }, "download the labels: ", ...downloadLinks()),
      el("div", { id: "lb-rejected", class: "error", hidden: true }),
      el("div", { id: "lb-job", class: "muted" }),
      el("details", {}, el("summary", {}, "transitions"), el("table", { id: "lb-list", style: "width:100%;font-size:12px" })),
      el("details", {}, el("summary", {}, "classes (vocabulary of this data folder)"), el("div", { id: "lb-vocab" })),
      el("div", { class: "muted", style: "font-size:11px" },
        "keys 1–9: class from now on · , . nudge 1 frame · < > nudge 1 s · Del delete · ctrl+z / ctrl+shift+z")));
  }
  // class buttons (click = insert at the current frame, like the key)
  $("#lb-classes").replaceChildren(...S.classes.map((c, i) => el("button", {
    class: "lb-class", "data-class-id": c.id, title: i < 9 ? `key ${i + 1}` : "",
    onclick: () => { useLabels(); insertAt(frameNow(), c.id); },
    style: `border-left:10px solid ${c.color}`,
  }, (i < 9 ? `${i + 1} ` : "") + c.name)));
  const selBox = $("#lb-selected");
  if (S.selected === null) selBox.replaceChildren(el("span", { class: "muted" }, "no boundary selected (click one on the timeline)"));
  else {
    const t = S.transitions.find((x) => x.frame === S.selected);
    const sel = el("select", { id: "lb-sel-class", onchange: (e) => setClass(S.selected, +e.target.value) },
      ...S.classes.map((c) => el("option", { value: c.id, selected: t && c.id === t.class_id }, c.name)));
    const tS = (S.ts[S.selected] - S.ts[0]) / 1e9;
    selBox.replaceChildren(el("span", {}, `boundary @ frame ${S.selected} (${tS.toFixed(2)} s) `), sel, " ",
      el("button", { id: "lb-nudge-m1s", onclick: () => nudge(0, -1) }, "−1 s"),
      el("button", { id: "lb-nudge-m1", onclick: () => nudge(-1, 0) }, "−1"),
      el("button", { id: "lb-nudge-p1", onclick: () => nudge(1, 0) }, "+1"),
      el("button", { id: "lb-nudge-p1s", onclick: () => nudge(0, 1) }, "+1 s"),
      el("button", { id: "lb-delete", onclick: removeSelected }, "delete"));
  }
  $("#lb-undo").disabled = !S.canUndo && S.pending === 0;
  $("#lb-redo").disabled = !S.canRedo && S.pending === 0;
  $("#lb-list").replaceChildren(el("tr", {}, el("th", {}, "frame"), el("th", {}, "t [s]"), el("th", {}, "class")),
    ...S.transitions.map((t) => el("tr", { class: t.frame === S.selected ? "selected" : "", onclick: () => { S.selected = t.frame; page.seek(t.frame); render(); } },
      el("td", {}, t.frame), el("td", {}, ((S.ts[t.frame] - S.ts[0]) / 1e9).toFixed(2)),
      el("td", {}, el("span", { style: `display:inline-block;width:10px;height:10px;background:${classById(t.class_id).color}` }), " ", classById(t.class_id).name))));
  renderVocab();
}

function renderVocab() {
  const box = $("#lb-vocab");
  if (!box || box.contains(document.activeElement)) return;
  const rows = S.classes.map((c) => el("div", { class: "lb-vocab-row", "data-id": c.id },
    el("input", { type: "color", value: c.color, "data-field": "color" }), " ",
    el("input", { type: "text", value: c.name, "data-field": "name", size: 10 }), ` id ${c.id}`));
  const add = el("div", {}, el("input", { type: "color", id: "lb-new-color", value: "#aa66cc" }), " ",
    el("input", { type: "text", id: "lb-new-name", placeholder: "new class", size: 10 }), " ",
    el("button", { id: "lb-add-class", onclick: addClass }, "add"));
  box.replaceChildren(...rows, el("button", { id: "lb-save-vocab", onclick: saveVocab }, "save classes"), add);
  box.dataset.version = String(S.classesVersion);  // the version these rows show: the one a save was made on
}

async function saveVocab() {
  const classes = [...document.querySelectorAll(".lb-vocab-row")].map((r) => ({
    id: +r.dataset.id, name: r.querySelector('[data-field="name"]').value, color: r.querySelector('[data-field="color"]').value }));
  if (document.activeElement && $("#lb-vocab").contains(document.activeElement)) document.activeElement.blur();  // let render() redraw the rows
  try { await takeClasses(apiRaw("/api/labels/classes", { method: "PUT", body: { classes, base_version: +($("#lb-vocab").dataset.version ?? S.classesVersion), client_id: S.clientId } })); setMsg("classes saved"); render(); }
  catch (e) {
    if (e.status === 409) { await takeClasses(); render(); setMsg("the classes were changed in another tab: reloaded them, edit again", true); }
    else setMsg(e.message, true);
  }
}

/** The vocabulary and its version (header X-Classes-Version) from a classes answer (default: a GET). */
async function takeClasses(answer) {
  const r = await (answer || apiRaw("/api/labels/classes"));
  S.classes = await r.json();
  S.classesVersion = +r.headers.get("X-Classes-Version");
}

async function addClass() {
  const name = $("#lb-new-name").value.trim();
  if (!name) return;
  try { await api("/api/labels/classes", { method: "POST", body: { name, color: $("#lb-new-color").value } }); await takeClasses(); setMsg(`class ${name} added`); render(); }
  catch (e) { setMsg(e.message, true); }
}

function render() {
  if (page.get().labelClasses !== S.classes) page.set({ labelClasses: S.classes });  // the cell report names them
  renderBands(); renderPanel(); updateCursor();
}

// ------------------------------------------------------------------ propagation, export, overlay
async function propagate() {
  await S.queue;
  const job = $("#lb-job");
  try {
    let st = await api(`${S.base}/labels/propagate`, { method: "POST", body: {} });
    while (st.status === "queued" || st.status === "running") {
      job.textContent = `propagating… ${(100 * st.progress).toFixed(0)} % ${st.message || ""}`;
      await new Promise((r) => setTimeout(r, 300));
      st = await api(`${S.base}/labels/propagate`);
    }
    if (st.status === "done") {
      job.textContent = `propagated v${st.result.version}: ${st.result.n_footholds} footholds into ${st.result.n_images} images (${st.result.seconds.toFixed(1)} s)`;
      S.maskVersion = Date.now();
      updateOverlay();
    } else job.textContent = `propagation failed: ${st.error}`;
  } catch (e) { job.textContent = "propagation failed: " + e.message; }
}

async function exportAll() {
  await S.queue;
  const job = $("#lb-job");
  job.textContent = "exporting…";
  try {
    let r = await api(`${S.base}/labels/export`, { method: "POST", body: { formats: ["all"] } });
    while (r.status === "queued" || r.status === "running") {  // png / all: a job (docs/HTTP_API.md "Jobs")
      job.textContent = `exporting… ${(100 * r.progress).toFixed(0)} % ${r.stage || ""}`;
      await new Promise((res) => setTimeout(res, 300));
      r = await api(`/api/jobs/${r.id}`);
    }
    if (r.status && r.status !== "done") throw new Error(r.error || r.status);
    const written = r.written || r.result.written;
    job.replaceChildren("exported into the session folder: " + Object.values(written).flat().join(", "), " · download: ", ...downloadLinks());
    S.maskVersion = Date.now();
    updateOverlay();
  } catch (e) { job.textContent = "export failed: " + e.message; }
}

/** Links that download the labels in the browser (the GET export routes answer attachments). */
function downloadLinks() {
  const name = S.sid.replaceAll("/", "_");
  return [["export.csv", `${name}_transitions.csv`, "CSV"], ["export.json", `${name}_transitions.json`, "JSON"], ["frame_class.npy", `${name}_frame_class.npy`, ".npy"]]
    .flatMap(([path, file, text], i) => [i ? " " : "", el("a", { class: "lb-download", href: withToken(`${S.base}/labels/${path}`), download: file, "data-format": text }, text)]);
}

function updateOverlay() {
  cameraOverlay("lb-mask-overlay", S.cameras, frameNow(), S.overlay && !!S.maskVersion,
    (cam, m) => `${S.base}/labels/masks/${encodeURIComponent(cam.name)}/${m}?style=overlay&v=${S.maskVersion}`);
}

// ------------------------------------------------------------------ keys
function onKey(e) {
  if (!S.ready || e.defaultPrevented) return;
  const tgt = e.target;
  if (tgt && (tgt.tagName === "INPUT" || tgt.tagName === "SELECT" || tgt.tagName === "TEXTAREA" || tgt.isContentEditable)) return;
  const digit = /^Digit[1-9]$/.test(e.code) || /^Numpad[1-9]$/.test(e.code);
  // keys over (or in the enlarged) paint panel belong to the painter (1-3 = hold classes, ctrl+z)
  if (document.querySelector("#paint-panel:hover, #paint-panel .expanded, #paint-panel.expanded")) {
    if (digit && !e.ctrlKey && !e.metaKey && !e.altKey) toast("digits go to the hold painter while the pointer is over the painting (1 foot · 2 hand · 3 both); move it away to label terrain", "warn", 2600);
    return;
  }
  const ctrl = e.ctrlKey || e.metaKey;
  if (ctrl && (e.key === "z" || e.key === "Z")) {
    // the paint panel has its own undo: only act when labelling was the last tool used
    const tool = page.get().activeTool;
    if (tool && tool !== "labels") return;
    e.preventDefault();
    if (e.shiftKey) { redo(); toast("redo (labels)"); } else { undo(); toast("undo (labels)"); }
    return;
  }
  if (ctrl || e.altKey) return;
  if (/^Digit[1-9]$/.test(e.code) || /^Numpad[1-9]$/.test(e.code)) {
    const k = +e.code.slice(-1);
    if (k <= S.classes.length) { e.preventDefault(); useLabels(); insertAt(frameNow(), S.classes[k - 1].id, true); }
    else toast(`no class ${k}: the vocabulary has ${S.classes.length} (add one in the labels tab)`, "warn");
    return;
  }
  if (S.selected === null) {
    if ([",", ".", "<", ">", "Delete"].includes(e.key)) toast("select a boundary first (click it on the timeline)", "warn");
    return;
  }
  if (e.key === ",") { e.preventDefault(); nudge(-1, 0); }
  else if (e.key === ".") { e.preventDefault(); nudge(1, 0); }
  else if (e.key === "<") { e.preventDefault(); nudge(0, -1); }
  else if (e.key === ">") { e.preventDefault(); nudge(0, 1); }
  else if (e.key === "Delete" || e.key === "Backspace") { e.preventDefault(); toast(`deleted the boundary at frame ${S.selected}`); removeSelected(); }
}

// ------------------------------------------------------------------ start
async function init(pg) {
  S.sid = pg.sessionId; S.base = `/api/sessions/${sidPath(S.sid)}`;
  S.nFrames = pg.nFrames; S.ts = pg.timestamps; S.cameras = pg.session.cameras || [];
  try {
    applyServer(await api(`${S.base}/labels`));
  } catch (e) {
    const p = $("#labels-panel");
    if (p) p.replaceChildren(el("div", { class: "error" }, "labels unavailable: " + e.message));
    return;
  }
  try {
    if ((await api(`${S.base}/labels/masks`)).available) S.maskVersion = Date.now();  // masks of an earlier propagation
  } catch (_) { /* no masks yet */ }
  S.ready = true;
  render();
  setSaved("saved");
  setTimeout(pollLive, POLL_MS);
  updateOverlay();
  document.addEventListener("keydown", onKey);
  page.watch("frame", () => { updateCursor(); updateOverlay(); });
  page.watch("liveEvent", onLiveEvent);
  page.watch("zoom", () => renderBands());
  const cs = $("#camera-select"); if (cs) cs.addEventListener("change", updateOverlay);
  const ck = $("#camera-kind"); if (ck) ck.addEventListener("change", updateOverlay);
  document.addEventListener("pointerdown", (e) => {
    if (e.target.closest && e.target.closest("#labels-panel, #timeline-bands")) useLabels();
  }, true);
}

page.when((pg) => pg.session, init);
