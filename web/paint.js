// TerrainStudio hold painting panel (doc 004): paints foot (blue) / hand (green) / both (red) on the
// camera images of a session, into #paint-panel of the session page.
//
// * The class map is kept losslessly (Uint8Array, 0 none 1 foot 2 hand 3 both) at image resolution.
// * A stroke is rasterised here, synchronously in the pointer handler, into the class map and the
//   overlay canvas (so it is on screen at the next animation frame), with exactly the rule of
//   terrainstudio/labels/holds.py: pixel centres within the radius of the polyline.
// * When the pointer lifts, the stroke's exact pixels (bbox + MSB-first packed bits, base64) go to
//   the server through a serial queue: saving never blocks painting; failed saves are retried with
//   the same client_stroke_id (idempotent). Undo / redo go through the same queue with the image's
//   version; a 409 (another tab changed the image) reloads and tells the painter.
// * Another tab's strokes are picked up live: the server pushes each committed hold edit to every
//   tab of the session over the tab's event WebSocket (page.liveEvent "holds_changed"), and the
//   panel reloads the mask of the image it shows; also from each answer's prev_version, and by
//   polling the version (every 3 s without the event socket, 10 s with it: the CLI's changes).
//
// Keys (while the pointer is over the panel): 1 / 2 / 3 foot / hand / both, b brush, e eraser,
// [ and ] brush size, ctrl+z undo, ctrl+shift+z or ctrl+y redo, 0 reset zoom. Wheel zooms at the
// pointer; middle / right drag or alt+drag pans.
//
// Hold prediction (doc 004, issue 15): "predict" runs a hold model on the image and draws each
// prediction above the threshold at its regressed position (foot red, hand yellow; dot = true
// positive, cross = false positive against the painted mask's patch labels, as doc 004 Fig. 6);
// "accept" turns them into painted labels as ONE undoable edit (recorded with the model's name and
// version); "predict run" predicts every image as a job; "plan route" draws the sec. IV route;
// "train" trains a hold model on the painted images as a job. The image list marks each image
// painted (●), predicted only (◐) or untouched (○).
//
// Mounts when the session page's store (lib.js `page`) has the session; follows its frame.

import { api, apiRaw, el, page, sidPath, testHandle, withToken } from "./lib.js";

const CLASS_RGB = { 1: [0, 0, 255], 2: [0, 255, 0], 3: [255, 0, 0] };
const CLASS_NAME = { 1: "foot", 2: "hand", 3: "both" };

const STYLE = `
#paint-panel .pp { background:var(--panel,#1d2026); border:1px solid var(--line,#2e323a); border-radius:4px; padding:6px 8px; }
#paint-panel .pp h3 { margin:0 0 4px; font-size:12px; text-transform:uppercase; letter-spacing:.04em; color:var(--muted,#9aa0aa); display:flex; justify-content:space-between; }
#paint-panel .pp.expanded { position:fixed; inset:16px; z-index:1000; overflow:auto; box-shadow:0 0 0 9999px rgba(0,0,0,.6); }
#paint-panel .pp-row { display:flex; flex-wrap:wrap; gap:4px; align-items:center; margin:3px 0; }
#paint-panel .pp-row button.on { border-color:var(--accent,#4fa3ff); background:#1f4f80; }
#paint-panel .pp-views { display:flex; gap:6px; align-items:flex-start; }
#paint-panel .pp-view { position:relative; overflow:hidden; background:#000; border:1px solid var(--line,#2e323a); flex:1; aspect-ratio: 4 / 3; touch-action:none; cursor:none; }
#paint-panel .pp.expanded .pp-view { aspect-ratio:auto; height:calc(100vh - 260px); }
#paint-panel .pp-stack { position:absolute; left:0; top:0; transform-origin:0 0; }
#paint-panel .pp-stack canvas { position:absolute; left:0; top:0; image-rendering:pixelated; }
#paint-panel .pp-cursor { position:absolute; border:1px solid #fff; border-radius:50%; pointer-events:none; box-shadow:0 0 0 1px #000; }
#paint-panel .pp-truth { display:none; }
#paint-panel .pp.truth-on .pp-truth { display:block; }
#paint-panel .pp-status { font-size:11px; color:var(--muted,#9aa0aa); }
#paint-panel .pp-status.bad { color:var(--bad,#ff6b6b); }
#paint-panel .pp-iou td, #paint-panel .pp-iou th { padding:1px 6px; font-variant-numeric:tabular-nums; }
#paint-panel .pp-pred input[type=range] { width:110px; }
#paint-panel .pp-pred .muted { font-size:11px; }
#paint-panel .sw { display:inline-block; width:10px; height:10px; margin-right:3px; vertical-align:middle; }
`;

const round2 = (v) => Math.round(v * 100) / 100;

/** Rasterise the capsule a-b of radius r into `bits` (Uint8Array W*H) and call set(idx) for each new pixel.
 * Same rule and operation order as terrainstudio.labels.holds.rasterise_stroke. Returns [x0,y0,x1,y1) touched. */
export function rasteriseSegment(ax, ay, bx, by, r, W, H, visit) {
  const x0 = Math.max(0, Math.floor(Math.min(ax, bx) - r - 1)), y0 = Math.max(0, Math.floor(Math.min(ay, by) - r - 1));
  const x1 = Math.min(W, Math.ceil(Math.max(ax, bx) + r + 1)), y1 = Math.min(H, Math.ceil(Math.max(ay, by) + r + 1));
  const dx = bx - ax, dy = by - ay, ll = dx * dx + dy * dy, r2 = r * r;
  for (let y = y0; y < y1; y++) {
    const py = y + 0.5;
    for (let x = x0; x < x1; x++) {
      const px = x + 0.5;
      let t = 0;
      if (ll > 0) { t = ((px - ax) * dx + (py - ay) * dy) / ll; t = t < 0 ? 0 : (t > 1 ? 1 : t); }
      const qx = ax + t * dx, qy = ay + t * dy, ex = px - qx, ey = py - qy;
      if (ex * ex + ey * ey <= r2) visit(y * W + x, x, y);
    }
  }
  return [x0, y0, x1, y1];
}

function b64encode(bytes) {
  let s = "";
  const CH = 0x8000;
  for (let i = 0; i < bytes.length; i += CH) s += String.fromCharCode.apply(null, bytes.subarray(i, i + CH));
  return btoa(s);
}

class PaintPanel {
  constructor(root, pg) {
    this.root = root;
    this.sid = pg.sessionId; this.clientId = pg.tabId || ("p" + Math.random().toString(16).slice(2));
    this.cameras = []; this.cam = null; this.m = -1; this.W = 0; this.H = 0;
    this.mask = null; this.version = 0; this.pending = []; this.queue = Promise.resolve(); this.queued = 0;
    this.stale = false; this.tool = "brush"; this.cls = 1; this.radius = 6; this.opacity = 0.6;
    this.view = "intensity"; this.zoom = 1; this.tx = 0; this.ty = 0; this.stroke = null; this.pan = null;
    this.hover = false; this.follow = true; this.seq = 0; this.loadToken = 0;
    this.stats = { latencies: [], handlerMs: [], misses: 0, probe: false };
    testHandle.paint = this; // test / debugging hook
    this.build();
  }

  // ------------------------------------------------------------------ http
  url(path) { return `/api/sessions/${sidPath(this.sid)}/holds${path}`; }

  // ------------------------------------------------------------------ ui
  build() {
    const st = document.createElement("style"); st.textContent = STYLE; document.head.append(st);
    const btn = (label, title, fn, attrs = {}) => el("button", { title, onclick: fn, ...attrs }, label);
    this.$cam = el("select", { id: "paint-camera", onchange: () => this.selectCamera(this.$cam.value) });
    this.$img = el("select", { id: "paint-image", onchange: () => { this.follow = false; this.$follow.checked = false; this.load(this.cam, +this.$img.value); } });
    this.$follow = el("input", { type: "checkbox", id: "paint-follow", checked: true, onchange: () => { this.follow = this.$follow.checked; if (this.follow) this.onFrame(page.get().frame); } });
    this.$view = el("select", { id: "paint-view", onchange: () => { this.view = this.$view.value; this.loadImage(); } },
      el("option", { value: "intensity" }, "intensity"), el("option", { value: "depth" }, "depth"), el("option", { value: "rgb" }, "rgb"));
    this.$tilt = el("span", { id: "paint-tilt", class: "muted" }, "tilt —");
    this.$classes = {};
    for (const c of [1, 2, 3]) {
      const [r, g, b] = CLASS_RGB[c];
      this.$classes[c] = btn(el("span", {}, el("i", { class: "sw", style: `background:rgb(${r},${g},${b})` }), CLASS_NAME[c]),
        `${CLASS_NAME[c]} (${c})`, () => this.setClass(c), { id: `paint-class-${CLASS_NAME[c]}` });
    }
    this.$brush = btn("brush", "brush (b)", () => this.setTool("brush"), { id: "paint-brush" });
    this.$eraser = btn("eraser", "eraser (e)", () => this.setTool("eraser"), { id: "paint-eraser" });
    this.$size = el("span", { id: "paint-size" }, "");
    this.$opacity = el("input", { type: "range", id: "paint-opacity", min: 0, max: 1, step: 0.05, value: this.opacity,
      oninput: () => { this.opacity = +this.$opacity.value; this.overlay.style.opacity = this.opacity; this.truthOverlay.style.opacity = this.opacity; } });
    this.$undo = btn("undo", "undo (ctrl+z)", () => this.undo(), { id: "paint-undo" });
    this.$redo = btn("redo", "redo (ctrl+shift+z)", () => this.redo(), { id: "paint-redo" });
    this.$grid = el("input", { type: "checkbox", id: "paint-grid", onchange: () => this.refreshGrid() });
    this.$truth = el("input", { type: "checkbox", id: "paint-truth", onchange: () => this.toggleTruth() });
    this.$status = el("div", { class: "pp-status", id: "paint-status" }, "");
    this.$iou = el("div", { id: "paint-iou", class: "pp-iou" });
    this.$import = el("input", { type: "file", accept: "image/png", id: "paint-import", style: "display:none", onchange: () => this.importPng() });
    this.$export = el("span", { id: "paint-export" });
    this.$model = el("select", { id: "paint-model", title: "hold model (models/ and <data folder>/models/)" });
    this.$thr = el("input", { type: "range", id: "paint-threshold", min: 0.05, max: 0.95, step: 0.05, value: 0.5,
      oninput: () => { this.$thrVal.textContent = (+this.$thr.value).toFixed(2); this.drawPredictions(); } });
    this.$thrVal = el("span", { id: "paint-threshold-value" }, "0.50");
    this.$predInfo = el("span", { id: "paint-pred-info", class: "muted" }, "");
    this.$trainName = el("input", { id: "paint-train-name", placeholder: "model name", size: 10 });
    const expand = btn("⤢", "expand / shrink the panel", () => { this.box.classList.toggle("expanded"); this.fit(); }, { id: "paint-expand" });

    // painted view
    this.base = el("canvas", { id: "paint-base" });
    this.overlay = el("canvas", { id: "paint-overlay" });
    this.gridCanvas = el("canvas", { id: "paint-gridlayer" });
    this.predCanvas = el("canvas", { id: "paint-predlayer" });
    this.overlay.style.opacity = this.opacity;
    this.stack = el("div", { class: "pp-stack" }, this.base, this.overlay, this.gridCanvas, this.predCanvas);
    this.cursor = el("div", { class: "pp-cursor" });
    this.viewEl = el("div", { class: "pp-view", id: "paint-view-painted" }, this.stack, this.cursor);
    // truth view (same transform)
    this.truthBase = el("canvas", { id: "paint-truth-base" });
    this.truthOverlay = el("canvas", { id: "paint-truth-overlay" });
    this.truthOverlay.style.opacity = this.opacity;
    this.truthStack = el("div", { class: "pp-stack" }, this.truthBase, this.truthOverlay);
    this.truthEl = el("div", { class: "pp-view pp-truth", id: "paint-view-truth" }, this.truthStack);

    this.box = el("section", { class: "pp", id: "paint" },
      el("h3", {}, el("span", {}, "hold painting"), expand),
      el("div", { class: "pp-row" }, "camera ", this.$cam, " image ", this.$img,
        el("label", {}, this.$follow, " follow timeline"), this.$view, this.$tilt),
      el("div", { class: "pp-row" }, ...Object.values(this.$classes), this.$brush, this.$eraser,
        " size ", this.$size, el("label", {}, " opacity ", this.$opacity)),
      el("div", { class: "pp-row" }, this.$undo, this.$redo,
        btn("−", "zoom out", () => this.zoomAt(1 / 1.25)), btn("+", "zoom in", () => this.zoomAt(1.25)), btn("fit", "fit (0)", () => this.fit()),
        el("label", {}, this.$grid, " proposal grid"), el("label", {}, this.$truth, " truth beside")),
      el("div", { class: "pp-row pp-pred" }, "model ", this.$model,
        btn("predict holds", "predict holds on this image", () => this.predict(), { id: "paint-predict" }),
        el("label", {}, " threshold ", this.$thr, this.$thrVal),
        btn("accept", "paint the predictions above the threshold (one undoable edit)", () => this.accept(), { id: "paint-accept" }),
        btn("clear", "hide the predictions and the route", () => this.clearPredictions(), { id: "paint-pred-clear" }),
        btn("plan route", "doc 004 sec. IV route from the predicted holds", () => this.planRoute(), { id: "paint-route" }),
        btn("predict run", "predict every image of this camera (a job)", () => this.predictRun(), { id: "paint-predict-run" }),
        this.$trainName, btn("train", "train a hold model on the painted images of this session (a job)", () => this.train(), { id: "paint-train" }),
        this.$predInfo),
      el("div", { class: "pp-views" }, this.viewEl, this.truthEl),
      this.$status, this.$iou,
      el("div", { class: "pp-row" }, "export: ", this.$export, btn("import PNG…", "import a PNG mask into this image", () => this.$import.click(), { id: "paint-import-btn" }), this.$import),
      el("div", { class: "muted" }, "keys over the panel: 1 2 3 class · b / e brush / eraser · [ ] size · ctrl+z / ctrl+shift+z · wheel zoom · right-drag pan"));
    this.root.append(this.box);
    this.setClass(1); this.setTool("brush"); this.setRadius(this.radius);

    const v = this.viewEl;
    v.addEventListener("pointerdown", (e) => this.onDown(e));
    v.addEventListener("pointermove", (e) => this.onMove(e));
    v.addEventListener("pointerup", (e) => this.onUp(e));
    v.addEventListener("pointercancel", (e) => this.onUp(e));
    v.addEventListener("pointerleave", () => { this.cursor.style.display = "none"; });
    v.addEventListener("contextmenu", (e) => e.preventDefault());
    v.addEventListener("wheel", (e) => { e.preventDefault(); const r = v.getBoundingClientRect(); this.zoomAt(Math.exp(-e.deltaY * 0.0015), e.clientX - r.left, e.clientY - r.top); }, { passive: false });
    this.box.addEventListener("pointerenter", () => { this.hover = true; });
    this.box.addEventListener("pointerleave", () => { this.hover = false; });
    window.addEventListener("keydown", (e) => this.onKey(e), true);
    page.watch("frame", (k) => this.onFrame(k));
    new ResizeObserver(() => { if (!this.userZoomed) this.fit(); }).observe(v);
    setInterval(() => this.poll(), 3000);
    page.watch("liveEvent", (ev) => this.onLive(ev));
  }

  /** Another tab's hold edit (pushed by the server): reload the mask when it is this image's. this.live:
   * how the latest change of another tab came ({by: "event" | "poll", version}, for the tests). */
  async onLive(ev) {
    if (!ev || ev.session_id !== this.sid || !this.cam) return;
    if (ev.type === "holds") { this.refreshState(); return; }  // accepted predictions (a job)
    if (ev.type !== "holds_changed" || ev.camera !== this.cam || ev.m !== this.m || ev.client_id === this.clientId || ev.version === this.version) return;
    if (this.queued > 0 || this.stroke || this.reloading) return;  // this tab's own edit answers with prev_version
    this.reloading = true;
    try { await this.reloadMask(); } finally { this.reloading = false; }
    if (this.version === ev.version) this.live = { by: "event", version: ev.version };
  }

  status(text, bad = false) { this.$status.textContent = text; this.$status.className = "pp-status" + (bad ? " bad" : ""); }
  saveStatus() {
    const note = this.notice && performance.now() - this.noticeAt < 8000 ? this.notice + " · " : "";
    if (this.queued > 0) this.status(`${note}saving ${this.queued}… (v${this.version})`, !!note);
    else this.status(`${note}saved · version ${this.version} · ${this.nActive ?? "?"} strokes`, !!note);
  }
  tell(msg) { this.notice = msg; this.noticeAt = performance.now(); this.saveStatus(); }
  setClass(c) { this.cls = c; if (this.tool === "eraser") this.setTool("brush"); for (const k in this.$classes) this.$classes[k].classList.toggle("on", +k === c); }
  setTool(t) { this.tool = t; this.$brush.classList.toggle("on", t === "brush"); this.$eraser.classList.toggle("on", t === "eraser"); }
  setRadius(r) { this.radius = Math.max(0.5, Math.min(200, r)); this.$size.textContent = `r ${this.radius.toFixed(1)} px`; this.updateCursorSize(); }

  // ------------------------------------------------------------------ data
  async start() {
    let ov;
    try { ov = await api(this.url("")); } catch (e) { this.status("holds API unavailable: " + e.message, true); return; }
    this.cameras = ov.cameras;
    if (!this.cameras.length) { this.status("this session has no camera images to paint"); return; }
    this.$cam.innerHTML = "";
    for (const c of this.cameras) this.$cam.append(el("option", { value: c.name }, c.name));
    this.$export.innerHTML = "";
    this.$export.append(el("a", { href: withToken(this.url("/export/coco")), id: "paint-export-coco", download: "" }, "COCO JSON"), " · ",
      el("a", { href: withToken(this.url("/export/masks.zip")), id: "paint-export-zip", download: "" }, "PNG masks (zip)"), " · ",
      (this.$maskLink = el("a", { href: "#", id: "paint-export-png", download: "" }, "this mask (PNG)")), " ");
    this.selectCamera(this.cameras[0].name);
    this.loadModels();
  }

  // ------------------------------------------------------------------ hold prediction (doc 004)
  async loadModels(select) {
    let r;
    try { r = await api("/api/holds/models"); } catch (e) { this.$predInfo.textContent = "hold models unavailable: " + e.message; return; }
    this.$model.innerHTML = "";
    for (const m of r.models) this.$model.append(el("option", { value: m.name }, `${m.name} (${m.method}, ${m.origin})`));
    const pick = select || (r.models.find((m) => m.name === "holds_cnn") || r.models[0] || {}).name;
    if (pick) this.$model.value = pick;
    if (!r.models.length) this.$predInfo.textContent = "no hold model: train one (train) or run scripts/train_models.sh";
  }
  predInfo(text, bad = false) { this.$predInfo.textContent = text; this.$predInfo.className = bad ? "pp-status bad" : "muted"; }
  async predict() {
    const cam = this.cam, m = this.m;
    this.predInfo("predicting…");
    try {
      const r = await api(this.url(`/${encodeURIComponent(cam)}/${m}/predict`), { method: "POST", body: { model: this.$model.value || null } });
      if (cam !== this.cam || m !== this.m) return;
      this.pred = r; this.route = null;
      this.drawPredictions();
    } catch (e) { this.pred = null; this.drawPredictions(); this.predInfo("predict: " + e.message, true); }
  }
  clearPredictions() { this.pred = null; this.route = null; this.drawPredictions(); this.predInfo(""); }
  predCounts() {
    const p = this.pred, t = +this.$thr.value, c = { foot: [0, 0], hand: [0, 0] };
    if (!p) return c;
    for (let i = 0; i < p.n; i++) {
      if (p.p_foot[i] >= t) c.foot[p.label_foot[i] ? 0 : 1]++;
      if (p.p_hand[i] >= t) c.hand[p.label_hand[i] ? 0 : 1]++;
    }
    return c;
  }
  drawPredictions() {
    const g = this.predCanvas.getContext("2d");
    g.clearRect(0, 0, this.W, this.H);
    const p = this.pred;
    if (p) {
      const t = +this.$thr.value;
      for (const [key, pk, lk, col] of [["foot_xy", "p_foot", "label_foot", "#ff3030"], ["hand_xy", "p_hand", "label_hand", "#ffe030"]]) {
        g.strokeStyle = col; g.fillStyle = col; g.lineWidth = 2;
        for (let i = 0; i < p.n; i++) {
          if (p[pk][i] < t) continue;
          const [x, y] = p[key][i];
          if (p[lk][i]) { g.beginPath(); g.arc(x, y, 4, 0, 2 * Math.PI); g.fill(); } // true positive: dot
          else { g.beginPath(); g.moveTo(x - 4, y - 4); g.lineTo(x + 4, y + 4); g.moveTo(x - 4, y + 4); g.lineTo(x + 4, y - 4); g.stroke(); } // false positive: cross
        }
      }
      const c = this.predCounts();
      this.predInfo(`${p.model} v${p.version.slice(0, 8)} · foot ${c.foot[0]} TP / ${c.foot[1]} FP · hand ${c.hand[0]} TP / ${c.hand[1]} FP` +
        (p.painted ? "" : " (image not painted: every prediction counts as FP)"));
    }
    const rt = this.route;
    if (rt && rt.found) {
      g.strokeStyle = "#30e0ff"; g.lineWidth = 3; g.beginPath();
      rt.path.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y))); g.stroke();
      g.lineWidth = 2;
      for (const s of rt.steps) {
        const [x, y] = rt.holds[s.hold].px;
        g.strokeStyle = s.limb < 2 ? "#ff40ff" : "#40ff90";
        g.beginPath();
        if (s.limb < 2) { g.moveTo(x - 6, y - 6); g.lineTo(x + 6, y + 6); g.moveTo(x - 6, y + 6); g.lineTo(x + 6, y - 6); } // front limb: cross
        else g.arc(x, y, 6, 0, 2 * Math.PI); // rear limb: circle
        g.stroke();
      }
    }
  }
  accept() {
    if (!this.pred) { this.predInfo("predict first", true); return; }
    if (this.stroke) this.finishStroke();
    const cam = this.cam, m = this.m, thr = +this.$thr.value, model = this.pred.model;
    this.enqueue(async () => {
      try {
        const r = await api(this.url(`/${encodeURIComponent(cam)}/${m}/accept`), { method: "POST", body: { model, threshold: thr, base_version: this.version } });
        if (cam === this.cam && m === this.m) { this.version = r.version; this.stale = true; }
        this.lastAccept = r;
        this.predInfo(`accepted ${r.accepted_foot} foot / ${r.accepted_hand} hand predictions of ${r.model} (${r.changed_pixels} px) · undo takes them back`);
        this.refreshImageStatus();
      } catch (e) {
        if (e.status === 409) { this.stale = true; throw new Error("accept refused: another tab changed this image; reloaded — accept again"); }
        throw e;
      }
    });
  }
  async planRoute() {
    const cam = this.cam, m = this.m;
    this.predInfo("planning…");
    try {
      const r = await api(this.url(`/${encodeURIComponent(cam)}/${m}/route`), { method: "POST", body: { model: this.$model.value || null, threshold: +this.$thr.value, tab_id: page.get().tabId || null } });
      if (cam !== this.cam || m !== this.m) return;
      this.route = r; this.drawPredictions();
      this.predInfo(r.found ? `route: ${r.path.length} body positions, ${r.steps.length} steps, ${r.n_holds} holds (${(r.time_s * 1000).toFixed(0)} ms) · 3D: ${r.view_3d}`
        : `no route: ${r.reason}`, !r.found);
    } catch (e) { this.predInfo("plan route: " + e.message, true); }
  }
  async followJob(id, what) {
    for (;;) {
      const j = await api(`/api/jobs/${id}`);
      this.predInfo(`${what}: ${j.status} ${j.message || ""}`, j.status === "failed");
      if (["done", "failed", "cancelled"].includes(j.status)) return j;
      await new Promise((res) => setTimeout(res, 1000));
    }
  }
  async predictRun() {
    try {
      const r = await api(this.url(`/${encodeURIComponent(this.cam)}/predict-run`), { method: "POST", body: { model: this.$model.value || null } });
      const j = await this.followJob(r.job_id, "predict run");
      if (j.status === "done") this.predInfo(`predicted ${j.result.images} images (${j.result.foot_holds} foot / ${j.result.hand_holds} hand patches ≥ 0.5)`);
      this.refreshImageStatus();
    } catch (e) { this.predInfo("predict run: " + e.message, true); }
  }
  async train() {
    const name = this.$trainName.value.trim() || `holds_${this.sid.replace(/[^A-Za-z0-9_-]/g, "_")}`;
    try {
      const r = await api("/api/holds/train", { method: "POST", body: { sessions: [this.sid], name } });
      const j = await this.followJob(r.job_id, `train ${name}`);
      if (j.status === "done") { await this.loadModels(name); this.predInfo(`trained ${name} (v${j.result.version.slice(0, 8)}): in the model list`); }
    } catch (e) { this.predInfo("train: " + e.message, true); }
  }
  async refreshImageStatus() {
    if (!this.cam) return;
    let r;
    try { r = await api(this.url(`/${encodeURIComponent(this.cam)}/status`)); } catch (e) { return; }
    this.imageStatus = r;
    const c = this.cameras.find((x) => x.name === r.camera), mark = { painted: "●", predicted: "◐", untouched: "○" };
    if (!c || r.camera !== this.cam) return;
    [...this.$img.options].forEach((o, m) => { o.textContent = `${mark[r.status[m]] || ""} ${m} (frame ${c.frames[m]})`; o.dataset.status = r.status[m]; });
  }

  selectCamera(name) {
    this.cam = name; const c = this.cameras.find((x) => x.name === name);
    this.$cam.value = name;
    this.$img.innerHTML = "";
    c.frames.forEach((f, m) => this.$img.append(el("option", { value: m }, `${m} (frame ${f})`)));
    this.$truth.disabled = !c.has_truth;
    if (this.follow) this.onFrame(page.get().frame, true); else this.load(name, 0);
  }

  onFrame(k, force = false) {
    if (!this.follow || !this.cam) return;
    const c = this.cameras.find((x) => x.name === this.cam);
    let m = 0;
    for (let i = 0; i < c.frames.length; i++) if (c.frames[i] <= k) m = i;
    if (force || m !== this.m) this.load(this.cam, m);
  }

  async load(cam, m) {
    if (this.stroke) this.finishStroke();
    const token = ++this.loadToken;
    await this.queue; // strokes of the previous image are saved first (in order)
    if (token !== this.loadToken) return;
    const c = this.cameras.find((x) => x.name === cam);
    this.cam = cam; this.m = m; this.W = c.width; this.H = c.height; this.pending = [];
    this.$img.value = String(m);
    for (const cv of [this.base, this.overlay, this.gridCanvas, this.predCanvas, this.truthBase, this.truthOverlay]) { cv.width = this.W; cv.height = this.H; }
    this.pred = null; this.route = null;
    for (const s of [this.stack, this.truthStack]) { s.style.width = this.W + "px"; s.style.height = this.H + "px"; }
    this.ctx = this.overlay.getContext("2d", { willReadFrequently: false });
    this.overlayData = this.ctx.createImageData(this.W, this.H);
    this.mask = new Uint8Array(this.W * this.H);
    const tilt = c.tilt ? c.tilt[m] : null;
    this.$tilt.textContent = tilt === null ? "tilt not recorded" : `tilt ${(tilt * 180 / Math.PI).toFixed(1)}° (${tilt.toFixed(3)} rad)`;
    this.$tilt.dataset.tilt = tilt === null ? "" : String(tilt);
    if (this.$maskLink) this.$maskLink.href = withToken(this.url(`/${encodeURIComponent(cam)}/${m}/mask?format=png`));
    this.userZoomed = false; this.fit();
    await Promise.all([this.loadImage(), this.reloadMask()]);
    if (this.$truth.checked) this.loadTruth();
    if (this.$grid.checked) this.refreshGrid();
    this.refreshImageStatus();
    this.loaded = true;
  }

  async loadImage() {
    if (!this.cam) return;
    const img = new Image();
    img.src = withToken(this.url(`/${encodeURIComponent(this.cam)}/${this.m}/image?view=${this.view}`));
    try { await img.decode(); } catch (e) { this.status("image failed to load: " + this.view, true); return; }
    for (const cv of [this.base, this.truthBase]) cv.getContext("2d").drawImage(img, 0, 0, this.W, this.H);
  }

  async reloadMask() {
    const cam = this.cam, m = this.m;
    let r;
    try { r = await apiRaw(this.url(`/${encodeURIComponent(cam)}/${m}/mask`)); } catch (e) { this.status("mask failed to load: " + e.message, true); return; }
    const buf = new Uint8Array(await r.arrayBuffer());
    if (cam !== this.cam || m !== this.m) return;
    const v = +r.headers.get("X-Hold-Version");
    if (buf.length !== this.W * this.H) { this.status(`mask size mismatch (${buf.length} bytes)`, true); return; }
    this.mask.set(buf);
    for (const s of this.pending) this.applyPacked(s); // strokes not acknowledged yet stay on top
    if (this.stroke) for (const i of this.stroke.list) this.mask[i] = this.stroke.value;
    this.version = v; this.stale = false;
    this.redrawAll();
    this.refreshState();
  }

  async refreshState() {
    try {
      const st = await api(this.url(`/${encodeURIComponent(this.cam)}/${this.m}/state`));
      this.nActive = st.n_active; this.$undo.disabled = !st.can_undo; this.$redo.disabled = !st.can_redo;
      if (this.queued === 0 && st.version !== this.version && !this.reloading) {
        this.reloading = true; await this.reloadMask(); this.reloading = false;
        this.live = { by: "poll", version: st.version }; return;
      }
      this.saveStatus();
    } catch (e) { /* transient */ }
    const key = `${this.cam}/${this.m}/${this.version}`;
    if (this.$truth.checked && this._iouKey !== key) { this._iouKey = key; this.refreshIou(); }
    if (this.$grid.checked && this._gridKey !== key) { this._gridKey = key; this.refreshGrid(); }
  }

  poll() {
    if (page.get().liveEvents && performance.now() - (this.polledAt || 0) < 9500) return;  // edits come as events
    this.polledAt = performance.now();
    if (this.cam && this.queued === 0 && !this.stroke && document.visibilityState !== "hidden") this.refreshState();
  }

  // ------------------------------------------------------------------ drawing
  redrawAll() {
    const d = this.overlayData.data, mk = this.mask;
    for (let i = 0, n = mk.length; i < n; i++) {
      const c = mk[i], j = i * 4;
      if (c) { const col = CLASS_RGB[c]; d[j] = col[0]; d[j + 1] = col[1]; d[j + 2] = col[2]; d[j + 3] = 255; } else d[j + 3] = 0;
    }
    this.ctx.putImageData(this.overlayData, 0, 0);
  }
  setPixel(i, value) {
    const d = this.overlayData.data, j = i * 4;
    if (value) { const col = CLASS_RGB[value]; d[j] = col[0]; d[j + 1] = col[1]; d[j + 2] = col[2]; d[j + 3] = 255; } else d[j + 3] = 0;
  }
  applyPacked(s) {
    const [x0, y0, w, h] = s.bbox, bytes = s.packed;
    for (let k = 0, n = w * h; k < n; k++) if (bytes[k >> 3] & (0x80 >> (k & 7))) this.mask[(y0 + Math.floor(k / w)) * this.W + x0 + (k % w)] = s.value;
  }

  toImage(e) {
    const r = this.overlay.getBoundingClientRect();
    return [round2((e.clientX - r.left) / r.width * this.W), round2((e.clientY - r.top) / r.height * this.H)];
  }

  onDown(e) {
    if (!this.mask || !this.loaded) return;
    if (e.button === 1 || e.button === 2 || e.altKey) {
      this.pan = { x: e.clientX, y: e.clientY, tx: this.tx, ty: this.ty }; this.viewEl.setPointerCapture(e.pointerId); e.preventDefault(); return;
    }
    if (e.button !== 0) return;
    e.preventDefault();
    this.viewEl.setPointerCapture(e.pointerId);
    const p = this.toImage(e);
    this.stroke = { tool: this.tool, value: this.tool === "eraser" ? 0 : this.cls, cls: this.tool === "eraser" ? 0 : this.cls,
      r: this.radius, points: [p], bits: new Uint8Array(this.W * this.H), list: [], x0: 1e9, y0: 1e9, x1: -1, y1: -1 };
    this.paintSegment(p, p, e);
  }

  onMove(e) {
    this.moveCursor(e);
    if (this.pan) { this.tx = this.pan.tx + e.clientX - this.pan.x; this.ty = this.pan.ty + e.clientY - this.pan.y; this.userZoomed = true; this.applyTransform(); return; }
    if (!this.stroke) return;
    const evs = e.getCoalescedEvents ? e.getCoalescedEvents() : [e];
    for (const ce of (evs.length ? evs : [e])) {
      const p = this.toImage(ce), last = this.stroke.points[this.stroke.points.length - 1];
      if (p[0] === last[0] && p[1] === last[1]) continue;
      this.stroke.points.push(p);
      this.paintSegment(last, p, e);
    }
  }

  paintSegment(a, b, e) {
    const t0 = performance.now();
    const s = this.stroke, W = this.W, mk = this.mask, bits = s.bits, v = s.value, list = s.list;
    const box = rasteriseSegment(a[0], a[1], b[0], b[1], s.r, W, this.H, (i) => {
      if (!bits[i]) { bits[i] = 1; list.push(i); }
      mk[i] = v; this.setPixel(i, v);
    });
    const [x0, y0, x1, y1] = box;
    if (x1 > x0 && y1 > y0) {
      s.x0 = Math.min(s.x0, x0); s.y0 = Math.min(s.y0, y0); s.x1 = Math.max(s.x1, x1); s.y1 = Math.max(s.y1, y1);
      this.ctx.putImageData(this.overlayData, 0, 0, x0, y0, x1 - x0, y1 - y0);
    }
    const t1 = performance.now();
    this.stats.handlerMs.push(t1 - t0);
    if (this.stats.probe && e) this.probe(b, e.timeStamp, v);
  }

  probe(p, evTime, v) {
    // measure: is the painted pixel under the pointer in the overlay at the next animation frame?
    const x = Math.min(this.W - 1, Math.max(0, Math.floor(p[0]))), y = Math.min(this.H - 1, Math.max(0, Math.floor(p[1])));
    requestAnimationFrame((ts) => {
      const px = this.ctx.getImageData(x, y, 1, 1).data;
      const want = v ? CLASS_RGB[v] : null;
      const ok = want ? (px[0] === want[0] && px[1] === want[1] && px[2] === want[2] && px[3] === 255) : px[3] === 0;
      if (!ok) this.stats.misses++;
      this.stats.latencies.push(ts - evTime);
    });
  }

  onUp(e) {
    if (this.pan) { this.pan = null; return; }
    if (this.stroke) this.finishStroke();
  }

  finishStroke() {
    const s = this.stroke; this.stroke = null;
    if (!s || s.x1 < 0) return;
    const w = s.x1 - s.x0, h = s.y1 - s.y0, packed = new Uint8Array((w * h + 7) >> 3);
    for (let y = 0; y < h; y++) {
      const row = (s.y0 + y) * this.W + s.x0;
      for (let x = 0; x < w; x++) if (s.bits[row + x]) { const k = y * w + x; packed[k >> 3] |= 0x80 >> (k & 7); }
    }
    const rec = { bbox: [s.x0, s.y0, w, h], packed, value: s.value, cam: this.cam, m: this.m,
      body: { tool: s.tool, class_id: s.cls, radius: s.r, points: s.points, bbox: [s.x0, s.y0, w, h], pixels: b64encode(packed),
        client_id: this.clientId, client_stroke_id: `${this.clientId}-${Date.now().toString(36)}-${++this.seq}` } };
    this.pending.push(rec);
    this.enqueue(() => this.sendStroke(rec));
  }

  enqueue(op) {
    this.queued++; this.saveStatus();
    this.queue = this.queue.then(op).catch((e) => this.tell(String(e.message || e))).finally(() => {
      this.queued--;
      if (this.queued === 0) { if (this.stale) this.reloadMask(); else this.refreshState(); }
      this.saveStatus();
    });
    return this.queue;
  }

  async sendStroke(rec) {
    const path = this.url(`/${encodeURIComponent(rec.cam)}/${rec.m}/strokes`);
    for (let attempt = 0; ; attempt++) {
      try {
        const r = await api(path, { method: "POST", body: rec.body });
        this.pending = this.pending.filter((x) => x !== rec);
        if (rec.cam === this.cam && rec.m === this.m) {
          if (r.prev_version !== this.version) this.stale = true; // another tab painted in between
          this.version = r.version;
        }
        this.lastAck = r;
        return r;
      } catch (e) {
        if (e.status && e.status < 500) { this.pending = this.pending.filter((x) => x !== rec); this.stale = true; throw e; } // refused: drop it
        this.status(`save failed (${e.message}); retrying…`, true);
        await new Promise((res) => setTimeout(res, Math.min(5000, 250 * 2 ** attempt)));
      }
    }
  }

  undo() { this.undoRedo("undo"); }
  redo() { this.undoRedo("redo"); }
  undoRedo(dir) {
    if (this.stroke) this.finishStroke();
    const cam = this.cam, m = this.m;
    this.enqueue(async () => {
      try {
        const r = await api(this.url(`/${encodeURIComponent(cam)}/${m}/${dir}`), { method: "POST", body: { base_version: this.version, client_id: this.clientId } });
        if (cam === this.cam && m === this.m) { this.version = r.version; this.stale = true; }
      } catch (e) {
        if (e.status === 409) { this.stale = true; throw new Error(`${dir} refused: another tab changed this image; reloaded — ${dir} again to apply`); }
        if (e.status === 400) throw new Error(`nothing to ${dir}`);
        throw e;
      }
    });
  }

  async importPng() {
    const f = this.$import.files[0]; if (!f) return;
    const cam = this.cam, m = this.m;
    this.enqueue(async () => {
      await apiRaw(this.url(`/${encodeURIComponent(cam)}/${m}/mask?base_version=${this.version}&client_id=${encodeURIComponent(this.clientId)}`),
        { method: "PUT", body: await f.arrayBuffer(), headers: { "Content-Type": "image/png" } });
      this.stale = true;
    });
    this.$import.value = "";
  }

  // ------------------------------------------------------------------ truth, IoU, proposal grid
  toggleTruth() { this.box.classList.toggle("truth-on", this.$truth.checked); if (this.$truth.checked) this.loadTruth(); else this.$iou.innerHTML = ""; this.fit(); }
  async loadTruth() {
    try {
      const r = await apiRaw(this.url(`/${encodeURIComponent(this.cam)}/${this.m}/truth`));
      const t = new Uint8Array(await r.arrayBuffer());
      const g = this.truthOverlay.getContext("2d"), img = g.createImageData(this.W, this.H), d = img.data;
      for (let i = 0; i < t.length; i++) { const c = t[i]; if (c) { const col = CLASS_RGB[c]; d[4 * i] = col[0]; d[4 * i + 1] = col[1]; d[4 * i + 2] = col[2]; d[4 * i + 3] = 255; } }
      g.putImageData(img, 0, 0);
      this.refreshIou();
    } catch (e) { this.$iou.textContent = "no true holds for this image"; }
  }
  async refreshIou() {
    clearTimeout(this._iouT);
    this._iouT = setTimeout(async () => {
      try {
        const c = await api(this.url(`/${encodeURIComponent(this.cam)}/${this.m}/compare`));
        const f = (v) => v === null ? "—" : v.toFixed(3);
        const rows = ["foot", "hand", "both", "foot_usable", "hand_usable", "any"].map((k) =>
          el("tr", { "data-class": k }, el("td", {}, k.replace("_", " ")), el("td", { class: "iou" }, f(c.iou[k])),
            el("td", { class: "muted" }, c.pixels[k] ? `${c.pixels[k].painted} / ${c.pixels[k].truth} px` : "")));
        this.$iou.innerHTML = "";
        this.$iou.append(el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "IoU vs truth"), el("th", {}, `v${c.version}`), el("th", {}, "painted / true"))), el("tbody", {}, ...rows)));
      } catch (e) { this.$iou.textContent = "IoU unavailable: " + e.message; }
    }, 150);
  }
  async refreshGrid() {
    const g = this.gridCanvas.getContext("2d");
    g.clearRect(0, 0, this.W, this.H);
    if (!this.$grid.checked) return;
    clearTimeout(this._gridT);
    this._gridT = setTimeout(async () => {
      let p;
      try { p = await api(this.url(`/${encodeURIComponent(this.cam)}/${this.m}/proposal`)); } catch (e) { this.status("proposal: " + e.message, true); return; }
      g.clearRect(0, 0, this.W, this.H);
      this.proposal = p;
      for (let i = 0; i < p.centers.length; i++) {
        const [cx, cy] = p.centers[i], s = p.size[i], [x0, y0] = p.origin[i], foot = p.foot[i], hand = p.hand[i];
        if (foot || hand) {
          g.strokeStyle = foot && hand ? "#ff3030" : foot ? "#3080ff" : "#30ff60"; g.lineWidth = 1.5;
          const m = (1 - p.central_fraction) / 2 * s;
          g.strokeRect(x0 + m, y0 + m, s - 2 * m, s - 2 * m);
          const t = p.targets[i];
          for (const [on, tx, ty] of [[foot, t[0], t[1]], [hand, t[2], t[3]]]) if (on) {
            const X = x0 + tx * s, Y = y0 + ty * s; g.beginPath(); g.moveTo(X - 3, Y - 3); g.lineTo(X + 3, Y + 3); g.moveTo(X - 3, Y + 3); g.lineTo(X + 3, Y - 3); g.stroke();
          }
        }
        g.fillStyle = "#fff"; g.fillRect(cx - 1, cy - 1, 2, 2);
      }
    }, 200);
  }

  // ------------------------------------------------------------------ zoom / pan
  fit() {
    if (!this.W) return;
    const r = this.viewEl.getBoundingClientRect();
    if (!r.width) return;
    this.zoom = Math.min(r.width / this.W, r.height / this.H) || 1;
    this.tx = (r.width - this.W * this.zoom) / 2; this.ty = (r.height - this.H * this.zoom) / 2;
    this.applyTransform();
  }
  zoomAt(f, px, py) {
    const r = this.viewEl.getBoundingClientRect();
    if (px === undefined) { px = r.width / 2; py = r.height / 2; }
    const z = Math.max(0.1, Math.min(32, this.zoom * f)), k = z / this.zoom;
    this.tx = px - (px - this.tx) * k; this.ty = py - (py - this.ty) * k; this.zoom = z; this.userZoomed = true;
    this.applyTransform();
  }
  applyTransform() {
    const t = `translate(${this.tx}px, ${this.ty}px) scale(${this.zoom})`;
    this.stack.style.transform = t; this.truthStack.style.transform = t;
    this.updateCursorSize();
  }
  updateCursorSize() { const d = 2 * this.radius * this.zoom; this.cursor.style.width = d + "px"; this.cursor.style.height = d + "px"; this.cursorD = d; }
  moveCursor(e) {
    const r = this.viewEl.getBoundingClientRect();
    this.cursor.style.display = "block";
    this.cursor.style.left = (e.clientX - r.left - this.cursorD / 2) + "px"; this.cursor.style.top = (e.clientY - r.top - this.cursorD / 2) + "px";
    this.cursor.style.borderColor = this.tool === "eraser" ? "#fff" : `rgb(${CLASS_RGB[this.cls].join(",")})`;
  }

  onKey(e) {
    if (!this.hover && !this.box.classList.contains("expanded")) return;
    const tag = e.target && e.target.tagName;
    if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA") return;
    let handled = true;
    const mod = e.ctrlKey || e.metaKey;
    if (mod && (e.key === "z" || e.key === "Z")) { if (e.shiftKey) this.redo(); else this.undo(); }
    else if (mod && e.key === "y") this.redo();
    else if (mod) handled = false;
    else if (e.key === "[") this.setRadius(this.radius / 1.25);
    else if (e.key === "]") this.setRadius(this.radius * 1.25);
    else if (e.key === "1" || e.key === "2" || e.key === "3") this.setClass(+e.key);
    else if (e.key === "b") this.setTool("brush");
    else if (e.key === "e") this.setTool("eraser");
    else if (e.key === "0") { this.userZoomed = false; this.fit(); }
    else handled = false;
    if (handled) { e.preventDefault(); e.stopImmediatePropagation(); }
  }
}

function mount(pg) {
  const root = document.getElementById("paint-panel");
  if (!root || root.dataset.mounted) return;
  root.dataset.mounted = "1";
  new PaintPanel(root, pg).start();
}

page.when((pg) => pg.session, mount);
