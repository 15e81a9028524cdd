"""Depth images from bags: 16UC1 / 32FC1 / compressedDepth, aligned to the colour camera or
registered into it, depth-only cameras; the registration and the time matching on their own."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.sessions import SessionReader, validate_session
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.bag import BagImportConfig, _DepthMatcher, import_bag, inspect_bag
from terrainstudio.sessions.importers.geometry import invert, register_depth, transform_from_pose
from terrainstudio.sessions.importers.rosmsg import compressed_depth_to_depth
from terrainstudio.testing.synthetic_bag import CAMERA_POSE, DEPTH_CAMERA_POSE, write_synthetic_bag

QA = 100.0 * 101.0  # compressed_depth_image_transport's inverse-depth quantisation (32FC1)


def _import(tmp_path, kind, camera="aligned", fmt="ros1", **cfg):
    path = tmp_path / ("run.bag" if fmt == "ros1" else "run")
    truth = write_synthetic_bag(path, fmt, duration_s=1.2, cloud_points=200, depth=kind, depth_camera=camera)
    out = import_bag(path, tmp_path / "s", BagImportConfig(name="d", **cfg))
    return truth, out


@pytest.mark.parametrize("kind,fmt", [("16UC1", "ros1"), ("32FC1", "ros2"), ("compressed16", "mcap"), ("compressed32", "ros1")])
def test_aligned_depth_roundtrip(tmp_path, kind, fmt):
    truth, out = _import(tmp_path, kind, fmt=fmt)
    assert [p.message for p in validate_session(out)] == []
    r = SessionReader(out)
    assert sorted(r.cameras) == ["front", "rear"]
    src = r.manifest["source"]["counts"]["depth"]["front"]
    assert src["mode"] == "aligned" and src["matched"] == len(truth.depth_front) and src["without_depth"] == 0
    assert r.depth("rear", 0) is None  # the other camera has no depth
    assert not any("depth" in w for w in r.manifest["source"]["warnings"])
    for m, want in enumerate(truth.depth_front):
        np.testing.assert_array_equal(r.image("front", m), truth.images[m])  # colour untouched
        got = r.depth("front", m)
        assert got.shape == want.shape and got.dtype == np.float32
        if kind == "compressed32":  # inverse-depth quantisation: error ~ d^2 / A, nothing beyond 10 m
            known = np.isfinite(want) & (want < 9.9)
            assert np.isfinite(got[known]).all() and not np.isfinite(got[~np.isfinite(want)]).any()
            assert np.all(np.abs(got[known] - want[known]) <= want[known] ** 2 / QA + 1e-3)
        else:
            np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
            k = np.isfinite(want)
            assert np.abs(got[k] - want[k]).max() <= 0.0005 + 1e-6  # stored in millimetres
            assert k.mean() > 0.3  # the ground fills the lower half of the view


def test_registered_depth(tmp_path):
    """A depth camera 5 cm to the left with other intrinsics, re-projected into the colour camera."""
    truth, out = _import(tmp_path, "32FC1", camera="separate", depth_pairs={"/depth_cam/image_raw": "/front/image_raw"})
    r = SessionReader(out)
    assert sorted(r.cameras) == ["front", "rear"]
    assert r.manifest["source"]["counts"]["depth"]["front"]["mode"] == "registered"
    for m, want in enumerate(truth.depth_front):
        got = r.depth("front", m)
        both = np.isfinite(got) & np.isfinite(want)
        assert both.sum() > 0.6 * np.isfinite(want).sum()  # lower-resolution depth leaves holes
        # no depth in the sky (but next to the 20 m cut-off, where a ray half a pixel away still hits)
        sky = got[~np.isfinite(want)]
        assert np.all(~np.isfinite(sky) | (sky > 15.0))
        # a splatted point lands within half a pixel of its ray: error within the depth change
        # over ~0.7 px (+ the millimetre storage)
        gy, gx = np.gradient(np.where(np.isfinite(want), want, np.nan))
        bound = 0.75 * (np.abs(gx) + np.abs(gy)) + 2e-3
        ok = both & np.isfinite(bound)
        assert np.mean(np.abs(got[ok] - want[ok]) <= bound[ok]) > 0.97


def test_depth_only_camera(tmp_path):
    """A depth stream with no colour partner becomes its own camera (grey picture + depth)."""
    truth, out = _import(tmp_path, "16UC1", camera="separate")
    r = SessionReader(out)
    assert sorted(r.cameras) == ["depth_cam", "front", "rear"]
    assert any("/depth_cam/image_raw: depth images without a colour camera" in w for w in r.manifest["source"]["warnings"])
    np.testing.assert_allclose(r.camera("depth_cam").K, truth.K_depth)  # its own CameraInfo
    T = r.camera("depth_cam").T_base_camera
    np.testing.assert_allclose(T, transform_from_pose(np.array(DEPTH_CAMERA_POSE)), atol=1e-9)
    for m, want in enumerate(truth.depth_written):
        got = r.depth("depth_cam", m)
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
        k = np.isfinite(want)
        assert np.abs(got[k] - want[k]).max() <= 0.0005 + 1e-6
        rgb = r.image("depth_cam", m)
        assert (rgb[..., 0] == rgb[..., 1]).all() and (rgb[~k] == 0).all() and rgb[k].max() > 100


def test_inspect_reports_depth_encoding(tmp_path):
    path = tmp_path / "run.bag"
    write_synthetic_bag(path, "ros1", duration_s=0.6, cloud_points=100, depth="16UC1")
    by = {t["topic"]: t for t in inspect_bag(path)["topics"]}
    assert by["/front/depth/image_raw"]["encoding"] == "16UC1" and by["/front/depth/image_raw"]["role"] == "image"
    assert by["/front/image_raw"]["encoding"] == "rgb8" and by["/rear/image_raw/compressed"]["encoding"] == "png"


def test_bad_depth_pairs_and_codec(tmp_path):
    path = tmp_path / "run.bag"
    write_synthetic_bag(path, "ros1", duration_s=0.6, cloud_points=100, depth="16UC1")
    with pytest.raises(ImporterError, match=r"depth_pairs\./front/image_raw: expected a depth image topic"):
        import_bag(path, tmp_path / "s", BagImportConfig(depth_pairs={"/front/image_raw": "/rear/image_raw/compressed"}))
    with pytest.raises(ImporterError, match=r"depth_pairs\./front/depth/image_raw: expected a colour image topic"):
        import_bag(path, tmp_path / "s", BagImportConfig(depth_pairs={"/front/depth/image_raw": "/nope"}))
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())

    class Msg:
        format = "32FC1; compressedDepth rvl"
        data = np.zeros(40, np.uint8)

    with pytest.raises(ImporterError, match="rvl codec is not supported"):
        compressed_depth_to_depth(Msg(), "/d")
    Msg.format = "16UC1; compressedDepth png"
    Msg.data = np.zeros(8, np.uint8)
    with pytest.raises(ImporterError, match="12-byte compressedDepth header"):
        compressed_depth_to_depth(Msg(), "/d")


# ------------------------------------------------------------------------- registration alone
def _brute_register(depth, K_d, K_c, T_cd, shape):
    out = np.full(shape, np.nan)
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            z = depth[v, u]
            if not np.isfinite(z):
                continue
            p = T_cd[:3, :3] @ np.array([(u - K_d[0, 2]) / K_d[0, 0] * z, (v - K_d[1, 2]) / K_d[1, 1] * z, z]) + T_cd[:3, 3]
            if p[2] <= 1e-6:
                continue
            uc = int(np.floor(K_c[0, 0] * p[0] / p[2] + K_c[0, 2] + 0.5))
            vc = int(np.floor(K_c[1, 1] * p[1] / p[2] + K_c[1, 2] + 0.5))
            if 0 <= uc < shape[1] and 0 <= vc < shape[0] and not (out[vc, uc] <= p[2]):
                out[vc, uc] = p[2]
    return out


def test_register_depth_against_a_loop_and_identity():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 4.0, (20, 30)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    K_d = np.array([[25.0, 0, 14.5], [0, 25.0, 9.5], [0, 0, 1]])
    K_c = np.array([[30.0, 0, 16.0], [0, 31.0, 12.0], [0, 0, 1]])
    T_cd = transform_from_pose(np.array([0.05, -0.02, 0.01, 0.02, -0.03, 0.05]))
    got = register_depth(depth, K_d, K_c, T_cd, (24, 33))
    np.testing.assert_allclose(got, _brute_register(depth, K_d, K_c, T_cd, (24, 33)), atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(register_depth(depth, K_d, K_d, np.eye(4), depth.shape), depth)
    # the synthetic bag's two cameras: optical frames 5 cm apart along the colour camera's x
    T = invert(transform_from_pose(np.array(CAMERA_POSE))) @ transform_from_pose(np.array(DEPTH_CAMERA_POSE))
    np.testing.assert_allclose(T[:3, 3], [-0.05, 0, 0], atol=1e-12)


def test_depth_matcher_nearest_within_tolerance_in_order():
    ms = 1_000_000
    m = _DepthMatcher(20 * ms, lambda d: d)
    out = []
    # depth at 0, 33, 66, ... ms; colour at 5, 40, 200 (no depth within 20 ms), 231 ms
    colour = [(0, 5), (1, 40), (2, 200), (3, 231)]
    depth_t = [0, 33, 66, 99, 233, 266]
    events = sorted([(t, "c", k) for k, t in colour] + [(t, "d", None) for t in depth_t], key=lambda e: e[0])
    for t, kind, k in events:
        if kind == "c":
            out += m.add_colour(k, t * ms, "f", np.full((1, 1, 3), k, np.uint8))
        else:
            out += m.add_depth(t * ms, np.full((1, 1), float(t), np.float32))
    out += m.flush()
    assert [o[0] for o in out] == [0, 1, 2, 3]  # in order
    got = [None if o[4] is None else float(o[4][0, 0]) for o in out]
    assert got == [0.0, 33.0, None, 233.0]
    assert (m.matched, m.unmatched) == (3, 1)
    assert len(m.depths) <= 2  # old depth images are dropped as the streams move on
