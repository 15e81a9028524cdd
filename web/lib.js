// TerrainStudio front-end library (plain ES module, no build step), imported by the page modules
// app.js, labels.js, paint.js, rerun.js, cot.js, attitude.js and terrain.js:
// * the API: api() (JSON in and out) and apiRaw() (the Response, for binary bodies), both with the
//   token and one error form; withToken() for URLs the browser fetches itself (img, a, iframe);
// * element helpers: $(), el(), fmt(), sidPath(), toast(); followJob() (a job to its end);
//   cameraOverlay() (an image laid over the camera image, as the label masks and terrain predictions);
// * createStore(): a tiny store with subscribe; `page` is the session page's (app.js writes it, the
//   panels read it, subscribe to it and mount when the session is loaded, in any module order).

const params = new URLSearchParams(location.search);
if (params.get("token")) sessionStorage.setItem("ts_token", params.get("token"));
/** The API token of this tab (from ?token=, kept for the tab's later pages), or null. */
export const token = sessionStorage.getItem("ts_token") || null;

/** `url` with ?token= appended when the app runs with a token. */
export function withToken(url) {
  if (!token) return url;
  return url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
}

const isRawBody = (b) => typeof b === "string" || b instanceof FormData || b instanceof Blob || b instanceof ArrayBuffer || ArrayBuffer.isView(b);

/** fetch() against the API with the token; a plain-object body goes as JSON. Returns the Response;
 * on 4xx / 5xx throws Error(`${status}: ${detail}`) with .status and .data (the parsed answer). */
export async function apiRaw(path, opts = {}) {
  const o = { ...opts, headers: { ...(opts.headers || {}) } };
  if (token) o.headers["Authorization"] = "Bearer " + token;
  if (o.body !== undefined && !isRawBody(o.body)) {
    o.body = JSON.stringify(o.body);
    o.headers["Content-Type"] = "application/json";
  }
  const r = await fetch(path, o);
  if (!r.ok) {
    const data = await readBody(r);
    const msg = (data && data.detail) ? (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail)) : String(data).slice(0, 300);
    const err = new Error(`${r.status}: ${msg}`);
    err.status = r.status; err.data = data;
    throw err;
  }
  return r;
}

async function readBody(r) {
  const ct = r.headers.get("content-type") || "";
  return ct.includes("application/json") ? r.json() : r.text();
}

/** apiRaw(), then the answer parsed: JSON, else text. */
export async function api(path, opts = {}) {
  return readBody(await apiRaw(path, opts));
}

/** document.querySelector (or within `root`). */
export const $ = (s, root = document) => root.querySelector(s);

/** Create an element: attrs `class`, `style` (CSS text), `on<event>` (listener), others as attributes
 * (true: present and empty; false / null / undefined: left out); kids: nodes or text (null / undefined left out). */
export function el(tag, attrs = {}, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "style") e.style.cssText = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null && v !== false) e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of kids) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

/** A number with `d` decimals; "—" for null / undefined / NaN. */
export const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v)) ? "—" : Number(v).toFixed(d);

/** A session id as one URL path segment (its "/" become "~", as the API expects). */
export const sidPath = (id) => encodeURIComponent(id.replaceAll("/", "~"));

/** Show a short message (what a key did, where keys go) at the bottom of the page for `ms`; returns
 * the toast element (#toasts > .toast, data-kind = kind). kind: "info" | "warn". */
export function toast(text, kind = "info", ms = 1800) {
  let box = document.getElementById("toasts");
  if (!box) { box = el("div", { id: "toasts", role: "status", "aria-live": "polite" }); document.body.append(box); }
  const t = el("div", { class: "toast " + kind, "data-kind": kind }, text);
  box.append(t);
  while (box.children.length > 4) box.firstChild.remove();
  setTimeout(() => t.remove(), ms);
  return t;
}

/** A tiny store: get(), set(patch) (shallow merge; every subscriber is called with (state, prev)),
 * subscribe(fn) -> unsubscribe, watch(key, fn) (fn(value, state) whenever state[key] changes),
 * when(pred, fn) (fn(state) once, as soon as pred(state) holds: at once if it already does). */
export function createStore(initial) {
  let state = { ...initial };
  const subs = new Set();
  const store = {
    get: () => state,
    set(patch) {
      const prev = state;
      state = { ...state, ...patch };
      for (const fn of [...subs]) fn(state, prev);
    },
    subscribe(fn) { subs.add(fn); return () => subs.delete(fn); },
    watch(key, fn) { return store.subscribe((s, prev) => { if (s[key] !== prev[key]) fn(s[key], s); }); },
    when(pred, fn) {
      if (pred(state)) { fn(state); return () => {}; }
      const off = store.subscribe((s) => { if (pred(s)) { off(); fn(s); } });
      return off;
    },
  };
  return store;
}

/** The session page's state. app.js sets sessionId, tabId, nFrames, timestamps (ns), frame, and last
 * `session` (GET /api/sessions/{id}: null until loaded, the panels mount on it); labels.js sets
 * labelClasses (the terrain-class vocabulary); activeTool ("labels" or null) says who gets ctrl+z;
 * zoom: [first, last] frame the timeline shows (null: the whole run; app.js sets it). */
export const page = createStore({
  sessionId: null, tabId: null, session: null, nFrames: 0, timestamps: [], frame: 0, labelClasses: [], activeTool: null, zoom: null,
});
/** Show frame k (clamped): the timeline, camera, plots, 3D view and panels follow. Set by app.js. */
page.seek = () => {};

/** The one window global: a handle for the end-to-end tests and the browser console (no module
 * reads it): frame, nFrames, tabId, sessionId, session, seek(k); the panels add labels and paint. */
export const testHandle = (window.TS = Object.defineProperties({}, {
  frame: { get: () => page.get().frame },
  nFrames: { get: () => page.get().nFrames },
  tabId: { get: () => page.get().tabId },
  sessionId: { get: () => page.get().sessionId },
  session: { get: () => page.get().session },
  seek: { value: (k) => page.seek(k) },
}));

/** Poll the job `id` (GET /api/jobs/{id}) until it finished, calling onUpdate(job) on every answer;
 * resolves with the job when it is done, throws Error(`${label}: status — error`) when it failed or
 * was cancelled (docs/HTTP_API.md "Jobs"). */
export async function followJob(id, label = "job", onUpdate = () => {}, everyMs = 500) {
  for (;;) {
    const j = await api(`/api/jobs/${encodeURIComponent(id)}`);
    onUpdate(j);
    if (["done", "failed", "cancelled"].includes(j.status)) {
      if (j.status !== "done") throw new Error(`${label}: ${j.status}${j.error ? " — " + j.error : ""}`);
      return j;
    }
    await new Promise((r) => setTimeout(r, everyMs));
  }
}

/** Index of the last of the sorted frame indices `frames` at or before frame k (-1: none). */
export function imageIndexAt(frames, k) {
  let lo = 0, hi = frames.length - 1, m = -1;
  while (lo <= hi) { const mid = (lo + hi) >> 1; if (frames[mid] <= k) { m = mid; lo = mid + 1; } else hi = mid - 1; }
  return m;
}

/** An image (<img id=`id`>, created on first use) laid over the session page's colour camera image
 * (#camera-img), kept on it as it resizes. It shows image m of the camera chosen in #camera-select
 * (m: the camera's last image at or before `frame`; `cameras`: [{name, frames}]) from urlOf(cam, m),
 * while `enabled` and not in the depth view; hidden otherwise. dataset.url: the URL asked for,
 * dataset.loaded: the last one that loaded. Returns the element (null without a camera image). */
export function cameraOverlay(id, cameras, frame, enabled, urlOf) {
  const img = $("#camera-img");
  if (!img) return null;
  let ov = document.getElementById(id);
  if (!ov) {
    ov = el("img", { id, alt: "", style: "position:absolute;pointer-events:none;display:none" });
    const place = () => {
      ov.style.left = img.offsetLeft + "px"; ov.style.top = img.offsetTop + "px";
      ov.style.width = img.offsetWidth + "px"; ov.style.height = img.offsetHeight + "px";
    };
    ov.addEventListener("error", () => { ov.style.display = "none"; ov.dataset.loaded = ""; });
    ov.addEventListener("load", () => { place(); ov.style.display = ov.dataset.on ? "block" : "none"; ov.dataset.loaded = ov.dataset.url; });
    img.after(ov);
    new ResizeObserver(place).observe(img);
  }
  const cam = cameras.find((c) => c.name === ($("#camera-select") || {}).value);
  const m = enabled && cam && ($("#camera-kind") || {}).value !== "depth" ? imageIndexAt(cam.frames || [], frame) : -1;
  ov.dataset.on = m >= 0 ? "1" : "";
  if (m < 0) { ov.style.display = "none"; return ov; }
  const url = urlOf(cam, m);
  if (ov.dataset.url !== url) { ov.dataset.url = url; ov.src = withToken(url); }
  else if (ov.dataset.loaded === url) ov.style.display = "block";
  return ov;
}
