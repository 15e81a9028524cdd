// Cost of transport (doc 003, docs/COT.md): the CoT per stride under the timeline's frame, the aerial
// CoT map with the robot's measured CoT along its path, and the map as a 3D layer (viser) / rerun file.
// Renders into <div id="cot-panel">; talks only to /api/sessions/{id}/cot*.
import { api, el, fmt, followJob, page, sidPath } from "./lib.js";

const TURBO = [[48, 18, 59], [70, 107, 227], [40, 187, 236], [49, 242, 153], [162, 252, 60], [237, 208, 58], [251, 128, 34], [208, 47, 6], [122, 4, 3]];
function turbo(t) {
  const x = Math.max(0, Math.min(1, t)) * (TURBO.length - 1);
  const i = Math.min(Math.floor(x), TURBO.length - 2), f = x - i;
  const a = TURBO[i], b = TURBO[i + 1];
  return `rgb(${a.map((v, k) => Math.round(v + f * (b[k] - v))).join(",")})`;
}

function mount(state) {
  const root = document.getElementById("cot-panel");
  if (!root || root.dataset.mounted) return;
  root.dataset.mounted = "1";
  const sid = sidPath(state.sessionId);
  const status = el("div", { id: "cot-status", class: "muted" }, "loading the CoT per stride…");
  const plot = el("canvas", { id: "cot-plot", width: 320, height: 110 });
  const mapBtn = el("button", { id: "cot-map-btn", type: "button" }, "CoT map from the aerial scan");
  const layerBtn = el("button", { id: "cot-layer-btn", type: "button", disabled: true }, "show in 3D");
  const rrBtn = el("button", { id: "cot-rerun-btn", type: "button", disabled: true }, "rerun file");
  const map = el("canvas", { id: "cot-map", width: 320, height: 320 });
  const info = el("div", { id: "cot-map-info", class: "muted" });
  root.append(el("section", { class: "panel" }, el("h3", {}, "cost of transport (doc 003)"), status, plot,
    el("div", {}, mapBtn, " ", layerBtn, " ", rrBtn), info, map));
  let sig = null;

  function drawPlot() {
    const g = plot.getContext("2d");
    g.clearRect(0, 0, plot.width, plot.height);
    if (!sig) return;
    const v = sig.cot.filter((x) => x !== null);
    const lo = Math.min(...v), hi = Math.max(...v), T = sig.t_s[sig.t_s.length - 1] || 1;
    g.strokeStyle = "#d9822b"; g.beginPath();
    sig.cot.forEach((c, i) => {
      if (c === null) return;
      const x = (sig.t_s[i] / T) * plot.width, y = plot.height - 8 - ((c - lo) / ((hi - lo) || 1)) * (plot.height - 16);
      i ? g.lineTo(x, y) : g.moveTo(x, y);
    });
    g.stroke();
    const ts = page.get().timestamps, k = page.get().frame || 0;
    if (ts && ts.length) {
      const t = (Number(ts[k]) - Number(ts[0])) / 1e9, x = (t / T) * plot.width;
      g.strokeStyle = "#888"; g.beginPath(); g.moveTo(x, 0); g.lineTo(x, plot.height); g.stroke();
      let s = sig.start.findIndex((a, i) => a <= k && k < sig.end[i]);
      status.textContent = `CoT per stride (${sig.window}, m = ${fmt(sig.mass_kg, 1)} kg): ` +
        (s >= 0 ? `stride ${s}: CoT ${fmt(sig.cot[s], 3)}, ${fmt(sig.speed[s], 2)} m/s, ${fmt(sig.power[s], 1)} W` : "no stride at this frame") +
        ` · range ${fmt(lo, 2)}–${fmt(hi, 2)}`;
    }
  }

  function drawMap(m) {
    const [H, W] = m.shape, g = map.getContext("2d");
    const s = Math.min(map.width / H, map.height / W);
    const [lo, hi] = m.range;
    g.clearRect(0, 0, map.width, map.height);
    for (let i = 0; i < H; i++) for (let j = 0; j < W; j++) {  // x to the right, y up
      const c = m.cot[i * W + j];
      if (c === null) continue;
      g.fillStyle = turbo((c - lo) / ((hi - lo) || 1));
      g.fillRect(i * s, map.height - (j + 1) * s, Math.ceil(s), Math.ceil(s));
    }
    const p = m.path, x0 = m.origin[0], y0 = m.origin[1], r = m.resolution;
    p.x.forEach((x, k) => {  // the measured CoT along the path, on the same colour scale, ringed
      if (x === null || p.measured[k] === null) return;
      g.beginPath();
      g.arc(((x - x0) / r) * s, map.height - ((p.y[k] - y0) / r) * s, 3, 0, 2 * Math.PI);
      g.fillStyle = turbo((p.measured[k] - lo) / ((hi - lo) || 1)); g.fill();
      g.strokeStyle = "#fff"; g.stroke();
    });
    info.textContent = `${H} x ${W} cells of ${m.resolution} m, learner ${m.learner}; CoT ${fmt(lo, 2)} (blue) – ${fmt(hi, 2)} (red); ` +
      `path: measured (rings) vs map, mean |error| ${fmt(m.path_mean_abs_error, 3)}`;
    map.dataset.cells = String(m.cot.filter((c) => c !== null).length);
  }

  // the map is a job (docs/HTTP_API.md "CoT"): follow it, then show the stored map
  const follow = (id) => followJob(id, "CoT map", (j) => { info.textContent = `predicting the CoT map… ${Math.round(100 * (j.progress || 0))} % ${j.stage || ""}`; });
  async function run(job) {
    mapBtn.disabled = true; info.classList.remove("error");
    try { await follow(await job); await loadMap(); } catch (e) { info.textContent = e.message; info.classList.add("error"); }
    mapBtn.disabled = false;
  }
  async function loadMap() {  // asks the status first: no GET of a map that is not there (a 404)
    const st = await api(`/api/sessions/${sid}/cot/map/status`);
    if (st.job && (st.job.status === "queued" || st.job.status === "running")) return run(st.job.id);
    if (st.available) { drawMap(await api(`/api/sessions/${sid}/cot/map`)); layerBtn.disabled = rrBtn.disabled = false; }
  }

  mapBtn.onclick = () => run(api(`/api/sessions/${sid}/cot/map`, { method: "POST", body: {} }).then((r) => r.job_id));
  let shown = false;
  layerBtn.onclick = async () => {
    try {
      const r = await api(`/api/sessions/${sid}/cot/layer`, { method: "POST", body: { tab_id: page.get().tabId, show: !shown } });
      shown = r.shown; layerBtn.textContent = shown ? "hide in 3D" : "show in 3D";
    } catch (e) { info.textContent = e.message; }
  };
  rrBtn.onclick = async () => {
    try { const r = await api(`/api/sessions/${sid}/cot/rerun`, { method: "POST" }); info.textContent = `wrote ${r.path} (${r.bytes} bytes)`; } catch (e) { info.textContent = e.message; }
  };

  api(`/api/sessions/${sid}/cot`).then((s) => { sig = s; drawPlot(); loadMap().catch((e) => { info.textContent = e.message; }); }).catch((e) => {
    status.textContent = e.message.replace(/^\d+: /, ""); status.classList.add("error"); mapBtn.disabled = true;
  });
  page.watch("frame", drawPlot);
}

page.when((s) => s.session, mount);
