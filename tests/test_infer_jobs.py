"""Inference: registry, cache merge, metrics against hand computation, li and pose jobs, CLI."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.infer.cache import ResultCache
from terrainstudio.infer.metrics import heightmap_errors, rms, table_i
from terrainstudio.infer.registry import InferenceMethod, get_method, list_methods, register_method
from terrainstudio.sessions import SessionReader
from terrainstudio.testing.synthetic import make_synthetic_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("infer")
    return make_synthetic_session(d, "run", n_frames=16, n_keyframes=2, grid_shape=(64, 64), n_images=2,
                                  image_size=(32, 24), lidar_points=32)


def test_registry_has_baselines_and_validates():
    names = {m.name for m in list_methods()}
    assert {"li", "pose"} <= names
    with pytest.raises(ValueError, match="nosuch"):
        get_method("nosuch")
    with pytest.raises(ValueError, match="kind"):
        InferenceMethod("x", "1", "image", "t")
    with pytest.raises(ValueError, match="already registered"):
        register_method(InferenceMethod("li", "9", "map", "other", run_keyframes=lambda c: None))
    with pytest.raises(ValueError, match="unknown"):
        get_method("pose").resolve_params({"mapp": "li"})


def test_rms_and_heightmap_errors_by_hand():
    assert rms([3.0, -4.0, np.nan]) == pytest.approx(np.sqrt(12.5))
    assert rms([np.nan]) is None
    pred = np.array([[[0.0, 1.0], [0.2, 0.0]], [[0.5, 0.5], [0.5, 0.5]]])
    gt = np.array([[[0.1, 0.9], [np.nan, 0.29]], [[0.31, 0.0], [0.2, np.nan]]])
    errs, per = heightmap_errors(pred, gt)  # cells with gt < 0.3: (0,0,0) (0,1,1) (1,0,1) (1,1,0)
    np.testing.assert_allclose(sorted(errs), sorted([-0.1, -0.29, 0.5, 0.3]))
    np.testing.assert_allclose(per, [np.sqrt((0.01 + 0.0841) / 2), np.sqrt((0.25 + 0.09) / 2)])
    with pytest.raises(ValueError, match="pred"):
        heightmap_errors(pred[:1], gt)


def test_cache_merges_partial_results(session):
    r = SessionReader(session)
    m = get_method("li")
    p = m.resolve_params({"max_hole_cells": 7})
    c = ResultCache(r)
    H, W = r.input_heightmap(0).shape
    c.store_maps(m, p, np.array([1]), np.full((1, H, W), 2.0, np.float32))
    maps, done = c.load_maps(m, p)
    assert done.tolist() == [False, True] and np.isnan(maps[0]).all() and (maps[1] == 2.0).all()
    c.store_maps(m, p, np.array([0]), np.full((1, H, W), 1.0, np.float32))
    maps, done = c.load_maps(m, p)
    assert done.all() and (maps[0] == 1.0).all() and (maps[1] == 2.0).all()
    assert "infer/li/v1/" in str(c.folder(m, p)).replace("\\", "/")
    assert c.folder(m, p) != c.folder(m, m.resolve_params(None))  # params are part of the key


def test_table_i_by_hand(session):
    """The table from fabricated results equals a hand computation."""
    r = SessionReader(session)
    N = r.n_frames
    poses = np.asarray(r.poses)
    kfi = np.asarray(r.keyframe_indices)
    kf_of = np.array([r.keyframe_for_frame(k) for k in range(N)])
    z_rel = poses[:, 2] - poses[kfi[kf_of], 2]
    rng = np.random.default_rng(0)
    e = rng.normal(0, 0.05, (N, 3))
    done = np.ones(N, bool)
    done[3] = False
    pr = {"roll": poses[:, 3] + e[:, 0], "pitch": poses[:, 4] + e[:, 1], "z": z_rel + e[:, 2], "done": done}
    gt = np.stack([r.ground_truth_heightmap(k).elevation for k in range(len(kfi))])
    maps = gt + 0.1
    t = table_i(r, {"li": (maps, np.array([True, False]))}, {"li": pr})
    a = t["blocks"]["all"]
    assert a["roll"]["li"] == pytest.approx(np.sqrt(np.mean(e[done, 0] ** 2)))
    assert a["z"]["li"] == pytest.approx(np.sqrt(np.mean(e[done, 2] ** 2)))
    # only keyframe 0; against the ground truth (rigid) or the true support (flexible: vegetation
    # more than 0.1 m above the support on >= 20 % of the cells), on reference cells below 0.3 m
    sup = r.truth_support_heightmap(0)
    if t["heightmap_reference"] == "truth_support":
        ref = sup.elevation
        veg = (gt[0] - ref > 0.1)[np.isfinite(gt[0]) & np.isfinite(ref) & (ref < 0.3)].mean()
        assert veg >= 0.2
        m = np.isfinite(ref) & np.isfinite(maps[0]) & (ref < 0.3)
        assert a["heightmap"]["li"] == pytest.approx(float(np.sqrt(np.mean((maps[0] - ref)[m] ** 2))), rel=1e-5)
    else:
        assert a["heightmap"]["li"] == pytest.approx(0.1, rel=1e-5)
    assert t["counts"]["all"]["li"] == {"frames": N - 1, "keyframes": 1}


def test_li_and_pose_jobs(session):
    from terrainstudio.core.gapfill import fill_linear
    from terrainstudio.infer.jobs import cached_poses
    from terrainstudio.workspace import Workspace

    ws = Workspace(session.parent)
    jm = ws.jobs
    try:
        job = ws.submit_inference("run", "pose", frames="keyframes", params={"map": "li"})
        assert jm.wait(job.id, 600).status == "done", job.error
        assert job.kind == "infer" and job.result["computed"] == job.total
        # li ran first as a dependency, for the keyframes needed
        r = SessionReader(session)
        li = get_method("li")
        maps, done = ResultCache(r).load_maps(li, li.resolve_params(None))
        assert done.all()
        np.testing.assert_allclose(maps[1], fill_linear(r.input_heightmap(1).elevation), equal_nan=True)
        poses = cached_poses(r)["li"]
        kfi = np.asarray(r.keyframe_indices)
        assert poses["done"][kfi].all() and poses["done"].sum() == len(kfi)
        # at a keyframe the map frame is base_link's: the ground-truth z there is 0
        gt = np.asarray(r.poses)[kfi]
        assert np.all(np.abs(poses["roll"][kfi] - gt[:, 3]) < 0.3)
        assert np.all(np.abs(poses["z"][kfi]) < 0.3)
        np.testing.assert_allclose(poses["z_world"][kfi], poses["z"][kfi] + gt[:, 2])
        # cancel before start
        blocker = ws.submit_inference("run", "pose", frames=[1, 2], params={"map": "ground_truth"})
        queued = ws.submit_inference("run", "pose", frames="all", params={"map": "input"})
        jm.cancel(queued.id)
        assert jm.wait(queued.id, 600).status == "cancelled"
        assert jm.wait(blocker.id, 600).status == "done"
    finally:
        ws.close()


def test_infer_cli(session):
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    res = CliRunner().invoke(app, ["infer", str(session), "--method", "li", "--frames", "all"])
    assert res.exit_code == 0, res.output
    assert "heightmap" in res.output and "li" in res.output
    bad = CliRunner().invoke(app, ["infer", str(session), "--method", "nosuch"])
    assert bad.exit_code != 0 and "nosuch" in bad.output


def test_resolve_indices_leaves_out_frames_without_a_map():
    """Frames before the first keyframe have no map; a session without keyframes refuses map jobs."""
    from types import SimpleNamespace

    from terrainstudio.infer.jobs import resolve_indices

    kfi = np.array([3, 7])
    r = SimpleNamespace(name="late", n_frames=10, keyframe_indices=kfi,
                        keyframe_for_frame=lambda k: int(np.searchsorted(kfi, k, side="right")) - 1)
    li, pose = get_method("li"), get_method("pose")
    assert resolve_indices(r, li, "all").tolist() == [0, 1]
    assert resolve_indices(r, pose, "all").tolist() == list(range(3, 10))
    assert resolve_indices(r, pose, [1, 4, 9]).tolist() == [4, 9]
    with pytest.raises(ValueError, match="first keyframe"):
        resolve_indices(r, pose, [0, 2])
    bare = SimpleNamespace(name="bare", n_frames=5, keyframe_indices=np.zeros(0, int), keyframe_for_frame=lambda k: -1)
    for m in (li, pose):
        with pytest.raises(ValueError, match="keyframe heightmaps"):
            resolve_indices(bare, m, "all")
