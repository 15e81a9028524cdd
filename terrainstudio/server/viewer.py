"""The in-process viser server and the per-tab viewer state.

Each browser tab generates a tab id and loads the viser client in an iframe from
``/viser/<tab>/``; the page's viser WebSocket goes to ``/viser/<tab>`` on the FastAPI app, which
proxies it to viser (127.0.0.1) at the path ``/tab/<tab>`` (see :mod:`.viser_proxy`). When viser
reports the new client, :class:`ViewerManager` reads that path to link the client id to the tab,
so every tab owns one viser client, one :class:`~terrainstudio.viz.scene.TabScene` and one
:class:`~terrainstudio.viz.scene.ViewState`; two tabs never share scene nodes (all nodes go
through ``client.scene``).

The page changes the state with ``PUT /api/tabs/<tab>`` or over the tab's event WebSocket. A
worker thread per tab applies the **latest** requested state (intermediate frames are skipped
when the scene cannot keep up, so playback never falls behind) and records the scene summary.
"""

from __future__ import annotations

import logging
import re
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError

from terrainstudio.infer.jobs import cached_poses
from terrainstudio.viz.scene import LayerStyle, MeshCache, TabScene, ViewState

__all__ = ["ViewerManager", "Tab", "TAB_ID", "tab_path"]

log = logging.getLogger("terrainstudio.viewer")

TAB_ID = re.compile(r"^[A-Za-z0-9_-]{4,64}$")
_PATH = re.compile(r"^/tab/([A-Za-z0-9_-]{4,64})/?$")


def tab_path(tab_id: str) -> str:
    """The viser WebSocket path that identifies ``tab_id``."""
    return f"/tab/{tab_id}"


def check_tab_id(tab_id: str) -> str:
    if not isinstance(tab_id, str) or not TAB_ID.match(tab_id):
        raise ValueError(f"tab id: expected 4-64 characters of letters, digits, '_' or '-', found {tab_id!r}")
    return tab_id


@dataclass
class Tab:
    id: str
    state: ViewState = field(default_factory=ViewState)
    client: Any = None
    scene: TabScene | None = None
    version: int = 0  # bumped by every state change
    applied_version: int = -1
    summary: dict = field(default_factory=dict)
    last_click: dict | None = None
    error: str | None = None
    events: list = field(default_factory=list)  # (seq, dict) for the event WebSocket
    seq: int = 0
    cond: threading.Condition = field(default_factory=threading.Condition)
    worker: threading.Thread | None = None
    closed: bool = False
    timings_ms: list = field(default_factory=list)
    last_seen: float = field(default_factory=time.time)
    camera_session: str | None = None
    follow_at: Any = None  # the robot position the follow camera last moved to (None: not following)
    owner: str = ""  # the client address that made the tab (tabs per client are bounded)


class ViewerManager:
    """Owns the viser server, the tabs and their workers."""

    def __init__(self, sessions, viser_port: int = 0, jobs=None, label_classes=None):
        """``label_classes``: ``() -> [TerrainClass | {id, color}]``, the terrain-class vocabulary
        that colours the label overlay (read at most every 2 s, and on :meth:`refresh_session`)."""
        import viser

        self.sessions = sessions
        self.jobs = jobs
        self._label_classes_fn = label_classes
        self._label_classes: tuple[float, list] = (0.0, [])
        self.server = viser.ViserServer(host="127.0.0.1", port=viser_port, verbose=False)
        self.port = int(self.server.get_port())
        self.mesh_cache = MeshCache()
        self._tabs: dict[str, Tab] = {}
        self._lock = threading.Lock()
        self._robots: dict[str, Any] = {}
        self._solved: dict = {}  # (session, map, frame) -> ((roll, pitch, z_world), max_violation)
        from concurrent.futures import ThreadPoolExecutor

        self._idle = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ts-viewer-idle")
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        if jobs is not None:
            jobs.add_listener(self._on_job_done)

    # ---------------------------------------------------------------- tabs
    #: at most this many tabs per client address; creating one more closes that client's least
    #: recently used tab without a connected 3D view (429 when every one of them has a view)
    max_tabs_per_client: int = 32
    #: a tab without a connected 3D view that no request touched for this long is closed (its
    #: worker thread ends); the page's next request makes it again
    tab_idle_s: float = 600.0

    def tab(self, tab_id: str, create: bool = True, owner: str | None = None) -> Tab:
        check_tab_id(tab_id)
        closed: list[Tab] = []
        try:
            with self._lock:
                t = self._tabs.get(tab_id)
                if t is None:
                    if not create:
                        raise KeyError(f"tab: no tab {tab_id!r}")
                    closed = self._reap_locked(owner or "")
                    t = Tab(tab_id, owner=owner or "")
                    self._tabs[tab_id] = t
                t.last_seen = time.time()
                return t
        finally:
            for old in closed:
                with old.cond:
                    old.closed = True
                    old.cond.notify_all()

    def _reap_locked(self, owner: str) -> list[Tab]:
        """Drop expired tabs, and make room for one more tab of ``owner`` (called under the lock)."""
        from terrainstudio.workspace.errors import TooMany

        now = time.time()
        out = [t for t in self._tabs.values() if t.client is None and now - t.last_seen > self.tab_idle_s]
        mine = [t for t in self._tabs.values() if t.owner == owner and t not in out]
        over = len(mine) - self.max_tabs_per_client + 1
        if over > 0:
            idle = sorted((t for t in mine if t.client is None), key=lambda t: t.last_seen)
            if len(idle) < over:
                raise TooMany(f"tabs: expected at most {self.max_tabs_per_client} tabs per client, found "
                              f"{len(mine)} with a connected 3D view; close a page first")
            out += idle[:over]
        for t in out:
            self._tabs.pop(t.id, None)
        return out

    def tabs(self) -> list[Tab]:
        with self._lock:
            return list(self._tabs.values())

    def set_state(self, tab_id: str, patch: dict, wait: float | None = None, owner: str | None = None) -> Tab:
        """Update a tab's view state with ``patch`` (validated) and schedule the scene update.

        Raises ValueError (bad field / frame out of range) or the session errors of the cache.
        With ``wait`` (seconds), returns after the worker applied this version (or the timeout).
        ``owner``: the client address (tabs per client are bounded, see :attr:`max_tabs_per_client`).
        """
        t = self.tab(tab_id, owner=owner)
        with t.cond:
            new = _patched(t.state, patch)
            if new.session_id is None:
                raise ValueError("session_id: expected a session id (the tab has none yet), found none")
            new.session_id = self.sessions.canonical_id(new.session_id)
            reader = self.sessions.get(new.session_id)
            n = int(reader.n_frames)
            if not (0 <= new.frame < n):
                raise IndexError(f"frame: expected a frame index in [0, {n - 1}], found {new.frame}")
            t.state = new
            t.version += 1
            version = t.version
            t.cond.notify_all()
        self._ensure_worker(t)
        if wait:
            self.wait_applied(tab_id, version, wait)
        return t

    def wait_applied(self, tab_id: str, version: int | None = None, timeout: float = 10.0) -> bool:
        t = self.tab(tab_id)
        deadline = time.time() + timeout
        with t.cond:
            target = t.version if version is None else version
            while t.applied_version < target:
                if t.client is None:
                    return False  # no viewer connected yet: nothing to apply to
                left = deadline - time.time()
                if left <= 0:
                    return False
                t.cond.wait(left)
        return True

    def push_event(self, t: Tab, ev: dict) -> None:
        with t.cond:
            t.seq += 1
            t.events.append((t.seq, ev))
            del t.events[:-50]
            t.cond.notify_all()

    def broadcast(self, session_id: str, ev: dict) -> int:
        """Push ``ev`` to every tab showing ``session_id`` (session-wide: a label or hold edit made
        in one tab reaches the others over their event WebSocket). Returns the number of tabs."""
        try:
            sid = self.sessions.canonical_id(session_id)
        except Exception:
            sid = session_id
        n = 0
        for t in self.tabs():
            if t.state.session_id == sid and not t.closed:
                self.push_event(t, ev)
                n += 1
        return n

    # ---------------------------------------------------------------- viser clients
    def _client_tab(self, client) -> str | None:
        """The tab id of a viser client, from the path of its WebSocket (set by the proxy)."""
        try:
            conn = self.server._websock_server._live_connections.get(client.client_id)  # noqa: SLF001
            path = conn.request.path if conn is not None and conn.request is not None else ""
            if conn is not None and conn.request is not None and conn.request.headers.get("Origin") is not None:
                return None  # a browser that connected to viser's port itself (the app's proxy sends no Origin)
        except AttributeError:  # pragma: no cover - other viser versions
            return None
        m = _PATH.match(path.split("?")[0])
        return m.group(1) if m else None

    def _on_connect(self, client) -> None:
        tab_id = self._client_tab(client)
        if tab_id is None:
            client.scene.add_label("/hint", "open this view from a TerrainStudio session page", position=(0, 0, 0))
            return
        t = self.tab(tab_id)
        try:
            client.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False)
            client.gui.main_panel.dock_right()
            client.gui.main_panel.minimize()  # viser's developer panel folded away (the page's "viser panel" opens it)
        except Exception:  # cosmetic only
            pass
        with t.cond:
            t.client = client
            t.camera_session = None
            t.scene = TabScene(client.scene, self.mesh_cache)
            t.applied_version = -1

            @client.scene.on_click()
            def _(event) -> None:  # noqa: ANN001
                self._on_click(t, event)

            t.cond.notify_all()
        self._ensure_worker(t)

    def _on_disconnect(self, client) -> None:
        for t in self.tabs():
            if t.client is not None and t.client.client_id == client.client_id:
                with t.cond:
                    t.client = None
                    t.scene = None
                    t.cond.notify_all()

    def _on_click(self, t: Tab, event) -> None:
        try:
            scene = t.scene
            if scene is None:
                return
            rep = scene.pick(event.ray_origin, event.ray_direction)
            if rep is None:
                return
            scene.mark(rep["hit"]["point"])
            rep["session_id"] = t.state.session_id
            rep["ray"] = {"origin": [float(v) for v in event.ray_origin], "direction": [float(v) for v in event.ray_direction],
                          "source": "viser"}
            t.last_click = rep
            self.push_event(t, {"type": "click", "report": rep})
        except Exception:
            log.error("click failed:\n%s", traceback.format_exc())

    def click(self, tab_id: str, origin, direction) -> dict | None:
        """Same as a click in the 3D view (used by the API and the tests)."""
        t = self.tab(tab_id, create=False)
        if t.scene is None:
            return None
        rep = t.scene.pick(origin, direction)
        if rep is not None:
            rep["session_id"] = t.state.session_id
            rep["ray"] = {"origin": [float(v) for v in origin], "direction": [float(v) for v in direction], "source": "api"}
            t.last_click = rep
            self.push_event(t, {"type": "click", "report": rep})
        return rep

    def label_classes(self, max_age: float = 2.0) -> list:
        """The vocabulary (cached for ``max_age`` s; [] without a label store)."""
        t, cl = self._label_classes
        if self._label_classes_fn is not None and time.time() - t > max_age:
            try:
                cl = list(self._label_classes_fn() or [])
            except Exception:  # a broken label store must not break the 3D view
                log.error("label classes:\n%s", traceback.format_exc())
                cl = []
            self._label_classes = (time.time(), cl)
        return cl

    def refresh_session(self, session_id: str, reason: str = "labels") -> int:
        """Re-apply the scene of every tab showing ``session_id`` (e.g. after a label propagation
        rewrote ``derived/labels``) and tell their pages (event ``{"type": reason}``). Returns the
        number of tabs refreshed."""
        try:
            sid = self.sessions.canonical_id(session_id)
        except Exception:
            sid = session_id
        self._label_classes = (0.0, self._label_classes[1])  # the vocabulary may have changed too
        n = 0
        for t in self.tabs():
            if t.state.session_id == sid:
                with t.cond:
                    t.version += 1
                    t.cond.notify_all()
                self.push_event(t, {"type": reason, "session_id": sid})
                n += 1
        return n

    def _on_job_done(self, job) -> None:
        for t in self.tabs():
            if t.state.session_id == job.session_id:
                with t.cond:
                    t.version += 1
                    t.cond.notify_all()
                self.push_event(t, {"type": "job", "job": job.to_json()})

    # ---------------------------------------------------------------- worker
    def _ensure_worker(self, t: Tab) -> None:
        with t.cond:
            if t.worker is None or not t.worker.is_alive():
                t.worker = threading.Thread(target=self._work, args=(t,), name=f"ts-tab-{t.id}", daemon=True)
                t.worker.start()

    def robot_for(self, reader):
        key = str(reader.path)
        r = self._robots.get(key)
        if r is None:
            r = reader.robot()
            self._robots[key] = r
        return r

    def _solved_lookup(self, session_id: str):
        def lookup(map_name: str, frame: int):
            return self._solved.get((session_id, map_name, int(frame)))
        return lookup

    def _work(self, t: Tab) -> None:
        """Apply the latest state. Idle work runs on a background thread, off the frame path: after
        0.4 s without a newer state the solver robot's pose is solved for the frame shown (then the
        state is re-applied, cheaply, to show it), and the next keyframe's meshes are prefetched."""
        while True:
            with t.cond:
                while not t.closed and (t.client is None or t.scene is None or t.state.session_id is None
                                        or t.applied_version >= t.version):
                    t.cond.wait(5.0)
                if t.closed:
                    return
                version, state, scene = t.version, _copy_state(t.state), t.scene
            try:
                reader = self.sessions.get(state.session_id)
                robot = self.robot_for(reader)
                pose_results = cached_poses(reader) if self.jobs is not None else None
                summary = scene.apply(state, reader, robot, predictions=self.jobs is not None, pose_results=pose_results,
                                      solved=self._solved_lookup(state.session_id), label_classes=self.label_classes())
                summary["version"] = version
                t.error = None
                if t.camera_session != state.session_id and t.client is not None:
                    self._frame_camera(t.client, np.asarray(reader.poses[state.frame], float))
                    t.camera_session = state.session_id
                    t.follow_at = None
                if state.follow_camera and t.client is not None:
                    summary["camera"] = self._follow_camera(t, np.asarray(reader.poses[state.frame], float))
                else:
                    t.follow_at = None
                self._idle.submit(self._idle_work, t, version, state, scene, reader, robot)
            except Exception as exc:
                log.error("tab %s: scene update failed:\n%s", t.id, traceback.format_exc())
                summary = dict(t.summary)
                t.error = f"{type(exc).__name__}: {exc}"
            with t.cond:
                t.summary = summary
                t.timings_ms.append(summary.get("update_ms", float("nan")))
                del t.timings_ms[:-500]
                t.applied_version = max(t.applied_version, version)
                t.cond.notify_all()
            layers = sorted((summary.get("maps") or {}).keys())
            if (summary.get("labels") or {}).get("available"):
                layers.append("labels")
            self.push_event(t, {"type": "applied", "frame": state.frame, "version": version,
                                "update_ms": summary.get("update_ms"), "error": t.error, "layers": layers,
                                "color_range": summary.get("color_range")})  # the page's height legend follows it

    def _idle_work(self, t: Tab, version: int, state, scene, reader, robot) -> None:
        time.sleep(0.4)
        if t.version != version or t.closed:
            return  # a newer state arrived: this frame is history
        try:
            scene.prefetch(state, reader, predictions=self.jobs is not None)
            need = scene.solver_inputs(state)
            if need is None or t.version != version:
                return
            pm, frame = need
            from terrainstudio.viz.scene import solve_on_map

            res = solve_on_map(pm, reader, robot, frame)
            if res is None:
                return
            self._solved[(state.session_id, pm.name, int(frame))] = res
            while len(self._solved) > 2000:
                self._solved.pop(next(iter(self._solved)))
            with t.cond:
                if t.version == version:  # still on that frame: re-apply to show the solver robot
                    t.version += 1
                    t.cond.notify_all()
        except Exception:
            log.error("tab %s: idle work failed:\n%s", t.id, traceback.format_exc())

    def _follow_camera(self, t: Tab, pose: np.ndarray) -> dict | None:
        """Move the tab's camera with the robot (the follow option): the camera and its look-at point
        shift by the robot's displacement since the last frame, then look at the robot, so the
        user's view angle and distance are kept; when following starts, frame the robot from behind.
        Returns the camera set (world: position, look_at) or None when viser has no camera yet."""
        p = np.asarray(pose[:3], float)
        cam = t.client.camera
        try:
            if t.follow_at is None:
                self._frame_camera(t.client, pose)
            else:
                d = p - np.asarray(t.follow_at, float)
                if np.any(d != 0.0):
                    cam.position = np.asarray(cam.position, float) + d  # viser moves look_at along
                cam.look_at = tuple(p)
            t.follow_at = p
            return {"follow": True, "position": [float(v) for v in cam.position], "look_at": [float(v) for v in cam.look_at]}
        except (AssertionError, ValueError, AttributeError):  # the client has not sent its camera yet
            t.follow_at = None
            return None

    @staticmethod
    def _frame_camera(client, pose: np.ndarray) -> None:
        """Look at the robot from behind and above (once per session and tab)."""
        c, s_ = np.cos(pose[5]), np.sin(pose[5])
        eye = pose[:3] + np.array([-4.0 * c + 2.0 * s_, -4.0 * s_ - 2.0 * c, 3.0])
        try:
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = tuple(eye)
            client.camera.look_at = tuple(pose[:3])
        except Exception:
            pass

    def stop(self) -> None:
        for t in self.tabs():
            with t.cond:
                t.closed = True
                t.cond.notify_all()
        self._idle.shutdown(wait=False, cancel_futures=True)
        try:
            self.server.stop()
        except Exception:
            pass



def _copy_state(s: ViewState) -> ViewState:
    return ViewState(**{**s.__dict__, "layers": {k: LayerStyle(v.visible, v.opacity) for k, v in s.layers.items()}})


class LayerStyleIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    visible: StrictBool | None = None
    opacity: float | None = Field(None, ge=0.0, le=1.0)


class TabPatchIn(BaseModel):
    """A change of a tab's view state (only the fields given change); the one validation of the
    state, for ``PUT /api/tabs/{tab}``, the tab's WebSocket and :meth:`ViewerManager.set_state`."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"session_id": "run_01", "frame": 10, "layers": {"input": {"visible": True, "opacity": 0.5}}}]})

    session_id: str | None = Field(None, max_length=512)
    frame: StrictInt | None = Field(None, ge=0)
    layers: dict[str, LayerStyleIn] | None = Field(None, max_length=64, description="map name -> style")
    color_mode: Literal["height", "error"] | None = None
    robot_map: str | None = Field(None, max_length=200, description="the map the robot's collisions and solver pose use")
    contact_tol: float | None = Field(None, gt=0.0, lt=1.0, description="m")
    show_robot: StrictBool | None = None
    show_solver: StrictBool | None = None
    show_trajectories: StrictBool | None = None
    show_lidar: StrictBool | None = None
    show_camera: StrictBool | None = None
    follow_camera: StrictBool | None = Field(None, description="the 3D view's camera follows the robot frame by frame "
                                                                "(keeps the user's view angle and distance)")

    def patch(self) -> dict:
        return self.model_dump(exclude_none=True)


def _patched(state: ViewState, patch) -> ViewState:
    if not isinstance(patch, TabPatchIn):
        if not isinstance(patch, dict):
            raise ValueError(f"state: expected a JSON object, found {type(patch).__name__}")
        try:
            patch = TabPatchIn.model_validate(patch)
        except ValidationError as exc:
            e = exc.errors()[0]
            where = ".".join(str(x) for x in e.get("loc", ())) or "state"
            if e.get("type") == "extra_forbidden":
                raise ValueError(f"state: expected fields among {sorted(TabPatchIn.model_fields)}, found unknown {where!r}") from None
            raise ValueError(f"{where}: {e.get('msg')}, found {e.get('input')!r}") from None
    p = patch.patch()
    s = _copy_state(state)
    if "session_id" in p and p["session_id"] != s.session_id:
        s.session_id = p["session_id"]
        if "frame" not in p:
            s.frame = 0
    for k in set(TabPatchIn.model_fields) - {"session_id", "layers"}:
        if k in p:
            setattr(s, k, p[k])
    for name, style in (p.get("layers") or {}).items():
        cur = s.style(name)
        if "visible" in style:
            cur.visible = style["visible"]
        if "opacity" in style:
            cur.opacity = float(style["opacity"])
    return s
