"""Per-client viser scene of one browser tab: maps, robots, trajectories, lidar, camera.

Everything goes through one client's ``client.scene`` (never the global ``server.scene``), so two
tabs show two different frames. Node names (stable, so updates replace nodes in place):

* ``/maps/<map>`` -- heightmap meshes (GLB via ``add_mesh_trimesh``, per-vertex colour, alpha
  blended with the layer's opacity); placed at their keyframe pose (see
  :mod:`terrainstudio.viz.scene_data`);
* ``/robot/gt`` -- mass points at the ground-truth pose (points in body frame, the node carries
  the pose): red = in collision with the robot map, green = supporting contact, grey otherwise
  (doc 000 Fig. 2);
* ``/robot/solver`` -- mass points at the pose the core solver finds on the robot map (orange);
* ``/traj/gt``, ``/traj/odom``, ``/traj/pred`` -- trajectories as line segments;
* ``/lidar`` -- the latest lidar scan at or before the frame (body frame + node pose);
* ``/camera/<name>`` -- camera frustum with the image in force;
* ``/labels/cells/<class id>`` -- the propagated terrain labels: the labelled cells of the world
  label map that lie on the shown terrain, as quads draped on it, one mesh per class in its colour
  (layer ``labels``: visible, opacity), and ``/labels/footholds`` -- all propagated footholds as
  class-coloured points (see :mod:`terrainstudio.viz.scene_labels`); reloaded when the propagation
  rewrites its files.

The meshes are the only heavy messages; their GLB bytes are cached (:class:`MeshCache`) by
(session, keyframe, map, colour mode, opacity), so replaying is mostly node-pose updates.
"""

from __future__ import annotations

import hashlib
import io
import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field

import numpy as np

from terrainstudio.core import pose_to_matrix, rpy_to_quat_wxyz
from terrainstudio.core.rotations import matrix_to_rpy

from .scene_colors import apply_colormap, error_colors
from .scene_data import FrameMaps, PlacedMap, clearance_flags, heightmap_mesh, intersect_ray_mesh, robot_points_world
from .scene_labels import class_color_lut, label_cells_mesh, load_label_overlay

__all__ = ["LayerStyle", "ViewState", "TabScene", "MeshCache", "build_map_glb", "map_colors", "pose_map_source", "solve_on_map"]

COLOR_COLLISION = (230, 40, 40)
COLOR_CONTACT = (60, 230, 90)
COLOR_FREE = (170, 175, 185)
COLOR_SOLVER = (255, 150, 20)
TRAJ_COLORS = {"gt": (80, 220, 120), "odom": (90, 160, 255), "pred": (255, 150, 20)}
LABELS_LAYER = "labels"  # the layer name of the label overlay in ViewState.layers
LABEL_LIFT = 0.03  # m above the terrain it is draped on


@dataclass
class LayerStyle:
    visible: bool = True
    opacity: float = 1.0


@dataclass
class ViewState:
    """What one tab wants to see (the ``/api/tabs/{tab}`` state)."""

    session_id: str | None = None
    frame: int = 0
    layers: dict[str, LayerStyle] = field(default_factory=dict)
    color_mode: str = "height"  # "height" | "error" (against ground truth)
    robot_map: str = "ground_truth"  # the map the robot's collisions and the solver pose use
    contact_tol: float = 0.03
    show_robot: bool = True
    show_solver: bool = True
    show_trajectories: bool = True
    show_lidar: bool = True
    show_camera: bool = True
    follow_camera: bool = False  # the 3D view's camera follows the robot (per tab, viewer.py)

    def style(self, name: str) -> LayerStyle:
        if name not in self.layers:
            # default: ground truth and predictions opaque, the sparse input and the labels semi-transparent
            opacity = {"input": 0.6, LABELS_LAYER: 0.75}.get(name, 1.0)
            self.layers[name] = LayerStyle(visible=name != "truth_support", opacity=opacity)
        return self.layers[name]

    def to_json(self) -> dict:
        d = asdict(self)
        return d


def pose_map_source(map_name: str) -> str:
    """The ``pose`` method's ``map`` parameter for a scene map name (``predicted:li`` -> ``li``)."""
    return map_name.split(":", 1)[1] if map_name.startswith("predicted:") else map_name


def map_colors(pm: PlacedMap, mode: str, vrange: tuple[float, float], gt: PlacedMap | None) -> np.ndarray:
    """Per-vertex RGB ``(H*W, 3)``: height colormap over ``vrange`` (world z) or the signed error
    against ground truth (sampled at the same world points) in ``"error"`` mode."""
    z = pm.hm.elevation.astype(np.float32) + np.float32(pm.position[2])
    if mode == "error" and gt is not None:
        if gt.hm.shape == pm.hm.shape and np.allclose(gt.position, pm.position) and gt.yaw == pm.yaw:
            g = gt.hm.elevation + np.float32(gt.position[2])
        else:
            X, Y = pm.hm.cell_centers()
            w = pm.local_to_world(np.stack([X, Y], -1))
            g = gt.sample_world(w)
        return error_colors((z - g).ravel())
    return apply_colormap(z.ravel(), vrange[0], vrange[1], "turbo")


def build_map_glb(pm: PlacedMap, colors: np.ndarray, opacity: float) -> tuple[bytes, dict]:
    """GLB bytes of a map mesh (trimesh, per-vertex RGBA colour, blended when ``opacity < 1``)
    and its geometry summary."""
    import trimesh
    from trimesh.visual.material import PBRMaterial
    from trimesh.visual.texture import TextureVisuals

    v, f, known = heightmap_mesh(pm.hm)
    rgba = np.empty((len(v), 4), np.uint8)
    rgba[:, :3] = colors
    rgba[:, 3] = int(round(255 * float(np.clip(opacity, 0.0, 1.0))))
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
    mat = PBRMaterial(
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=0.9,
        doubleSided=True,
        alphaMode="BLEND" if opacity < 0.999 else "OPAQUE",
    )
    mesh.visual = TextureVisuals(material=mat)
    mesh.visual.vertex_attributes["color"] = rgba
    buf = io.BytesIO()
    mesh.export(buf, file_type="glb")
    zk = v[known, 2]
    summary = {
        "n_vertices_known": int(known.sum()),
        "n_faces": int(len(f)),
        "z_local_mean": float(zk.mean()) if zk.size else None,
        "z_world_mean": float(zk.mean() + pm.position[2]) if zk.size else None,
        "checksum": hashlib.sha1(np.ascontiguousarray(pm.hm.elevation).tobytes()).hexdigest()[:16],
    }
    return buf.getvalue(), summary


class MeshCache:
    """LRU of map GLBs shared by all tabs (thread-safe)."""

    def __init__(self, max_items: int = 48):
        self.max_items = max_items
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key, build):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                self.hits += 1
                return self._d[key]
        val = build()
        with self._lock:
            self.misses += 1
            self._d[key] = val
            while len(self._d) > self.max_items:
                self._d.popitem(last=False)
        return val


def _wxyz_yaw(yaw: float) -> np.ndarray:
    return rpy_to_quat_wxyz(0.0, 0.0, yaw)


class TabScene:
    """The scene of one viser client. Not thread-safe: one tab worker calls :meth:`apply`."""

    def __init__(self, scene_api, mesh_cache: MeshCache | None = None):
        self.scene = scene_api
        self.mesh_cache = mesh_cache or MeshCache()
        self._maps: dict[str, dict] = {}  # name -> {"key", "handle", "summary", "placed"}
        self._session: str | None = None
        self._robot_handles: dict = {}
        self._lidar = None
        self._lidar_frame: int | None = None
        self._cams: dict[str, dict] = {}
        self._traj_key = None
        self.summary: dict = {}
        self.frame_maps: FrameMaps | None = None
        self._click_marker = None
        self._labels: dict = {}  # "cells", "feet": handles; "cells_key", "feet_key", "cells_info"
        self._label_cache: dict = {}
        self._init_static()

    def _init_static(self) -> None:
        self.scene.add_grid("/grid", width=60.0, height=60.0, cell_size=1.0, plane="xy", position=(0, 0, -0.01), visible=False)

    # ----------------------------------------------------------------- reset
    def clear_session(self) -> None:
        for rec in self._maps.values():
            rec["handle"].remove()
        self._maps.clear()
        for h in self._robot_handles.values():
            h.remove()
        self._robot_handles.clear()
        if self._lidar is not None:
            self._lidar.remove()
            self._lidar = None
        for rec in self._cams.values():
            rec["handle"].remove()
        self._cams.clear()
        for name in ("gt", "odom", "pred"):
            h = getattr(self, f"_traj_{name}", None)
            if h is not None:
                h.remove()
                setattr(self, f"_traj_{name}", None)
        self._traj_key = None
        self._lidar_frame = None
        self._clear_labels()
        self._label_cache = {}

    def _clear_labels(self) -> None:
        for h in (self._labels.get("cells") or {}).values():
            h.remove()
        if self._labels.get("feet") is not None:
            self._labels["feet"].remove()
        self._labels.clear()

    # ----------------------------------------------------------------- main update
    def apply(self, state: ViewState, reader, robot, predictions: bool = False, pose_results: dict | None = None, solve_now: bool = False,
              solved=None, label_classes=None) -> dict:
        """Bring the scene to ``state`` (frame, layers, options). Returns the scene summary.

        The solver robot comes from the cached ``pose`` results when that frame was solved;
        otherwise from ``solved(map_name, frame) -> ((roll, pitch, z_world), max_violation) | None``
        (poses solved off the frame path by the server), else solved here with ``solve_now`` (the
        solver takes seconds on a busy CPU), else hidden and marked ``pending``.
        ``label_classes``: the terrain-class vocabulary (objects / dicts with ``id``, ``color``) that
        colours the label overlay.
        """
        t0 = time.perf_counter()
        k = int(state.frame)
        if state.session_id != self._session:
            self.clear_session()
            self._session = state.session_id
        fm = FrameMaps.load(reader, k, predictions=predictions)
        self.frame_maps = fm
        poses = np.asarray(reader.poses, float)
        pose = poses[k]
        vr = self._color_range(fm)
        with self.scene.atomic() if hasattr(self.scene, "atomic") else _null():
            self._apply_maps(state, fm, vr)
        maps_ms = (time.perf_counter() - t0) * 1e3
        robot_summary = self._apply_robot(state, reader, robot, fm, pose, k)
        solver_summary = self._apply_solver(state, reader, robot, fm, k, pose_results, solve_now, solved)
        self._apply_trajectories(state, reader, pose_results)
        lidar_summary = self._apply_lidar(state, reader, poses, k)
        cam_summary = self._apply_cameras(state, reader, poses, k)
        labels_summary = self._apply_labels(state, reader, fm, label_classes)
        self.summary = {
            "session_id": state.session_id,
            "frame": k,
            "keyframe": fm.keyframe,
            "keyframe_frame": fm.keyframe_frame,
            "maps": self._maps_summary(state, fm),
            "robot": robot_summary,
            "solver": solver_summary,
            "lidar": lidar_summary,
            "cameras": cam_summary,
            "labels": labels_summary,
            "color_range": list(vr),
            "robot_map": state.robot_map,
            "maps_ms": maps_ms,
            "update_ms": (time.perf_counter() - t0) * 1e3,
        }
        return self.summary

    def _maps_summary(self, state: ViewState, fm: FrameMaps) -> dict:
        out = {}
        for n in fm.maps:
            st = state.style(n)
            rec = self._maps.get(n)
            if rec is None or not st.visible:
                out[n] = {"visible": False, "opacity": st.opacity, "built": rec is not None and not rec.get("stale", False),
                          "keyframe": rec["keyframe"] if rec is not None else None}
                continue
            out[n] = {**rec["summary"], "visible": bool(rec["handle"].visible), "built": True, "opacity": rec["opacity"],
                      "keyframe": rec["keyframe"], "position": [float(v) for v in rec["handle"].position],
                      "wxyz": [float(v) for v in rec["handle"].wxyz], "color_mode": rec["mode"]}
        return out

    def prefetch(self, state: ViewState, reader, predictions: bool = False) -> int:
        """Build (into the shared cache) the visible meshes of the next keyframe; returns how many."""
        kfi = np.asarray(reader.keyframe_indices, int)
        if self.frame_maps is None:
            return 0
        nk = 0 if self.frame_maps.keyframe is None else self.frame_maps.keyframe + 1
        if nk >= len(kfi):
            return 0
        nxt = FrameMaps.load(reader, int(kfi[nk]), predictions=predictions)
        vr = self._color_range(nxt)
        gt = nxt.maps.get("ground_truth")
        n = 0
        for name, pm in nxt.maps.items():
            st = state.style(name)
            if not st.visible:
                continue
            mode = state.color_mode if name != "ground_truth" else "height"
            opacity = round(float(np.clip(st.opacity, 0.05, 1.0)), 2)
            key = (state.session_id, nxt.keyframe, name, mode, opacity, tuple(np.round(vr, 2)) if mode == "height" else None)
            self.mesh_cache.get(key, lambda: build_map_glb(pm, map_colors(pm, mode, vr, gt), opacity))
            n += 1
        return n

    @staticmethod
    def _color_range(fm: FrameMaps) -> tuple[float, float]:
        """Shared colour range of a frame: robust range (2-98 %) of the ground truth in world z."""
        ref = fm.maps.get("ground_truth") or next(iter(fm.maps.values()), None)
        if ref is None:  # no map at this frame (before the first keyframe, or none in the session)
            return (0.0, 1.0)
        zz = ref.hm.elevation[np.isfinite(ref.hm.elevation)]
        vr = (float(np.percentile(zz, 2)) + float(ref.position[2]), float(np.percentile(zz, 98)) + float(ref.position[2])) if zz.size else (0.0, 1.0)
        if vr[1] - vr[0] < 0.05:
            vr = (vr[0] - 0.05, vr[1] + 0.05)
        return vr

    def _apply_maps(self, state: ViewState, fm: FrameMaps, vr) -> None:
        gt = fm.maps.get("ground_truth")
        for name in list(self._maps):
            if name not in fm.maps:
                self._maps.pop(name)["handle"].remove()
        for name, pm in fm.maps.items():
            st = state.style(name)
            mode = state.color_mode if name != "ground_truth" else "height"
            opacity = round(float(np.clip(st.opacity, 0.05, 1.0)), 2)
            # the colour range is part of the key only in height mode
            key = (state.session_id, fm.keyframe, name, mode, opacity, tuple(np.round(vr, 2)) if mode == "height" else None)
            rec = self._maps.get(name)
            if not st.visible:
                # hidden layers are not (re)built: hide the old node, build when shown
                if rec is not None and rec["handle"].visible:
                    rec["handle"].visible = False
                if rec is not None and rec["key"] != key:
                    rec["stale"] = True
                continue
            if rec is None or rec["key"] != key:
                glb, summary = self.mesh_cache.get(key, lambda: build_map_glb(pm, map_colors(pm, mode, vr, gt), opacity))
                if rec is not None:  # remove first: re-adding a name invalidates the old handle
                    rec["handle"].remove()
                    rec = None
                # the GLB is what add_mesh_trimesh would send; built once per key and cached
                h = self.scene.add_glb(f"/maps/{name.replace(':', '_')}", glb_data=glb, position=tuple(pm.position),
                                       wxyz=tuple(_wxyz_yaw(pm.yaw)), visible=st.visible, cast_shadow=False, receive_shadow=False)
                rec = {"key": key, "handle": h, "summary": summary, "opacity": opacity, "keyframe": fm.keyframe, "mode": mode}
                self._maps[name] = rec
            h = rec["handle"]
            if bool(h.visible) != bool(st.visible):
                h.visible = bool(st.visible)

    def _robot_map(self, state: ViewState, fm: FrameMaps) -> PlacedMap | None:
        return fm.maps.get(state.robot_map) or fm.maps.get("ground_truth")

    def _apply_robot(self, state, reader, robot, fm, pose, k) -> dict:
        pts_body = _robot_points(robot, reader, k)
        world = robot_points_world(pts_body, pose)
        pm = self._robot_map(state, fm)
        flags = clearance_flags(world, pm, state.contact_tol) if pm is not None else None
        colors = np.tile(np.array(COLOR_FREE, np.uint8), (len(world), 1))
        if flags is not None:
            colors[flags["contact"]] = COLOR_CONTACT
            colors[flags["collision"]] = COLOR_COLLISION
        wxyz = rpy_to_quat_wxyz(pose[3], pose[4], pose[5])
        h = self._robot_handles.get("gt")
        if h is None or len(h.points) != len(pts_body):
            if h is not None:
                h.remove()
            h = self.scene.add_point_cloud("/robot/gt", pts_body.astype(np.float32), colors, point_size=0.06,
                                           point_shape="circle", precision="float32", position=tuple(pose[:3]), wxyz=tuple(wxyz))
            self._robot_handles["gt"] = h
        else:
            h.points = pts_body.astype(np.float32)
            h.colors = colors
            h.position = tuple(pose[:3])
            h.wxyz = tuple(wxyz)
        h.visible = bool(state.show_robot)
        return {
            "position": [float(v) for v in pose[:3]], "rpy": [float(v) for v in pose[3:]], "wxyz": [float(v) for v in h.wxyz],
            "n_points": int(len(world)), "map": pm.name if pm is not None else None,
            "n_collision": int(flags["collision"].sum()) if flags else 0,
            "n_contact": int(flags["contact"].sum()) if flags else 0,
            "max_penetration": float(np.nanmax(-flags["clearance"])) if flags and np.isfinite(flags["clearance"]).any() else None,
        }

    def update_solver(self, state: ViewState, reader, robot, pose_results: dict | None = None) -> dict | None:
        """Solve (if needed) and show the solver robot for the frame last applied."""
        if self.frame_maps is None or self.frame_maps.frame != int(state.frame):
            return None
        sol = self._apply_solver(state, reader, robot, self.frame_maps, int(state.frame), pose_results, True)
        self.summary["solver"] = sol
        return sol

    def _apply_solver(self, state, reader, robot, fm, k, pose_results, solve_now: bool = False, solved=None) -> dict | None:
        """Second robot at the solver's pose on the robot map: from the cached ``pose`` results
        when that frame was solved, else solved now for this frame."""
        h = self._robot_handles.get("solver")
        pm = self._robot_map(state, fm)
        if not state.show_solver or pm is None:
            if h is not None:
                h.visible = False
            return None
        src = pose_map_source(pm.name)
        sol = None
        origin = "cache"
        pr = (pose_results or {}).get(src)
        if pr is not None and pr["done"][k]:
            rpz = (float(pr["roll"][k]), float(pr["pitch"][k]), float(pr["z_world"][k]))
            viol = float(pr["max_violation"][k])
        elif solved is not None and solved(pm.name, k) is not None:
            origin = "solved"
            solve_ms = None
            rpz, viol = solved(pm.name, k)
        else:
            if not solve_now:
                if h is not None:
                    h.visible = False
                return {"status": "pending", "map": pm.name}
            origin = "solved"
            t0 = time.perf_counter()
            sol = solve_on_map(pm, reader, robot, k)
            solve_ms = (time.perf_counter() - t0) * 1e3
            if sol is None:
                if h is not None:
                    h.visible = False
                return {"status": "unavailable"}
            rpz, viol = sol
        gt_pose = np.asarray(reader.poses[k], float)
        pose = np.array([gt_pose[0], gt_pose[1], rpz[2], rpz[0], rpz[1], gt_pose[5]])
        pts_body = _robot_points(robot, reader, k).astype(np.float32)
        wxyz = rpy_to_quat_wxyz(pose[3], pose[4], pose[5])
        if h is None or len(h.points) != len(pts_body):
            if h is not None:
                h.remove()
            h = self.scene.add_point_cloud("/robot/solver", pts_body, COLOR_SOLVER, point_size=0.05, point_shape="diamond",
                                           precision="float32", position=tuple(pose[:3]), wxyz=tuple(wxyz))
            self._robot_handles["solver"] = h
        else:
            h.position = tuple(pose[:3])
            h.wxyz = tuple(wxyz)
        h.visible = True
        return {"status": "shown", "origin": origin, "map": pm.name, "frame": k, "position": [float(v) for v in pose[:3]],
                "rpy": [float(v) for v in pose[3:]], "max_violation": viol,
                "solve_ms": solve_ms if origin == "solved" else None}

    def solver_inputs(self, state: ViewState):
        """``(map, frame)`` the solver robot waits for (None when it is shown or off)."""
        fm = self.frame_maps
        sol = self.summary.get("solver") if self.summary else None
        if fm is None or not sol or sol.get("status") != "pending":
            return None
        pm = self._robot_map(state, fm)
        return (pm, fm.frame) if pm is not None else None

    def _apply_trajectories(self, state, reader, pose_results) -> None:
        pred = (pose_results or {}).get(pose_map_source(state.robot_map))
        key = (state.session_id, None if pred is None else int(pred["done"].sum()), state.show_trajectories, state.robot_map)
        if key == self._traj_key:
            return
        self._traj_key = key
        poses = np.asarray(reader.poses, float)
        series = {"gt": poses[:, :3]}
        if reader.odometry is not None:
            series["odom"] = np.asarray(reader.odometry, float)[:, :3]
        if pred is not None and pred["done"].any():
            p = poses[:, :3].copy()
            p[:, 2] = np.where(pred["done"], pred["z_world"], np.nan)
            series["pred"] = p
        for name in ("gt", "odom", "pred"):
            old = getattr(self, f"_traj_{name}", None)
            if old is not None:
                old.remove()
                setattr(self, f"_traj_{name}", None)
            if name not in series or not state.show_trajectories:
                continue
            p = series[name]
            ok = np.isfinite(p).all(1)
            seg_ok = ok[:-1] & ok[1:]
            segs = np.stack([p[:-1], p[1:]], 1)[seg_ok].astype(np.float32)
            if len(segs) == 0:
                continue
            h = self.scene.add_line_segments(f"/traj/{name}", segs, TRAJ_COLORS[name], thickness=0.04)
            setattr(self, f"_traj_{name}", h)

    def _apply_lidar(self, state, reader, poses, k) -> dict | None:
        lf = np.asarray(reader.lidar_frames) if reader.lidar_frames is not None else np.zeros(0, int)
        m = int(np.searchsorted(lf, k, side="right")) - 1
        if m < 0 or not state.show_lidar:
            if self._lidar is not None:
                self._lidar.visible = False
            return None
        f = int(lf[m])
        pose = poses[f]
        if self._lidar_frame != f or self._lidar is None:
            scan = reader.lidar_scan(f)
            if scan is None:
                return None
            scan = np.asarray(scan, np.float32)
            if len(scan) > 60000:
                scan = scan[:: int(np.ceil(len(scan) / 60000))]
            inten = scan[:, 3] if scan.shape[1] > 3 else np.zeros(len(scan), np.float32)
            hi = float(np.percentile(inten, 99)) if len(inten) else 1.0
            col = apply_colormap(inten, 0.0, max(hi, 1e-6), "viridis")
            if self._lidar is not None:
                self._lidar.remove()
            self._lidar = self.scene.add_point_cloud("/lidar", scan[:, :3], col, point_size=0.03, precision="float32",
                                                     position=tuple(pose[:3]), wxyz=tuple(rpy_to_quat_wxyz(*pose[3:])))
            self._lidar_frame = f
            self._lidar_n = len(scan)
        self._lidar.visible = True
        return {"frame": f, "n_points": int(self._lidar_n)}

    def _apply_cameras(self, state, reader, poses, k) -> dict:
        out = {}
        for name in reader.cameras or []:
            cf = np.asarray(reader.camera_frames(name)).astype(int)
            m = int(np.searchsorted(cf, k, side="right")) - 1
            rec = self._cams.get(name)
            if m < 0 or not state.show_camera:
                if rec is not None:
                    rec["handle"].visible = False
                continue
            info = reader.camera(name)
            f = int(cf[m])
            T = pose_to_matrix(poses[f]) @ np.asarray(info.T_base_camera, float)
            r, p, y = matrix_to_rpy(T[:3, :3])
            wxyz = rpy_to_quat_wxyz(r, p, y)
            if rec is None or rec["m"] != m:
                img = np.asarray(reader.image(name, m))
                step = max(1, img.shape[1] // 160)
                thumb = np.ascontiguousarray(img[::step, ::step])
                fy = float(np.asarray(info.K)[1, 1])
                fov = 2.0 * np.arctan2(info.height / 2.0, fy)
                if rec is not None:
                    rec["handle"].remove()
                h = self.scene.add_camera_frustum(f"/camera/{name}", fov=fov, aspect=info.width / info.height, scale=0.4,
                                                  image=thumb, format="jpeg", position=tuple(T[:3, 3]), wxyz=tuple(wxyz),
                                                  color=(240, 200, 60))
                rec = {"handle": h, "m": m}
                self._cams[name] = rec
            rec["handle"].visible = True
            out[name] = {"image": m, "frame": f, "position": [float(v) for v in T[:3, 3]]}
        return out

    # ----------------------------------------------------------------- labels
    def _drape_surfaces(self, state: ViewState, fm: FrameMaps) -> list[PlacedMap]:
        """Maps the label quads are draped on: the visible ones, robot map and ground truth first;
        the ground truth also when hidden (then the labels lie where the terrain is)."""
        order = [state.robot_map, "ground_truth"] + sorted(n for n in fm.maps if n.startswith("predicted:")) + ["input", "truth_support"]
        seen, out = set(), []
        for n in order:
            if n in fm.maps and n not in seen and state.style(n).visible:
                seen.add(n)
                out.append(fm.maps[n])
        if "ground_truth" in fm.maps and "ground_truth" not in seen:
            out.append(fm.maps["ground_truth"])
        return out

    def _apply_labels(self, state: ViewState, reader, fm: FrameMaps, label_classes=None) -> dict:
        """The label overlay: labelled cells on the shown terrain (one mesh per class, coloured and
        made transparent through node properties) and the footholds as class-coloured points."""
        try:
            ov = load_label_overlay(reader.path, self._label_cache)
        except ValueError as exc:
            self._clear_labels()
            return {"available": False, "error": str(exc)}
        if ov is None:
            self._clear_labels()
            return {"available": False}
        st = state.style(LABELS_LAYER)
        opacity = round(float(np.clip(st.opacity, 0.05, 1.0)), 2)
        lut = class_color_lut(label_classes)
        surfaces = self._drape_surfaces(state, fm)
        cells_key = (ov.key, fm.keyframe, tuple(s.name for s in surfaces))
        classes, counts = np.unique(ov.label[ov.label > 0], return_counts=True)
        summary = {"available": True, "visible": bool(st.visible), "opacity": opacity, "resolution": ov.resolution,
                   "center": [float(v) for v in ov.center], "shape": list(ov.shape),
                   "n_cells": int(counts.sum()), "cells_per_class": {str(int(c)): int(n) for c, n in zip(classes, counts)},
                   "n_footholds": int(len(ov.foothold_center)), "lift": LABEL_LIFT}
        cells = self._labels.setdefault("cells", {})
        if not st.visible:
            for h in [*cells.values(), self._labels.get("feet")]:
                if h is not None and h.visible:
                    h.visible = False
            return summary
        if self._labels.get("cells_key") != cells_key:
            # new labels or another terrain under them (keyframe change): new geometry
            v, f, cls, _, draped = label_cells_mesh(ov, surfaces, LABEL_LIFT)
            for h in cells.values():
                h.remove()
            cells.clear()
            bounds = np.searchsorted(cls, np.arange(257))  # cells are sorted by class
            for c in np.unique(cls):
                a, b = int(bounds[c]), int(bounds[c + 1])
                vv = v[4 * a:4 * b]
                ff = (f[2 * a:2 * b] - np.uint32(4 * a)).astype(np.uint32)
                cells[int(c)] = self.scene.add_mesh_simple(
                    f"/labels/cells/{int(c)}", vv, ff, color=tuple(int(x) for x in lut[c]), opacity=opacity,
                    flat_shading=True, side="double", cast_shadow=False, receive_shadow=False)
            self._labels["cells_key"] = cells_key
            self._labels["cells_info"] = {"draped_on": [s.name for s in surfaces], "n_drawn": int(len(cls)),
                                          "drawn_per_class": {str(int(c)): int(n) for c, n in zip(*np.unique(cls, return_counts=True))},
                                          "n_draped_corners": int(draped.sum()), "n_corners": int(len(draped))}
        for c, h in cells.items():  # colour and opacity are node properties: no geometry is re-sent
            col = tuple(int(x) for x in lut[c])
            if tuple(int(x) for x in h.color) != col:
                h.color = col
            if h.opacity is None or abs(float(h.opacity) - opacity) > 1e-6:
                h.opacity = opacity
            if not h.visible:
                h.visible = True
        feet_key = (ov.key, hashlib.sha1(lut.tobytes()).hexdigest()[:12])
        if self._labels.get("feet_key") != feet_key:
            old = self._labels.pop("feet", None)
            if old is not None:
                old.remove()
            if len(ov.foothold_center):
                pts = (ov.foothold_center + np.array([0.0, 0.0, LABEL_LIFT])).astype(np.float32)
                self._labels["feet"] = self.scene.add_point_cloud("/labels/footholds", pts, lut[ov.foothold_class],
                                                                  point_size=0.07, point_shape="square", precision="float32")
            self._labels["feet_key"] = feet_key
        feet = self._labels.get("feet")
        if feet is not None and not feet.visible:
            feet.visible = True
        summary.update(self._labels.get("cells_info", {}))
        summary["nodes"] = [f"/labels/cells/{c}" for c in sorted(cells)] + (["/labels/footholds"] if feet is not None else [])
        return summary

    def label_handles(self) -> dict:
        """The viser handles of the label overlay: ``cells`` ``{class id: MeshHandle}`` and ``feet``
        (PointCloudHandle) -- for tests and tools."""
        out = {}
        if self._labels.get("cells"):
            out["cells"] = dict(self._labels["cells"])
        if self._labels.get("feet") is not None:
            out["feet"] = self._labels["feet"]
        return out

    # ----------------------------------------------------------------- picking
    def pick(self, origin, direction, visible_only: bool = True) -> dict | None:
        """Cell report of the first visible map hit by a click ray (world frame), or None."""
        fm = self.frame_maps
        if fm is None:
            return None
        best = None
        for name, pm in fm.maps.items():
            rec = self._maps.get(name)
            if visible_only and (rec is None or not rec["handle"].visible):
                continue
            o = pm.world_to_local(np.asarray(origin, float))
            d = np.asarray(direction, float) @ pm.rotation  # R^T d
            v, f, _ = heightmap_mesh(pm.hm)
            t = intersect_ray_mesh(v, f, o, d)
            if t is not None and (best is None or t < best[0]):
                best = (t, name)
        if best is None:
            return None
        hit = np.asarray(origin, float) + best[0] * np.asarray(direction, float)
        rep = fm.cell_report(float(hit[0]), float(hit[1]))
        rep["hit"] = {"map": best[1], "point": [float(v) for v in hit]}
        ov = self._label_cache.get("overlay")
        if ov is not None:
            rep["label"] = {"class_id": int(ov.class_at(hit[None, :2])[0])}
        return rep

    def mark(self, point) -> None:
        if self._click_marker is not None:
            self._click_marker.remove()
        self._click_marker = self.scene.add_icosphere("/click", radius=0.08, color=(255, 255, 255), position=tuple(point))


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _robot_points(robot, reader, k: int) -> np.ndarray:
    """Mass points ``(N, 3)`` in base_link with the frame's joint angles (if recorded)."""
    if reader.joints is not None and len(getattr(robot, "joint_names", []) or []):
        try:
            return np.asarray(robot.points_at(np.asarray(reader.joints[k], float)), float)
        except Exception:
            pass
    return np.asarray(robot.points, float)


def solve_on_map(pm: PlacedMap, reader, robot, k: int):
    """``((roll, pitch, z_world), max_violation)`` of the solver on map ``pm`` at frame ``k`` (or None)."""
    try:
        from terrainstudio.physics import solve_pose
    except ImportError:
        return None
    from terrainstudio.core import relative_pose

    pose = np.asarray(reader.poses[k], float)
    if pm.hm.frame == "map":
        x, y, yaw, zref = pose[0], pose[1], pose[5], 0.0
    else:
        ref = np.array([pm.position[0], pm.position[1], pm.position[2], 0, 0, pm.yaw])
        rel = relative_pose(pose, ref)[0]
        x, y, yaw, zref = rel[0], rel[1], rel[5], float(pm.position[2])
    joints = np.asarray(reader.joints[k], float)[None] if reader.joints is not None else None
    try:
        sol = solve_pose(pm.hm.elevation[None].astype(np.float32), np.array([x]), np.array([y]), np.array([yaw]), robot,
                         joint_angles=joints, resolution=pm.hm.resolution, center=pm.hm.center)
    except Exception:
        return None
    return (float(sol.roll[0]), float(sol.pitch[0]), float(sol.z[0]) + zref), float(sol.max_violation[0])
