"""Wheeled skid-steer robots (Jackal-like, Husky-like) for imported runs: their published
dimensions, `import bag --robot`, and `infer pose` on them (issue 20 point 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from terrainstudio.robots import list_robots, load_robot
from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag
from terrainstudio.testing.synthetic_bag import write_synthetic_bag

# published: spec sheets (overall size, mass) and the URDFs (wheelbase, track, wheel radius, axle height)
SPEC = {
    "jackal": dict(mass=17.0, wheelbase=0.262, track=0.37559, radius=0.098, axle=0.0345, width=0.04, height=0.25),
    "husky": dict(mass=50.0, wheelbase=0.512, track=0.5708, radius=0.1651, axle=0.03282, width=0.1143, height=0.39),
}


@pytest.mark.parametrize("name", sorted(SPEC))
def test_wheeled_models_have_the_published_dimensions(name):
    s = SPEC[name]
    assert name in list_robots()
    r = load_robot(name)
    assert r.joint_names == [] and math.isclose(r.total_mass, s["mass"], rel_tol=1e-9)
    wheels = [p for p in r.parts if p.startswith("wheel_")]
    assert len(wheels) == 8 and set(r.contact_parts) == set(wheels)
    ground = s["axle"] - s["radius"]
    assert math.isclose(r.points[:, 2].min(), ground, abs_tol=1e-9)  # the wheels' bottoms touch the ground
    for part in ("wheel_front_left", "wheel_rear_right"):
        P = r.points[r.parts[part]]
        c = np.array([s["wheelbase"] / 2 * (1 if "front" in part else -1), s["axle"]])
        d = np.linalg.norm(P[:, [0, 2]] - c, axis=1)  # on the tyre, or on a chord of its 10 deg polygon
        assert np.all(d <= s["radius"] + 1e-9) and np.all(d >= s["radius"] * np.cos(np.radians(5)) - 1e-9)
        assert math.isclose(np.abs(P[:, 1]).mean(), s["track"] / 2, abs_tol=1e-9)
        assert math.isclose(np.ptp(P[:, 1]), s["width"], abs_tol=1e-9)
    # the body sits above the wheels' bottoms; overall height as published (Husky) or within 3 mm
    assert abs((r.points[:, 2].max() - ground) - s["height"]) < 3e-3
    body = r.points[np.concatenate([r.parts["body_bottom"], r.parts["body_top"]])]
    assert body[:, 2].min() > ground + 0.05  # ground clearance


@pytest.mark.parametrize("name", sorted(SPEC))
def test_import_bag_robot_and_infer_pose(name, tmp_path):
    """A run on level ground imported as a wheeled robot: `infer pose` puts base_link at the
    axle height minus the wheel radius above the ground (wheels on the ground), level. The bag's
    flipper joint states are not this robot's joints: kept, with a warning, and not used."""
    from terrainstudio.workspace import Workspace

    write_synthetic_bag(tmp_path / "w.bag", "ros1", duration_s=2.0, cloud_points=3000, image_hz=1.0, slope=0.0)
    out = import_bag(tmp_path / "w.bag", tmp_path / "data", BagImportConfig(name="w", robot=name))
    assert [p for p in validate_session(out) if p.severity == "error"] == []
    r = SessionReader(out)
    assert r.robot_name == name and r.manifest["source"]["robot"] == {"name": name, "choice": "--robot"}
    assert any("are not joints of robot" in w for w in r.manifest["source"]["warnings"])
    ws = Workspace(tmp_path / "data")
    job = ws.submit_inference("w", "pose", frames="keyframes", params={"map": "ground_truth"})
    ws.jobs.follow(job, bar=False)
    assert job.status == "done", job.error
    from terrainstudio.infer.jobs import cached_poses

    sol = cached_poses(ws.reader("w"))["ground_truth"]
    ws.close()
    s = SPEC[name]
    clearance = s["radius"] - s["axle"]  # base_link above the ground, wheels touching it
    assert np.nanmax(np.abs(np.asarray(sol["z_world"]) - clearance)) < 0.02  # a noise-free plane: the map is exact, the solver within its tolerance
    assert np.nanmax(np.abs(np.degrees(sol["roll"]))) < 1.0 and np.nanmax(np.abs(np.degrees(sol["pitch"]))) < 1.0


def test_robot_default_and_unknown(tmp_path):
    write_synthetic_bag(tmp_path / "d.bag", "ros1", duration_s=1.0, cloud_points=100, image_hz=1.0)
    r = SessionReader(import_bag(tmp_path / "d.bag", tmp_path / "s"))
    assert r.robot_name == "tracked_flippers" and r.manifest["source"]["robot"]["choice"].startswith("default")
    with pytest.raises(ImporterError, match=r"robot: expected a shipped robot \[.*'husky'.*'jackal'.*\], found 'rover'"):
        import_bag(tmp_path / "d.bag", tmp_path / "s", BagImportConfig(robot="rover"))


def test_husky_bag_picks_the_husky(realdata, tmp_path):
    bag = realdata / "ros1_bag_husky" / "test1.bag"
    if not bag.is_file():
        pytest.skip("husky bag absent")
    r = SessionReader(import_bag(bag, tmp_path, BagImportConfig(frame_rate_hz=0.5, imu_mount_rpy=[np.pi / 2, 0.0, -np.pi / 2])))
    assert r.robot_name == "husky" and r.manifest["source"]["robot"]["choice"] == "from the topic names ('husky' in a topic)"
    # no point clouds in this bag: `infer pose` refuses, saying why
    from terrainstudio.workspace import Workspace, WorkspaceError

    ws = Workspace(tmp_path)
    with pytest.raises(WorkspaceError, match="method 'pose' expected keyframe heightmaps, found none"):
        ws.submit_inference(r.path.name, "pose")
    ws.close()
