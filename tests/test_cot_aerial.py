"""The simulator's aerial coloured scan: it lies on the world's surface with the world's materials,
colours as the robot's camera renders them, LAS / LAZ round trip, and `simulate --aerial`."""

import numpy as np
from typer.testing import CliRunner

from terrainstudio.sessions.simulate.aerial import aerial_scan, aerial_scan_path, read_aerial_scan, write_aerial_scan
from terrainstudio.sessions.simulate.materials import MATERIALS
from terrainstudio.sessions.simulate.worlds import make_world


def test_scan_on_the_surface_with_material_colours(tmp_path):
    w = make_world("terrain_patches", 0)
    xyz, rgb, mat = aerial_scan(w, spacing=0.25, seed=1)
    assert len(xyz) == 120 * 120
    surf = w.grid.sample(xyz[:, :2], "surface", "bilinear")
    assert np.abs(xyz[:, 2] - surf).max() < 0.06  # 1 cm noise + the surface mesh between cell centres
    world_mat = w.grid.sample(xyz[:, :2], "material", "nearest").astype(np.uint8)
    assert (mat == world_mat).mean() > 0.99  # (triangles carry their cell's material: borders may differ by a cell)
    for m in np.unique(mat):
        base = np.array(MATERIALS[m].color, float)
        mean = rgb[mat == m].mean(0)
        # albedo x Lambert shading (0.35 + 0.65 |n.l|, ~0.9 on flat ground): the material's hue
        assert np.allclose(mean / mean.sum(), base / base.sum(), atol=0.04), (MATERIALS[m].name, mean, base)
    again = aerial_scan(w, spacing=0.25, seed=1)
    np.testing.assert_array_equal(again[0], xyz)  # deterministic
    p = write_aerial_scan(tmp_path / "a.laz", xyz, rgb, mat)
    x2, c2, m2 = read_aerial_scan(p)
    assert np.abs(x2 - xyz).max() <= 0.0005 + 1e-9 and (np.round(c2 * 255) == rgb).all() and (m2 == mat).all()
    from terrainstudio.sessions.importers.clouds import read_cloud

    assert read_cloud(p).shape == (len(xyz), 4)  # the clouds importer reads it too


def test_simulate_cli_writes_the_aerial_scan(tmp_path):
    from terrainstudio.cli import app

    r = CliRunner().invoke(app, ["simulate", "--world", "terrain_patches", "--seed", "3", "--duration", "1", "--no-camera",
                                 "--no-features", "--keyframe-interval", "1", "--lidar-beams", "31", "--aerial", "0.5", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    p = aerial_scan_path(tmp_path / "terrain_patches_s3")
    assert p.is_file() and f"wrote {p}" in r.output
    xyz, rgb, _ = read_aerial_scan(p)
    assert len(xyz) == 60 * 60 and rgb.shape == (3600, 3)
