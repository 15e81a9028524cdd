"""Doc 004 hold-prediction worlds: the terrain types of its training and test sets (sec. III-C, D).

Three worlds, each seen by the arm RGB-D camera of ``climbing_wall`` (640 x 480, tilt swept over
-45..45 deg), each a terrain row of doc 004 Table I:

``holds_wall``    a climbing gym: two walls (6 x 3.5 m, facing each other 6 m apart) densely set with
                  holds of three shapes (round, wide edges, tall pinches; a new set every seed: "new
                  holds"); classes by height on the wall (low = foot, middle = both, high = hand).
``holds_floor``   the rotated-down wall: the same kind of hold field lying on the floor; every hold is
                  a **foothold** only (seen looking down, a bump on the floor is a step, not a grip:
                  doc 004 Fig. 2), so appearance alone cannot tell it from a wall's handhold.
``holds_stairs``  a straight staircase (6 steps up, a landing, 6 down) whose tread edges are footholds,
                  with a hold wall behind it.

Hold density: about 12 holds per m2 of wall (doc 004's painted gym walls), so that 10-20 % of the
patches that see a wall are positive (``docs/HOLDS.md``).

Variety (so that neither colour, relief nor viewing distance alone gives a hold's class away and the
tilt has to be used, doc 004 Fig. 2): a textured gym wall, lit by a gym's many lamps. Every wall
carries flat coloured marks in the holds' palette (half as many as holds, class 0: a hold's colour
without its relief) and as many bumps of the wall's own moulded texture (wall-coloured, hold-sized
and hold-shaped, class 0: a hold's relief without its colour); 97 % of the light is diffuse
(``GYM_DIFFUSE``), so the intensity image shows little of the relief; the tilt sweep's period
is drawn per seed in [6.3, 9.7] s (at one image a second an 8 s period gave the same five tilts in
every run); the rotated-down wall is seen from a camera 1.8 m above the robot looking down 30-80 deg,
at the distances the walls are seen from (doc 004's rotated-down wall is its wall images with an
adjusted tilt), not from 0.6 m where its large near patches alone would tell it from a wall.
"""

from __future__ import annotations

import numpy as np

from .materials import material_id
from .worlds import MeshPart, World, _box, _finish, _stairs, _start, _wall_mesh

__all__ = ["HOLD_WORLDS", "rotate_part_z", "lay_down"]

HOLDS_PER_M2 = 12.0
GYM_DIFFUSE = 0.97  # share of the light that comes evenly from all sides (a gym's many lamps)
_CAMERA = dict(width=640, height=480, fov_deg=60.0, rate_hz=1.0, xyz=(0.3, 0.0, 0.6), pitch_deg=0.0,
               tilt_range_deg=(-45.0, 45.0), tilt_period_s=8.0)


def rotate_part_z(part: MeshPart, angle: float) -> MeshPart:
    """The mesh rotated by ``angle`` (rad) about the world z axis through the origin."""
    c, s = np.cos(angle), np.sin(angle)
    v = part.vertices.astype(np.float64)
    out = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], 1).astype(np.float32)
    return MeshPart(out, part.triangles, part.material, part.hold, part.name, part.color)


def lay_down(part: MeshPart, x_wall: float, x0: float, z0: float = 0.01) -> MeshPart:
    """A wall of :func:`_wall_mesh` (facing -x at ``x_wall``, height along z) laid flat on the floor:
    wall height z -> x = x0 + z, protrusion -> height above z0; every hold becomes a foothold."""
    v = part.vertices.astype(np.float64)
    out = np.stack([x0 + v[:, 2], v[:, 1], z0 + (x_wall - v[:, 0])], 1).astype(np.float32)
    hold = np.where(part.hold > 0, 1, 0).astype(np.uint8)
    return MeshPart(out, part.triangles, part.material, hold, part.name + "_rotated_down", part.color)


def _flat_floor(seed: int, world_id: int):
    rng, g, X, Y = _start(seed, world_id, -7, 7, -5, 5)
    h = rng.normal(0.0, 0.002, X.shape)
    mat = np.full(X.shape, material_id("concrete"), np.int16)
    return rng, g, X, Y, h, mat


def _wall_block(X, Y, h, mat, x_face: float, side: float):
    """The 2.5D support sees a wall as a 3 m block just behind its face (``side`` +1: behind is +x)."""
    a, b = sorted((x_face + side * 0.05, x_face + side * 0.6))
    behind = _box(X, Y, a, b, -3.5, 3.5)
    mat[behind] = material_id("wall")
    return np.where(behind, 3.0, h)


def _n_holds(width: float, height: float) -> int:
    return int(round(HOLDS_PER_M2 * width * height))


def _camera(seed: int, **kw) -> dict:
    """The arm camera of a hold world: the tilt period drawn per seed (its own stream)."""
    period = float(np.random.default_rng([int(seed), 4004]).uniform(6.3, 9.7))
    return {**_CAMERA, "tilt_period_s": round(period, 3), **kw}


def _holds_wall_mesh(rng, x_wall, y0, y1, height, n):
    return _wall_mesh(rng, x_wall, y0, y1, height, n_holds=n, shapes=True, decals=n // 2, relief=n // 2)


def _world(name, grid, path, extra, description, camera) -> World:
    return World(name, grid, path, "quadruped", 0.3, extra, 10.0, camera=camera, description=description,
                 ceiling_m=None, appearance=dict(diffuse=GYM_DIFFUSE))


def holds_wall(seed: int) -> World:
    rng, g, X, Y, h, mat = _flat_floor(seed, 40)
    h = _wall_block(X, Y, h, mat, 3.0, 1.0)
    h = _wall_block(X, Y, h, mat, -3.0, -1.0)
    n = _n_holds(6.0, 3.5)
    east, _ = _holds_wall_mesh(rng, 3.0, -3.0, 3.0, 3.5, n)
    west, _ = _holds_wall_mesh(rng, 3.0, -3.0, 3.0, 3.5, n)
    path = np.array([[-1.2, -1.0], [1.2, -1.0], [1.2, 1.0], [-1.2, 1.0]], float)
    return _world("holds_wall", _finish(g, h, mat), path, [east, rotate_part_z(west, np.pi)],
                  "climbing gym: two dense hold walls facing each other, holds of three shapes (doc 004)",
                  _camera(seed))


def holds_floor(seed: int) -> World:
    rng, g, X, Y, h, mat = _flat_floor(seed, 41)
    n = _n_holds(5.0, 6.0)
    wall, _ = _holds_wall_mesh(rng, 4.0, -2.5, 2.5, 6.0, n)
    plate = lay_down(wall, 4.0, -3.0)
    path = np.array([[-4.5, -1.2], [4.5, -1.2], [4.5, 1.2], [-4.5, 1.2]], float)
    return _world("holds_floor", _finish(g, h, mat), path, [plate],
                  "rotated-down climbing wall: a hold field on the floor, every hold a foothold (doc 004)",
                  _camera(seed, xyz=(0.3, 0.0, 1.8), tilt_range_deg=(-80.0, -30.0)))


def holds_stairs(seed: int) -> World:
    rng, g, X, Y, h, mat = _flat_floor(seed, 42)
    lane = (Y > -1.0) & (Y < 1.0)
    up = _stairs(X, -3.0, 0.15, 0.3, 6)  # rises while x increases from -3
    down = _stairs(-X, -1.2, 0.15, 0.3, 6)  # rises while x decreases from 1.2
    st = np.minimum(up, down)
    area = lane & (X > -3.2) & (X < 1.4)
    h = np.where(area, np.maximum(h, st), h)
    mat[area & (st > 0.01)] = material_id("wood")
    hold = np.zeros(X.shape, np.uint8)
    edge_up = (np.mod(X + 3.0, 0.3) < 0.1) & (up > 0) & (up < 0.85)
    edge_dn = (np.mod(-X + 1.2, 0.3) < 0.1) & (down > 0) & (down < 0.85)
    hold[area & (edge_up | edge_dn) & (st > 0.01)] = 1
    h = _wall_block(X, Y, h, mat, 5.0, 1.0)
    wall, _ = _holds_wall_mesh(rng, 5.0, -3.0, 3.0, 3.0, _n_holds(6.0, 3.0))
    path = np.array([[-5.5, 0.0], [3.5, 0.0], [3.5, 2.5], [-5.5, 2.5]], float)
    return _world("holds_stairs", _finish(g, h, mat, hold=hold), path, [wall],
                  "a staircase with foothold tread edges in front of a hold wall (doc 004)",
                  _camera(seed))


HOLD_WORLDS = {"holds_wall": holds_wall, "holds_floor": holds_floor, "holds_stairs": holds_stairs}
