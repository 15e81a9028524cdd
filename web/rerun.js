// Rerun action of the session page: write a .rrd of the session (optionally a frame range and the
// cached predictions), show progress, download it, and start / stop a local rerun web viewer
// (bound to 127.0.0.1 by the server). Lives in #actions; mounts when the session page's store
// (lib.js `page`) has the session.

import { api, el, page, sidPath, withToken } from "./lib.js";

// The viewer through the app (no outside request: CSP of /rerun-viewer/), reading the recording from
// the app; the viewer's own port (v.url) only when the server is older. With a token the recording's
// URL carries it too: the viewer fetches the .rrd without the page's cookie.
const viewerUrl = (v) => v.app_viewer ? withToken(`${location.origin}${v.app_viewer}?url=${encodeURIComponent(withToken(location.origin + v.app_rrd))}`) : v.url;

function mount(pg) {
  const host = document.getElementById("actions");
  if (!host || document.getElementById("rerun-panel")) return;
  const base = `/api/sessions/${sidPath(pg.sessionId)}/rerun`;

  const frames = el("input", { id: "rerun-frames", type: "text", size: "11", placeholder: `0:${pg.nFrames}`, title: "half-open frame range A:B (empty: whole run)" });
  const derived = el("input", { id: "rerun-derived", type: "checkbox", title: "include cached predictions (derived/)" });
  const write = el("button", { id: "rerun-write", class: "primary", title: "write a rerun recording (.rrd) of this session" }, "Rerun .rrd");
  const bar = el("progress", { id: "rerun-progress", max: "1", value: "0", hidden: "" });
  const status = el("span", { id: "rerun-status", class: "muted" });
  const download = el("a", { id: "rerun-download", hidden: "", download: "" }, "download");
  const open = el("button", { id: "rerun-open", hidden: "", title: "serve the recording in a local rerun web viewer (127.0.0.1)" }, "Open viewer");
  const stop = el("button", { id: "rerun-stop", hidden: "" }, "Stop viewer");
  const link = el("a", { id: "rerun-viewer-link", target: "_blank", rel: "noopener", hidden: "" }, "viewer");
  host.append(el("span", { id: "rerun-panel", class: "rerun-panel" },
    write, " frames ", frames, el("label", {}, derived, " predictions"), " ", bar, " ", status, " ", download, " ", open, " ", stop, " ", link));

  let polling = null;

  function showFiles(st) {
    const recs = st.recordings || [];
    const last = recs[recs.length - 1];
    if (last) {
      download.hidden = false;
      download.textContent = `${last.name} (${(last.bytes / 1e6).toFixed(1)} MB)`;
      download.href = withToken(`${base}/file?name=${encodeURIComponent(last.name)}`);
      open.hidden = false;
    }
    const v = st.viewer || {};
    const mine = v.running && v.session_id === pg.sessionId;
    stop.hidden = !v.running;
    link.hidden = !mine;
    if (mine) { link.href = viewerUrl(v); link.textContent = "viewer"; link.title = `rerun web viewer (through this app; its own port: ${v.web_port})`; }
  }

  function showJob(job) {
    if (!job) return;  // no recording written in this server yet
    if (job.status === "queued" || job.status === "running") {
      bar.hidden = false; bar.value = job.progress || 0;
      status.textContent = `${job.stage} ${job.done}/${job.total}`;
      write.disabled = true;
    } else {
      bar.hidden = job.status !== "done"; bar.value = job.status === "done" ? 1 : 0;
      write.disabled = false;
      if (job.status === "done" && job.result) {
        const s = job.result.summary;
        status.textContent = `written: ${s.n_frames} frames, ${s.n_keyframes} keyframes in ${s.seconds.toFixed(1)} s`;
      } else if (job.status === "failed" || job.status === "cancelled") {
        status.textContent = job.error; status.className = "error";
      }
    }
  }

  async function refresh() {
    try {
      const st = await api(base);
      showJob(st.recording); showFiles(st);
      return st;
    } catch (e) { status.textContent = e.message; status.className = "error"; return null; }
  }

  function poll() {
    if (polling) return;
    polling = setInterval(async () => {
      const st = await refresh();
      if (!st || !st.recording || !["queued", "running"].includes(st.recording.status)) { clearInterval(polling); polling = null; }
    }, 500);
  }

  write.addEventListener("click", async () => {
    status.className = "muted"; status.textContent = "starting…";
    const body = { with_derived: derived.checked };
    if (frames.value.trim()) body.frames = frames.value.trim();
    try { showJob(await api(base, { method: "POST", body })); poll(); }
    catch (e) { status.textContent = e.message; status.className = "error"; }
  });
  open.addEventListener("click", async () => {
    status.className = "muted"; status.textContent = "starting viewer…";
    try {
      const v = await api(`${base}/viewer`, { method: "POST", body: {} });
      status.textContent = "viewer running on 127.0.0.1";
      await refresh();
      window.open(viewerUrl(v), "_blank", "noopener");
    } catch (e) { status.textContent = e.message; status.className = "error"; }
  });
  stop.addEventListener("click", async () => {
    try { await api("/api/rerun/viewer", { method: "DELETE" }); status.textContent = "viewer stopped"; await refresh(); }
    catch (e) { status.textContent = e.message; status.className = "error"; }
  });
  refresh().then((st) => { if (st && st.recording && ["queued", "running"].includes(st.recording.status)) poll(); });
}

page.when((s) => s.session, mount);
