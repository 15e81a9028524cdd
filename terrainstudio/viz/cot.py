"""The CoT map of doc 003 as a 3D layer: viser (per tab) and rerun (a recording in derived/).

Both draw the same things: the aerial CoT map as a mesh draped on the scan's mean heights, its
vertices coloured by the predicted CoT (turbo colormap over the map's 2-98 % range), and the
robot's **measured** CoT per stride along its path as points 0.3 m above the map, coloured on the
same scale, for comparison.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .rerun_colormap import colorize, colormap_lut, robust_range

__all__ = ["cot_map_geometry", "show_cot_layer", "remove_cot_layer", "log_cot_rerun", "COT_NODE"]

COT_NODE = "/cot"


def cot_map_geometry(d: dict):
    """Mesh and path of a stored CoT map (``workspace.cot.read_cot_map``).

    Returns:
        ``vertices (V, 3) float32, faces (F, 3) uint32, vertex colours (V, 3) uint8,
        path points (S, 3) float32, path colours (S, 3) uint8, (vmin, vmax)``.
    """
    cot, elev = d["cot"], d["elevation"]
    res = float(d["meta"]["resolution"])
    x0, y0 = d["meta"]["origin"]
    H, W = cot.shape
    xs = x0 + (np.arange(H) + 0.5) * res
    ys = y0 + (np.arange(W) + 0.5) * res
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = np.where(np.isfinite(elev), elev, np.nanmean(elev))
    verts = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(H * W).reshape(H, W)
    a, b, c, e = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    known = np.isfinite(cot)
    quad = known[:-1, :-1] & known[1:, :-1] & known[:-1, 1:] & known[1:, 1:]
    faces = np.concatenate([np.stack([a, b, e], -1)[quad], np.stack([a, e, c], -1)[quad]]).astype(np.uint32)
    finite = cot[known]
    vmin, vmax = robust_range(finite) if len(finite) else (0.0, 1.0)
    lut = colormap_lut("turbo")
    vcol = colorize(cot.reshape(-1), vmin, vmax, lut)
    pxy = np.asarray(d["path_xy"], np.float64)
    pc = np.asarray(d["path_cot"], np.float64)
    ok = np.isfinite(pc)
    i = np.clip(np.floor((pxy[ok, 0] - x0) / res).astype(int), 0, H - 1)
    j = np.clip(np.floor((pxy[ok, 1] - y0) / res).astype(int), 0, W - 1)
    pts = np.column_stack([pxy[ok], Z[i, j] + 0.3]).astype(np.float32)
    pcol = colorize(pc[ok], vmin, vmax, lut)
    return verts, faces, vcol, pts, pcol, (float(vmin), float(vmax))


def show_cot_layer(scene, d: dict) -> dict:
    """Add the CoT layer to a viser scene (``client.scene`` of a tab): handles under ``/cot``.

    Returns a summary (node names, cells, strides, colour range).
    """
    verts, faces, vcol, pts, pcol, vr = cot_map_geometry(d)
    import trimesh

    mesh = trimesh.Trimesh(vertices=verts, faces=faces, vertex_colors=np.column_stack([vcol, np.full(len(vcol), 255, np.uint8)]), process=False)
    scene.add_mesh_trimesh(f"{COT_NODE}/map", mesh)
    scene.add_point_cloud(f"{COT_NODE}/measured", points=pts, colors=pcol, point_size=0.25)
    return {"nodes": [f"{COT_NODE}/map", f"{COT_NODE}/measured"], "faces": int(len(faces)), "strides": int(len(pts)), "range": list(vr)}


def remove_cot_layer(scene) -> None:
    for n in ("map", "measured"):
        try:
            scene.remove_by_name(f"{COT_NODE}/{n}")
        except Exception:  # noqa: BLE001 - absent nodes are fine
            pass


def log_cot_rerun(d: dict, out_path, recording_id: str = "cot") -> Path:
    """Write a rerun recording (``.rrd``) with the CoT map mesh and the measured CoT along the path."""
    import rerun as rr

    verts, faces, vcol, pts, pcol, vr = cot_map_geometry(d)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    rec = rr.RecordingStream("terrainstudio_cot", recording_id=recording_id)
    rec.save(str(tmp))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/cot/map", rr.Mesh3D(vertex_positions=verts, triangle_indices=faces, vertex_colors=vcol), static=True)
    rec.log("world/cot/measured", rr.Points3D(pts, colors=pcol, radii=0.12), static=True)
    rec.log("world/cot/range", rr.TextDocument(f"CoT colour range {vr[0]:.3f} .. {vr[1]:.3f} (turbo); learner {d['meta']['learner']}"), static=True)
    rec.flush()
    rec.disconnect()
    tmp.replace(out)
    return out
