"""Issue 19 point 11 (recording items): two recordings of one session have recording ids of their
own (they do not merge in the viewer), and the ``time`` timeline is a duration since the first
frame (a run starting at t = 0 showed 1970 dates)."""

from __future__ import annotations

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from terrainstudio.sessions import SessionReader  # noqa: E402
from terrainstudio.testing.rerun_testdata import write_rerun_test_session  # noqa: E402
from terrainstudio.viz.rerun_log import RerunLogConfig, log_session  # noqa: E402


def test_recordings_have_their_own_ids_and_a_duration_timeline(tmp_path):
    s = write_rerun_test_session(tmp_path, n_frames=20)
    cfg = RerunLogConfig(max_meshes=1, depth="none")
    log_session(s, tmp_path / "a.rrd", cfg)
    log_session(s, tmp_path / "b.rrd", cfg)
    ids = [RrdReader(tmp_path / n).recordings()[0].recording_id for n in ("a.rrd", "b.rrd")]
    assert ids[0] != ids[1] and all(i.startswith("rerun_test") for i in ids)
    # an explicit id is kept
    log_session(s, tmp_path / "c.rrd", RerunLogConfig(max_meshes=1, depth="none", recording_id="mine"))
    assert RrdReader(tmp_path / "c.rrd").recordings()[0].recording_id == "mine"
    ts = np.asarray(SessionReader(s).timestamps)
    for chunk in RrdReader(tmp_path / "a.rrd").stream():
        if chunk.entity_path == "/world/robot" and not chunk.is_static:
            rb = chunk.to_record_batch()
            assert "duration" in str(rb.schema.field("time").type)
            t = rb.column("time").cast("int64").to_numpy()
            np.testing.assert_array_equal(t, ts[np.asarray(rb.column("frame").to_pylist())] - ts[0])
            return
    raise AssertionError("no /world/robot chunk")


def test_terrain_meshes_have_normals(tmp_path):
    from terrainstudio.viz.rerun_log import heightmap_mesh, vertex_normals

    # a tilted plane z = 0.3 x - 0.2 y: every normal is (-0.3, 0.2, 1) / |.| (analytic)
    H, W, res = 20, 16, 0.1
    from terrainstudio.core.grid import axis_centers

    X, Y = np.meshgrid(axis_centers(H, res, 0.0), axis_centers(W, res, 0.0), indexing="ij")
    verts, tris, _ = heightmap_mesh((0.3 * X - 0.2 * Y).astype(np.float32), res, (0.0, 0.0), stride=1)
    n = vertex_normals(verts, tris)
    want = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(n, np.broadcast_to(want, n.shape), atol=1e-5)
    # the recording's terrain meshes carry them (rerun draws them lit)
    s = write_rerun_test_session(tmp_path, n_frames=20)
    log_session(s, tmp_path / "a.rrd", RerunLogConfig(max_meshes=2, depth="none"))
    found = 0
    for chunk in RrdReader(tmp_path / "a.rrd").stream():
        if chunk.entity_path.startswith("/world/terrain/") and not chunk.is_static:
            rb = chunk.to_record_batch()
            names = rb.schema.names
            assert "Mesh3D:vertex_normals" in names, names
            nn = np.asarray(rb.column("Mesh3D:vertex_normals").to_pylist()[0], float)
            assert nn.shape[1] == 3 and np.allclose(np.linalg.norm(nn, axis=1), 1.0, atol=1e-5) and (nn[:, 2] > 0).all()
            found += 1
    assert found


def test_sensors_and_the_true_trajectory_are_logged(tmp_path):
    s = write_rerun_test_session(tmp_path, n_frames=20)
    reader = SessionReader(s)
    log_session(s, tmp_path / "a.rrd", RerunLogConfig(max_meshes=1, depth="none"))
    got: dict = {}
    for chunk in RrdReader(tmp_path / "a.rrd").stream():
        rb = chunk.to_record_batch()
        if "Scalars:scalars" in rb.schema.names and not chunk.is_static:
            vals = [v[0] for v in rb.column("Scalars:scalars").to_pylist()]
            got.setdefault(chunk.entity_path, {}).update(dict(zip(rb.column("frame").to_pylist(), vals)))
        if chunk.entity_path == "/world/trajectory/truth" and "LineStrips3D:strips" in rb.schema.names:
            got["truth"] = np.asarray(rb.column("LineStrips3D:strips").to_pylist()[0][0], float)
    frames = sorted(got["/plots/z/ground_truth"])
    if reader.imu is not None:
        imu = np.asarray(reader.imu)
        np.testing.assert_allclose([got["/plots/imu/accel/z"][k] for k in frames], imu[frames, 2], rtol=1e-6)
        np.testing.assert_allclose([got["/plots/imu/gyro/x"][k] for k in frames], imu[frames, 3], rtol=1e-6)
    if reader.joints is not None:
        path = next(p for p in got if p.startswith("/plots/joints/"))
        assert len(got[path]) == len(frames)
    if reader.foot_force is not None:
        assert "/plots/foot_force/0" in got
    assert reader.imu is not None or reader.joints is not None or reader.foot_force is not None
    if reader.truth_poses is not None:
        np.testing.assert_allclose(got["truth"], np.asarray(reader.truth_poses)[:, :3], atol=1e-5)


def test_no_copy_of_the_recorded_trajectory_labelled_predicted(tmp_path):
    from terrainstudio.viz.rerun_sources import PosePrediction, Predictions

    s = write_rerun_test_session(tmp_path, n_frames=20)
    poses = np.asarray(SessionReader(s).poses)
    same = PosePrediction(source="same", method="pose", version="1", map="ground_truth", roll=poses[:, 3], pitch=poses[:, 4], z=poses[:, 2], xy=None)
    lower = PosePrediction(source="lower", method="pose", version="1", map="li", roll=poses[:, 3], pitch=poses[:, 4], z=poses[:, 2] - 0.05, xy=None)
    log_session(s, tmp_path / "a.rrd", RerunLogConfig(max_meshes=0, depth="none", with_derived=True),
                predictions=Predictions(poses=[same, lower]))
    paths = {c.entity_path for c in RrdReader(tmp_path / "a.rrd").stream()}
    assert "/world/trajectory/predicted/lower" in paths
    assert "/world/trajectory/predicted/same" not in paths  # it would be the recorded trajectory again


def test_a_legged_run_logs_foot_forces_contacts_and_the_feet(tmp_path):
    """Foot forces (magnitude per foot, N), contacts (1 stance / 0 swing) and the feet in the world
    (positions per frame, green in stance, grey in swing) of a legged run, read back exactly."""
    from terrainstudio.testing.synthetic import make_synthetic_session

    s = make_synthetic_session(tmp_path, "legs", n_frames=24, n_keyframes=2, robot="quadruped", grid_shape=(32, 32),
                               n_images=0, with_camera=False, lidar_points=16)
    reader = SessionReader(s)
    assert reader.foot_force is not None and reader.foot_contact is not None and reader.foot_positions is not None
    rr.set_strict_mode(True)
    try:
        log_session(s, tmp_path / "legs.rrd", RerunLogConfig(max_meshes=0, depth="none"))
    finally:
        rr.set_strict_mode(False)
    scal: dict = {}
    feet: dict = {}
    for chunk in RrdReader(tmp_path / "legs.rrd").stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        fr = rb.column("frame").to_pylist()
        if "Scalars:scalars" in rb.schema.names:
            scal.setdefault(chunk.entity_path, {}).update({f: v[0] for f, v in zip(fr, rb.column("Scalars:scalars").to_pylist())})
        if chunk.entity_path == "/world/feet" and "Points3D:positions" in rb.schema.names:
            cols = rb.column("Points3D:colors").to_pylist()
            for f, p, c in zip(fr, rb.column("Points3D:positions").to_pylist(), cols):
                feet[f] = (np.asarray(p, float), [((u >> 24) & 255, (u >> 16) & 255, (u >> 8) & 255) for u in c])
    F = np.linalg.norm(np.asarray(reader.foot_force, float), axis=-1)
    C = np.asarray(reader.foot_contact, bool)
    P = np.asarray(reader.foot_positions, float)
    frames = sorted(scal["/plots/z/ground_truth"])
    assert frames == list(range(reader.n_frames))
    for i in range(F.shape[1]):
        np.testing.assert_allclose([scal[f"/plots/foot_force/{i}"][k] for k in frames], F[frames, i], rtol=1e-9)
        assert [scal[f"/plots/foot_contact/{i}"][k] for k in frames] == C[frames, i].astype(float).tolist()
    assert C.any() and (~C).any()  # both stance and swing occur
    assert sorted(feet) == frames
    for k in frames:
        pos, col = feet[k]
        np.testing.assert_allclose(pos, P[k], atol=1e-5)  # float32 positions
        assert col == [(40, 220, 80) if c else (150, 150, 160) for c in C[k]]
