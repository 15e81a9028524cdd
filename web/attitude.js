// Attitude ahead of the robot (doc 002, docs/ATTITUDE.md): renders into #attitude-panel (its own
// tab). "Predict" submits a predict_attitude job (POST /api/sessions/{id}/attitude/predict; the
// status line follows its progress, "cancel" stops it), then GET /api/sessions/{id}/attitude serves
// the cached roll / pitch each method predicts D ahead, drawn at the frame where the robot gets there beside the measured attitude (so a late or
// wrong prediction shows), with the danger band (predicted attitude past the overturning limits,
// doc 002: pitch 45, roll 35 deg; configurable) in the plots and on the timeline. The mode advisor
// (GET .../attitude/advice) shows, for the DEM D ahead of the current frame, the attitude predicted
// in each of the five flipper modes of Table 2.1 with the safest one marked. A session of another
// robot gets the server's message.

import { $, api, el, fmt, page, sidPath } from "./lib.js";

// the job to its end (GET /api/jobs/{id}); a failed or cancelled job throws with its reason
async function waitJob(id, onUpdate) {
  for (;;) {
    const j = await api(`/api/jobs/${encodeURIComponent(id)}`);
    onUpdate(j);
    if (j.status === "done") return j;
    if (j.status === "failed" || j.status === "cancelled") throw new Error(`attitude prediction: ${j.status}${j.error ? " — " + j.error : ""}`);
    await new Promise((r) => setTimeout(r, 250));
  }
}

const COLORS = { measured: "#c9d1d9", linear: "#f0883e", pwc: "#a371f7", gp: "#3fb950" };

function drawPlot(canvas, data, key, limit, frame) {
  const ctx = canvas.getContext("2d");
  const W = (canvas.width = canvas.clientWidth || 360), H = (canvas.height = 120);
  ctx.clearRect(0, 0, W, H);
  const t = data.t_s, T = t[t.length - 1] || 1;
  const series = [["measured", data.measured[key], null]];
  for (const m of data.methods) series.push([m, data.predicted[m][key], data.arrival_frame]);
  let lo = -limit, hi = limit;
  for (const [, v] of series) for (const x of v) if (x !== null) { lo = Math.min(lo, x); hi = Math.max(hi, x); }
  const X = (s) => (s / T) * (W - 30) + 28, Y = (v) => H - 4 - ((v - lo) / (hi - lo || 1)) * (H - 8);
  ctx.fillStyle = "rgba(248,81,73,0.18)";
  for (const [a, b] of data.danger) ctx.fillRect(X(t[a]), 0, Math.max(2, X(t[b]) - X(t[a])), H);
  ctx.strokeStyle = "rgba(248,81,73,0.6)"; ctx.setLineDash([4, 3]);
  for (const l of [limit, -limit]) { ctx.beginPath(); ctx.moveTo(28, Y(l)); ctx.lineTo(W, Y(l)); ctx.stroke(); }
  ctx.setLineDash([]);
  for (const [name, v, at] of series) {
    ctx.strokeStyle = COLORS[name] || "#ddd"; ctx.lineWidth = name === "measured" ? 2 : 1.2; ctx.beginPath();
    let pen = false;
    v.forEach((y, i) => {
      const f = at ? at[i] : i;
      if (y === null || f < 0) { pen = false; return; }
      const px = X(t[f]), py = Y(y);
      if (pen) ctx.lineTo(px, py); else ctx.moveTo(px, py);
      pen = true;
    });
    ctx.stroke();
  }
  ctx.fillStyle = "#8b949e"; ctx.font = "10px sans-serif";
  ctx.fillText(`${key} [deg]`, 30, 10); ctx.fillText(fmt(hi, 0), 0, 10); ctx.fillText(fmt(lo, 0), 0, H - 2);
  if (frame !== null && t[frame] !== undefined) { ctx.strokeStyle = "#58a6ff"; ctx.beginPath(); ctx.moveTo(X(t[frame]), 0); ctx.lineTo(X(t[frame]), H); ctx.stroke(); }
  canvas.onclick = (e) => {
    const s = ((e.offsetX - 28) / (W - 30)) * T;
    let k = 0; while (k < t.length - 1 && t[k] < s) k++;
    page.seek(k);
  };
}

function mount(pg) {
  const host = document.getElementById("attitude-panel");
  if (!host || host.dataset.mounted) return;
  host.dataset.mounted = "1";
  const base = `/api/sessions/${sidPath(pg.sessionId)}/attitude`;
  const dist = el("select", { id: "attitude-distance", title: "prediction distance D (doc 002: 0..70 cm)" },
    ...[0, 10, 20, 30, 40, 50, 60, 70].map((d) => el("option", d === 30 ? { value: d, selected: "" } : { value: d }, `${d} cm`)));
  const pitchLim = el("input", { id: "attitude-pitch-limit", type: "number", value: "45", min: "1", max: "90", size: "3", title: "pitch limit [deg]" });
  const rollLim = el("input", { id: "attitude-roll-limit", type: "number", value: "35", min: "1", max: "90", size: "3", title: "roll limit [deg]" });
  const go = el("button", { id: "attitude-predict", class: "primary" }, "Predict");
  const stop = el("button", { id: "attitude-cancel", style: "display:none", title: "cancel the prediction job" }, "cancel");
  const status = el("div", { id: "attitude-status", class: "muted" });
  const legend = el("div", { class: "muted", id: "attitude-legend" });
  const cPitch = el("canvas", { id: "attitude-pitch-plot", class: "attitude-plot", style: "width:100%;height:120px" });
  const cRoll = el("canvas", { id: "attitude-roll-plot", class: "attitude-plot", style: "width:100%;height:120px" });
  const advisor = el("div", { id: "attitude-advisor" });
  host.append(el("h3", {}, "attitude ahead (doc 002)"),
    el("div", { class: "row" }, "D ", dist, " pitch ≤ ", pitchLim, "° roll ≤ ", rollLim, "° ", go, " ", stop),
    status, legend, cPitch, cRoll, el("h3", {}, "mode advisor"), advisor);
  // the danger band on the timeline, under the label bands
  const band = el("div", { id: "attitude-danger-band", title: "predicted attitude past the limits (doc 002)", style: "position:relative;height:8px;margin-top:2px" });
  const tl = $(".timeline");
  if (tl) tl.insertBefore(band, $("#timeline-bands") ? $("#timeline-bands").nextSibling : null);

  let data = null;
  const q = () => `distance_cm=${dist.value}&pitch_limit_deg=${pitchLim.value}&roll_limit_deg=${rollLim.value}`;
  const redraw = () => {
    if (!data) return;
    const f = page.get().frame;
    drawPlot(cPitch, data, "pitch", data.limits_deg.pitch, f);
    drawPlot(cRoll, data, "roll", data.limits_deg.roll, f);
  };
  const drawBand = () => {
    band.replaceChildren();
    if (!data) return;
    const n = data.t_s.length;
    for (const [a, b] of data.danger) {
      band.append(el("span", { class: "attitude-danger", style: `position:absolute;top:0;bottom:0;background:#f85149;left:${(100 * a) / n}%;width:${Math.max(0.3, (100 * (b - a + 1)) / n)}%`,
        title: `frames ${a}-${b}: predicted attitude past the limits` }));
    }
  };

  async function advise() {
    const f = page.get().frame;
    try {
      const a = await api(`${base}/advice?frame=${f}&${q()}`);
      const rows = a.modes.map((m) => el("tr", { class: m.mode === a.safest ? "safest" : "", "data-mode": m.mode, style: m.mode === a.safest ? "background:rgba(63,185,80,0.25)" : "" },
        el("td", {}, `${m.mode} ${m.name}${m.mode === a.safest ? " ✓ safest" : ""}${m.mode === a.current_mode ? " (current)" : ""}`),
        el("td", {}, fmt(m.predicted[a.method].pitch_deg, 1)), el("td", {}, fmt(m.predicted[a.method].roll_deg, 1)),
        el("td", {}, m.physics ? `${fmt(m.physics.pitch_deg, 1)} / ${fmt(m.physics.roll_deg, 1)}` : "—"),
        el("td", {}, fmt(m.risk, 2))));
      advisor.replaceChildren(
        el("div", { class: "muted" }, `frame ${a.frame}, ${a.distance_cm} cm ahead, ${a.method}${a.reliable ? "" : ` (unreliable: ${a.unknown_cells} unknown cells)`}`),
        el("table", { class: "attitude-advisor" },
          el("tr", {}, el("th", {}, "mode"), el("th", {}, "pitch°"), el("th", {}, "roll°"), el("th", {}, "physics p/r°"), el("th", {}, "risk")), ...rows));
    } catch (e) { advisor.replaceChildren(el("div", { class: "error", id: "attitude-advisor-error" }, e.message)); }
  }

  let jobId = null;
  stop.addEventListener("click", async () => {
    if (jobId) try { await api(`/api/jobs/${encodeURIComponent(jobId)}`, { method: "DELETE" }); } catch (e) { status.textContent = e.message; }
  });
  go.addEventListener("click", async () => {
    status.className = "muted"; status.textContent = "predicting…";
    try {
      const sub = await api(`${base}/predict`, { method: "POST", body: { distance_cm: Number(dist.value) } });
      jobId = sub.job_id; status.dataset.job = jobId; stop.style.display = "";
      try {
        await waitJob(jobId, (j) => {
          status.textContent = `predicting… ${j.stage || j.status}${j.total ? ` ${Math.round(100 * j.progress)} %` : ""}`;
        });
      } finally { stop.style.display = "none"; }
      data = await api(`${base}?${q()}`);
      const n = data.frame.length;
      status.textContent = `${data.model}: ${n} frames predicted ${data.distance_cm} cm ahead; ${data.danger.length} danger interval(s)`;
      legend.replaceChildren(...["measured", ...data.methods].map((m) => el("span", { style: `color:${COLORS[m] || "#ddd"}` }, `■ ${m} `)));
      redraw(); drawBand(); advise();
    } catch (e) { data = null; status.className = "error"; status.textContent = e.message; drawBand(); }
  });
  let pending = null;
  page.watch("frame", () => {
    redraw();
    if (!data) return;
    clearTimeout(pending); pending = setTimeout(advise, 250);  // the advisor follows the frame
  });
}

page.when((s) => s.session, mount);
