"""Robot mass-point models: YAML loading, Table 2.1 modes, kinematics against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from terrainstudio.robots import RobotDescriptionError, RobotModel, list_robots, load_robot

FLIPPERS = ["flipper_front_left", "flipper_front_right", "flipper_rear_left", "flipper_rear_right"]
TABLE_2_1 = {  # doc 002 Table 2.1: mode number -> (front deg, hind deg)
    1: (0, 0),
    2: (-165, 115),
    3: (-45, 10),
    4: (-10, 45),
    5: (40, -40),
}


def _rot(axis, a):
    x, y, z = np.asarray(axis, float) / np.linalg.norm(axis)
    c, s = math.cos(a), math.sin(a)
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def test_shipped_robots_listed_and_load():
    names = list_robots()
    for n in ("tracked_flippers", "quadruped", "hexapod", "kkt_reference"):
        assert n in names
        r = load_robot(n)
        assert isinstance(r, RobotModel)
        assert r.points.dtype == np.float64 and r.points.shape == (r.n_points, 3)
        assert r.masses.shape == (r.n_points,) and np.all(r.masses > 0)
        assert math.isclose(r.masses.sum(), r.total_mass, rel_tol=1e-12)
        # parts partition the points
        allidx = np.sort(np.concatenate(list(r.parts.values())))
        np.testing.assert_array_equal(allidx, np.arange(r.n_points))
        assert set(r.contact_parts) <= set(r.parts)
        ci = r.contact_point_indices()
        assert ci.ndim == 1 and 0 < ci.size <= r.n_points
        ext = r.points.max(0) - r.points.min(0)
        assert np.allclose([r.length, r.width, r.height], ext)


def test_tracked_flippers_structure_and_size():
    r = load_robot("tracked_flippers")
    assert r.joint_names == FLIPPERS
    for p in ("body_bottom", "body_top", "track_left", "track_right", *FLIPPERS):
        assert p in r.parts
    assert set(r.contact_parts) == {"track_left", "track_right", *FLIPPERS}
    assert math.isclose(r.total_mass, 25.0)
    dims = r.meta["dimensions"]
    assert dims["body_length"] == 0.7 and dims["body_width"] == 0.5 and dims["flipper_length"] == 0.3
    # main tracks: 0.7 m long over the wheels, outer edges 0.5 m apart
    tr = r.points[np.concatenate([r.parts["track_left"], r.parts["track_right"]])]
    assert math.isclose(tr[:, 0].max() - tr[:, 0].min(), 0.7, abs_tol=1e-9)
    assert math.isclose(tr[:, 1].max() - tr[:, 1].min(), 0.49, abs_tol=1e-9)
    # flippers: 0.3 m from pivot to tip (+ the tip radius) and outboard of the tracks
    for f in FLIPPERS:
        j = r.joints[r.joint_names.index(f)]
        d = np.linalg.norm((r.points[r.parts[f]] - j.pivot)[:, [0, 2]], axis=1)
        assert 0.3 <= d.max() <= 0.3 + 0.05 + 1e-9
        assert np.all(np.abs(r.points[r.parts[f], 1]) > 0.245)
    assert math.isclose(r.width, 0.6, abs_tol=1e-9)


@pytest.mark.parametrize("number", sorted(TABLE_2_1))
def test_table_2_1_modes_by_name_and_number(number):
    r = load_robot("tracked_flippers")
    name = r.mode_numbers[number]
    front, hind = TABLE_2_1[number]
    expect = np.radians([front, front, hind, hind])
    np.testing.assert_allclose(r.mode_angles(name), expect)
    np.testing.assert_allclose(r.mode_angles(number), expect)
    np.testing.assert_allclose(r.mode_angles(str(number)), expect)
    # load_robot(mode=...) puts `points` in that mode
    r2 = load_robot("tracked_flippers", mode=name)
    np.testing.assert_allclose(r2.points, r.points_at(expect))
    assert r2.default_mode == name


def test_flipper_signs_follow_table_2_1():
    """Front obstacle mode: front flippers -45 deg point up; back obstacle: hind +45 deg up."""
    r = load_robot("tracked_flippers")
    z0 = r.points_at("unstable_terrain")[:, 2]
    z3 = r.points_at("front_obstacle")[:, 2]
    z4 = r.points_at("back_obstacle")[:, 2]
    fl, rl = r.parts["flipper_front_left"], r.parts["flipper_rear_left"]
    assert z3[fl].mean() > z0[fl].mean() + 0.08  # front flippers raised (tip side up)
    assert z4[rl].mean() > z0[rl].mean() + 0.08  # hind flippers raised
    x3 = r.points_at("front_obstacle")[fl, 0]
    assert x3.max() > 0.45  # still pointing forward
    z5 = r.points_at("edge_traversing")[:, 2]
    assert z5.min() < -0.2  # mode 5: flippers down, body lifted off the tracks


def test_flippers_independent_and_rigid():
    r = load_robot("tracked_flippers")
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-math.pi, math.pi, 4)
        P = r.points_at(a)
        for k, f in enumerate(FLIPPERS):
            idx = r.parts[f]
            j = r.joints[k]
            R = _rot(j.axis, a[k])
            np.testing.assert_allclose(P[idx], (r.points_zero[idx] - j.pivot) @ R.T + j.pivot, atol=1e-12)
        # points not on a flipper never move
        fixed = np.setdiff1d(np.arange(r.n_points), np.concatenate([r.parts[f] for f in FLIPPERS]))
        np.testing.assert_array_equal(P[fixed], r.points_zero[fixed])
    # moving one flipper moves only its own points
    a = np.zeros(4)
    a[2] = 0.7
    moved = np.flatnonzero(np.any(r.points_at(a) != r.points_zero, axis=1))
    assert set(moved) <= set(r.parts["flipper_rear_left"]) and moved.size > 0


def test_points_at_batch_dict_and_mode_agree():
    r = load_robot("tracked_flippers")
    A = np.random.default_rng(1).uniform(-2, 2, (7, 4))
    PB = r.points_at(A)
    assert PB.shape == (7, r.n_points, 3)
    for b in range(7):
        np.testing.assert_allclose(PB[b], r.points_at(A[b]), atol=1e-12)
    d = dict(zip(r.joint_names, A[0]))
    np.testing.assert_allclose(r.points_at(d), PB[0], atol=1e-12)
    np.testing.assert_allclose(r.points_at(None), r.points)


def test_quadruped_leg_kinematics_brute_force():
    r = load_robot("quadruped")
    assert r.foot_names == ["LF", "RF", "LH", "RH"]
    assert r.foot_positions_nominal.shape == (4, 3)
    np.testing.assert_allclose(r.foot_positions_nominal, r.points[r.foot_point_indices])
    rng = np.random.default_rng(2)
    a = rng.uniform(-1, 1, r.n_joints)
    P = r.points_at(a)
    for f, leg in enumerate(r.foot_names):
        haa, hfe, kfe = (a[r.joint_names.index(f"{leg}_{j}")] for j in ("HAA", "HFE", "KFE"))
        hip = r.joints[r.joint_names.index(f"{leg}_HAA")].pivot
        side = np.sign(hip[1])
        foot = hip + _rot([1, 0, 0], haa) @ (
            np.array([0, side * 0.08, 0]) + _rot([0, 1, 0], hfe) @ (np.array([0, 0, -0.25]) + _rot([0, 1, 0], kfe) @ np.array([0, 0, -0.3]))
        )
        np.testing.assert_allclose(P[r.foot_point_indices[f]], foot, atol=1e-12)
    # feet from recorded kinematics
    feet = r.foot_positions_nominal + 0.01
    Q = r.points_with_feet(feet)
    np.testing.assert_allclose(Q[r.foot_point_indices], feet)
    assert r.points_with_feet(np.stack([feet, feet])).shape == (2, r.n_points, 3)
    assert r.contact_parts == [f"foot_{n}" for n in r.foot_names]


def test_hexapod_six_legs_three_joints():
    r = load_robot("hexapod")
    assert len(r.foot_names) == 6 and r.n_joints == 18
    # standing feet are below the body and spread around it
    f = r.foot_positions_nominal
    assert np.all(f[:, 2] < r.points[r.parts["body_bottom"], 2].min())
    assert np.all(np.hypot(f[:, 0], f[:, 1]) > 0.15)


def test_kkt_reference_63_points():
    r = load_robot("kkt_reference")
    assert r.n_points == 63
    P = r.points
    assert len(np.unique(P[:, 0].round(6))) == 9 and len(np.unique(P[:, 1].round(6))) == 7
    np.testing.assert_allclose([P[:, 0].min(), P[:, 0].max(), P[:, 1].min(), P[:, 1].max()], [-0.4, 0.4, -0.3, 0.3])
    body_z = P[r.parts["body"], 2]
    track_z = P[np.concatenate([r.parts["track_left"], r.parts["track_right"]]), 2]
    assert np.allclose(body_z - track_z[0], 0.1) and np.allclose(track_z, track_z[0])
    assert np.allclose(np.abs(P[r.parts["track_left"], 1]), 0.3)
    # grid spacing 0.1: every point has a neighbour at 0.1 m in x
    assert np.allclose(np.diff(np.unique(P[:, 0].round(6))), 0.1)


@pytest.mark.parametrize("spacing", [0.05, 0.08, 0.1])
def test_spacing_configurable(spacing):
    r = load_robot("tracked_flippers", spacing=spacing)
    assert r.spacing == spacing
    assert math.isclose(r.total_mass, 25.0)
    # neighbouring points along a track are at most `spacing` apart
    tr = r.points[r.parts["track_left"]]
    row = tr[np.isclose(tr[:, 1], tr[:, 1].max())]
    gaps = np.linalg.norm(np.diff(row, axis=0), axis=1)
    assert gaps.max() <= spacing + 1e-9
    assert load_robot("tracked_flippers", spacing=0.05).n_points > load_robot("tracked_flippers", spacing=0.1).n_points


def test_bad_input_messages(tmp_path):
    with pytest.raises(ValueError, match="name_or_path.*expected.*found 'no_such_robot'"):
        load_robot("no_such_robot")
    with pytest.raises(ValueError, match="spacing: expected"):
        load_robot("tracked_flippers", spacing=0.0)
    r = load_robot("tracked_flippers")
    with pytest.raises(ValueError, match=r"mode: expected one of .*found 'flying'"):
        r.points_at("flying")
    with pytest.raises(ValueError, match=r"mode: expected one of the numbers .*found 9"):
        r.points_at(9)
    with pytest.raises(ValueError, match=r"joint_angles: expected shape \(4,\) or \(B, 4\).*found \(3,\)"):
        r.points_at(np.zeros(3))
    with pytest.raises(ValueError, match="joint_angles: expected finite"):
        r.points_at(np.array([0, np.nan, 0, 0]))
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema_version: 1\nname: x\nparts:\n  - {name: a, shape: rect, x: [0, 1], y: [0, 1], z: 0}\n")
    with pytest.raises(RobotDescriptionError, match=r"bad.yaml: parts\[0\]\.mass: expected a value"):
        load_robot(str(bad))
    bad.write_text("schema_version: 1\nname: x\nparts: []\n")
    with pytest.raises(RobotDescriptionError, match="parts: expected at least one part"):
        load_robot(str(bad))
    with pytest.raises(ValueError, match="points: expected a non-empty"):
        RobotModel("e", np.zeros((0, 3)), np.zeros(0), {}, [], {}, [], 0, 0, 0, 0)


def test_load_from_path_roundtrip(tmp_path):
    from terrainstudio.robots import robot_description_path

    src = robot_description_path("kkt_reference")
    dst = tmp_path / "copy.yaml"
    dst.write_text(src.read_text())
    a, b = load_robot("kkt_reference"), load_robot(str(dst))
    np.testing.assert_array_equal(a.points, b.points)
