"""Procedural worlds: true support heightmaps, material maps, vegetation, extra meshes and paths.

A :class:`World` is the simulator's whole truth about a place:

* ``grid``: a world-frame :class:`~terrainstudio.core.Heightmap` (``frame="map"``, 0.05 m cells)
  with layers ``elevation`` (= the **true rigid support**, what a robot rests on), ``material``
  (int16 index into :data:`~.materials.MATERIALS`, also the terrain class id), ``canopy``
  (vegetation height above the support, 0 where bare; grass / bushes 0.1..0.5 m) and ``surface``
  (the height a lidar or camera ray meets: support + canopy, or the water level over a pond),
  ``hold`` (uint8 doc-004 hold class of the ground: 0 none, 1 foot, 2 hand, 3 both);
* ``extra``: triangle meshes that are not part of the 2.5D support (a ceiling, a vertical climbing
  wall with holds), each with a material and hold class per triangle;
* ``path``: a closed loop of waypoints ``(P, 2)`` the driver follows, a nominal speed and the robot.

Worlds (names used by ``terrainstudio simulate --world``):

``indoor_obstacles``  rigid hall with pallets, a ramp, stairs and boxes under a ceiling (docs 000 / 002).
``outdoor_flexible``  rolling terrain with grass and bushes (returns 0.1-0.5 m above the support),
                      shallow water and black rubber (no return or noise), rocks, cobblestones
                      (doc 000 Table II, partially flexible terrain).
``terrain_patches``   asphalt, gravel, grass, dirt and sand patches and a slope for a legged robot
                      (docs 001 / 003: terrain classes, ground reaction, cost of transport).
``climbing_wall``     a vertical wall with hand / foot holds and stairs, seen by an arm RGB-D camera
                      tilting from -45 to 45 degrees (doc 004).

Every function here is deterministic given its ``seed``; no Python loop runs over cells.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from terrainstudio.core import Heightmap

from .materials import material_id

__all__ = ["World", "MeshPart", "WORLD_NAMES", "make_world", "WORLD_RESOLUTION"]

WORLD_RESOLUTION = 0.05


@dataclass
class MeshPart:
    """A triangle mesh outside the 2.5D support (ceiling, wall).

    Attributes:
        vertices: ``(V, 3)`` float32 world coordinates.
        triangles: ``(T, 3)`` uint32 vertex indices.
        material: ``(T,)`` int16 material id per triangle.
        hold: ``(T,)`` uint8 hold class per triangle (0 none, 1 foot, 2 hand, 3 both).
        name: a label for the part.
        color: ``(T, 3)`` float RGB 0..1 per triangle overriding the material colour (NaN = none).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    hold: np.ndarray
    name: str = ""
    color: np.ndarray | None = None


@dataclass
class World:
    """A procedural world (see the module docstring for the layers)."""

    name: str
    grid: Heightmap
    path: np.ndarray
    robot: str
    speed: float
    extra: list[MeshPart] = field(default_factory=list)
    rate_hz: float = 10.0
    camera: dict = field(default_factory=dict)
    description: str = ""
    ceiling_m: float | None = None
    appearance: dict = field(default_factory=dict)  # camera look of held-out variants (sensors.render_cameras)

    @property
    def support(self) -> np.ndarray:
        """``(H, W)`` float32 true rigid support heights."""
        return self.grid.layers["elevation"]

    def support_heightmap(self) -> Heightmap:
        """The true support as its own Heightmap (``elevation`` = support, plus ``material``)."""
        return Heightmap(
            {"elevation": self.support.copy(), "material": self.grid.layers["material"].copy()},
            self.grid.resolution,
            self.grid.center,
            "map",
        )


# ---------------------------------------------------------------------------------------- helpers
def _grid(x0: float, x1: float, y0: float, y1: float, res: float = WORLD_RESOLUTION) -> Heightmap:
    H = int(round((x1 - x0) / res))
    W = int(round((y1 - y0) / res))
    return Heightmap.zeros((H, W), res, ((x0 + x1) / 2, (y0 + y1) / 2), "map")


def _start(seed: int, world_id: int, x0: float, x1: float, y0: float, y1: float):
    """``(rng, grid, X, Y)``: a world's random generator (seeded by the run's seed and the world's own
    id, so worlds of one seed differ), its empty grid over ``[x0, x1] x [y0, y1]`` and the grid's cell
    centres."""
    g = _grid(x0, x1, y0, y1)
    X, Y = g.cell_centers()
    return np.random.default_rng([seed, world_id]), g, X, Y


def _box(X, Y, x0, x1, y0, y1):
    return (X >= x0) & (X < x1) & (Y >= y0) & (Y < y1)


def _smooth_noise(X, Y, rng: np.random.Generator, amplitude: float, wavelength: float, n: int = 12) -> np.ndarray:
    """Sum of ``n`` random plane waves with wavelengths around ``wavelength``: ``(H, W)``, std ~ amplitude."""
    out = np.zeros_like(X, dtype=np.float64)
    for _ in range(n):  # loop over waves, not cells
        ang = rng.uniform(0, 2 * np.pi)
        lam = wavelength * rng.uniform(0.5, 1.5)
        ph = rng.uniform(0, 2 * np.pi)
        out += np.cos((np.cos(ang) * X + np.sin(ang) * Y) * 2 * np.pi / lam + ph)
    return amplitude * out * np.sqrt(2.0 / n)


def _stairs(X, x_start: float, rise: float, run: float, n: int, direction: float = 1.0) -> np.ndarray:
    """Staircase height along x: ``n`` steps of ``rise`` every ``run`` from ``x_start`` (``direction`` +-1)."""
    k = np.floor((X - x_start) * direction / run) + 1
    return np.clip(k, 0, n) * rise


def _ramp(X, x0: float, x1: float, h0: float, h1: float) -> np.ndarray:
    return h0 + (h1 - h0) * np.clip((X - x0) / (x1 - x0), 0.0, 1.0)


def _window(g: Heightmap, x: float, y: float, r: float) -> tuple[slice, slice]:
    """Index window of the cells within ``r`` of ``(x, y)`` (a bounding square)."""
    i0, j0, _ = g.world_to_cell(np.array([x - r, y - r]))
    i1, j1, _ = g.world_to_cell(np.array([x + r, y + r]))
    H, W = g.shape
    return slice(max(int(i0), 0), min(int(i1) + 1, H)), slice(max(int(j0), 0), min(int(j1) + 1, W))


def _dome(X, Y, x, y, r, h):
    """A spherical-cap-like dome of radius ``r`` and height ``h`` at ``(x, y)``; 0 outside."""
    return h * np.sqrt(np.clip(1 - ((X - x) ** 2 + (Y - y) ** 2) / r**2, 0, None))


def _finish(grid: Heightmap, support, material, canopy=None, surface=None, hold=None) -> Heightmap:
    support = support.astype(np.float32)
    canopy = np.zeros_like(support) if canopy is None else canopy.astype(np.float32)
    if surface is None:
        surface = support + canopy
    grid.layers["elevation"] = support
    grid.layers["material"] = material.astype(np.int16)
    grid.layers["canopy"] = canopy
    grid.layers["surface"] = np.maximum(surface, support).astype(np.float32)
    grid.layers["hold"] = (np.zeros(support.shape, np.uint8) if hold is None else hold.astype(np.uint8))
    return grid


def _plane_mesh(x0, x1, y0, y1, z, mat: str, name: str) -> MeshPart:
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float32)
    t = np.array([[0, 2, 1], [0, 3, 2]], np.uint32)
    return MeshPart(v, t, np.full(2, material_id(mat), np.int16), np.zeros(2, np.uint8), name)


# ---------------------------------------------------------------------------------------- worlds
def indoor_obstacles(seed: int) -> World:
    """A rigid hall (36 x 20 m): pallets, a ramp, stairs, a low step and boxes; ceiling at 3 m."""
    rng, g, X, Y = _start(seed, 1, -18, 18, -10, 10)
    conc, wood, metal, wallm = (material_id(n) for n in ("concrete", "wood", "metal", "wall"))
    h = rng.normal(0.0, 0.002, X.shape)  # a flat but not perfect floor
    mat = np.full(X.shape, conc, np.int16)

    def put(mask, height, m, mode="set"):
        nonlocal h
        h = np.where(mask, np.maximum(h, height) if mode == "max" else height, h)
        mat[mask] = m

    lane = (Y > -5.5) & (Y < -2.5)  # the outbound lane (y = -4), obstacles wider than the robot
    put(lane & _box(X, Y, -10, -8.8, -6, 0), 0.15, wood)  # pallet
    ramp = np.where(X < -2, _ramp(X, -4, -2, 0, 0.3), _ramp(X, 0, 2, 0.3, 0.0))
    put(lane & _box(X, Y, -4, 2, -6, 0), ramp, wood)  # ramp up, plateau, ramp down
    # stairs: 3 steps of 0.15 m up from x = 5.0, a landing at 0.45 m, 3 steps down to x = 9.2
    stairs = np.minimum(_stairs(X, 5.0, 0.15, 0.35, 3), _stairs(-X, -9.2, 0.15, 0.35, 3))
    put(lane & _box(X, Y, 5.0, 9.2, -6, 0), stairs, conc)
    put(lane & _box(X, Y, 10.5, 11.7, -6, 0), 0.3, wood)  # double pallet
    back = (Y > 2.5) & (Y < 5.5)  # the return lane (y = 4)
    put(back & _box(X, Y, 6, 7.2, 0, 10), 0.08, metal)  # a low metal plate / step
    put(back & _box(X, Y, -6, -4.8, 0, 10), 0.15, wood)  # pallet on the way back
    # boxes off the lanes: occluders of various heights
    for _ in range(14):
        cx, cy = rng.uniform(-16, 16), rng.choice([rng.uniform(-9, -6.5), rng.uniform(-1.5, 1.5), rng.uniform(6.5, 9)])
        sx, sy = rng.uniform(0.4, 1.2, 2)
        put(_box(X, Y, cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2), rng.uniform(0.3, 1.2), rng.choice([wood, metal]))
    walls = (X < -17.8) | (X > 17.8) | (Y < -9.8) | (Y > 9.8)
    put(walls, 2.8, wallm)
    grid = _finish(g, h, mat)
    path = np.array([[-14, -4], [14, -4], [15.5, -2.5], [15.5, 2.5], [14, 4], [-14, 4], [-15.5, 2.5], [-15.5, -2.5]], float)
    ceiling = _plane_mesh(-18, 18, -10, 10, 3.0, "ceiling", "ceiling")
    return World(
        "indoor_obstacles", grid, path, "tracked_flippers", 0.4, [ceiling], 10.0,
        camera=dict(xyz=(0.25, 0.0, 0.35)),  # CameraConfig defaults otherwise
        description="rigid hall with pallets, ramp, stairs, boxes and a ceiling (docs 000/002)",
        ceiling_m=1.5,
    )


def outdoor_flexible(seed: int) -> World:
    """Rolling terrain (50 x 50 m) with grass, bushes, a shallow pond, black rubber, rocks, cobblestones."""
    rng, g, X, Y = _start(seed, 2, -25, 25, -25, 25)
    base = _smooth_noise(X, Y, rng, 0.25, 18.0) + _smooth_noise(X, Y, rng, 0.02, 1.5)
    ids = {n: material_id(n) for n in ("grass", "bushes", "dirt", "cobblestone", "shallow_water", "black_surface", "rock", "gravel")}
    mat = np.full(X.shape, ids["grass"], np.int16)
    # the loop: an ellipse; sectors of it carry different materials
    a, b = 16.0, 10.0
    r = np.sqrt((X / a) ** 2 + (Y / b) ** 2)
    theta = np.degrees(np.arctan2(Y / b, X / a)) % 360
    band = np.abs(r - 1.0) * min(a, b) < 1.6
    sectors = [(0, 55, "grass"), (55, 100, "cobblestone"), (100, 140, "shallow_water"), (140, 180, "dirt"),
               (180, 225, "black_surface"), (225, 270, "bushes"), (270, 320, "rock"), (320, 360, "gravel")]
    support = base.copy()
    surface_extra = np.zeros_like(base)
    for lo, hi, name in sectors:  # loop over 8 sectors, not cells
        m = band & (theta >= lo) & (theta < hi)
        mat[m] = ids[name]
    cob = mat == ids["cobblestone"]
    support += np.where(cob, 0.025 * np.abs(np.sin(X * np.pi / 0.15) * np.sin(Y * np.pi / 0.15)), 0.0)
    # pond: support sinks by up to 0.2 m, water surface flat at the rim
    pond = mat == ids["shallow_water"]
    cx, cy = a * np.cos(np.radians(120)), b * np.sin(np.radians(120))
    d = np.sqrt((X - cx) ** 2 + (Y - cy) ** 2)
    depth = np.clip(0.2 * (1 - (d / 4.5) ** 2), 0, 0.2)
    pond_area = pond | (d < 3.0)
    mat[pond_area] = ids["shallow_water"]
    support = np.where(pond_area, support - depth, support)
    level = float(np.median(base[pond_area])) - 0.02
    # small rocks on the path sector, big rocks and bush clusters elsewhere
    rocksec = mat == ids["rock"]
    for _ in range(160):  # loop over rocks, each on its own small window
        rx, ry, rr, rh = rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(0.1, 0.35), rng.uniform(0.04, 0.12)
        w = _window(g, rx, ry, rr)
        bump = _dome(X[w], Y[w], rx, ry, rr, rh)
        support[w] = np.where(rocksec[w], np.maximum(support[w], base[w] + bump), support[w])
    for _ in range(25):
        rx, ry = rng.uniform(-24, 24), rng.uniform(-24, 24)
        rr, rh = rng.uniform(0.4, 1.2), rng.uniform(0.3, 1.0)
        if abs(np.hypot(rx / a, ry / b) - 1.0) * min(a, b) < 3.0:
            continue
        w = _window(g, rx, ry, rr)
        bump = _dome(X[w], Y[w], rx, ry, rr, rh)
        support[w] = support[w] + bump
        mat[w][bump > 0] = ids["rock"]
    for _ in range(30):
        rx, ry, rr = rng.uniform(-24, 24), rng.uniform(-24, 24), rng.uniform(0.8, 2.0)
        w = _window(g, rx, ry, rr)
        m = ((X[w] - rx) ** 2 + (Y[w] - ry) ** 2 < rr**2) & (mat[w] == ids["grass"])
        mat[w][m] = ids["bushes"]
    # vegetation heights: smooth fields inside each material's range
    u = 0.5 + 0.5 * np.tanh(_smooth_noise(X, Y, rng, 1.0, 3.0))
    canopy = np.where(mat == ids["grass"], 0.1 + 0.4 * u, 0.0)
    canopy = np.where(mat == ids["bushes"], 0.3 + 0.2 * u, canopy)
    surface = support + canopy + surface_extra
    surface = np.where(pond_area, np.maximum(support, level), surface)
    grid = _finish(g, support, mat, canopy, surface)
    t = np.radians(np.arange(0, 360, 7.5))
    path = np.stack([a * np.cos(t), b * np.sin(t)], -1)
    return World(
        "outdoor_flexible", grid, path, "tracked_flippers", 0.5, [], 10.0,
        camera=dict(fov_deg=80.0, xyz=(0.25, 0.0, 0.45)),
        description="grass and bushes (lidar 0.1-0.5 m above support), shallow water and black rubber (no return / noise), rocks, cobblestones (doc 000 Table II)",
        ceiling_m=2.0,
    )


def terrain_patches(seed: int) -> World:
    """A 30 x 30 m field of asphalt, gravel, grass, dirt and sand patches and an asphalt slope (docs 001/003)."""
    rng, g, X, Y = _start(seed, 3, -15, 15, -15, 15)
    names = ["asphalt", "gravel", "grass", "dirt", "sand", "asphalt"]
    ids = [material_id(n) for n in names]
    # 3 x 2 patches of 9 x 12 m; patch k covers x in [-13.5 + 9 (k % 3), ...), y halves
    col = np.clip(np.floor((X + 13.5) / 9.0), 0, 2).astype(int)
    row = (Y >= 0).astype(int)
    k = col + 3 * row
    mat = np.asarray(ids, np.int16)[k]
    h = _smooth_noise(X, Y, rng, 0.05, 10.0)
    rough = {"asphalt": 0.002, "gravel": 0.015, "grass": 0.01, "dirt": 0.025, "sand": 0.01}
    for name, amp in rough.items():  # five materials
        m = mat == material_id(name)
        h = h + np.where(m, _smooth_noise(X, Y, rng, amp, 0.4 if name != "sand" else 1.2), 0.0)
    # the last patch is asphalt on a hill (grades up to ~11 deg) for the slope term of the power
    h = h + 0.8 * np.exp(-((X - 9.0) ** 2 + (Y - 7.5) ** 2) / (2 * 2.5**2))
    u = 0.5 + 0.5 * np.tanh(_smooth_noise(X, Y, rng, 1.0, 2.0))
    canopy = np.where(mat == material_id("grass"), 0.1 + 0.05 * u, 0.0)
    grid = _finish(g, h, mat, canopy)
    # a serpentine loop through every patch
    path = np.array([[-12, -7], [-6, -3], [0, -8], [6, -3], [12, -7], [12.5, -1], [12, 4], [9, 8], [6, 4],
                     [0, 9], [-6, 4], [-12, 8], [-12.5, 1]], float)
    return World(
        "terrain_patches", grid, path, "quadruped", 0.3, [], 20.0,
        camera=dict(xyz=(0.35, 0.0, 0.2), pitch_deg=22.3),
        description="asphalt, gravel, grass, dirt, sand patches and a slope (docs 001/003)",
        ceiling_m=2.0,
    )


def terrain_classes(seed: int) -> World:
    """The ``terrain_patches`` field with a compact loop that meets all five classes of doc 001 in
    under two minutes (the serpentine loop of ``terrain_patches`` reaches dirt only after ~4 min).

    An ellipse (semi-axes 6 x 2 m) around the line where the six patches meet, counter-clockwise
    from the asphalt patch: asphalt, gravel, grass, the hill's asphalt edge, sand, dirt (~25 m of
    travel at 0.2-0.3 m/s, about 100 s), then asphalt again.
    """
    import dataclasses

    base = terrain_patches(seed)
    a = np.radians(np.arange(190.0, 190.0 + 360.0, 15.0))
    path = np.stack([6.0 * np.cos(a), 2.0 * np.sin(a)], 1)
    return dataclasses.replace(base, name="terrain_classes", path=path,
                               description="terrain_patches with a compact loop through every class (doc 001)")


def terrain_classes_worn(seed: int) -> World:
    """A harder held-out variant of ``terrain_classes`` for doc 001's image model: a low evening sun
    from another side (cast shadows, dimmer, warmer light), drifting cloud shadows and worn,
    dusty patches on every material. The geometry, materials and path are ``terrain_classes``'."""
    import dataclasses

    return dataclasses.replace(terrain_classes(seed), name="terrain_classes_worn",
                               appearance=dict(light_dir=(-0.7, 0.45, 0.35), gain=0.75, shadows=True, worn=0.45,
                                               tint=(1.08, 0.97, 0.85)),
                               description="terrain_classes under a low sun, cloud shadows and worn textures (held out)")


_HOLD_SHAPES = ((1.0, 1.0), (2.0, 0.55), (0.6, 1.5))  # (y, z) stretch: round, wide edge, tall pinch


def _bump(rng: np.random.Generator, yy: np.ndarray, zz: np.ndarray, hy: float, hz: float, rad: float,
          shapes: bool) -> np.ndarray:
    """The protrusion over the wall's ``(y, z)`` grid of one hold-like bump at ``(hy, hz)``: a
    half-ellipsoid of radius ``rad`` standing out 0.6-1.0 ``rad``, round or (``shapes``) one of
    :data:`_HOLD_SHAPES`; draws the protrusion, then the shape, from ``rng``."""
    prot = rad * rng.uniform(0.6, 1.0)
    ay, az = _HOLD_SHAPES[int(rng.integers(0, len(_HOLD_SHAPES)))] if shapes else (1.0, 1.0)
    return prot * np.sqrt(np.clip(1 - (((yy - hy) / ay) ** 2 + ((zz - hz) / az) ** 2) / rad**2, 0, None))


def _wall_mesh(rng: np.random.Generator, x_wall: float, y0: float, y1: float, height: float, res: float = 0.02,
               n_holds: int = 60, shapes: bool = False, decals: int = 0,
               relief: int = 0) -> tuple[MeshPart, np.ndarray]:
    """A vertical wall facing -x at ``x_wall`` with holds as bumps; returns the mesh and hold table.
    ``shapes``: also wide edges and tall pinches beside the round holds (doc 004's "new holds").
    ``decals``: that many flat coloured marks (route tape, painted spots, chalk: ellipses of 4-15 cm
    in the holds' palette, no relief of their own, class 0) under the holds, so that a hold's colour does not
    tell it from the wall; ``relief``: that many bumps of the wall's own moulded texture
    (a textured wall: hold-sized, hold-shaped, in the wall's colour, class 0: no painter paints the
    wall), so that relief alone does not tell a hold either. All draw from ``rng`` only when used
    (other worlds unchanged), after the holds (the holds are the same with and without them).

    The wall is a heightfield over ``(y, z)``: a vertex at ``(y, z)`` lies at ``x = x_wall - d(y, z)``
    where ``d`` is the protrusion of the holds. Hold classes: low large holds = foot (1), high small
    holds = hand (2), mid-height medium holds = both (3).
    """
    ny, nz = int(round((y1 - y0) / res)) + 1, int(round(height / res)) + 1
    yy, zz = np.meshgrid(np.linspace(y0, y1, ny), np.linspace(0.0, height, nz), indexing="ij")
    d = np.zeros_like(yy)
    cls = np.zeros(yy.shape, np.uint8)
    hid = np.full(yy.shape, -1, np.int64)
    holds = []
    for _ in range(n_holds):  # loop over holds
        hz = rng.uniform(0.1, height - 0.1)
        hy = rng.uniform(y0 + 0.2, y1 - 0.2)
        if hz < 0.9:
            c, rad = 1, rng.uniform(0.06, 0.12)
        elif hz > 1.6:
            c, rad = 2, rng.uniform(0.03, 0.07)
        else:
            c, rad = 3, rng.uniform(0.05, 0.09)
        bump = _bump(rng, yy, zz, hy, hz, rad, shapes)
        top = (bump > 0.004) & (bump > d)
        cls = np.where(top, c, cls)
        hid = np.where(top, len(holds), hid)
        d = np.maximum(d, bump)
        holds.append((hy, hz, rad, c))
    for _ in range(relief):  # the wall's own texture: hold-like bumps, class 0, where they are on top
        hz, hy = rng.uniform(0.1, height - 0.1), rng.uniform(y0 + 0.2, y1 - 0.2)
        bump = _bump(rng, yy, zz, hy, hz, rng.uniform(0.03, 0.12), shapes)
        top = (bump > 0.004) & (bump > d)
        cls = np.where(top, 0, cls)
        hid = np.where(top, -1, hid)
        d = np.maximum(d, bump)
    verts = np.stack([x_wall - d, yy, zz], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(ny * nz).reshape(ny, nz)
    a, b, c_, e = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    # normals towards -x: (y, z) grid with y along axis 0 -> order (a, e, c) gives -x facing
    tri = np.concatenate([np.stack([a, e, c_], -1).reshape(-1, 3), np.stack([a, c_, b], -1).reshape(-1, 3)]).astype(np.uint32)
    cell_cls = np.maximum.reduce([cls[:-1, :-1], cls[1:, :-1], cls[1:, 1:], cls[:-1, 1:]]).reshape(-1)
    tri_cls = np.concatenate([cell_cls, cell_cls]).astype(np.uint8)
    mat = np.where(tri_cls > 0, material_id("hold"), material_id("wall")).astype(np.int16)
    # one colour per hold (route colours), from a fixed palette
    palette = np.array([[0.9, 0.5, 0.1], [0.9, 0.85, 0.1], [0.6, 0.2, 0.7], [0.1, 0.6, 0.8], [0.85, 0.2, 0.3], [0.2, 0.75, 0.3]])
    hold_color = palette[rng.integers(0, len(palette), n_holds)]
    cell_hid = np.maximum.reduce([hid[:-1, :-1], hid[1:, :-1], hid[1:, 1:], hid[:-1, 1:]]).reshape(-1)
    tri_hid = np.concatenate([cell_hid, cell_hid])
    color = np.where((tri_hid >= 0)[:, None], hold_color[np.clip(tri_hid, 0, None)], np.nan)
    if decals > 0:  # flat marks on the wall (not on holds): the holds' colours without their relief
        mark = np.full(yy.shape, -1, np.int64)
        for k in range(decals):
            dz, dy = rng.uniform(0.05, height - 0.05), rng.uniform(y0 + 0.1, y1 - 0.1)
            ry, rz = rng.uniform(0.04, 0.15, 2)
            mark[((yy - dy) / ry) ** 2 + ((zz - dz) / rz) ** 2 <= 1.0] = k
        mark_color = palette[rng.integers(0, len(palette), decals)]
        cell_mark = np.maximum.reduce([mark[:-1, :-1], mark[1:, :-1], mark[1:, 1:], mark[:-1, 1:]]).reshape(-1)
        tri_mark = np.concatenate([cell_mark, cell_mark])
        flat = (tri_mark >= 0) & (tri_hid < 0)
        color = np.where(flat[:, None], mark_color[np.clip(tri_mark, 0, None)], color)
    return MeshPart(verts, tri, mat, tri_cls, "climbing_wall", color), np.array(holds, float)


def climbing_wall(seed: int) -> World:
    """A climbing wall (6 x 3 m) with holds facing the robot, and a stair block (doc 004)."""
    rng, g, X, Y = _start(seed, 4, -7, 7, -5, 5)
    conc, wallm, wood = material_id("concrete"), material_id("wall"), material_id("wood")
    h = rng.normal(0.0, 0.002, X.shape)
    mat = np.full(X.shape, conc, np.int16)
    hold = np.zeros(X.shape, np.uint8)
    x_wall = 4.0
    # the 2.5D support sees the wall as a 3 m block just behind its face
    behind = _box(X, Y, x_wall + 0.05, x_wall + 0.6, -3.5, 3.5)
    h = np.where(behind, 3.0, h)
    mat[behind] = wallm
    # stair block along x at y in [0.5, 3.5]: 3 steps up towards -x from x = -1, platform, 3 down
    lane = (Y > 0.5) & (Y < 3.5)
    up = _stairs(-X, 1.0, 0.15, 0.3, 3)  # rises while x decreases from -1.0
    down = _stairs(X, -4.9, 0.15, 0.3, 3)  # rises while x increases from -4.9
    st = np.minimum(up, down)
    stair_area = lane & (X < -0.7) & (X > -5.2)
    h = np.where(stair_area, np.maximum(h, st), h)
    mat[stair_area & (st > 0)] = wood
    # footholds on the stairs: the front 0.1 m of each tread
    edge_up = (np.mod(-X - 1.0, 0.3) < 0.1) & (up > 0) & (up < 0.45)
    edge_dn = (np.mod(X + 4.9, 0.3) < 0.1) & (down > 0) & (down < 0.45)
    hold[stair_area & (edge_up | edge_dn)] = 1
    grid = _finish(g, h, mat, hold=hold)
    wall, holds = _wall_mesh(rng, x_wall, -3.0, 3.0, 3.0)
    path = np.array([[-3.0, -2.0], [2.6, -2.0], [2.6, 2.0], [0.5, 2.0], [-6.0, 2.0], [-6.0, -2.0]], float)
    world = World(
        "climbing_wall", grid, path, "quadruped", 0.3, [wall], 10.0,
        camera=dict(width=640, height=480, fov_deg=60.0, rate_hz=1.0, xyz=(0.3, 0.0, 0.6), pitch_deg=0.0,
                    tilt_range_deg=(-45.0, 45.0), tilt_period_s=8.0),
        description="vertical climbing wall with hand/foot holds and stairs, arm RGB-D camera at tilts -45..45 deg (doc 004)",
        ceiling_m=None,
    )
    world.grid.meta["holds"] = holds.tolist()
    return world


_BUILDERS = {
    "indoor_obstacles": indoor_obstacles,
    "outdoor_flexible": outdoor_flexible,
    "terrain_patches": terrain_patches,
    "terrain_classes": terrain_classes,
    "terrain_classes_worn": terrain_classes_worn,
    "climbing_wall": climbing_wall,
}
from .holds_worlds import HOLD_WORLDS  # noqa: E402  (doc 004 hold worlds; they use the helpers above)

_BUILDERS.update(HOLD_WORLDS)
WORLD_NAMES: list[str] = list(_BUILDERS)


def make_world(name: str, seed: int = 0) -> World:
    """Build a world by name (one of :data:`WORLD_NAMES`); deterministic in ``seed``."""
    if name not in _BUILDERS:
        raise ValueError(f"world: expected one of {WORLD_NAMES}, found {name!r}")
    return _BUILDERS[name](int(seed))
