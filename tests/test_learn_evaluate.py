"""Doc 000 Tables I / II (terrainstudio.learn.metrics, learn.support.evaluate, `evaluate support`).

References: hand computations and analytic poses on planes (a rigid body resting on the plane
z = tan(theta) y has roll theta and its base ``0.1 / cos(theta)`` above the plane for the
kkt_reference robot, whose track rows are 0.1 m below base_link), a brute-force nearest-cell
search for the footprint, and explicit rotations for the keyframe frame.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from terrainstudio.core.heightmap import Heightmap
from terrainstudio.learn.metrics import (
    error_table,
    footprint_measured,
    heightmap_errors,
    measured_frames,
    poses_in_keyframe_frames,
    rms,
)
from terrainstudio.learn.support.evaluate import (
    Column,
    evaluate_session,
    evaluate_support,
    format_markdown,
    format_text,
    select_keyframes,
)
from terrainstudio.robots import load_robot
from terrainstudio.sessions import SessionReader, SessionWriter

RES = 0.1
G = 41  # odd: cell centres on multiples of 0.1 m, so the robot's points sit on cell centres
YAW = 0.3
DZ_REC = 0.03  # recorded z - true z (the keyframe frame is the recorded pose)
TRUE_XY = np.array([[0.2, -0.1], [0.9, 0.3], [-0.5, 0.6], [0.0, 0.0], [1.0, -0.6], [-0.8, -0.5]])
KF_FRAMES = [0, 3]


def _rel_xy(f: int, kf_frame: int) -> np.ndarray:
    d = TRUE_XY[f] - TRUE_XY[kf_frame]
    c, s = np.cos(YAW), np.sin(YAW)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def _hole_cell() -> tuple[int, int]:
    """The cell under frame 5's base_link in keyframe 1's map (a kkt_reference mass point)."""
    u = _rel_xy(5, 3) / RES + (G - 1) / 2
    return int(round(u[0])), int(round(u[1]))


def _write_plane(out, name: str, flexible: bool = False):
    """Flat world ground z = 0, the robot resting on it (true z 0.1), recorded z + 0.03; a 1 m wall
    in one corner; keyframe 1's input has a hole under frame 5."""
    N = len(TRUE_XY)
    true = np.zeros((N, 6))
    true[:, :2] = TRUE_XY
    true[:, 2] = 0.1
    true[:, 5] = YAW
    rec = true.copy()
    rec[:, 2] += DZ_REC
    gt = np.full((G, G), -0.1 - DZ_REC, np.float32)
    gt[:4, :4] = 1.0
    with SessionWriter(out, name, robot="kkt_reference") as w:
        w.set_frames(np.arange(N, dtype=np.int64) * 100_000_000, rec)
        for n, k in enumerate(KF_FRAMES):
            sp = gt.copy()
            if n == 1:
                sp[_hole_cell()] = np.nan
            sup = None
            if flexible:
                s = gt.copy()
                s[:, G // 2:] -= 0.2  # "grass": the measured surface 0.2 m above the support
                sup = Heightmap({"elevation": s}, RES, (0.0, 0.0), "base_link")
            w.add_keyframe(k, Heightmap({"elevation": sp}, RES, (0.0, 0.0), "base_link"),
                           Heightmap({"elevation": gt}, RES, (0.0, 0.0), "base_link"), truth_support=sup)
        w.set_truth_poses(true)
    return w.path


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    return _write_plane(tmp_path_factory.mktemp("plane"), "plane")


@pytest.fixture(scope="module")
def plane_flexible(tmp_path_factory):
    return _write_plane(tmp_path_factory.mktemp("plane_flex"), "plane_flex", flexible=True)


def _col(name, fn):
    return Column(name, name, False, lambda r, kfs: np.stack([fn(r, int(k)) for k in kfs]).astype(np.float32))


def _gt(r, k):
    return r.ground_truth_heightmap(k).elevation


THETA = np.radians(8.0)


def _tilted(r, k):
    hm = r.ground_truth_heightmap(k)
    X, Y = hm.cell_centers()
    return np.where(hm.elevation < 0.3, hm.elevation + np.tan(THETA) * Y, hm.elevation)


# ------------------------------------------------------------------------------------- metrics
def test_rms_heightmap_errors_and_error_table_by_hand():
    pred = np.array([[[0.0, 1.0], [0.2, 0.0]], [[0.5, 0.5], [0.5, 0.5]]])
    gt = np.array([[[0.1, 0.9], [np.nan, 0.29]], [[0.31, 0.0], [0.2, np.nan]]])
    errs, per = heightmap_errors(pred, gt)  # cells with gt < 0.3: (0,0,0) (0,1,1) (1,0,1) (1,1,0)
    np.testing.assert_allclose(sorted(errs), sorted([-0.1, -0.29, 0.5, 0.3]))
    np.testing.assert_allclose(per, [np.sqrt((0.01 + 0.0841) / 2), np.sqrt((0.25 + 0.09) / 2)])
    pose = {"a": {"err": np.array([[0.1, 0.0, 1.0], [0.3, 0.2, -1.0], [np.nan, 0.4, 2.0]]),
                  "measured": np.array([True, False, True])}}
    maps = {"a": {"err": [np.array([3.0, 4.0]), np.array([1.0])], "measured": np.array([False, True])}}
    blocks, counts = error_table(["a", "b"], pose, maps)
    assert blocks["all"]["roll"]["a"] == pytest.approx(np.sqrt((0.01 + 0.09) / 2))  # NaN left out
    assert blocks["measured"]["z"]["a"] == pytest.approx(np.sqrt((1 + 4) / 2))
    assert blocks["all"]["heightmap"]["a"] == pytest.approx(np.sqrt(26 / 3))
    assert blocks["measured"]["heightmap"]["a"] == pytest.approx(1.0)
    assert counts["measured"]["a"] == {"frames": 2, "keyframes": 1} and counts["all"]["a"] == {"frames": 3, "keyframes": 2}
    assert blocks["all"]["roll"]["b"] is None and counts["all"]["b"] == {}
    assert rms([]) is None


def _brute_force_measured(known, poses, robot, res, center):
    """Nearest cell centre by exhaustive search (Chebyshev distance <= res / 2 means inside)."""
    H, W = known.shape
    ci = center[0] + (np.arange(H) - (H - 1) / 2) * res
    cj = center[1] + (np.arange(W) - (W - 1) / 2) * res
    out = []
    for x, y, z, roll, pitch, yaw in poses:
        cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ok = True
        for p in robot.points:
            q = Rz @ Ry @ Rx @ p + [x, y, z]
            i, j = int(np.argmin(np.abs(ci - q[0]))), int(np.argmin(np.abs(cj - q[1])))
            inside = abs(ci[i] - q[0]) <= res / 2 + 1e-9 and abs(cj[j] - q[1]) <= res / 2 + 1e-9
            ok &= inside and bool(known[i, j])
        out.append(ok)
    return np.array(out)


def test_footprint_measured_on_a_hand_made_mask():
    robot = load_robot("kkt_reference")  # 9 x 7 points at 0.1 m: x in [-0.4, 0.4], y in [-0.3, 0.3]
    e = np.zeros((21, 21), np.float32)  # centres on multiples of 0.1 m, -1.0 .. 1.0
    e[14, 13] = np.nan  # cell centre (0.4, 0.3): the robot's front-left corner point at yaw 0
    hm = Heightmap({"elevation": e}, 0.1, (0.0, 0.0), "base_link")
    poses = np.array([
        [0.0, 0.0, 0.1, 0.0, 0.0, 0.0],          # corner point over the hole
        [0.0, 0.0, 0.1, 0.0, 0.0, np.pi / 2],    # turned: (0.4, 0.3) -> (-0.3, 0.4); the hole is free
        [-0.1, 0.0, 0.1, 0.0, 0.0, 0.0],         # moved back one cell: the hole is ahead of the robot
        [0.5, 0.0, 0.1, 0.0, 0.0, 0.0],          # front points at x = 0.9: inside, hole is under (−0.1, 0.3)
        [0.7, 0.0, 0.1, 0.0, 0.0, 0.0],          # front points at x = 1.1: off the map
        [0.03, 0.02, 0.1, 0.05, -0.04, 0.02],    # a small offset and tilt: still over the hole
    ])
    expect = np.array([False, True, True, False, False, False])
    got = footprint_measured(hm, poses, robot)
    np.testing.assert_array_equal(got, expect)
    np.testing.assert_array_equal(_brute_force_measured(np.isfinite(e), poses, robot, 0.1, (0.0, 0.0)), expect)
    rng = np.random.default_rng(3)
    e2 = np.where(rng.random((21, 21)) < 0.03, np.nan, 0.0)
    hm2 = Heightmap({"elevation": e2}, 0.1, (0.05, -0.02), "base_link")
    p2 = np.column_stack([rng.uniform(-0.6, 0.6, (40, 2)), np.full(40, 0.1), rng.uniform(-0.2, 0.2, (40, 2)), rng.uniform(-3, 3, 40)])
    np.testing.assert_array_equal(footprint_measured(hm2, p2, robot),
                                  _brute_force_measured(np.isfinite(e2), p2, robot, 0.1, (0.05, -0.02)))


def test_poses_in_keyframe_frames_and_measured_frames(plane):
    r = SessionReader(plane)
    rel, kf_of, src = poses_in_keyframe_frames(r, truth=True)
    assert src == "truth" and kf_of.tolist() == [0, 0, 0, 1, 1, 1]
    for f in range(6):
        kf_frame = KF_FRAMES[kf_of[f]]
        np.testing.assert_allclose(rel[f, :2], _rel_xy(f, kf_frame), atol=1e-12)
        assert rel[f, 2] == pytest.approx(-DZ_REC) and abs(rel[f, 5]) < 1e-12
    rec, _, src = poses_in_keyframe_frames(r, truth=False)
    assert src == "recorded" and rec[:, 2] == pytest.approx(np.zeros(6))
    assert measured_frames(r, truth=True).tolist() == [True] * 5 + [False]
    assert measured_frames(r, frames=[0, 5], truth=True).tolist() == [True, False, False, False, False, False]


# ------------------------------------------------------------------------------ the evaluation
def test_evaluation_on_planes_matches_the_analytic_poses(plane):
    cols = [_col("exact", _gt), _col("offset", lambda r, k: _gt(r, k) + 0.05), _col("tilted", _tilted)]
    res = evaluate_session(plane, cols, tol=1e-5)
    assert res["terrain"] == "rigid" and res["reference"] == "ground_truth" and res["pose_source"] == "truth"
    assert res["n_frames"] == 6 and res["n_measured_frames"] == 5 and res["n_measured_keyframes"] == 1
    b, c = res["blocks"], res["counts"]
    for row in ("roll", "pitch", "z", "heightmap"):
        assert b["all"][row]["exact"] < 2e-4, row
    assert b["all"]["z"]["offset"] == pytest.approx(0.05, abs=2e-4)
    assert b["all"]["roll"]["offset"] < 2e-4 and b["all"]["pitch"]["offset"] < 2e-4
    assert b["all"]["heightmap"]["offset"] == pytest.approx(0.05, abs=1e-6)  # the wall (1 m) is left out
    assert b["measured"]["heightmap"]["offset"] == pytest.approx(0.05, abs=1e-6)
    # tilted plane z = tan(theta) y (map frame): roll theta, pitch 0, z = h(x, y) + 0.1 / cos(theta)
    assert b["all"]["roll"]["tilted"] == pytest.approx(THETA, abs=5e-4)
    assert b["all"]["pitch"]["tilted"] < 5e-4
    ez = [np.tan(THETA) * _rel_xy(f, KF_FRAMES[f // 3])[1] + 0.1 / np.cos(THETA) - 0.1 for f in range(6)]
    assert b["all"]["z"]["tilted"] == pytest.approx(np.sqrt(np.mean(np.square(ez))), abs=5e-4)
    assert b["measured"]["z"]["tilted"] == pytest.approx(np.sqrt(np.mean(np.square(ez[:5]))), abs=5e-4)
    H = np.tan(THETA) * Heightmap.zeros((G, G), RES).cell_centers()[1]
    keep = np.ones((G, G), bool)
    keep[:4, :4] = False
    assert b["all"]["heightmap"]["tilted"] == pytest.approx(np.sqrt(np.mean(H[keep] ** 2)), rel=1e-5)
    assert c["measured"]["tilted"] == {"frames": 5, "keyframes": 1} and c["all"]["tilted"] == {"frames": 6, "keyframes": 2}
    assert res["converged"] == {"exact": 1.0, "offset": 1.0, "tilted": 1.0} and res["failed"]["exact"] == 0


def test_flexible_run_is_scored_against_the_true_support(plane_flexible):
    res = evaluate_session(plane_flexible, [_col("gt", _gt)], keyframes=1)
    assert res["terrain"] == "flexible" and res["reference"] == "truth_support"
    assert res["flexible_fraction"] == pytest.approx(41 * 21 / (41 * 41 - 16), rel=1e-9)  # columns 20..40 lowered; wall left out
    r = SessionReader(plane_flexible)
    gt, sup = _gt(r, 0), r.truth_support_heightmap(0).elevation
    m = sup < 0.3
    assert res["blocks"]["all"]["heightmap"]["gt"] == pytest.approx(np.sqrt(np.mean((gt - sup)[m] ** 2)), rel=1e-5)
    assert evaluate_session(plane_flexible, [_col("gt", _gt)], keyframes=1, terrain="rigid")["blocks"]["all"]["heightmap"]["gt"] < 1e-6


def test_flexible_needs_a_support_layer(plane):
    with pytest.raises(ValueError, match="true support layer"):
        evaluate_session(plane, [_col("gt", _gt)], keyframes=1, terrain="flexible")
    with pytest.raises(ValueError, match="terrain"):
        evaluate_session(plane, [_col("gt", _gt)], terrain="soft")


def test_select_keyframes():
    assert select_keyframes(7).tolist() == list(range(7))
    assert select_keyframes(7, 3).tolist() == [0, 3, 6]
    assert select_keyframes(2, 5).tolist() == [0, 1]
    with pytest.raises(ValueError, match="keyframes"):
        select_keyframes(7, 0)


def test_evaluate_support_pools_sessions_into_tables(plane, plane_flexible):
    res = evaluate_support([], [plane, plane_flexible], keyframes=1)
    assert res["columns"] == ["li"]
    assert res["tables"]["rigid"]["sessions"] == ["plane"] and res["tables"]["flexible"]["sessions"] == ["plane_flex"]
    json.dumps(res)
    txt = format_text(res)
    assert "I: li" in txt and "II: li" in txt and "roll [deg]" in txt
    md = format_markdown(res)
    assert md.startswith("| block | error | I: li | II: li |")
    res = evaluate_support([], [plane, plane_flexible], keyframes=1, include_li=False, oracles=True)
    assert res["columns"] == ["ground_truth", "truth_support"]
    rigid, flex = res["tables"]["rigid"]["blocks"]["all"], res["tables"]["flexible"]["blocks"]["all"]
    assert rigid["heightmap"]["ground_truth"] == 0.0 and rigid["z"]["ground_truth"] < 2e-3
    assert rigid["heightmap"]["truth_support"] is None  # the rigid plane has no support layer: skipped
    assert flex["heightmap"]["truth_support"] == 0.0 and flex["heightmap"]["ground_truth"] > 0.1


# ---------------------------------------------------------------------------------------- CLI
def _app():
    from terrainstudio.cli import app

    return app


def test_cli_li_on_indoor_obstacles(repo_root):
    run = CliRunner().invoke
    data = str(repo_root / "sample_data" / "indoor_obstacles")
    res = run(_app(), ["evaluate", "support", "--data", data, "--keyframes", "2", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert out["columns"] == ["li"] and out["tables"]["flexible"] is None
    t = out["tables"]["rigid"]
    assert t["sessions"] == ["indoor_obstacles"] and t["reference"] == "ground_truth"
    assert set(t["blocks"]) == {"measured", "all"} and set(t["blocks"]["all"]) == {"roll", "pitch", "z", "heightmap"}
    assert t["counts"]["measured"]["li"]["frames"] > 0  # measured is no longer always empty
    assert all(t["blocks"]["all"][row]["li"] is not None for row in ("roll", "pitch", "z", "heightmap"))
    res = run(_app(), ["evaluate", "support", "--data", data, "--keyframes", "2"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    head = next(n for n, l in enumerate(lines) if l.startswith("block"))
    assert lines[head].split() == ["block", "error", "I:", "li"]
    rows = lines[head + 1 : head + 13]  # columns: block (8 wide), error (13 wide), li
    assert [l[:8].strip() for l in rows] == ["measured"] + [""] * 5 + ["all"] + [""] * 5
    assert [l[10:23].strip() for l in rows] == ["roll [deg]", "pitch [deg]", "z [m]", "heightmap [m]", "frames", "keyframes"] * 2
    assert int(rows[4].split()[-1]) > 0 and int(rows[10].split()[-1]) == 100  # measured / all frames
    res = run(_app(), ["evaluate", "support", "--data", data, "--keyframes", "1", "--markdown"])
    assert res.exit_code == 0 and "| **measured** | roll [deg] |" in res.stdout


def _checkpoint(path, robot="tracked_flippers", features=()):
    import torch

    from terrainstudio.learn.checkpoint import ModelCard, save_checkpoint
    from terrainstudio.learn.support.networks import RIGID_ARCH, SOFT_ARCH, RigidTerrainNet, SoftTerrainNet

    torch.manual_seed(0)
    C = 2 + len(features)
    if features:
        net, arch, method = SoftTerrainNet(C, 4, 4), {"name": SOFT_ARCH, "kwargs": {"in_channels": C, "width": 4, "soft_width": 4}}, "r+kkt soft"
    else:
        net, arch, method = RigidTerrainNet(2, width=4), {"name": RIGID_ARCH, "kwargs": {"in_channels": 2, "width": 4}}, "r"
    card = ModelCard(name=path.name, task="support", method=method, robot=robot, architecture=arch,
                     input_channels=["height", "known", *features], data=[], config={}, git_commit=None, metrics={},
                     train_time_s=0.0, n_parameters=0, weights_sha256="", created="",
                     extra={"kind": "soft" if features else "rigid"})
    return save_checkpoint(path, net, card)


def test_a_soft_model_is_skipped_on_a_run_without_features(tmp_path, repo_root):
    feats = SessionReader(repo_root / "sample_data" / "outdoor_flexible").feature_names
    soft = _checkpoint(tmp_path / "soft", features=tuple(feats))
    res = evaluate_support([soft], [repo_root / "sample_data" / "indoor_obstacles"], keyframes=1)
    assert res["methods"]["soft"]["soft"] and res["methods"]["soft"]["method"] == "r+kkt"
    assert res["tables"]["rigid"]["blocks"]["all"]["heightmap"]["soft"] is None
    assert res["tables"]["rigid"]["blocks"]["all"]["heightmap"]["li"] is not None
    assert "visual feature channels" in res["sessions"][0]["skipped"]["soft"]
    assert "soft not evaluated on indoor_obstacles" in format_text(res)


def test_cli_with_a_checkpoint_and_bad_input(tmp_path, repo_root):
    run = CliRunner().invoke
    data = str(repo_root / "sample_data" / "indoor_obstacles")
    good = _checkpoint(tmp_path / "models" / "tiny_r")
    import shutil

    # a folder of checkpoints like models/ holds other tasks' models too: they are left out
    shutil.copytree(repo_root / "models" / "holds_svm", tmp_path / "models" / "holds_svm")
    res = run(_app(), ["evaluate", "support", str(tmp_path / "models"), "--data", data, "--keyframes", "1", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert out["columns"] == ["li", "tiny_r"] and out["methods"]["tiny_r"]["method"] == "r"
    assert out["tables"]["rigid"]["blocks"]["all"]["heightmap"]["tiny_r"] is not None

    def bad(args, match):
        res = run(_app(), ["evaluate", "support", *args, "--data", data, "--keyframes", "1"])
        assert res.exit_code == 1, res.output
        assert "Traceback" not in res.output and (res.exception is None or isinstance(res.exception, SystemExit))
        assert match in res.output, res.output

    bad([str(_checkpoint(tmp_path / "quad", robot="quadruped"))], "trained for robot 'quadruped'")
    bad([str(tmp_path / "models" / "holds_svm")], "is a 'holds' model, not 'support'")  # named: an error
    broken = tmp_path / "broken"
    shutil.copytree(good, broken)
    (broken / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    bad([str(broken)], "corrupted")
    card = json.loads((broken / "card.json").read_text())  # the card agrees with the broken file
    import hashlib

    card["weights_sha256"] = hashlib.sha256((broken / "model.safetensors").read_bytes()).hexdigest()
    (broken / "card.json").write_text(json.dumps(card))
    bad([str(broken)], "not a valid safetensors file")
    bad([str(tmp_path / "nothing")], "not found")
    # a session without keyframes
    with SessionWriter(tmp_path / "data", "bare", robot="tracked_flippers") as w:
        w.set_frames(np.arange(5, dtype=np.int64) * 100_000_000, np.zeros((5, 6)))
    res = run(_app(), ["evaluate", "support", "--data", str(tmp_path / "data" / "bare")])
    assert res.exit_code == 1 and "has no keyframes" in res.output and "Traceback" not in res.output
    res = run(_app(), ["evaluate", "support", "--data", data, "--keyframes", "x"])
    assert res.exit_code == 2 and "--keyframes" in res.output
