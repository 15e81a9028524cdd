// TerrainStudio front end (plain ES module, no build step): the page logic of the session browser
// and of the session view (both in index.html). On the session page it fills the shared
// store `page` of lib.js (session, frame, ...) that the labels / paint / rerun panels subscribe to,
// and provides page.seek(k).

import { $, api, apiRaw, el, fmt, page, sidPath, testHandle, toast, token, withToken } from "./lib.js";
import { initTabs } from "./tabs.js";

const params = new URLSearchParams(location.search);

// ------------------------------------------------------------------ session browser
async function initIndex() {
  const tbody = $("#sessions tbody");
  try {
    const h = await api("/api/health");
    $("#data-dir").textContent = h.data_dir;
    const data = await api("/api/sessions");
    const rows = data.sessions.map((s) => ({ s, tr: sessionRow(s), text: [s.id, s.name, s.robot, ...sensorList(s)].join(" ").toLowerCase() }));
    // search and sort (folders with hundreds of runs): the rows are made once, filtered and ordered here
    let sortKey = null, sortDir = 1;
    const render = () => {
      const q = $("#session-search").value.trim().toLowerCase();
      let shown = rows.filter((r) => !q || q.split(/\s+/).every((w) => r.text.includes(w)));
      if (sortKey) shown = [...shown].sort((x, y) => { const a = x.s[sortKey] ?? -1, b = y.s[sortKey] ?? -1; return (a < b ? -1 : a > b ? 1 : 0) * sortDir; });
      tbody.replaceChildren(...shown.map((r) => r.tr));
      if (!data.sessions.length) tbody.append(el("tr", {}, el("td", { colspan: 10, class: "muted" }, "no valid sessions in this folder")));
      else if (!shown.length) tbody.append(el("tr", {}, el("td", { colspan: 10, class: "muted" }, "no session matches the search")));
      $("#session-count").textContent = `${shown.length} of ${rows.length} sessions`;
      for (const th of document.querySelectorAll("#sessions th[data-sort]")) th.dataset.dir = th.dataset.sort === sortKey ? (sortDir > 0 ? "asc" : "desc") : "";
    };
    for (const th of document.querySelectorAll("#sessions th[data-sort]")) {
      th.style.cursor = "pointer";
      th.addEventListener("click", () => { if (sortKey === th.dataset.sort) sortDir = -sortDir; else { sortKey = th.dataset.sort; sortDir = 1; } render(); });
    }
    $("#session-search").addEventListener("input", render);
    render();
    const inv = $("#invalid");
    inv.innerHTML = "";
    for (const b of data.invalid) {
      const li = el("li", { "data-invalid": b.id }, el("b", {}, b.id));
      const ul = el("ul");
      for (const p of b.problems.slice(0, 20)) ul.append(el("li", { class: "problem" }, [p.file, p.field].filter(Boolean).join(" ") + ": " + (p.message || JSON.stringify(p))));
      li.append(ul); inv.append(li);
    }
    $("#invalid-section").hidden = data.invalid.length === 0;
  } catch (e) {
    tbody.innerHTML = "";
    $("#error").hidden = false; $("#error").textContent = String(e.message || e);
  }
}

function sensorList(s) {
  return [...s.sensors.cameras.map((c) => "cam:" + c), s.sensors.lidar_scans ? `lidar(${s.sensors.lidar_scans})` : null,
    s.sensors.imu ? "imu" : null, s.sensors.odometry ? "odom" : null, s.sensors.power ? "power" : null,
    s.sensors.joints.length ? `joints(${s.sensors.joints.length})` : null, s.sensors.foot_force ? "foot force" : null].filter(Boolean);
}

function bar(frac) {
  return el("span", {}, el("span", { class: "progress" }, el("i", { style: `width:${Math.round(frac * 100)}%` })), ` ${Math.round(frac * 100)}%`);
}

/** One row of the session browser: thumbnail, name, counts, terrain-label and hold-painting progress. */
function sessionRow(s) {
  const lp = s.label_progress;
  const painted = s.n_images ? el("span", { title: `${s.n_painted_images} of ${s.n_images} images have painted holds` }, bar(s.n_painted_images / s.n_images), ` (${s.n_painted_images}/${s.n_images})`)
    : el("span", { class: "muted" }, "—");
  const thumb = s.thumbnail ? el("img", { class: "thumb", loading: "lazy", alt: "",
    src: withToken(`/api/sessions/${sidPath(s.id)}/cameras/${encodeURIComponent(s.thumbnail.camera)}/frames/${s.thumbnail.frame}`) }) : "";
  return el("tr", { "data-session": s.id },
    el("td", {}, thumb),
    el("td", {}, el("a", { href: withToken("/session/" + sidPath(s.id)), class: "session-link" }, s.name || s.id),
      s.name !== s.id ? el("div", { class: "muted" }, s.id) : ""),
    el("td", {}, s.robot), el("td", { class: "num" }, fmt(s.duration_s, 1) + " s"), el("td", { class: "num" }, s.n_frames),
    el("td", { class: "num" }, s.n_keyframes), el("td", { class: "num" }, s.n_images), el("td", {}, sensorList(s).join(", ")),
    el("td", { "data-col": "labelled" }, lp === null ? el("span", { class: "muted" }, "—") : bar(lp)), el("td", { "data-col": "painted" }, painted));
}

// ------------------------------------------------------------------ session view
function makeTabId() {
  const a = new Uint8Array(9); crypto.getRandomValues(a);
  return "t" + Array.from(a, (b) => b.toString(16).padStart(2, "0")).join("");
}

class Plot {
  // Stacked strips of series on one <canvas>, with a cursor (the playhead), a time axis [s] at the
  // bottom and, under the pointer, a hover line with each series' value there (canvas.dataset.hover:
  // the same as JSON, {t, values: {name: [...]}}); x is time (s), a click seeks there.
  constructor(canvas, onSeek) {
    this.c = canvas; this.series = []; this.t = []; this.cursor = 0; this.onSeek = onSeek; this.hover = null;
    canvas.addEventListener("mousemove", (ev) => { const r = canvas.getBoundingClientRect(); this.hover = { x: ev.clientX - r.left }; this.draw(); });
    canvas.addEventListener("mouseleave", () => { this.hover = null; delete canvas.dataset.hover; this.draw(); });
    canvas.addEventListener("click", (ev) => {
      if (!this.t.length) return;
      const r = canvas.getBoundingClientRect(); const x = (ev.clientX - r.left) / r.width;
      const a = this.range ? this.range[0] : this.t[0], b = this.range ? this.range[1] : this.t[this.t.length - 1];
      const t = a + x * (b - a);
      this.onSeek && this.onSeek(t);
    });
    new ResizeObserver(() => this.draw()).observe(canvas);
  }
  set(t, series) { this.t = t; this.series = series; this.draw(); }
  setRange(range) { this.range = range; this.draw(); }  // [t0, t1] s shown (the timeline's zoom), or null
  setCursor(t) { this.cursor = t; this.draw(); }
  draw() {
    const c = this.c, dpr = window.devicePixelRatio || 1;
    const W = c.clientWidth, H = c.clientHeight; if (!W || !H) return;
    if (c.width !== Math.round(W * dpr) || c.height !== Math.round(H * dpr)) { c.width = Math.round(W * dpr); c.height = Math.round(H * dpr); }
    const g = c.getContext("2d"); g.setTransform(dpr, 0, 0, dpr, 0, 0); g.clearRect(0, 0, W, H);
    const n = this.series.length; if (!n || !this.t.length) return;
    const AX = 14;  // the time axis below the strips
    const t0 = this.range ? this.range[0] : this.t[0], t1 = this.range ? this.range[1] : (this.t[this.t.length - 1] || 1), sh = (H - AX) / n, left = 44;
    const X = (t) => left + (t - t0) / Math.max(t1 - t0, 1e-9) * (W - left - 4);
    // time axis: ticks at a 1-2-5 step, labelled in seconds
    const span = Math.max(t1 - t0, 1e-9), raw = span / Math.max(2, (W - left) / 70);
    const p10 = Math.pow(10, Math.floor(Math.log10(raw))), step = [1, 2, 5, 10].map((m) => m * p10).find((v) => v >= raw);
    g.font = "10px system-ui"; g.textBaseline = "top"; g.fillStyle = "#9aa0aa"; g.strokeStyle = "#3a3f48";
    for (let tt = Math.ceil(t0 / step) * step; tt <= t1 + 1e-9; tt += step) {
      const x = X(tt); g.beginPath(); g.moveTo(x, H - AX); g.lineTo(x, H - AX + 3); g.stroke();
      g.fillText(`${+tt.toFixed(6)}`, x - 6, H - AX + 3);
    }
    g.fillText("t [s]", 2, H - AX + 3);
    g.font = "10px system-ui"; g.textBaseline = "top";
    this.series.forEach((s, i) => {
      const y0 = i * sh + 3, hh = sh - 14;
      let lo = Infinity, hi = -Infinity;
      for (const line of s.lines) for (const v of line.values) if (v !== null && Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
      if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
      if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
      const Y = (v) => y0 + hh - (v - lo) / (hi - lo) * hh;
      g.strokeStyle = "#2e323a"; g.strokeRect(left, y0, W - left - 4, hh);
      g.fillStyle = "#9aa0aa"; g.fillText(s.name, 2, y0); g.fillText(hi.toPrecision(3), 2, y0 + 11); g.fillText(lo.toPrecision(3), 2, y0 + hh - 10);
      if (lo < 0 && hi > 0) { g.strokeStyle = "#3a3f48"; g.beginPath(); g.moveTo(left, Y(0)); g.lineTo(W - 4, Y(0)); g.stroke(); }
      for (const line of s.lines) {
        g.strokeStyle = line.color; g.lineWidth = 1.2; g.beginPath(); let pen = false;
        const step = Math.max(1, Math.floor(line.values.length / (W * 2)));
        const ok = (k) => k >= 0 && k < line.values.length && line.values[k] !== null && Number.isFinite(line.values[k]);
        g.fillStyle = line.color;
        for (let k = 0; k < line.values.length; k += step) {
          const v = line.values[k];
          if (!ok(k)) { pen = false; continue; }
          const x = X(this.t[k]), y = Y(v);
          if (!ok(k - step) && !ok(k + step)) g.fillRect(x - 2, y - 2, 4, 4);  // isolated value: a dot
          if (pen) g.lineTo(x, y); else { g.moveTo(x, y); pen = true; }
        }
        g.stroke();
      }
    });
    g.strokeStyle = "#ffd34f"; g.lineWidth = 1; g.beginPath(); const xc = X(this.cursor); g.moveTo(xc, 0); g.lineTo(xc, H - AX); g.stroke();
    if (this.hover && this.hover.x >= left) {  // the values under the pointer
      const th = t0 + (this.hover.x - left) / Math.max(W - left - 4, 1) * (t1 - t0);
      let k = 0, lo = 0, hi = this.t.length - 1;
      while (lo <= hi) { const m = (lo + hi) >> 1; if (this.t[m] <= th) { k = m; lo = m + 1; } else hi = m - 1; }
      if (k + 1 < this.t.length && Math.abs(this.t[k + 1] - th) < Math.abs(this.t[k] - th)) k += 1;
      const xh = X(this.t[k]);
      g.strokeStyle = "#ffffff"; g.setLineDash([3, 3]); g.beginPath(); g.moveTo(xh, 0); g.lineTo(xh, H - AX); g.stroke(); g.setLineDash([]);
      const values = {};
      this.series.forEach((s, i) => {
        const vs = s.lines.map((line) => line.values[k]);
        values[s.name] = vs;
        const txt = vs.map((v) => (v === null || v === undefined || !Number.isFinite(v)) ? "—" : v.toPrecision(3)).join(" / ");
        const tw = g.measureText(txt).width, x = Math.min(xh + 4, W - tw - 6), y = i * sh + 3;
        g.fillStyle = "rgba(20,22,26,.85)"; g.fillRect(x - 2, y, tw + 4, 12); g.fillStyle = "#ffffff"; g.fillText(txt, x, y + 1);
      });
      g.fillStyle = "#ffffff"; g.fillText(`t = ${this.t[k].toFixed(2)} s`, Math.min(xh + 4, W - 60), H - AX + 3);
      this.c.dataset.hover = JSON.stringify({ t: this.t[k], k, values });
    }
  }
}

// Table I columns by method: [header, what the column is]
const METHOD_NAMES = {
  li: ["li (gap filling)", "doc 000 baseline: the input map's gaps filled by linear interpolation; the pose solved on it"],
  ground_truth: ["first principle on ground truth", "the pose solved on the dense ground-truth map (the solver's own error)"],
  truth_support: ["first principle on true support", "the pose solved on the simulator's true support layer"],
  input: ["raw input", "the pose solved on the sparse input map, gaps left unknown"],
};

async function initSession() {
  const sid = decodeURIComponent(location.pathname.split("/session/")[1] || "").replaceAll("~", "/");
  const tabId = makeTabId();
  const tabs = initTabs($("#side"), $("#side-tabs"), { initial: params.get("tab") });
  testHandle.showTab = tabs.show; testHandle.tabs = tabs;
  page.set({ sessionId: sid, tabId });
  page.seek = (k) => seek(k);
  const cur = () => page.get().frame;
  let info;
  try {
    info = await api("/api/sessions/" + sidPath(sid));
  } catch (e) {  // an unknown (or invalid) session: a page that says so, with the way back
    $("#status").textContent = String(e.message); $("#status").className = "error";
    document.title = "TerrainStudio — no such session";
    $(".layout").replaceWith(el("main", { class: "browser", id: "no-session" },
      el("h2", {}, e.status === 404 ? `No session "${sid}" in this data folder` : `Session "${sid}" cannot be opened`),
      el("p", { class: "error" }, String(e.message)),
      el("p", {}, el("a", { href: withToken("/"), id: "back-to-sessions" }, "← all sessions"))));
    return;
  }
  page.set({ nFrames: info.n_frames, timestamps: info.timestamps_ns });
  const tS = info.t_s;
  $("#session-name").textContent = `${info.name} · ${info.robot} · ${info.n_frames} frames · ${fmt(info.duration_s, 1)} s`;
  document.title = "TerrainStudio — " + info.name;

  // ---- tab event socket (state changes out, applied / click / job / labels events in). The 3D
  // view is optional: without viser (503) the rest of the page works and no state is sent.
  let ws = null, wsReady = false, viewerOff = false, tabReady = false, pending = null;
  let appliedSeen = -1;  // the newest scene version an "applied" event announced (older reads must not undo it)
  const wsUrl = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + `/api/tabs/${tabId}/events` + (token ? "?token=" + encodeURIComponent(token) : "");
  const sendState = (patch) => {
    if (viewerOff) return;
    if (!tabReady) { pending = { ...(pending || {}), ...patch }; return; }  // sent with the first PUT
    if (wsReady) ws.send(JSON.stringify({ type: "state", patch }));
    else api(`/api/tabs/${tabId}`, { method: "PUT", body: patch }).catch((e) => showStatus(e.message, true));
  };
  function connectWs() {
    if (viewerOff) return;
    ws = new WebSocket(wsUrl);
    ws.onopen = () => { wsReady = true; page.set({ liveEvents: true }); };
    ws.onclose = () => { wsReady = false; page.set({ liveEvents: false }); if (!viewerOff) setTimeout(connectWs, 1000); };
    ws.onmessage = (m) => {
      const ev = JSON.parse(m.data);
      // session-wide events (a label or hold edit in another tab of this session) go to the panels
      // through the store: page.liveEvent (labels.js, paint.js watch it)
      if (ev.type === "labels_changed" || ev.type === "holds_changed" || ev.type === "holds" || ev.type === "labels") page.set({ liveEvent: ev });
      if (ev.type === "applied" && typeof ev.version === "number") appliedSeen = Math.max(appliedSeen, ev.version);
      if (ev.type === "applied" && ev.color_range) { colorRange = ev.color_range; mapLegend($("#color-mode").value); }
      if (ev.type === "applied") { if (!layersLoaded || (ev.layers && ev.layers.join(",") !== shownLayers.join(","))) refreshLayers(); $("#applied").textContent = `scene: frame ${ev.frame}` + (ev.update_ms ? ` (${ev.update_ms.toFixed(0)} ms)` : "") + (ev.error ? " error: " + ev.error : ""); }
      else if (ev.type === "click") { showCell(ev.report); page.set({ lastClick: ev.report }); }
      else if (ev.type === "job") { refreshJobs(); refreshResults(); layersLoaded = false; }
      else if (ev.type === "labels") { layersLoaded = false; }
      else if (ev.type === "error") showStatus(ev.detail, true);
    };
  }
  function showStatus(msg, bad) { const s = $("#status"); s.textContent = msg; s.className = bad ? "error" : "muted"; }

  // ---- timeline
  const slider = $("#frame-slider"); slider.max = info.n_frames - 1;
  const frameInput = $("#frame-input"); frameInput.max = info.n_frames - 1;
  let playing = false, speed = 1, playT = 0, lastTs = null, lastSent = -1;
  const frameAtTime = (t) => { let lo = 0, hi = tS.length - 1; while (lo < hi) { const m = (lo + hi + 1) >> 1; if (tS[m] <= t) lo = m; else hi = m - 1; } return lo; };
  function seek(k, fromPlay = false) {
    k = Math.max(0, Math.min(info.n_frames - 1, Math.round(k)));
    if (!fromPlay) playT = tS[k];
    if (k === cur() && lastSent === k) return;
    const z = page.get().zoom;  // a zoomed timeline follows the playhead out of its window
    if (z && (k < z[0] || k > z[1])) { const w = z[1] - z[0], lo = Math.max(0, Math.min(info.n_frames - 1 - w, k - Math.round(w / 2))); setZoom([lo, lo + w]); }
    slider.value = k; frameInput.value = k;
    $("#time-label").textContent = `t = ${fmt(tS[k], 2)} s`;
    plot.setCursor(tS[k]); errPlot.setCursor(tS[k]); errStrip.cursor();
    updateCamera();
    if (lastSent !== k) { sendState({ frame: k }); lastSent = k; }
    page.set({ frame: k });  // the panels follow
    followUrl(k);
    mapNote(k);
  }
  // the page URL follows the frame (?frame=K: a link opens that moment); replaced, not pushed, and at
  // most every 250 ms while playing
  let urlTimer = null;
  function followUrl(k) {
    clearTimeout(urlTimer);
    urlTimer = setTimeout(() => {
      const u = new URL(location.href); u.searchParams.set("frame", String(k));
      history.replaceState(history.state, "", u.pathname + u.search + u.hash);
    }, playing ? 250 : 0);
  }
  // bookmarks: frames the user marked (m or the button), kept per session in localStorage; a click goes there
  const BM_KEY = "ts.bookmarks." + sid;
  const bookmarks = () => { try { return JSON.parse(localStorage.getItem(BM_KEY) || "[]"); } catch (_) { return []; } };
  function renderBookmarks() {
    $("#bookmarks").replaceChildren(...bookmarks().map((k) => el("span", { class: "bookmark", "data-frame": k },
      el("button", { class: "bm-go", title: `go to frame ${k}`, onclick: () => seek(k) }, `★ ${fmt(tS[k], 1)} s`),
      el("button", { class: "bm-del", title: "remove this bookmark", onclick: () => { localStorage.setItem(BM_KEY, JSON.stringify(bookmarks().filter((b) => b !== k))); renderBookmarks(); } }, "×"))));
  }
  function addBookmark() {
    const k = cur(); const b = bookmarks();
    if (b.includes(k)) { toast(`frame ${k} is already bookmarked`); return; }
    localStorage.setItem(BM_KEY, JSON.stringify([...b, k].sort((x, y) => x - y))); renderBookmarks();
    toast(`bookmarked frame ${k} (t = ${fmt(tS[k], 2)} s)`);
  }
  $("#bookmark-add").addEventListener("click", addBookmark);
  // timeline zoom: the slider, the label bands and the plots show frames [a, b] (page.zoom)
  function setZoom(z) {
    const n = info.n_frames - 1;
    if (z && (z[0] <= 0 && z[1] >= n)) z = null;
    page.set({ zoom: z });
    slider.min = z ? z[0] : 0; slider.max = z ? z[1] : n; slider.value = cur();
    const r = z ? [tS[z[0]], tS[z[1]]] : null;
    plot.setRange(r); errPlot.setRange(r);
    $("#zoom-label").textContent = z ? `${fmt(tS[z[0]], 1)}–${fmt(tS[z[1]], 1)} s` : "";
  }
  function zoomBy(f) {
    const n = info.n_frames - 1, [a, b] = page.get().zoom || [0, n];
    const w = Math.max(10, Math.round((b - a) * f)), lo = Math.max(0, Math.min(n - w, Math.round(cur() - w / 2)));
    setZoom(w >= n ? null : [lo, Math.min(n, lo + w)]);
  }
  $("#zoom-in").addEventListener("click", () => zoomBy(0.5));
  $("#zoom-out").addEventListener("click", () => zoomBy(2));
  $("#zoom-all").addEventListener("click", () => setZoom(null));
  renderBookmarks();
  // before the first keyframe there is no heightmap to show: say so (the session opens at frame 0)
  function mapNote(k) {
    const n = $("#map-note"); const kfs = info.keyframe_indices || [];
    if (!kfs.length) { n.textContent = "no maps in this session"; n.hidden = false; return; }
    n.hidden = k >= kfs[0];
    if (!n.hidden) {
      n.replaceChildren(`no map before t = ${fmt(tS[kfs[0]], 2)} s (frame ${kfs[0]}, the first keyframe) `,
        el("button", { id: "go-first-map", onclick: () => seek(kfs[0]) }, "go there"));
    }
  }
  slider.addEventListener("input", () => seek(+slider.value));
  frameInput.addEventListener("change", () => seek(+frameInput.value));
  $("#time-input").addEventListener("change", (e) => seek(frameAtTime(+e.target.value)));
  $("#play").addEventListener("click", () => togglePlay());
  $("#speed").addEventListener("change", (e) => { speed = +e.target.value; });
  $("#step-back").addEventListener("click", () => seek(cur() - 1));
  $("#step-fwd").addEventListener("click", () => seek(cur() + 1));
  function togglePlay() {
    playing = !playing; $("#play").textContent = playing ? "⏸ pause" : "▶ play";
    if (playing) { if (cur() >= info.n_frames - 1) seek(0); playT = tS[cur()]; lastTs = null; requestAnimationFrame(tick); }
  }
  function tick(ts) {
    if (!playing) return;
    if (lastTs !== null) playT += (ts - lastTs) / 1000 * speed;
    lastTs = ts;
    const k = frameAtTime(playT);
    if (k !== cur()) seek(k, true);
    if (k >= info.n_frames - 1) { togglePlay(); return; }
    requestAnimationFrame(tick);
  }
  // keys: the help overlay (?), Esc out of a text box, the timeline keys (with a toast for play)
  const help = $("#help-overlay");
  const showHelp = (on) => { help.hidden = !on; };
  $("#help-button").addEventListener("click", () => showHelp(help.hidden));
  $("#help-close").addEventListener("click", () => showHelp(false));
  help.addEventListener("click", (e) => { if (e.target === help) showHelp(false); });
  let boxHintAt = 0;
  document.addEventListener("keydown", (e) => {
    const t = e.target;
    const inBox = t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA" || t.isContentEditable);
    if (e.key === "Escape") {
      if (!help.hidden) { showHelp(false); e.preventDefault(); return; }
      if (inBox) { t.blur(); toast("keys back to the page (timeline, labels)"); e.preventDefault(); return; }
    }
    if (inBox) {
      const textual = t.tagName === "TEXTAREA" || t.isContentEditable || (t.tagName === "INPUT" && !["range", "checkbox", "radio", "button", "color"].includes(t.type));
      if (textual && (e.key === "ArrowLeft" || e.key === "ArrowRight") && Date.now() - boxHintAt > 4000) {
        boxHintAt = Date.now();
        toast("← → edit this box — Esc gives the keys back to the timeline", "warn");
      }
      return;
    }
    if (e.key === "?" && !e.ctrlKey && !e.metaKey) { e.preventDefault(); showHelp(help.hidden); return; }
    if (e.key === "m" && !e.ctrlKey && !e.metaKey && !e.altKey) { e.preventDefault(); addBookmark(); return; }
    const big = Math.max(1, Math.round(info.n_frames / 20));
    if (e.code === "Space") { e.preventDefault(); togglePlay(); toast(playing ? `▶ playing at ${speed}×` : "⏸ paused"); }
    else if (e.key === "ArrowRight") { e.preventDefault(); seek(cur() + (e.shiftKey ? big : 1)); }
    else if (e.key === "ArrowLeft") { e.preventDefault(); seek(cur() - (e.shiftKey ? big : 1)); }
  });

  // ---- camera
  const camSel = $("#camera-select");
  for (const c of info.cameras) camSel.append(el("option", { value: c.name }, c.name));
  if (!info.cameras.length) { $("#camera-panel").append(el("div", { class: "muted" }, "no cameras in this session")); }
  let camTimer = null;
  function updateCamera() {
    if (!info.cameras.length) return;
    clearTimeout(camTimer);
    camTimer = setTimeout(async () => {
      const kind = $("#camera-kind").value;
      const img = $("#camera-img");
      const cam = info.cameras.find((c) => c.name === camSel.value) || info.cameras[0];
      // the image shown is the latest at or before the playhead: say when it was taken
      let m = -1; for (let lo = 0, hi = cam.frames.length - 1; lo <= hi;) { const mid = (lo + hi) >> 1; if (cam.frames[mid] <= cur()) { m = mid; lo = mid + 1; } else hi = mid - 1; }
      const camInfo = $("#camera-info");
      $("#depth-legend").hidden = kind !== "depth" || m < 0;
      if (m < 0) {  // nothing to ask the server for (no 404)
        img.removeAttribute("src"); img.alt = "no image yet";
        camInfo.textContent = cam.frames.length ? `no image before t = ${fmt(tS[cam.frames[0]], 2)} s (frame ${cam.frames[0]})` : "no images";
        return;
      }
      const dt = tS[cur()] - tS[cam.frames[m]];
      camInfo.textContent = `image ${m + 1}/${cam.frames.length} taken at t = ${fmt(tS[cam.frames[m]], 2)} s · playhead ${fmt(tS[cur()], 2)} s` +
        (dt > 1e-6 ? ` (image ${fmt(dt, 2)} s older)` : " (now)");
      camInfo.dataset.imageFrame = cam.frames[m];
      const url = withToken(`/api/sessions/${sidPath(sid)}/cameras/${encodeURIComponent(cam.name)}/frames/${cur()}?kind=${kind}`);
      if (kind !== "depth") { img.src = url; return; }
      try {  // depth: the colour scale's top (X-Depth-Max-M) goes to the legend
        const r = await apiRaw(url);
        $("#depth-max").textContent = fmt(+r.headers.get("X-Depth-Max-M"), 2) + " m";
        const old = img.src; img.src = URL.createObjectURL(await r.blob());
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
      } catch (e) { img.alt = e.message; }
    }, playing ? 60 : 0);
  }
  camSel.addEventListener("change", updateCamera); $("#camera-kind").addEventListener("change", updateCamera);
  $("#camera-img").addEventListener("error", () => { $("#camera-img").alt = "no image at this frame"; });

  // ---- signal plots (filled once the signals arrive, after the session is loaded)
  const plot = new Plot($("#plots"), (t) => seek(frameAtTime(t)));
  const errPlot = new Plot($("#error-plots"), (t) => seek(frameAtTime(t)));
  async function loadSignals() {
    const sig = await api(`/api/sessions/${sidPath(sid)}/signals`);
    const plotSeries = [
      { name: "roll [rad]", lines: [{ values: sig.roll, color: "#4fa3ff" }] },
      { name: "pitch [rad]", lines: [{ values: sig.pitch, color: "#5fd38d" }] },
      { name: "z [m]", lines: [{ values: sig.z, color: "#e5c07b" }] },
      { name: "speed [m/s]", lines: [{ values: sig.speed, color: "#c678dd" }] },
    ];
    if (sig.power) plotSeries.push({ name: "power [W]", lines: [{ values: sig.power, color: "#ff7b72" }] });
    if (sig.cot) plotSeries.push({ name: "CoT per stride", lines: [{ values: sig.cot, color: "#d9822b" }] });
    plot.set(sig.t_s, plotSeries);
  }

  // ---- layers
  const layerState = {};
  let layersLoaded = false, shownLayers = [];  // the layer names of the table (map names + "labels")
  let layersBusy = false, layersAgain = false;
  async function refreshLayers() {
    if (viewerOff || !tabReady) return;
    if (layersBusy) { layersAgain = true; return; }  // asked while a read is under way: read once more after it
    let tab;
    layersBusy = true;
    try { tab = await api(`/api/tabs/${tabId}/scene`); } catch (e) { showStatus("3D layers: " + e.message, true); return; }
    finally { layersBusy = false; if (layersAgain) { layersAgain = false; setTimeout(refreshLayers, 0); } }
    const maps = (tab.scene && tab.scene.maps) || {};
    const names = Object.keys(maps);
    // a read that started before the newest "applied" event may answer an older scene: its range
    // would put back a frame's legend that is no longer shown
    if (tab.scene && tab.scene.color_range && (tab.scene.version ?? -1) >= appliedSeen) { colorRange = tab.scene.color_range; mapLegend(tab.state.color_mode); }
    const labels = tab.scene && tab.scene.labels;
    if (!names.length && !(labels && labels.available)) return;
    layersLoaded = true;
    shownLayers = [...names].sort().concat(labels && labels.available ? ["labels"] : []);
    const tbody = $("#layers tbody"); tbody.innerHTML = "";
    const robotSel = $("#robot-map"); const cur = tab.state.robot_map; robotSel.innerHTML = "";
    for (const n of names) {
      const m = maps[n];
      layerState[n] = { visible: m.visible, opacity: m.opacity };
      const cb = el("input", { type: "checkbox", "data-layer": n }); cb.checked = m.visible;
      cb.addEventListener("change", () => { layerState[n].visible = cb.checked; sendState({ layers: { [n]: { visible: cb.checked } } }); });
      const op = el("input", { type: "range", min: 0.05, max: 1, step: 0.05, value: m.opacity, "data-opacity": n });
      op.addEventListener("change", () => sendState({ layers: { [n]: { opacity: +op.value } } }));
      tbody.append(el("tr", {}, el("td", {}, cb), el("td", {}, n), el("td", {}, op)));
      robotSel.append(el("option", { value: n }, n));
    }
    if (labels && labels.available) {  // the terrain-label overlay (labelled cells + footholds)
      const cb = el("input", { type: "checkbox", "data-layer": "labels" }); cb.checked = labels.visible;
      cb.addEventListener("change", () => sendState({ layers: { labels: { visible: cb.checked } } }));
      const op = el("input", { type: "range", min: 0.05, max: 1, step: 0.05, value: labels.opacity, "data-opacity": "labels" });
      op.addEventListener("change", () => sendState({ layers: { labels: { opacity: +op.value } } }));
      tbody.append(el("tr", {}, el("td", {}, cb), el("td", { title: `${labels.n_cells} labelled cells, ${labels.n_footholds} footholds` }, "labels"), el("td", {}, op)));
    }
    robotSel.value = names.includes(cur) ? cur : "ground_truth";
  }
  $("#robot-map").addEventListener("change", (e) => sendState({ robot_map: e.target.value }));
  $("#color-mode").addEventListener("change", (e) => { sendState({ color_mode: e.target.value }); mapLegend(e.target.value); });

  // ---- legends: the map colour scale (height: turbo over the frame's shared range of world z;
  // error: coolwarm, signed, saturating at +-0.30 m as viz/scene_colors.error_colors), the terrain
  // classes' colours; the robot / trajectory swatches are static in index.html
  let colorRange = null;
  function mapLegend(mode) {
    const bar = $("#legend-bar");
    if (mode === "error") {
      bar.className = "legend-bar coolwarm";
      $("#legend-map-title").textContent = "error vs ground truth [m]: blue too low, red too high";
      $("#legend-lo").textContent = "−0.30"; $("#legend-hi").textContent = "+0.30 m";
    } else {
      bar.className = "legend-bar turbo";
      $("#legend-map-title").textContent = "height (world z) [m]";
      $("#legend-lo").textContent = colorRange ? fmt(colorRange[0], 2) : "";
      $("#legend-hi").textContent = colorRange ? fmt(colorRange[1], 2) + " m" : "";
    }
    $("#legend").dataset.mode = mode;
  }
  mapLegend($("#color-mode").value);
  page.watch("labelClasses", (classes) => {
    $("#legend-classes").replaceChildren(...(classes.length ? ["terrain classes: "] : []),
      ...classes.flatMap((c, i) => [i ? " · " : "", el("span", { class: "swatch", style: `background:${c.color}`, "data-class": c.name }), c.name]));
  });
  for (const k of ["show_robot", "show_solver", "show_trajectories", "show_lidar", "show_camera", "follow_camera"]) {
    const cb = $("#" + k); cb.addEventListener("change", () => sendState({ [k]: cb.checked }));
  }

  // ---- clicked cell
  function showCell(rep) {
    const lines = [`x = ${fmt(rep.x)} m  y = ${fmt(rep.y)} m  (frame ${rep.frame}, keyframe ${rep.keyframe}, hit ${rep.hit ? rep.hit.map : ""})`];
    // every value with its unit (the server names it: m, m², points, class id, 0/1, rad, 1)
    const withUnit = (m, k, v) => { const u = (m.units || {})[k]; return fmt(v) + (u === "m" || u === "m²" || u === "rad" ? " " + u : u ? ` (${u})` : ""); };
    if (rep.label) {
      const cls = page.get().labelClasses.find((c) => c.id === rep.label.class_id);
      lines.push(`label: ${rep.label.class_id === 0 ? "unlabelled" : (cls ? cls.name : "class " + rep.label.class_id)}`);
    }
    for (const [name, m] of Object.entries(rep.maps)) {
      if (!m.inside) { lines.push(`${name}: outside`); continue; }
      const vals = Object.entries(m.layers).map(([k, v]) => `${k}=${v === null ? "unknown" : withUnit(m, k, v)}`).join("  ");
      lines.push(`${name} [${m.i}, ${m.j}]: ${vals}`);
    }
    $("#cell-report").textContent = lines.join("\n");
  }

  // ---- inference
  async function runJob(method, scope) {
    const params = method === "pose" ? { map: $("#pose-map").value } : {};
    try {
      await api("/api/jobs", { method: "POST", body: { session_id: sid, method, frames: scope === "frame" ? cur() : "all", params } });
      refreshJobs();
    } catch (e) { showStatus(e.message, true); }
  }
  $("#run-model-frame").addEventListener("click", () => runJob($("#model-select").value, "frame"));
  $("#run-model-all").addEventListener("click", () => runJob($("#model-select").value, "all"));
  // the learned models (map methods of models/) and every map the pose can be solved on. A model
  // trained for another robot, or on visual feature channels this run does not have, would only
  // fail as a job (the server's checks in infer/methods/learned.py, learn/support/evaluate.py): it
  // is listed greyed out with the reason, and the first model that fits is chosen.
  const sessionFeatures = ((info.manifest || {}).keyframes || {}).feature_names || [];
  function unfit(m) {
    const card = (m.info && m.info.card) || {};
    if (card.robot && card.robot !== info.robot) return `trained for ${card.robot}, not ${info.robot}`;
    const feats = (card.input_channels || []).slice(2);
    if (feats.length && feats.join() !== sessionFeatures.join()) return `needs visual features (${feats.join(", ")}); this run has ${sessionFeatures.length ? sessionFeatures.join(", ") : "none"}`;
    return "";
  }
  async function loadMethods() {
    const { methods } = await api("/api/methods");
    const all = methods.filter((m) => m.kind === "map" && m.info && m.info.learned);
    const learned = all.filter((m) => !unfit(m));
    const msel = $("#model-select"); msel.innerHTML = "";
    for (const m of learned) msel.append(el("option", { value: m.name, title: m.title }, m.name));
    for (const m of all.filter((x) => unfit(x))) msel.append(el("option", { value: m.name, disabled: true, title: m.title }, `${m.name} (${unfit(m)})`));
    $("#model-row").hidden = !learned.length; $("#no-models").hidden = !!learned.length;
    if (all.length && !learned.length) {  // say why none of them is offered (grouped by reason)
      const why = new Map();
      for (const m of all) why.set(unfit(m), [...(why.get(unfit(m)) || []), m.name]);
      $("#no-models").textContent = "no learned support-terrain model fits this run: " +
        [...why].map(([reason, names]) => `${names.join(", ")} ${reason}`).join("; ") + " — train one on runs like it (scripts/train_models.sh), or serve --models DIR";
    }
    const psel = $("#pose-map"); const keep = psel.value; psel.innerHTML = "";
    const maps = [["li", "li"], ...learned.map((m) => [m.name, m.name]), ["ground_truth", "ground truth"], ["input", "input"], ["truth_support", "true support"]];
    for (const [v, t] of maps) psel.append(el("option", { value: v }, t));
    psel.value = maps.some(([v]) => v === keep) ? keep : "li";
  }
  $("#run-li-frame").addEventListener("click", () => runJob("li", "frame"));
  $("#run-li-all").addEventListener("click", () => runJob("li", "all"));
  $("#run-pose-frame").addEventListener("click", () => runJob("pose", "frame"));
  $("#run-pose-all").addEventListener("click", () => runJob("pose", "all"));
  // The job list is updated in place (a row per job id, created once): its cancel button stays under
  // the pointer while the progress moves, so a click on it lands.
  let jobsTimer = null;
  const jobLabel = (j) => j.kind === "infer" ? `${j.method}${j.params.map ? "(" + j.params.map + ")" : ""} · ${j.n_indices} idx` : j.title;
  async function cancelJob(id, btn) {
    btn.disabled = true; btn.textContent = "cancelling…";
    try { await api("/api/jobs/" + id, { method: "DELETE" }); } catch (e) { showStatus("cancel: " + e.message, true); }
    refreshJobs();
  }
  async function refreshJobs() {
    clearTimeout(jobsTimer);
    const { jobs } = await api("/api/jobs?session_id=" + encodeURIComponent(sid));
    const box = $("#jobs");
    const shown = jobs.slice(-8).reverse();
    const keep = new Set(shown.map((j) => j.id));
    for (const row of [...box.children]) if (!keep.has(row.dataset.job)) row.remove();
    let active = false, prev = null;
    for (const j of shown) {
      const running = j.status === "running" || j.status === "queued"; active ||= running;
      let row = box.querySelector(`.job[data-job="${CSS.escape(j.id)}"]`);
      if (!row) {
        row = el("div", { class: "job", "data-job": j.id },
          el("span", { class: "job-title" }, jobLabel(j)),
          el("span", { class: "progress" }, el("i", {})),
          el("span", { class: "job-status" }));
      }
      if ((prev ? prev.nextSibling : box.firstChild) !== row) { if (prev) prev.after(row); else box.prepend(row); }
      prev = row;
      row.dataset.status = j.status;
      row.querySelector(".progress > i").style.width = `${Math.round(j.progress * 100)}%`;
      const st = row.querySelector(".job-status");
      st.className = "job-status " + (j.status === "failed" ? "error" : "muted");
      st.textContent = j.status + (j.error ? ": " + j.error : "");
      let btn = row.querySelector("button.job-cancel");
      if (running && !btn) {
        btn = el("button", { class: "job-cancel", title: "stop this job after its current step" }, "cancel");
        btn.addEventListener("click", () => cancelJob(j.id, btn));
        row.append(btn);
      } else if (!running && btn) btn.remove();
    }
    if (active) jobsTimer = setTimeout(() => { refreshJobs(); }, 500);
    else { refreshResults(); refreshLayers(); }
  }

  // ---- results: Table I and error plots
  async function refreshResults() {
    const res = await api(`/api/sessions/${sidPath(sid)}/results`);
    const t = res.table; const box = $("#metrics-table"); box.innerHTML = "";
    if (!t.columns.length) { box.append(el("div", { class: "muted" }, "no results yet: run li and pose")); errPlot.set([], []); return; }
    // columns by method (doc 000 Table I): the support-terrain method that made the map, and the pose
    // solved on it; the reference map against itself has no error to show ("ref.", not 0.000)
    const table = el("table", { class: "table", id: "table-i" });
    const method = (c) => METHOD_NAMES[c] || [`${c} (learned model)`, "its map; the pose solved on it"];
    table.append(el("thead", {}, el("tr", {}, el("th", {}, ""), el("th", {}, "errors"), ...t.columns.map((c) =>
      el("th", { class: "num", "data-col": c, title: method(c)[1] }, method(c)[0], el("div", { class: "muted method-sub" }, c))))));
    const tb = el("tbody");
    const units = { roll: "roll [rad]", pitch: "pitch [rad]", z: "z [m]", heightmap: "heightmap [m]" };
    const ref = t.heightmap_reference || "ground_truth";
    for (const block of ["measured", "all"]) {
      const rows = block === "measured" ? ["roll", "pitch", "z"] : ["roll", "pitch", "z", "heightmap"];
      rows.forEach((r, i) => tb.append(el("tr", { "data-row": `${block}.${r}` }, el("td", {}, i === 0 ? block : ""), el("td", {}, units[r]),
        ...t.columns.map((c) => (r === "heightmap" && c === ref)
          ? el("td", { class: "num muted", "data-col": c, "data-reference": "", title: "the reference map itself: no error to measure" }, "ref.")
          : el("td", { class: "num", "data-col": c }, fmt(t.blocks[block][r][c]))))));
    }
    table.append(tb); box.append(table);
    box.append(el("div", { class: "muted" }, `heightmap RMS against the ${t.heightmap_reference === "truth_support" ? "true support (a flexible run: doc 000 Table II)" : "ground truth"} on cells below ${t.gt_height_limit} m; measured = ${t.n_measured_frames ?? "?"}/${t.n_frames ?? "?"} frames whose input is known under every robot point (${t.n_measured_keyframes}/${t.n_keyframes} keyframes)`));
    const palette = ["#56b6c2", "#e06c75", "#98c379", "#e5c07b", "#61afef", "#d19a66"];  // models: apart from li's orange
    const colors = { li: "#ff9f1a", ground_truth: "#5fd38d", input: "#4fa3ff", truth_support: "#c678dd" };
    Object.keys(res.pose_errors).filter((s) => !(s in colors)).forEach((s, i) => { colors[s] = palette[i % palette.length]; });
    const srcs = Object.keys(res.pose_errors);
    errPlot.set(tS, ["roll", "pitch", "z"].map((q) => ({ name: `${q} err`, lines: srcs.map((s) => ({ values: res.pose_errors[s][q], color: colors[s] || "#ddd" })) })));
    const legend = $("#error-legend"); legend.innerHTML = "";
    srcs.forEach((s, i) => legend.append(i ? " · " : "", el("span", { class: "swatch", "data-source": s, style: `background:${colors[s] || "#ddd"}` }), `pose on ${s}`));
    if (srcs.length) legend.append(" — per frame: roll, pitch [rad], z [m] of the pose minus the recorded one");
    errStrip.set(res.pose_errors);
  }

  // ---- pose-error strip under the timeline: one band per map the pose was solved on, coloured by
  // the tilt error sqrt(d_roll^2 + d_pitch^2) of each frame (green 0 -> yellow 5 -> red >= 10 deg;
  // grey: not computed); a click goes to that frame
  const errStrip = (() => {
    const cv = $("#error-strip"); let rows = [];
    const BAND = 9, GAP = 2, FULL = 10;  // px, px, deg
    function colour(e) {
      if (e === null || !Number.isFinite(e)) return [60, 62, 68];
      const u = Math.min(1, e / FULL);
      return u < 0.5 ? [Math.round(95 + 2 * u * (230 - 95)), Math.round(211 + 2 * u * (200 - 211)), Math.round(141 - 2 * u * 141)]
        : [Math.round(230 + (2 * u - 1) * (255 - 230)), Math.round(200 - (2 * u - 1) * 200), 0];
    }
    function draw() {
      const n = info.n_frames;
      cv.width = Math.max(1, cv.clientWidth); cv.height = rows.length * (BAND + GAP);
      const ctx = cv.getContext("2d"); const W = cv.width;
      ctx.clearRect(0, 0, W, cv.height);
      rows.forEach(([, err], r) => {
        const img = ctx.createImageData(W, BAND);
        for (let x = 0; x < W; x++) {
          const a = Math.floor(x * n / W), b = Math.max(a + 1, Math.floor((x + 1) * n / W));
          let worst = null;  // the worst frame under this pixel column
          for (let k = a; k < b; k++) if (err[k] !== null && (worst === null || err[k] > worst)) worst = err[k];
          const [R, G, B] = colour(worst);
          for (let y = 0; y < BAND; y++) { const i = 4 * (y * W + x); img.data[i] = R; img.data[i + 1] = G; img.data[i + 2] = B; img.data[i + 3] = 255; }
        }
        ctx.putImageData(img, 0, r * (BAND + GAP));
      });
      const x = (cur() + 0.5) * W / n; ctx.fillStyle = "#fff"; ctx.fillRect(Math.round(x), 0, 1, cv.height);
    }
    cv.addEventListener("click", (e) => { const r = cv.getBoundingClientRect(); seek(Math.floor((e.clientX - r.left) / r.width * info.n_frames)); });
    return {
      set(poseErrors) {
        const deg = 180 / Math.PI;
        rows = Object.entries(poseErrors).map(([src, e]) => [src, e.roll.map((r, k) => (r === null || e.pitch[k] === null) ? null : deg * Math.hypot(r, e.pitch[k]))]);
        $("#error-strip-box").hidden = !rows.length;
        cv.dataset.sources = rows.map(([s]) => s).join(",");
        $("#error-strip-legend").textContent = rows.length ? `pose tilt error per frame, top to bottom: ${rows.map(([s]) => s).join(", ")} · green 0, yellow 5, red ≥ ${FULL}° · grey: not solved · click to go there` : "";
        if (rows.length) draw();
      },
      cursor() { if (rows.length) draw(); },
    };
  })();

  // ---- the session is loaded: the labels / paint / rerun panels mount now, whatever the 3D view does
  // Start at ?frame=K if given, else at frame 0 (a note says when the first map comes).
  const askedFrame = parseInt(params.get("frame") || "", 10);
  seek(Number.isFinite(askedFrame) ? Math.max(0, Math.min(info.n_frames - 1, askedFrame)) : 0);
  page.set({ session: info });
  loadSignals().catch((e) => showStatus("signals: " + e.message, true));
  refreshJobs().catch((e) => showStatus("jobs: " + e.message, true));
  refreshResults().catch((e) => showStatus("results: " + e.message, true));
  loadMethods().catch((e) => showStatus("methods: " + e.message, true));
  startViewer();

  // ---- 3D view (one viser client per tab, proxied through this app)
  async function startViewer() {
    try {
      await api(`/api/tabs/${tabId}`, { method: "PUT", body: { session_id: sid, frame: cur(), show_solver: $("#show_solver").checked, follow_camera: $("#follow_camera").checked, ...(pending || {}) } });
    } catch (e) {
      viewerOff = true;
      $("#viewer").replaceWith(el("div", { id: "viewer-off", class: "muted viewer-off" }, "3D view unavailable: " + e.message));
      showStatus("3D view unavailable: " + e.message, e.status !== 503);
      return;
    }
    pending = null; tabReady = true;
    if (lastSent !== cur()) sendState({ frame: cur() });
    const frameEl = $("#viewer");
    frameEl.dataset.tab = tabId;
    frameEl.addEventListener("load", () => { forwardViewerKeys(frameEl); viserPanel(frameEl); });
    frameEl.src = withToken(`/viser/${tabId}/`);
    connectWs();
    setTimeout(refreshLayers, 1500);
  }
}

// Keys pressed while the 3D view (the viser iframe, same origin through the proxy) has the focus:
// viser keeps its camera keys (W A S D Q E and the arrows move the camera); every other key (space,
// digits, ctrl+z, , . < > Delete ...) goes on to the page's shortcuts. Escape hands the focus back
// to the page, so the arrows step frames again.
const VISER_CAMERA_KEYS = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);
function forwardViewerKeys(frameEl) {
  let doc;
  try { doc = frameEl.contentDocument; } catch (_) { return; }  // not same-origin: nothing to forward
  if (!doc || doc.__tsKeys) return;
  doc.__tsKeys = true;
  doc.addEventListener("keydown", (e) => {
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA" || t.isContentEditable)) return;
    if (e.key === "Escape") { e.preventDefault(); frameEl.blur(); window.focus(); return; }
    if (VISER_CAMERA_KEYS.has(e.code) && !e.ctrlKey && !e.metaKey) return;
    const fwd = new KeyboardEvent("keydown", { key: e.key, code: e.code, shiftKey: e.shiftKey, ctrlKey: e.ctrlKey, altKey: e.altKey,
      metaKey: e.metaKey, repeat: e.repeat, bubbles: true, cancelable: true });
    document.body.dispatchEvent(fwd);
    if (fwd.defaultPrevented) e.preventDefault();
  });
}

// viser's own control panel (connection, scene tree, developer settings) took ~40 % of the 3D view:
// the server minimises it for every tab (viewer.py); "viser panel" (remembered in localStorage
// "ts.viserPanel") opens it again. The iframe is same-origin (the proxy), so the page presses viser's
// own minimise / expand control of the panel (viser 1.1: aria-expanded on that control).
const VISER_PANEL_KEY = "ts.viserPanel";
function viserPanel(frameEl) {
  const cb = $("#show_viser_panel");
  if (!cb) return;
  let doc;
  try { doc = frameEl.contentDocument; } catch (_) { return; }
  if (!doc) return;
  cb.checked = localStorage.getItem(VISER_PANEL_KEY) === "1";
  // Only the user's wish is acted on: unticked, the server's minimise stands (no click in the
  // iframe, which could take the keyboard focus from the page); ticked, the panel is expanded.
  const CTL = '[aria-label="Minimize panel"][aria-expanded], [aria-label="Expand column"][aria-expanded], [data-dock-region-collapse]';
  const sync = (act) => {  // true once viser's control exists
    const b = doc.querySelector(CTL);
    if (!b) return false;
    const shown = b.getAttribute("aria-expanded") === "true";
    if (act && shown !== cb.checked) {
      b.click();
      if (document.activeElement === frameEl) { frameEl.blur(); window.focus(); }  // the keys stay the page's
    }
    frameEl.dataset.viserPanel = (act && shown !== cb.checked ? !shown : shown) ? "shown" : "hidden";
    return true;
  };
  if (!cb.__tsBound) {
    cb.__tsBound = true;
    cb.addEventListener("change", () => { localStorage.setItem(VISER_PANEL_KEY, cb.checked ? "1" : "0"); sync(true); });
  }
  // viser builds its panel after its WebSocket connects and the server's minimise arrives a moment
  // later: follow its DOM for a while (a remembered "shown" is applied once it is minimised)
  const obs = new MutationObserver(() => sync(cb.checked));
  obs.observe(doc.body || doc.documentElement, { childList: true, subtree: true, attributes: true, attributeFilter: ["aria-expanded"] });
  setTimeout(() => obs.disconnect(), 20000);
  sync(cb.checked);
}

// ------------------------------------------------------------------ start
// index.html is the one page: "/" shows the session browser, "/session/{id}" the session view and
// its panels (labels, paint, rerun: they mount once the store `page` has the session).
const route = location.pathname.startsWith("/session/") ? "session" : "index";
document.body.dataset.page = route;
document.body.prepend(document.getElementById("page-" + route).content.cloneNode(true));
if (route === "index") {
  document.title = "TerrainStudio — sessions";
  initIndex();
} else {
  document.title = "TerrainStudio — session";
  initSession();
  for (const m of ["./labels.js", "./paint.js", "./rerun.js", "./cot.js", "./attitude.js", "./terrain.js"]) import(m).catch((e) => console.error(`${m} failed to load`, e));
}
