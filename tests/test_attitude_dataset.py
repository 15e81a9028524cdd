"""Doc 002 Alg. 2 data (learn/attitude/dataset.py) against brute-force loops."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.core.gapfill import fill_plane
from terrainstudio.learn.attitude import dataset as ds
from terrainstudio.sessions.reader import SessionReader

SAMPLE = "sample_data/indoor_obstacles"


def test_travelled_distance_is_eq_4_1():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.05, 0.15, 50))
    vx = rng.uniform(-0.1, 0.5, 50)
    pitch = rng.uniform(-0.5, 0.5, 50)
    d = ds.travelled_distance(t, vx, pitch)
    ref = [0.0]
    for i in range(1, 50):
        ref.append(ref[-1] + max(vx[i - 1], 0.0) * (t[i] - t[i - 1]) * np.cos(pitch[i - 1]))
    np.testing.assert_allclose(d, ref, atol=1e-12)


def test_future_frames_is_the_first_match_of_alg_2():
    rng = np.random.default_rng(1)
    d = np.cumsum(rng.choice([0.0, 0.01, 0.03, 0.08], 300))
    for D in (0.0, 0.1, 0.3, 0.7):
        j = ds.future_frames(d, D, 0.05)
        for i in range(len(d)):
            ref = -1
            for k in range(i, len(d)):
                if -0.05 < d[k] - d[i] - D < 0.05:
                    ref = k
                    break
            assert j[i] == ref, (D, i)


def _brute_moments(vox, poses, frames, shape, offs, res):
    H, W = shape
    cnt = np.zeros((len(frames), H, W))
    vals = [[[[] for _ in range(W)] for _ in range(H)] for _ in frames]
    for q, (f, o) in enumerate(zip(frames, offs)):
        x, y, z, _, _, yaw = poses[f]
        for p, ff in zip(vox.xyz, vox.first_frame):
            if ff > f:
                continue
            dx, dy = p[0] - x, p[1] - y
            u = np.cos(yaw) * dx + np.sin(yaw) * dy - o
            w = -np.sin(yaw) * dx + np.cos(yaw) * dy
            a, b = int(np.floor(u / res + H / 2)), int(np.floor(w / res + W / 2))
            if 0 <= a < H and 0 <= b < W:
                vals[q][a][b].append(p[2] - z)
    mean = np.full(cnt.shape, np.nan)
    var = np.full(cnt.shape, np.nan)
    for q in range(len(frames)):
        for a in range(H):
            for b in range(W):
                v = vals[q][a][b]
                cnt[q, a, b] = len(v)
                if v:
                    mean[q, a, b] = np.mean(v)
                    var[q, a, b] = np.var(v)
    return cnt, mean, var


def test_robot_centric_moments_match_a_loop():
    rng = np.random.default_rng(2)
    xyz = np.concatenate([rng.uniform(-2, 2, (600, 2)), rng.normal(0, 0.05, (600, 1))], 1)
    ff = rng.integers(0, 6, 600)
    vox = ds.WorldVoxels.build(xyz, ff, hash_cell=0.25)
    poses = np.zeros((6, 6))
    poses[:, 0] = np.linspace(-0.5, 0.5, 6)
    poses[:, 1] = rng.uniform(-0.3, 0.3, 6)
    poses[:, 2] = rng.uniform(-0.1, 0.1, 6)
    poses[:, 5] = rng.uniform(-np.pi, np.pi, 6)
    frames = np.array([0, 2, 3, 5, 5])
    offs = np.array([0.0, 0.3, 0.1, 0.7, 0.0])
    cnt, mean, var = ds.robot_centric_moments(vox, poses, frames, (20, 5), offs, 0.1, chunk_pairs=500)
    rc, rm, rv = _brute_moments(vox, poses, frames, (20, 5), offs, 0.1)
    np.testing.assert_array_equal(cnt, rc)
    np.testing.assert_allclose(mean, rm, atol=1e-12)
    np.testing.assert_allclose(var, rv, atol=1e-12)
    assert cnt.sum() > 50


def test_fill_plane_batch_matches_core_fill_plane():
    rng = np.random.default_rng(3)
    maps = rng.normal(0, 0.02, (30, 20, 5)) + np.linspace(0, 0.3, 20)[None, :, None]
    for b in range(30):
        for _ in range(rng.integers(0, 4)):
            maps[b, rng.integers(0, 20), rng.integers(0, 5)] = np.nan
    out = ds.fill_plane_batch(maps, 2)
    assert np.isfinite(out).all()
    for b in range(30):
        ref = fill_plane(maps[b], radius_cells=2, max_hole_cells=None, max_iterations=1)
        ok = np.isfinite(ref)
        np.testing.assert_allclose(out[b][ok], ref[ok], atol=1e-9)
    np.testing.assert_array_equal(out[np.isfinite(maps)], maps[np.isfinite(maps)])


@pytest.fixture(scope="module")
def reader():
    return SessionReader(SAMPLE)


def test_world_voxels_hold_nothing_from_later_frames(reader):
    """Each voxel's centroid is the mean of the returns of the first frame that saw it (a loop over
    frames in time order), so the DEM of frame i uses no return recorded after frame i."""
    from terrainstudio.core.rotations import rpy_to_matrix
    from terrainstudio.sessions import format as F

    cfg = ds.AttitudeDataConfig()
    vox = ds.world_voxels(reader, cfg)
    poses = np.asarray(reader.poses, np.float64)
    off = np.asarray(reader._arr(F.LIDAR_ARRAYS["offsets"].path), np.int64)
    pts = np.asarray(reader._arr(F.LIDAR_ARRAYS["points"].path)[: off[-1], :3], np.float64)
    first: dict = {}
    for k, f in enumerate(np.asarray(reader.lidar_frames, np.int64)):  # frames in time order
        P = poses[f]
        w = pts[off[k] : off[k + 1]] @ rpy_to_matrix(P[3], P[4], P[5]).T + P[:3]
        w = w[w[:, 2] <= P[2] + cfg.ceiling]
        uk, inv = np.unique(np.floor(w / cfg.voxel).astype(np.int64), axis=0, return_inverse=True)
        inv = inv.ravel()
        n = np.bincount(inv, minlength=len(uk))
        mean = np.stack([np.bincount(inv, weights=w[:, a], minlength=len(uk)) for a in range(3)], 1) / n[:, None]
        for key, c in zip(map(tuple, uk), mean):
            if key not in first:
                first[key] = (int(f), c)
    assert len(first) == len(vox.xyz)
    got = {tuple(np.floor(c / cfg.voxel).astype(np.int64)): (int(f), c) for c, f in zip(vox.xyz, vox.first_frame)}
    rng = np.random.default_rng(0)
    for key in [list(first)[i] for i in rng.choice(len(first), 300, replace=False)]:
        f, c = got[key]
        assert f == first[key][0]
        np.testing.assert_allclose(c, first[key][1], atol=1e-9)


def test_samples_match_a_loop_over_frames(reader):
    cfg = ds.AttitudeDataConfig()
    vox = ds.world_voxels(reader, cfg)
    poses = np.asarray(reader.poses, np.float64)
    t = np.asarray(reader.timestamps) * 1e-9
    vx = np.asarray(reader.velocity)[:, 0]
    d = ds.travelled_distance(t, vx, poses[:, 4])
    D = 3
    s = ds.attitude_samples(reader, D, cfg, vox=vox)
    # Alg. 2 as a loop over frames (moments of each candidate frame computed one at a time)
    ref_frames, ref_target = [], []
    for i in range(0, reader.n_frames, 3):
        if not vx[i] > cfg.min_speed:
            continue
        j = next((k for k in range(i, reader.n_frames) if abs(d[k] - d[i] - 0.1 * D) < cfg.tolerance), None)
        if j is None:
            continue
        cnt, _, _ = ds.robot_centric_moments(vox, poses, [i], (20, 5), [0.1 * D])
        if (cnt == 0).sum() > cfg.max_unknown:
            continue
        ref_frames.append(i)
        ref_target.append(j)
    mine = {int(f): int(j) for f, j in zip(s.frame, s.target_frame) if f % 3 == 0}
    assert mine == dict(zip(ref_frames, ref_target))
    assert len(s) > 100 and s.heights.shape[1:] == (20, 5)
    np.testing.assert_allclose(s.pitch, poses[s.target_frame, 4])
    assert (s.unknown <= 2).all() and np.isfinite(s.heights).all()
    assert set(np.unique(s.mode)) <= {1, 2, 3, 4, 5}


def test_samples_of_shift_0_are_their_own_frame_and_the_ceiling_is_gone(reader):
    s = ds.attitude_samples(reader, 0)
    np.testing.assert_array_equal(s.frame, s.target_frame)
    assert float(np.abs(s.heights).max()) < 1.0  # the hall's ceiling (3 m) is not in any cell


def test_other_robot_gets_a_clear_message():
    r = SessionReader("sample_data/terrain_patches")
    with pytest.raises(ValueError, match="tracked robot with flipper modes"):
        ds.attitude_samples(r, 0)


def test_bad_shift(reader):
    with pytest.raises(ValueError, match="0..7"):
        ds.attitude_samples(reader, 8)
