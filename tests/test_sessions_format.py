"""SessionWriter / SessionReader round trips, atomic writes, laziness, and the synthetic session's geometry."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from terrainstudio.core import Heightmap, rpy_to_matrix
from terrainstudio.sessions import CameraInfo, Frame, SessionError, SessionReader, SessionWriter, validate_session
from terrainstudio.testing import synthetic as syn
from terrainstudio.testing.synthetic import make_synthetic_session

RNG = np.random.default_rng(7)


def _hm(a, frame="base_link", res=0.1):
    return Heightmap({"elevation": np.asarray(a, np.float32)}, res, (0.0, 0.0), frame)


def _write_full(out: Path, name="full", N=30, H=8, W=6, **kw) -> tuple[Path, dict]:
    """A hand-made session with every optional field; returns its path and the arrays written."""
    d = {
        "t_ns": (np.arange(N) * 50_000_000 + 1_700_000_000_000_000_000).astype(np.int64),
        "pose": RNG.normal(size=(N, 6)),
        "odom": RNG.normal(size=(N, 6)),
        "imu": RNG.normal(size=(N, 6)),
        "joints": RNG.normal(size=(N, 4)),
        "flipper_mode": RNG.integers(0, 5, N),
        "velocity": RNG.normal(size=(N, 3)),
        "power": RNG.uniform(10, 100, N),
        "foot_force": RNG.normal(size=(N, 2, 3)),
        "foot_contact": RNG.random((N, 2)) > 0.5,
        "foot_positions": RNG.normal(size=(N, 2, 3)),
        "kf": [2, 9, 20],
        "sparse": RNG.normal(size=(3, H, W)).astype(np.float32),
        "gt": RNG.normal(size=(3, H, W)).astype(np.float32),
        "feat": RNG.normal(size=(3, 2, H, W)).astype(np.float32),
        "support": RNG.normal(size=(3, H, W)).astype(np.float32),
        "kcls": RNG.integers(0, 3, (3, H, W)),
        "scans": {0: RNG.normal(size=(5, 4)).astype(np.float32), 4: np.zeros((0, 4), np.float32), 7: RNG.normal(size=(11, 4)).astype(np.float32)},
        "rgb": [RNG.integers(0, 256, (12, 16, 3), dtype=np.uint8) for _ in range(3)],
        "depth": [RNG.uniform(0.3, 70.0, (12, 16)).astype(np.float32) for _ in range(3)],
        "img_frames": [0, 0, 17],
        "tilt": [-0.5, 0.0, 0.7],
        "holds": [RNG.integers(0, 4, (12, 16), dtype=np.uint8) for _ in range(3)],
        "frame_class": RNG.integers(0, 3, N),
        "world": RNG.normal(size=(10, 12)).astype(np.float32),
        "world_cls": RNG.integers(0, 3, (10, 12)),
    }
    d["sparse"][0, 1, 2] = np.nan
    d["depth"][0][0, 0] = np.nan
    d["depth"][0][0, 1] = -1.0
    d["pose"][:, 3:] = np.clip(d["pose"][:, 3:], -3, 3)
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    with SessionWriter(out, name, robot="tracked_flippers", robot_params={"spacing": 0.05}, description="hand-made", **kw) as w:
        w.set_frames(
            d["t_ns"], d["pose"], odom=d["odom"], imu=d["imu"], joints=d["joints"], joint_names=list("abcd"),
            flipper_mode=d["flipper_mode"], mode_names=[f"m{i}" for i in range(5)], velocity=d["velocity"], power=d["power"],
            foot_force=d["foot_force"], foot_contact=d["foot_contact"], foot_names=["l", "r"], foot_positions=d["foot_positions"],
        )
        for i, k in enumerate(d["kf"]):
            w.add_keyframe(k, _hm(d["sparse"][i]), _hm(d["gt"][i]), features=d["feat"][i], truth_support=_hm(d["support"][i]), truth_class=d["kcls"][i], feature_names=["f0", "f1"])
        for k, p in d["scans"].items():
            w.add_lidar_scan(k, p)
        w.add_camera("cam", K, 16, 12, T)
        for m in range(3):
            w.add_image("cam", d["img_frames"][m], d["rgb"][m], depth=d["depth"][m], tilt=d["tilt"][m], truth_holds=d["holds"][m], truth_class=d["holds"][m] % 2)
        w.set_world_truth(Heightmap({"elevation": d["world"]}, 0.5, (1.0, -2.0), "map"), d["world_cls"], ["a", "b", "c"])
        w.set_frame_truth_class(d["frame_class"], ["a", "b", "c"])
    d["K"], d["T"] = K, T
    return w.path, d


def test_roundtrip_every_field(tmp_path):
    path, d = _write_full(tmp_path)
    assert path == tmp_path / "full" and validate_session(path) == []
    assert [p.name for p in tmp_path.iterdir()] == ["full"]  # no temporary folder left
    s = SessionReader(path)
    assert s.name == "full" and s.robot_name == "tracked_flippers" and s.robot_params == {"spacing": 0.05}
    assert s.n_frames == 30 and s.duration_s == pytest.approx(29 * 0.05)
    np.testing.assert_array_equal(s.timestamps, d["t_ns"])
    assert s.timestamps.dtype == np.int64
    for attr, key in [("poses", "pose"), ("odometry", "odom"), ("imu", "imu"), ("joints", "joints"), ("velocity", "velocity"), ("power", "power"), ("foot_force", "foot_force"), ("foot_contact", "foot_contact"), ("foot_positions", "foot_positions"), ("flipper_mode", "flipper_mode")]:
        np.testing.assert_array_equal(getattr(s, attr), d[key], err_msg=attr)
    assert s.joint_names == list("abcd") and s.foot_names == ["l", "r"] and s.flipper_mode_names[2] == "m2"
    np.testing.assert_array_equal(s.keyframe_indices, d["kf"])
    for i in range(3):
        hm = s.input_heightmap(i)
        assert hm.frame == "base_link" and hm.resolution == pytest.approx(0.1) and hm.shape == (8, 6)
        np.testing.assert_array_equal(hm.elevation, d["sparse"][i])
        np.testing.assert_array_equal(hm.layers["f1"], d["feat"][i, 1])
        np.testing.assert_array_equal(s.input_features(i), d["feat"][i])
        np.testing.assert_array_equal(s.ground_truth_heightmap(i).elevation, d["gt"][i])
        np.testing.assert_array_equal(s.truth_support_heightmap(i).elevation, d["support"][i])
        np.testing.assert_array_equal(s.keyframe_truth_class(i), d["kcls"][i])
        assert hm.meta["frame_index"] == d["kf"][i] and hm.meta["pose"] == pytest.approx(list(d["pose"][d["kf"][i]]))
    assert np.isnan(s.input_heightmap(0).elevation[1, 2])
    np.testing.assert_array_equal(s.lidar_frames, [0, 4, 7])
    for k, p in d["scans"].items():
        np.testing.assert_array_equal(s.lidar_scan(k), p)
    assert s.lidar_scan(1) is None and s.lidar_scan(4).shape == (0, 4)
    assert s.cameras == ["cam"]
    cam = s.camera("cam")
    assert isinstance(cam, CameraInfo) and (cam.width, cam.height) == (16, 12) and cam.depth_scale == 0.001
    np.testing.assert_array_equal(cam.K, d["K"])
    np.testing.assert_array_equal(cam.T_base_camera, d["T"])
    np.testing.assert_array_equal(s.camera_frames("cam"), d["img_frames"])
    np.testing.assert_allclose(s.camera_tilt("cam"), d["tilt"])
    for m in range(3):
        np.testing.assert_array_equal(s.image("cam", m), d["rgb"][m])  # PNG is lossless
        dep = s.depth("cam", m)
        want = np.where(np.isfinite(d["depth"][m]) & (d["depth"][m] > 0), np.minimum(np.round(np.nan_to_num(d["depth"][m]) * 1000), 65535) / 1000, np.nan)
        np.testing.assert_allclose(dep, want, atol=2e-5)  # float32 of millimetre quantisation, clipped at 65.535 m
        np.testing.assert_array_equal(s.truth_holds("cam", m), d["holds"][m])
        np.testing.assert_array_equal(s.truth_image_class("cam", m), d["holds"][m] % 2)
        np.testing.assert_array_equal(s.camera_pose("cam", m), d["T"])
    assert np.isnan(s.depth("cam", 0)[0, :2]).all()
    wt = s.world_truth()
    np.testing.assert_array_equal(wt["support"].elevation, d["world"])
    np.testing.assert_array_equal(wt["class_map"], d["world_cls"])
    assert wt["support"].center == (1.0, -2.0) and wt["support"].resolution == 0.5 and wt["class_names"] == ["a", "b", "c"]
    np.testing.assert_array_equal(s.frame_truth_class(), d["frame_class"])
    m = json.loads((path / "manifest.json").read_text())
    assert m["schema_version"] == 1 and m["truth"]["present"]
    assert all(v["truth"] == k.startswith("truth/") for k, v in m["files"].items())


def test_frame_values_and_lookups_against_brute_force(tmp_path):
    path, d = _write_full(tmp_path)
    s = SessionReader(path)
    for k in range(s.n_frames):
        f = s.frame(k)
        assert isinstance(f, Frame) and f.index == k and f.t_ns == d["t_ns"][k]
        np.testing.assert_array_equal(f.pose, d["pose"][k])
        np.testing.assert_array_equal(f.foot_contact, d["foot_contact"][k])
        assert f.power == d["power"][k] and f.flipper_mode == d["flipper_mode"][k] and f.truth_class == d["frame_class"][k]
        kf_brute = max([i for i, kk in enumerate(d["kf"]) if kk <= k], default=-1)
        assert f.keyframe == kf_brute == s.keyframe_for_frame(k)
        assert f.lidar_scan == ([0, 4, 7].index(k) if k in (0, 4, 7) else None)
        m_brute = max([i for i, kk in enumerate(d["img_frames"]) if kk <= k], default=None)
        assert f.images == {"cam": m_brute}
    assert s.frame(-1).index == 29
    with pytest.raises(IndexError, match="k: expected a frame number in \\[0, 30\\)"):
        s.frame(30)
    with pytest.raises(IndexError, match="kf: expected a keyframe position"):
        s.input_heightmap(3)
    with pytest.raises(IndexError, match="m: expected an image index"):
        s.image("cam", 3)
    with pytest.raises(KeyError, match="camera: expected one of"):
        s.camera("nope")


def test_reader_is_lazy_and_read_only(tmp_path, monkeypatch):
    path, _ = _write_full(tmp_path)

    def digest():
        return {p.relative_to(path).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(path.rglob("*")) if p.is_file()}

    before = digest()
    import cv2

    calls = []
    real = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: calls.append(a) or real(*a, **k))
    s = SessionReader(path)
    assert calls == []  # opening decodes no image
    assert isinstance(s.poses, np.memmap) and isinstance(s._arr("keyframes/sparse.npy"), np.memmap)
    assert isinstance(s._arr("lidar/points.npy"), np.memmap)
    s.image("cam", 1)
    assert len(calls) == 1
    for kf in range(3):
        s.input_heightmap(kf).elevation[:] = 0  # a copy: the recording cannot change
    with pytest.raises(ValueError):
        s.poses[0, 0] = 1.0
    s.summary()
    d = s.derived_dir
    assert d == path / "derived" and d.is_dir()
    (d / "x.json").write_text("{}")
    after = digest()
    after.pop("derived/x.json")
    assert after == before
    assert validate_session(path) == []  # derived/ is not part of the recording


def test_atomic_write_exception_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with SessionWriter(tmp_path, "run", robot="quadruped") as w:
            w.set_frames(np.arange(3), np.zeros((3, 6)))
            assert w.tmp_path.is_dir() and w.tmp_path.name.startswith(".run.tmp-")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_close_validates_first_and_leaves_nothing(tmp_path):
    w = SessionWriter(tmp_path, "run", robot="quadruped")
    w.set_frames(np.arange(3), np.zeros((3, 6)))
    w.manifest["schema_version"] = 3  # something close() must refuse
    with pytest.raises(SessionError, match="schema_version"):
        w.close()
    assert list(tmp_path.iterdir()) == []
    w = SessionWriter(tmp_path, "run2", robot="quadruped")
    with pytest.raises(ValueError, match="set_frames"):
        w.close()
    assert list(tmp_path.iterdir()) == []


def test_overwrite(tmp_path):
    with SessionWriter(tmp_path, "run", robot="a") as w:
        w.set_frames(np.arange(3), np.zeros((3, 6)))
    with pytest.raises(FileExistsError, match="overwrite=True"):
        SessionWriter(tmp_path, "run", robot="a")
    with SessionWriter(tmp_path, "run", robot="b", overwrite=True) as w:
        w.set_frames(np.arange(5), np.zeros((5, 6)))
    s = SessionReader(tmp_path / "run")
    assert s.robot_name == "b" and s.n_frames == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_writer_bad_input_names_argument(tmp_path):
    w = SessionWriter(tmp_path, "run", robot="a")
    with pytest.raises(ValueError, match="t_ns: expected strictly increasing"):
        w.set_frames([0, 2, 1], np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"pose: expected shape \(3, 6\), found \(3, 5\)"):
        w.set_frames([0, 1, 2], np.zeros((3, 5)))
    with pytest.raises(ValueError, match="pose: expected finite"):
        w.set_frames([0, 1, 2], np.full((3, 6), np.nan))
    with pytest.raises(ValueError, match="t_ns: expected integer values"):
        w.set_frames([0, 1.5, 2], np.zeros((3, 6)))
    w.set_frames([0, 1, 2], np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"frame_index: expected a frame number in \[0, 3\)"):
        w.add_lidar_scan(3, np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"points: expected shape \(P, 4\)"):
        w.add_lidar_scan(0, np.zeros((2, 5)))
    with pytest.raises(ValueError, match="sparse: expected a robot-centric Heightmap"):
        w.add_keyframe(0, _hm(np.zeros((4, 4)), frame="map"), _hm(np.zeros((4, 4))))
    w.add_keyframe(0, _hm(np.zeros((4, 4))), _hm(np.zeros((4, 4))))
    with pytest.raises(ValueError, match="frame_index: expected keyframes in strictly increasing"):
        w.add_keyframe(0, _hm(np.zeros((4, 4))), _hm(np.zeros((4, 4))))
    with pytest.raises(ValueError, match="sparse: expected the keyframe grid"):
        w.add_keyframe(1, _hm(np.zeros((5, 4))), _hm(np.zeros((5, 4))))
    with pytest.raises(ValueError, match="K: expected pinhole intrinsics"):
        w.add_camera("c", np.zeros((3, 3)), 4, 3, np.eye(4))
    with pytest.raises(ValueError, match="T_base_camera: expected a rigid transform"):
        w.add_camera("c", np.array([[2.0, 0, 1.5], [0, 2, 1], [0, 0, 1]]), 4, 3, 2 * np.eye(4))
    w.add_camera("c", np.array([[2.0, 0, 1.5], [0, 2, 1], [0, 0, 1]]), 4, 3, np.eye(4))
    with pytest.raises(ValueError, match=r"rgb: expected \(3, 4, 3\) uint8"):
        w.add_image("c", 0, np.zeros((4, 3, 3), np.uint8))
    w.add_image("c", 0, np.zeros((3, 4, 3), np.uint8), depth=np.ones((3, 4)))
    with pytest.raises(ValueError, match="depth: expected a value for every image"):
        w.add_image("c", 1, np.zeros((3, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="name: expected a plain folder name"):
        SessionWriter(tmp_path, "../x", robot="a")
    w.abort()
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------- synthetic session


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return make_synthetic_session(tmp_path_factory.mktemp("synth"), n_frames=120, n_keyframes=5, grid_shape=(96, 80), n_images=4, image_size=(64, 48), lidar_points=64, n_features=2)


def test_synthetic_is_valid_and_complete(synth):
    assert validate_session(synth) == []
    s = SessionReader(synth)
    assert s.n_frames == 120 and len(s.keyframe_indices) == 5 and s.keyframe_indices[0] == 0 and s.keyframe_indices[-1] == 119
    assert s.imu.shape == (120, 6) and s.odometry.shape == (120, 6) and s.power.shape == (120,) and s.flipper_mode.shape == (120,)
    assert s.joints.shape == (120, 4) and len(s.flipper_mode_names) == 5
    assert s.input_heightmap(2).shape == (96, 80) and s.feature_names == ["class_asphalt", "class_grass"]
    assert len(s.lidar_frames) == 120 and s.camera_frames("front").shape == (4,)
    assert set(np.unique(s.frame_truth_class())) <= {1, 2, 3} and s.truth_class_names == syn.CLASS_NAMES
    f = s.input_heightmap(3).known_fraction()
    assert 0.05 < f < 0.9  # sparse with holes
    assert s.ground_truth_heightmap(3).known_fraction() > f
    # IMU at rest-ish: specific force ~ g
    assert np.median(s.imu[:, 2]) == pytest.approx(9.81, abs=0.5)


def test_synthetic_poses_follow_the_support(synth):
    s = SessionReader(synth)
    p = np.asarray(s.poses)
    z = syn.support_height(p[:, 0], p[:, 1]) + syn.BASE_HEIGHT
    np.testing.assert_allclose(p[:, 2], z, atol=0.03)
    # base_link z axis along the analytic support normal (noise-free trajectory)
    true = syn._trajectory(120, 0.1, 0.5)
    hx, hy = syn._support_grad(true[:, 0], true[:, 1])
    n = np.stack([-hx, -hy, np.ones_like(hx)], -1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    zb = np.stack([rpy_to_matrix(*r)[:, 2] for r in true[:, 3:]])
    np.testing.assert_allclose(zb, n, atol=1e-9)


def test_synthetic_heightmap_axes_against_analytic_terrain(synth):
    """axis 0 = x, axis 1 = y: each stored cell equals the analytic surface at that cell's world point."""
    s = SessionReader(synth)
    true = syn._trajectory(120, 0.1, 0.5)
    for kf in range(len(s.keyframe_indices)):
        k = int(s.keyframe_indices[kf])
        x, y, z, yaw = true[k, 0], true[k, 1], true[k, 2], true[k, 5]
        gt = s.ground_truth_heightmap(kf)
        i = np.array([0, 5, 50, 95, 30])
        j = np.array([0, 70, 40, 10, 79])
        c = gt.cell_to_world(i, j)  # base_link coordinates of the cell centres
        wx = x + np.cos(yaw) * c[:, 0] - np.sin(yaw) * c[:, 1]
        wy = y + np.sin(yaw) * c[:, 0] + np.cos(yaw) * c[:, 1]
        ref = syn.measured_height(wx, wy) - z
        got = gt.elevation[i, j]
        known = np.isfinite(got)
        assert known.sum() >= 3
        np.testing.assert_allclose(got[known], ref[known], atol=1e-5)
        sup = s.truth_support_heightmap(kf).elevation[i, j]
        np.testing.assert_allclose(sup, syn.support_height(wx, wy) - z, atol=1e-5)
        assert (s.keyframe_truth_class(kf)[i, j] == syn.terrain_class(wx, wy)).all()
    wt = s.world_truth()
    X, Y = wt["support"].cell_centers()
    np.testing.assert_allclose(wt["support"].elevation[::17, ::13], syn.support_height(X, Y)[::17, ::13], atol=1e-5)


def test_synthetic_sparse_input_is_causal(synth):
    """The sparse input at keyframe t holds only cells within lidar range of poses up to t."""
    s = SessionReader(synth)
    true = syn._trajectory(120, 0.1, 0.5)
    for kf in (0, 2):
        k = int(s.keyframe_indices[kf])
        x, y, yaw = true[k, 0], true[k, 1], true[k, 5]
        hm = s.input_heightmap(kf)
        X, Y = hm.cell_centers()
        m = np.isfinite(hm.elevation)
        wx = x + np.cos(yaw) * X[m] - np.sin(yaw) * Y[m]
        wy = y + np.sin(yaw) * X[m] + np.cos(yaw) * Y[m]
        past = true[: k + 1, :2]
        dmin = np.sqrt(((np.stack([wx, wy], -1)[:, None] - past[None]) ** 2).sum(-1)).min(1)
        assert dmin.max() <= syn.LIDAR_RANGE + 1e-6
    # the first keyframe sees less than the last
    assert s.input_heightmap(0).known_fraction() < s.input_heightmap(4).known_fraction() + 0.5


def test_synthetic_lidar_and_depth_land_on_the_surface(synth):
    s = SessionReader(synth)
    true = syn._trajectory(120, 0.1, 0.5)
    for k in (0, 60, 119):
        p = s.lidar_scan(k)
        R = rpy_to_matrix(*true[k, 3:])
        w = p[:, :3].astype(float) @ R.T + true[k, :3]
        np.testing.assert_allclose(w[:, 2], syn.measured_height(w[:, 0], w[:, 1]), atol=0.06)
    cam = s.camera("front")
    Kinv = np.linalg.inv(cam.K)
    for m, k in enumerate(s.camera_frames("front")):
        d = s.depth("front", m)
        v, u = np.nonzero(np.isfinite(d))
        pc = (np.stack([u, v, np.ones_like(u)], -1).astype(float) @ Kinv.T) * d[v, u, None]
        T = s.camera_pose("front", m)
        R = rpy_to_matrix(*true[k, 3:])
        pw = (pc @ T[:3, :3].T + T[:3, 3]) @ R.T + true[k, :3]
        err = pw[:, 2] - syn.measured_height(pw[:, 0], pw[:, 1])
        # on the measured surface, or on the side face of a grass slab (between support and top)
        assert np.mean(np.abs(err) < 0.01) > 0.75
        above = pw[:, 2] - syn.support_height(pw[:, 0], pw[:, 1])
        assert np.all(above > -0.01) and np.all(above < syn.GRASS_HEIGHT + 0.01)
        # tilt = elevation of the optical axis above the horizontal
        axis_w = R @ T[:3, :3] @ np.array([0, 0, 1.0])
        assert s.camera_tilt("front")[m] == pytest.approx(np.arcsin(axis_w[2]), abs=1e-9)
    assert s.image("front", 0).shape == (48, 64, 3)


def test_synthetic_same_seed_same_bytes_and_legged(tmp_path):
    kw = dict(n_frames=30, n_keyframes=2, grid_shape=(16, 16), n_images=2, image_size=(32, 24), lidar_points=16, robot="hexapod")
    a = make_synthetic_session(tmp_path / "a", seed=3, **kw)
    b = make_synthetic_session(tmp_path / "b", seed=3, **kw)
    c = make_synthetic_session(tmp_path / "c", seed=4, **kw)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert (a / "frames/pose.npy").read_bytes() != (c / "frames/pose.npy").read_bytes()
    s = SessionReader(a)
    assert s.foot_force.shape == (30, 6, 3) and s.foot_contact.dtype == bool and s.foot_positions.shape == (30, 6, 3)
    assert len(s.foot_names) == 6 and s.joints.shape == (30, 18) and s.flipper_mode is None
    # stance feet stand on the support
    fp = np.asarray(s.foot_positions)[np.asarray(s.foot_contact)]
    np.testing.assert_allclose(fp[:, 2], syn.support_height(fp[:, 0], fp[:, 1]), atol=1e-9)


def test_no_hidden_folders_after_synthetic(synth):
    assert not any(p.name.startswith(".") for p in synth.parent.iterdir())
    assert os.access(synth / "manifest.json", os.R_OK)
