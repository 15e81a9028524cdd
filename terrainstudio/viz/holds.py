"""The doc 004 route of one image in a tab's viser scene (nodes under ``/holds_route``): the body path
as a line, the front-limb holds of the footsteps magenta, the rear-limb holds green."""

from __future__ import annotations

import numpy as np

__all__ = ["show_route_layer", "remove_route_layer", "ROUTE_NODE"]

ROUTE_NODE = "/holds_route"


def show_route_layer(scene, path_world: np.ndarray, front_world: np.ndarray, rear_world: np.ndarray) -> dict:
    """path_world: (N, 3), front_world / rear_world: (M, 3) points in the scene's world (map) frame."""
    remove_route_layer(scene)
    path = np.asarray(path_world, np.float32).reshape(-1, 3)
    nodes = []
    if len(path) >= 2:
        seg = np.stack([path[:-1], path[1:]], 1)  # (N-1, 2, 3) segments
        scene.add_line_segments(f"{ROUTE_NODE}/path", points=seg, colors=(48, 224, 255), line_width=4.0)
        nodes.append(f"{ROUTE_NODE}/path")
    for name, pts, col in (("front", front_world, (255, 64, 255)), ("rear", rear_world, (64, 255, 144))):
        pts = np.asarray(pts, np.float32).reshape(-1, 3)
        if len(pts):
            scene.add_point_cloud(f"{ROUTE_NODE}/{name}", points=pts, colors=np.tile(np.array(col, np.uint8), (len(pts), 1)),
                                  point_size=0.06)
            nodes.append(f"{ROUTE_NODE}/{name}")
    return {"nodes": nodes, "path_points": int(len(path))}


def remove_route_layer(scene) -> None:
    for n in ("path", "front", "rear"):
        try:
            scene.remove_by_name(f"{ROUTE_NODE}/{n}")
        except Exception:  # noqa: BLE001 - absent nodes are fine
            pass
