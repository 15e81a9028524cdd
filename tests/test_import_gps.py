"""GPS (sensor_msgs/NavSatFix): the UTM projection against reference coordinates, the GPS signal and
georeference of an imported run, GPS as the position source, and an aerial scan placed under a run
(issue 20 point 2)."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag
from terrainstudio.sessions.importers.georef import latlon_to_utm, map_from_utm, utm_from_map, utm_to_latlon, utm_zone
from terrainstudio.testing.synthetic_bag import write_synthetic_bag

# (lat, lon, zone, north, easting, northing): PROJ 9 (pyproj 3.7.2, EPSG:4326 -> EPSG:326zz / 327zz)
REFERENCE = [
    (48.85837, 2.294481, 31, True, 448250.5768, 5411951.5880),
    (40.689247, -74.044502, 18, True, 580735.6450, 4504700.3807),
    (-33.856784, 151.215297, 56, False, 334900.2613, 6252290.5224),
    (35.658581, 139.745433, 54, True, 386440.5631, 3946806.0096),
    (-22.951916, -43.210487, 23, False, 683477.8207, 7460685.5202),
    (64.1466, -21.9426, 27, True, 454138.3765, 7113689.8690),
    (0.0, 3.0, 31, True, 500000.0000, 0.0000),
    (44.0, -123.0, 10, True, 500000.0000, 4871872.8408),
    (50.077, 14.4378, 33, True, 459773.2713, 5547343.3290),
]


@pytest.mark.parametrize("lat, lon, zone, north, E, N", REFERENCE)
def test_utm_matches_reference_coordinates(lat, lon, zone, north, E, N):
    e, n, z, h = latlon_to_utm(lat, lon)
    assert (z, h) == (zone, north) and utm_zone(lon) == zone
    assert abs(e - E) < 1e-4 and abs(n - N) < 1e-4  # the reference's 0.1 mm rounding
    la, lo = utm_to_latlon(e, n, z, h)
    assert abs(la - lat) < 1e-10 and abs(lo - lon) < 1e-10


def test_utm_against_pyproj_when_installed():
    pyproj = pytest.importorskip("pyproj")
    rng = np.random.default_rng(0)
    lat, lon = rng.uniform(-80, 84, 300), rng.uniform(-180, 180, 300)
    for a, b in zip(lat, lon):
        e, n, z, h = latlon_to_utm(a, b)
        E, N = pyproj.Transformer.from_crs(4326, (32600 if h else 32700) + z, always_xy=True).transform(b, a)
        assert abs(e - E) < 1e-6 and abs(n - N) < 1e-6


@pytest.fixture(scope="module")
def gps_run(tmp_path_factory):
    """A 12 s run with 5 Hz fixes, its odom frame turned 40.1 deg (0.7 rad) from east-north-up."""
    d = tmp_path_factory.mktemp("gps")
    truth = write_synthetic_bag(d / "g.bag", "ros1", duration_s=12.0, cloud_hz=2.0, cloud_points=1500, image_hz=0.5, slope=0.0, gps_hz=5.0, gps_map_yaw=0.7)
    out = import_bag(d / "g.bag", d / "s", BagImportConfig(name="g"))
    return d, truth, out


def test_gps_signal_and_georeference(gps_run):
    _, truth, out = gps_run
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    g = r.manifest["source"]["georeference"]
    assert g["zone"] == 33 and g["north"] and g["epsg"] == 32633 and g["crs"] == "WGS84 / UTM zone 33N"
    e0, n0, _, _ = latlon_to_utm(50.0770, 14.4378)
    np.testing.assert_allclose(g["origin_utm"][:2], [e0, n0], atol=1e-6)
    T = np.asarray(g["T_utm_map"])
    assert np.degrees(np.arctan2(T[1, 0], T[0, 0])) == pytest.approx(np.degrees(0.7), abs=0.01) and g["fit_rms_m"] < 1e-3
    # the signal: nearest fix per frame (5 Hz fixes, 20 Hz frames: within 0.1 s; the last frames
    # come after the last fix, within gps_tolerance_s)
    assert r.manifest["channels"]["gps"] == ["lat", "lon", "alt", "status", "std_h", "dt"]
    ok = np.isfinite(r.gps[:, 0])
    inside = r.timestamps <= truth.gps_t[-1]
    assert ok.all() and np.abs(r.gps[inside, 5]).max() <= 0.1 + 1e-9 and np.abs(r.gps[:, 5]).max() <= 1.0
    np.testing.assert_allclose(r.gps[ok, 4], 0.02)  # sqrt of the east variance
    # the fixes, through the georeference, land on the path
    k = np.flatnonzero(ok)
    E, N, _, _ = latlon_to_utm(r.gps[k, 0], r.gps[k, 1])
    p_map = map_from_utm(g, E, N, r.gps[k, 2])
    near = np.searchsorted(r.timestamps, r.timestamps[k] + np.round(r.gps[k, 5] * 1e9).astype(np.int64))
    np.testing.assert_allclose(p_map[:, :2], truth.poses[near, :2], atol=1e-3)
    np.testing.assert_allclose(utm_from_map(g, p_map)[:, :2], np.column_stack([E, N]), atol=1e-6)


def test_gps_as_the_position_source(tmp_path):
    truth = write_synthetic_bag(tmp_path / "h.bag", "ros1", duration_s=8.0, cloud_hz=1.0, cloud_points=200, image_hz=0.5, slope=0.0, gps_hz=5.0)
    r = SessionReader(import_bag(tmp_path / "h.bag", tmp_path / "s", BagImportConfig(pose_source="gps", name="gps")))
    src = r.manifest["source"]
    assert src["pose_source"]["used"] == "gps" and src["georeference"]["T_utm_map"] == np.eye(4).tolist()
    assert src["alignment"]["gps_heading_vs_course_deg"] == pytest.approx(0.0, abs=0.5)
    k = np.searchsorted(truth.t_ns, r.timestamps)
    # positions: the fixes, linearly between them (chord of a 10 m radius arc at 1 m/s over 0.2 s: 0.5 mm)
    np.testing.assert_allclose(r.poses[:, :2], truth.poses[k, :2], atol=1e-3)
    np.testing.assert_allclose(r.poses[:, 2], truth.poses[k, 2] - truth.poses[0, 2], atol=1e-6)  # z: altitude above the first fix
    # heading: the IMU's (nearest sample, 50 Hz)
    assert np.abs(np.angle(np.exp(1j * (r.poses[:, 5] - truth.poses[k, 5])))).max() < 2e-3
    with pytest.raises(ImporterError, match="--pose-source gps: expected sensor_msgs/msg/NavSatFix fixes"):
        write_synthetic_bag(tmp_path / "n.bag", "ros1", duration_s=1.0, cloud_points=50)
        import_bag(tmp_path / "n.bag", tmp_path / "s", BagImportConfig(pose_source="gps", name="n"))


def test_gps_heading_aligned_to_the_course(tmp_path):
    """An IMU whose yaw is not east-referenced (here: the odom frame, 0.5 rad from east): the
    heading is turned onto the GPS course (a warning), or kept with gps_heading imu."""
    truth = write_synthetic_bag(tmp_path / "a.bag", "ros1", duration_s=8.0, cloud_hz=1.0, cloud_points=100, image_hz=0.5, slope=0.0, gps_hz=5.0, gps_map_yaw=0.5)
    r = SessionReader(import_bag(tmp_path / "a.bag", tmp_path / "s", BagImportConfig(pose_source="gps", name="a")))
    k = np.searchsorted(truth.t_ns, r.timestamps)
    assert any("differs from the GPS course by -29 deg" in w and "turned by +29 deg" in w for w in r.manifest["source"]["warnings"])
    assert np.abs(np.angle(np.exp(1j * (r.poses[:, 5] - truth.poses[k, 5] - 0.5)))).max() < 5e-3
    raw = SessionReader(import_bag(tmp_path / "a.bag", tmp_path / "s", BagImportConfig(pose_source="gps", gps_heading="imu", name="raw")))
    assert np.abs(np.angle(np.exp(1j * (raw.poses[:, 5] - truth.poses[k, 5])))).max() < 2e-3


def test_aerial_scan_placed_under_the_run(gps_run, tmp_path):
    """An aerial LAS in UTM (a 0.5 m box on flat ground at map (6, 1.5), on the path) imported with
    the run's georeference lands at that map position."""
    import laspy
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    d, truth, out = gps_run
    g = SessionReader(out).manifest["source"]["georeference"]
    rng = np.random.default_rng(1)
    xy = rng.uniform(-10, 20, (20000, 2))
    box = (np.abs(xy[:, 0] - 6.0) < 0.5) & (np.abs(xy[:, 1] - 1.5) < 0.5)
    z = np.where(box, 0.5, 0.0)
    utm = utm_from_map(g, np.column_stack([xy, z]))
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales, hdr.offsets = np.array([0.001, 0.001, 0.001]), utm.min(0)
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = utm[:, 0], utm[:, 1], utm[:, 2]
    las.classification = np.full(len(utm), 2, np.uint8)
    las.write(str(tmp_path / "aerial.las"))
    res = CliRunner().invoke(app, ["import", "clouds", str(tmp_path / "aerial.las"), "--out", str(tmp_path / "s"), "--georef-from", str(out),
                                   "--resolution", "0.2", "--size", "200", "--ceiling", "0", "--no-progress"])
    assert res.exit_code == 0, res.output
    r = SessionReader(tmp_path / "s" / "aerial")
    assert r.manifest["source"]["georeference"] == g
    pts = r.lidar_scan(0)[:, :3] + r.poses[0, :3]
    np.testing.assert_allclose(pts[:, :2], xy, atol=2e-3)  # millimetre LAS quantisation
    hm = r.ground_truth_heightmap(0)
    X, Y = hm.cell_centers()
    high = np.nan_to_num(hm.elevation, nan=-np.inf) > np.nanmin(hm.elevation) + 0.25
    xt, yt = X[high].mean() + r.poses[0, 0], Y[high].mean() + r.poses[0, 1]
    assert abs(xt - 6.0) < 0.1 and abs(yt - 1.5) < 0.1, (xt, yt)  # the box's cells centred on it
    res = CliRunner().invoke(app, ["import", "clouds", str(tmp_path / "aerial.las"), "--out", str(tmp_path / "s"), "--georef-from", str(tmp_path), "--no-progress"])
    assert res.exit_code == 2 and "expected a session folder with a manifest.json" in res.output


def test_husky_fix_is_a_signal(realdata, tmp_path):
    bag = realdata / "ros1_bag_husky" / "test1.bag"
    if not bag.is_file():
        pytest.skip("husky bag absent")
    r = SessionReader(import_bag(bag, tmp_path, BagImportConfig(frame_rate_hz=2.0, imu_mount_rpy=[np.pi / 2, 0.0, -np.pi / 2])))
    g = r.manifest["source"]["georeference"]
    assert g is not None and r.gps is not None and np.isfinite(r.gps[:, 0]).mean() > 0.9
    assert g["fit_rms_m"] is not None
