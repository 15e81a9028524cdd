"""Rerun recordings of a session, written in strict mode and read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from terrainstudio.core.heightmap import Heightmap  # noqa: E402
from terrainstudio.core.rotations import rpy_to_matrix  # noqa: E402
from terrainstudio.viz.rerun_colormap import colorize, colormap_lut, map_picture_view  # noqa: E402
from terrainstudio.viz.rerun_log import (  # noqa: E402
    G,
    RerunLogConfig,
    build_blueprint,
    cost_of_transport,
    heightmap_mesh,
    log_session,
    parse_frames,
)
from terrainstudio.viz.rerun_sources import load_labels, load_predictions  # noqa: E402
from terrainstudio.testing.rerun_testdata import write_rerun_test_session  # noqa: E402

SESSION_ID = "rerun_test"
RANGE = (12, 71)
TRANSITIONS = [(0, 1), (20, 3), (50, 5), (75, 2)]  # the one at 75 lies outside RANGE
TINY = "tiny_model"  # a map method registered by the test (like a learned model of models/)
# the pose method's results per map source: (frame step, roll, pitch, z offsets) of the cached predictions
POSE_OFFSETS = {"li": (2, 0.01, -0.02, 0.05), TINY: (3, -0.03, 0.015, -0.04)}


@pytest.fixture(autouse=True)
def strict_mode():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


@pytest.fixture(scope="module")
def cached(tmp_path_factory) -> SimpleNamespace:
    """The session, its labels and cached predictions of two map methods (li and TINY) and of the
    pose method on both (written through the real infer cache); the stored arrays."""
    d = tmp_path_factory.mktemp("rerun_data")
    write_rerun_test_session(d, SESSION_ID, n_frames=80, keyframe_every=10, image_every=5)
    from terrainstudio.labels.store import LabelStore
    from terrainstudio.sessions.reader import SessionReader

    reader = SessionReader(d / SESSION_ID)
    store = LabelStore(d / "labels.sqlite")
    for f, c in TRANSITIONS:
        store.insert_transition(SESSION_ID, f, int(reader.timestamps[f]), c, None)
    # a painted foothold stroke on image 4 of the front camera (the holds tables of the same store)
    from terrainstudio.labels.holds_store import HoldStore

    cam = reader.camera("front")
    HoldStore(store).add_stroke(SESSION_ID, "front", 4, (cam.height, cam.width), "brush", 1, 3.0, [[10, 10], [30, 20]])
    # terrain labels propagated into the images by the labels package (derived/labels/masks/...)
    from terrainstudio.labels.propagate import propagate

    propagate(reader, store.transitions(SESSION_ID), out_dir=d / SESSION_ID / "derived" / "labels", progress=False)
    # cached predictions, written by the infer cache itself with registered methods
    from terrainstudio.infer.cache import ResultCache
    from terrainstudio.infer.registry import InferenceMethod, get_method, register_method, unregister_method

    li, pose = get_method("li"), get_method("pose")
    tiny = InferenceMethod(name=TINY, version="3", kind="map", title="test map method", run_keyframes=lambda ctx: None)
    cache = ResultCache(reader)
    K = len(reader.keyframe_indices)
    gt = np.stack([reader.ground_truth_heightmap(k).elevation for k in range(K)])
    ramp = 0.004 * np.arange(gt.shape[1])[:, None]  # varies along x
    stored = SimpleNamespace(path=d, maps={}, poses={})
    stored.maps["li"] = (np.arange(0, K, 2), gt[::2] + 0.1)  # every other keyframe
    stored.maps[TINY] = (np.arange(K), (gt - 0.15 + ramp).astype(np.float32))
    register_method(tiny)
    try:
        # an older version of TINY, superseded by v3 (written later): never logged
        cache.store_maps(SimpleNamespace(name=TINY, version="2"), {}, np.arange(K), gt - 5.0)
        cache.store_maps(li, li.resolve_params(None), *stored.maps["li"])
        cache.store_maps(tiny, tiny.resolve_params(None), *stored.maps[TINY])
        poses = np.asarray(reader.poses)
        for src, (step, dr, dp, dz) in POSE_OFFSETS.items():
            idx = np.arange(0, reader.n_frames, step)
            values = {"roll": poses[idx, 3] + dr, "pitch": poses[idx, 4] + dp, "z": np.zeros(len(idx)),
                      "z_world": poses[idx, 2] + dz, "max_violation": np.zeros(len(idx))}
            cache.store_poses(pose, pose.resolve_params({"map": src}), idx, values)
            stored.poses[src] = (idx, values)
    finally:
        unregister_method(TINY)
    return stored


@pytest.fixture(scope="module")
def data_dir(cached) -> Path:
    return cached.path


@pytest.fixture(scope="module")
def reader(data_dir):
    from terrainstudio.sessions.reader import SessionReader

    return SessionReader(data_dir / SESSION_ID)


@pytest.fixture(scope="module")
def recording(data_dir, reader, tmp_path_factory):
    rr.set_strict_mode(True)
    try:
        out = tmp_path_factory.mktemp("rrd") / "run.rrd"
        labels = load_labels(data_dir / "labels.sqlite", SESSION_ID, reader)
        stages = []
        summary = log_session(reader, out, RerunLogConfig(frames=RANGE, with_derived=True), labels=labels,
                              progress=lambda s, d, t: stages.append((s, d, t)))
        return SimpleNamespace(path=out, summary=summary, rows=_read_rows(out), labels=labels, stages=stages)
    finally:
        rr.set_strict_mode(False)


def _read_rows(path: Path) -> dict[str, list[dict]]:
    """entity path -> rows (dicts of column name -> value), static rows marked with ``_static``."""
    rows: dict[str, list[dict]] = {}
    import pyarrow as pa

    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        cols = [c.cast(pa.int64()) if pa.types.is_timestamp(c.type) else c for c in rb.columns]  # exact ns
        for r in pa.RecordBatch.from_arrays(cols, names=rb.schema.names).to_pylist():
            r["_static"] = chunk.is_static
            rows.setdefault(chunk.entity_path, []).append(r)
    return rows


def _temporal(rows, entity, column):
    out = [r for r in rows.get(entity, []) if not r["_static"] and r.get(column) is not None]
    return sorted(out, key=lambda r: r["frame"])


def _argb_to_rgb(u32: int) -> tuple[int, int, int]:
    return (u32 >> 24) & 255, (u32 >> 16) & 255, (u32 >> 8) & 255


# ---------------------------------------------------------------------------------------- read back


def test_pose_at_frame_k_equals_session(recording, reader):
    rows = _temporal(recording.rows, "/world/robot", "Transform3D:translation")
    frames = [r["frame"] for r in rows]
    assert frames == list(range(*RANGE))
    poses = np.asarray(reader.poses)
    for r in rows:
        k = r["frame"]
        np.testing.assert_allclose(r["Transform3D:translation"][0], poses[k, :3], rtol=0, atol=1e-5)
        R = Rotation.from_quat(r["Transform3D:quaternion"][0]).as_matrix()  # scipy: xyzw, like rerun
        np.testing.assert_allclose(R, rpy_to_matrix(*poses[k, 3:]), atol=1e-6)
    # the time timeline is the duration since the session's first frame (issue 19: no 1970 dates)
    t = np.array([np.timedelta64(r["time"], "ns").astype(np.int64) for r in rows], np.int64)  # read back as timedelta (µs)
    ts = np.asarray(reader.timestamps)
    np.testing.assert_allclose(t, ts[RANGE[0] : RANGE[1]] - ts[0], rtol=0, atol=1000)


def test_number_of_images_equals_camera_frames_in_range(recording, reader):
    cf = np.asarray(reader.camera_frames("front"))
    expected = cf[(cf >= RANGE[0]) & (cf < RANGE[1])]
    assert len(expected) > 0 and len(expected) < len(cf)
    for sub, col in (("rgb", "EncodedImage:blob"), ("depth", "EncodedDepthImage:blob"), ("truth_class", "SegmentationImage:buffer"),
                     ("truth_holds", "SegmentationImage:buffer")):
        rows = _temporal(recording.rows, f"/world/robot/front/{sub}", col)
        assert [r["frame"] for r in rows] == expected.tolist(), sub
    assert recording.summary.images == {"front": len(expected)}


def test_images_decode_to_the_session_images(recording, reader):
    import cv2

    cf = np.asarray(reader.camera_frames("front"))
    rows = _temporal(recording.rows, "/world/robot/front/rgb", "EncodedImage:blob")
    depth_rows = _temporal(recording.rows, "/world/robot/front/depth", "EncodedDepthImage:blob")
    r, d = rows[1], depth_rows[1]
    m = int(np.nonzero(cf == r["frame"])[0][0])
    img = cv2.imdecode(np.frombuffer(bytes(r["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.abs(img.astype(int) - reader.image("front", m).astype(int)).mean() < 3.0  # JPEG
    dep = cv2.imdecode(np.frombuffer(bytes(d["EncodedDepthImage:blob"][0]), np.uint8), cv2.IMREAD_UNCHANGED)
    meter = d["EncodedDepthImage:meter"][0]
    dm = np.where(dep == 0, np.nan, dep / meter)
    np.testing.assert_allclose(dm, reader.depth("front", m), atol=1e-3, equal_nan=True)
    # extrinsics and intrinsics
    pin = [row for row in recording.rows["/world/robot/front"] if row.get("Pinhole:image_from_camera")]
    K = np.asarray(pin[0]["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # rerun stores column-major
    np.testing.assert_allclose(K, reader.camera("front").K, atol=1e-5)


def test_propagated_label_masks_are_segmentation_images(recording, reader, data_dir):
    import cv2

    cf = np.asarray(reader.camera_frames("front"))
    rows = _temporal(recording.rows, "/world/robot/front/labels", "SegmentationImage:buffer")
    mask_dir = data_dir / SESSION_ID / "derived" / "labels" / "masks" / "front"
    written = sorted(int(p.stem) for p in mask_dir.glob("*.png"))
    in_range = [m for m in written if RANGE[0] <= cf[m] < RANGE[1]]
    assert in_range and [r["frame"] for r in rows] == [int(cf[m]) for m in in_range]
    m = in_range[0]
    ref = cv2.imread(str(mask_dir / f"{m:06d}.png"), cv2.IMREAD_UNCHANGED)
    got = np.asarray(rows[0]["SegmentationImage:buffer"][0], np.uint8).reshape(ref.shape)
    np.testing.assert_array_equal(got, ref)


def test_painted_holds_are_segmentation_images(recording, reader, data_dir):
    from terrainstudio.labels.holds_store import HoldStore
    from terrainstudio.labels.store import LabelStore

    cf = np.asarray(reader.camera_frames("front"))
    rows = _temporal(recording.rows, "/world/robot/front/holds", "SegmentationImage:buffer")
    assert [r["frame"] for r in rows] == [int(cf[4])]
    mask, _ = HoldStore(LabelStore(data_dir / "labels.sqlite")).mask(SESSION_ID, "front", 4)
    got = np.asarray(rows[0]["SegmentationImage:buffer"][0], np.uint8).reshape(mask.shape)
    np.testing.assert_array_equal(got, mask)
    assert (mask == 1).sum() > 20
    ctx = [r for r in recording.rows["/world/robot/front/holds"] if r.get("AnnotationContext:context")]
    colors = {e["class_id"]: _argb_to_rgb(e["class_description"]["info"]["color"]) for e in ctx[0]["AnnotationContext:context"][0]}
    assert colors == {1: (0, 0, 255), 2: (0, 255, 0), 3: (255, 0, 0)}  # doc 004: foot blue, hand green, both red


def test_map_labels_are_the_propagated_label_map_on_each_keyframe_grid(recording, reader, data_dir):
    """``maps/labels`` (docs/RERUN.md): per keyframe, the class of the world label map
    (``derived/labels/label_map.npz``) under each robot-centric cell, seen from above like the other
    map pictures, decimated by the segmentation stride (2)."""
    from terrainstudio.core import rpy_to_matrix
    from terrainstudio.core.grid import axis_centers

    z = np.load(data_dir / SESSION_ID / "derived" / "labels" / "label_map.npz")
    lab, res, centre = np.asarray(z["label"]), float(z["resolution"]), np.asarray(z["center"], float)
    origin = centre - np.asarray(lab.shape) * res / 2.0
    g = reader.keyframe_grid
    X, Y = np.meshgrid(axis_centers(g["shape"][0], g["resolution"], g["center"][0]),
                       axis_centers(g["shape"][1], g["resolution"], g["center"][1]), indexing="ij")
    kfi = np.asarray(reader.keyframe_indices)
    in_range = [kf for kf, f in enumerate(kfi) if RANGE[0] <= f < RANGE[1]]
    rows = _temporal(recording.rows, "/maps/labels", "SegmentationImage:buffer")
    assert [r["frame"] for r in rows] == [int(kfi[kf]) for kf in in_range]
    n_labelled = 0
    for kf, row in zip(in_range, rows):
        p = np.asarray(reader.poses[int(kfi[kf])], float)
        w = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], -1) @ rpy_to_matrix(0.0, 0.0, p[5]).T + [p[0], p[1], 0.0]
        ij = np.floor((w[:, :2] - origin) / res).astype(int)
        ok = (ij >= 0).all(1) & (ij[:, 0] < lab.shape[0]) & (ij[:, 1] < lab.shape[1])
        want = np.zeros(X.size, np.uint8)
        want[ok] = lab[ij[ok, 0], ij[ok, 1]]
        ref = map_picture_view(want.reshape(X.shape))[::2, ::2]
        got = np.asarray(row["SegmentationImage:buffer"][0], np.uint8).reshape(ref.shape)
        np.testing.assert_array_equal(got, ref)
        n_labelled += int((got > 0).sum())
    assert n_labelled > 50  # the propagated labels are there, not an empty mask


def test_labelled_footholds_are_class_points(recording, data_dir):
    z = np.load(data_dir / SESSION_ID / "derived" / "labels" / "footholds.npz")
    rows = [r for r in recording.rows["/world/labels/footholds"] if r.get("Points3D:positions")]
    np.testing.assert_allclose(np.asarray(rows[0]["Points3D:positions"]), z["center"], atol=1e-5)
    assert rows[0]["Points3D:class_ids"] == z["class_id"].tolist()
    assert set(z["class_id"].tolist()) == {1, 3, 5}  # the transitions' classes (asphalt, grass, sand) reach the footholds


def test_each_label_class_colour_is_in_the_annotation_context(recording, data_dir):
    from terrainstudio.labels.store import LabelStore

    ctx = [r for r in recording.rows["/"] if r.get("AnnotationContext:context")]
    assert ctx, "no annotation context at the root"
    entries = {e["class_id"]: e["class_description"]["info"] for e in ctx[0]["AnnotationContext:context"][0]}
    classes = LabelStore(data_dir / "labels.sqlite").classes()
    assert len(classes) >= 5
    for c in classes:
        info = entries[c.id]
        assert info["label"] == c.name
        want = tuple(int(c.color.lstrip("#")[i : i + 2], 16) for i in (0, 2, 4))
        assert _argb_to_rgb(info["color"]) == want, c.name


def test_truth_class_context_uses_material_colours(recording, reader):
    from terrainstudio.sessions.simulate.materials import MATERIALS

    ctx = [r for r in recording.rows["/world/robot/front/truth_class"] if r.get("AnnotationContext:context")]
    entries = {e["class_id"]: e["class_description"]["info"] for e in ctx[0]["AnnotationContext:context"][0]}
    for cid in (1, 2, 3, 6):
        assert entries[cid]["label"] == MATERIALS[cid].name
        assert _argb_to_rgb(entries[cid]["color"]) == tuple(MATERIALS[cid].color)


def test_transitions_are_text_log_entries(recording):
    rows = _temporal(recording.rows, "/log/transitions", "TextLog:text")
    # the class in force at the range start (from frame 0), then those inside the range
    assert [r["frame"] for r in rows] == [RANGE[0], 20, 50]
    assert [r["TextLog:text"][0] for r in rows] == [f"frame {RANGE[0]}: asphalt", "frame 20: grass", "frame 50: sand"]
    truth = _temporal(recording.rows, "/log/truth_transitions", "TextLog:text")
    assert truth and truth[0]["frame"] == RANGE[0]


def _series(rows, entity) -> np.ndarray:
    got = _temporal(rows, entity, "Scalars:scalars")
    assert [r["frame"] for r in got] == list(range(*RANGE)), entity
    return np.array([r["Scalars:scalars"][0] for r in got])


def test_every_pose_source_its_predictions_and_errors(recording, reader, cached):
    assert recording.summary.with_predictions
    assert recording.summary.pose_sources == ["li", TINY]
    poses = np.asarray(reader.poses)
    frames = np.arange(*RANGE)
    for src, (idx, values) in cached.poses.items():
        step, dr, dp, dz = POSE_OFFSETS[src]
        predicted = np.isin(frames, idx)
        at = np.searchsorted(idx, frames[predicted])  # rows of the stored arrays
        assert 0 < predicted.sum() < len(frames)
        for entity, want in ((f"/plots/attitude/roll/predicted/{src}", np.degrees(values["roll"][at])),
                             (f"/plots/attitude/pitch/predicted/{src}", np.degrees(values["pitch"][at])),
                             (f"/plots/z/predicted/{src}", values["z_world"][at]),
                             (f"/plots/error/{src}/roll", np.degrees(values["roll"][at] - poses[frames[predicted], 3])),
                             (f"/plots/error/{src}/pitch", np.degrees(values["pitch"][at] - poses[frames[predicted], 4])),
                             (f"/plots/error/{src}/z", values["z_world"][at] - poses[frames[predicted], 2])):
            vals = _series(recording.rows, entity)
            np.testing.assert_allclose(vals[predicted], want, rtol=0, atol=1e-9, err_msg=entity)
            assert np.isnan(vals[~predicted]).all(), entity
        np.testing.assert_allclose(_series(recording.rows, f"/plots/error/{src}/roll")[predicted], np.degrees(dr), atol=1e-9)
        # the error magnitude: the angle between the predicted and the true base z axes (rotation matrices)
        mag = _series(recording.rows, f"/plots/error/{src}/magnitude")
        for k, j in zip(frames[predicted], at):
            up_pred = rpy_to_matrix(values["roll"][j], values["pitch"][j], poses[k, 5])[:, 2]
            up_gt = rpy_to_matrix(*poses[k, 3:])[:, 2]
            ref = np.degrees(np.arccos(np.clip(up_pred @ up_gt, -1.0, 1.0)))
            assert abs(mag[k - RANGE[0]] - ref) < 1e-4, (src, k)
        assert np.isnan(mag[~predicted]).all()
        traj = [r for r in recording.rows[f"/world/trajectory/predicted/{src}"] if r.get("LineStrips3D:strips")]
        np.testing.assert_allclose(np.asarray(traj[0]["LineStrips3D:strips"][0])[:, 2], values["z_world"][at], atol=1e-5)
    for old in ("/plots/error/roll", "/plots/z/predicted", "/maps/predicted_support", "/maps/support_error"):
        assert old not in recording.rows


def _picture(row) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(bytes(row["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)


def _legend_range(recording) -> tuple[float, float]:
    import re

    legend = [r for r in recording.rows["/maps/legend"] if r.get("TextDocument:text")][0]["TextDocument:text"][0]
    return tuple(float(v) for v in re.search(r"from (-?[\d.]+) m \(blue\) to (-?[\d.]+) m", legend).groups())


def test_every_map_method_its_layer_error_and_mesh(recording, reader, cached):
    assert recording.summary.map_methods == ["li", TINY]  # TINY once: only its newest version (v3)
    kff = np.asarray(reader.keyframe_indices)
    in_range = np.nonzero((kff >= RANGE[0]) & (kff < RANGE[1]))[0]
    for layer in ("sparse", "ground_truth", "truth_support", "predicted/li", f"predicted/{TINY}", "error/li", f"error/{TINY}"):
        rows = _temporal(recording.rows, f"/maps/{layer}", "EncodedImage:blob")
        assert [r["frame"] for r in rows] == kff[in_range].tolist(), layer
    lo, hi = _legend_range(recording)
    turbo, diverging = colormap_lut("turbo"), colormap_lut("diverging")
    mesh_seen = 0
    for m, (kfs, stack) in cached.maps.items():
        pics = {r["frame"]: r for r in _temporal(recording.rows, f"/maps/predicted/{m}", "EncodedImage:blob")}
        errs = {r["frame"]: r for r in _temporal(recording.rows, f"/maps/error/{m}", "EncodedImage:blob")}
        meshes = {r["frame"]: r for r in _temporal(recording.rows, f"/world/terrain/predicted/{m}", "Mesh3D:vertex_positions")}
        assert meshes, m
        for kf in in_range:
            f = int(kff[kf])
            hit = np.nonzero(kfs == kf)[0]
            if not len(hit):  # not predicted here: an all-black (unknown) picture and an empty mesh
                assert _picture(pics[f]).max() < 10 and _picture(errs[f]).max() < 10
                assert f not in meshes or len(meshes[f]["Mesh3D:vertex_positions"]) == 0
                continue
            h = stack[hit[0]]
            ref = colorize(map_picture_view(h), lo, hi, turbo)
            assert np.abs(_picture(pics[f]) - ref).mean() < 6.0, (m, kf)  # JPEG, rounded legend range
            truth = reader.truth_support_heightmap(int(kf)).elevation
            ref_err = colorize(map_picture_view(h - truth), -0.3, 0.3, diverging)
            assert np.abs(_picture(errs[f]) - ref_err).mean() < 6.0, (m, kf)
            if f in meshes:
                z = np.asarray(meshes[f]["Mesh3D:vertex_positions"])[:, 2]
                np.testing.assert_allclose(z, h[::4, ::4].ravel(), atol=1e-5)
                mesh_seen += 1
    assert mesh_seen >= 2
    # the error pictures differ between the methods (li: +0.1 m everywhere; TINY: a ramp)
    f = int(kff[in_range[0]])
    assert not np.array_equal(_picture(_temporal(recording.rows, "/maps/error/li", "EncodedImage:blob")[0]),
                              _picture(_temporal(recording.rows, f"/maps/error/{TINY}", "EncodedImage:blob")[0]))


def test_load_predictions_newest_result_per_method_and_filters(reader, cached):
    p = load_predictions(reader)
    assert [m.method for m in p.maps] == ["li", TINY] and [m.version for m in p.maps] == ["1", "3"]
    assert [q.source for q in p.poses] == ["li", TINY] and {q.method for q in p.poses} == {"pose"}
    kfs, stack = cached.maps[TINY]
    np.testing.assert_array_equal(p.maps[1].support(2).elevation, stack[2])
    assert p.maps[0].support(1) is None and p.maps[0].n_support == len(cached.maps["li"][0])
    one = load_predictions(reader, pose_method=TINY, map_method=["li"])  # the old single-method case
    assert [m.method for m in one.maps] == ["li"] and [q.source for q in one.poses] == [TINY]
    assert [q.source for q in load_predictions(reader, pose_method="pose", map_method=f"li,{TINY}").poses] == ["li", TINY]
    with pytest.raises(ValueError, match="map_method.*nope"):
        load_predictions(reader, map_method="li,nope")
    with pytest.raises(ValueError, match="pose_method"):
        load_predictions(reader, pose_method=["ground_truth"])


def test_time_series_values(recording, reader):
    poses = np.asarray(reader.poses)
    frames = np.arange(*RANGE)
    roll = _temporal(recording.rows, "/plots/attitude/roll/ground_truth", "Scalars:scalars")
    np.testing.assert_allclose([r["Scalars:scalars"][0] for r in roll], np.degrees(poses[frames, 3]))
    cot = np.array([r["Scalars:scalars"][0] for r in _temporal(recording.rows, "/plots/energy/cot", "Scalars:scalars")])
    v = np.hypot(*np.asarray(reader.velocity)[frames, :2].T)
    expected = np.asarray(reader.power)[frames] / (reader.robot().total_mass * 9.81 * v)
    np.testing.assert_allclose(cot, expected, rtol=1e-9)


def test_mass_points_follow_the_flipper_angles(recording, reader):
    rows = _temporal(recording.rows, "/world/robot/mass_points", "Points3D:positions")
    assert len(rows) > 1  # re-logged where the flippers moved
    # nothing static on the same component would shadow them in the viewer
    static = [r for r in recording.rows["/world/robot/mass_points"] if r["_static"]]
    assert static and all(r.get("Points3D:positions") is None for r in static)
    for ent, col in (("/world/terrain/ground_truth", "Mesh3D:vertex_positions"), ("/world/robot", "Transform3D:translation")):
        assert all(r.get(col) is None for r in recording.rows[ent] if r["_static"]), ent
    robot = reader.robot()
    k = rows[-1]["frame"]
    J = np.asarray(reader.joints)[k]
    np.testing.assert_allclose(np.asarray(rows[-1]["Points3D:positions"]), robot.points_at(J), atol=1e-5)


def test_keyframe_map_picture_is_the_colormapped_layer(recording, reader):
    import cv2

    rows = _temporal(recording.rows, "/maps/ground_truth", "EncodedImage:blob")
    kf = int(reader.keyframe_for_frame(rows[0]["frame"]))
    pic = cv2.imdecode(np.frombuffer(bytes(rows[0]["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    legend = [r for r in recording.rows["/maps/legend"] if r.get("TextDocument:text")][0]["TextDocument:text"][0]
    import re

    lo, hi = (float(v) for v in re.search(r"from (-?[\d.]+) m \(blue\) to (-?[\d.]+) m", legend).groups())
    ref = colorize(map_picture_view(reader.ground_truth_heightmap(kf).elevation), lo, hi, colormap_lut("turbo"))
    assert np.abs(pic.astype(int) - ref.astype(int)).mean() < 6.0  # JPEG, rounded legend range


def test_blueprint_is_written(recording):
    bps = RrdReader(recording.path).blueprints()
    assert len(bps) == 1
    paths = {c.entity_path for c in RrdReader(recording.path).stream(store=bps[0])}
    assert sum(p.startswith("/view/") for p in paths) >= 5  # 3D, text log, camera, maps, time series
    assert any(p.startswith("/container/") for p in paths)
    # a view for every map layer (each method's prediction and error), error views comparing the pose sources
    origins, queries = set(), []
    for c in RrdReader(recording.path).stream(store=bps[0]):
        rb = c.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins.update(v for row in rb.column("ViewBlueprint:space_origin").to_pylist() if row for v in row)
        if "ViewContents:query" in rb.schema.names:
            queries += [row for row in rb.column("ViewContents:query").to_pylist() if row]
    for layer in ("ground_truth", "predicted/li", f"predicted/{TINY}", "error/li", f"error/{TINY}"):
        assert f"maps/{layer}" in origins, layer
    for q in ("roll", "pitch", "z", "magnitude"):
        assert [f"+ /plots/error/li/{q}", f"+ /plots/error/{TINY}/{q}"] in queries, q


def _blueprint_views(path: Path) -> dict[str, dict]:
    """View entity -> {"class", "name", "origin", "query"} of the recording's blueprint; a view
    without stored contents has the viewer's default ``$origin/**``."""
    views: dict[str, dict] = {}
    for c in RrdReader(path).stream(store=RrdReader(path).blueprints()[0]):
        rb = c.to_record_batch()
        for col, key in (("ViewBlueprint:class_identifier", "class"), ("ViewBlueprint:display_name", "name"),
                         ("ViewBlueprint:space_origin", "origin")):
            if col in rb.schema.names:
                views.setdefault(c.entity_path, {})[key] = next(v for row in rb.column(col).to_pylist() if row for v in row)
        if "ViewContents:query" in rb.schema.names and c.entity_path.endswith("/ViewContents"):
            queries = [q for row in rb.column("ViewContents:query").to_pylist() if row for q in row]
            views.setdefault(c.entity_path.rsplit("/", 1)[0], {})["query"] = queries
    for v in views.values():
        v.setdefault("query", ["$origin/**"])
    return views


def _view_shows(view: dict, entity: str) -> bool:
    """Whether an entity path is in a view's contents (``+``/``-`` rules, ``/**`` subtrees; an
    exclusion wins over an inclusion, as in the viewer)."""
    origin = "/" + view["origin"].strip("/")
    included = excluded = False
    for rule in view["query"]:
        sign, _, pat = rule.strip().rpartition(" ")
        pat = "/" + pat.replace("$origin", origin).strip("/")
        hit = entity == pat or (pat.endswith("/**") and (entity == pat[:-3] or entity.startswith(pat[:-3] + "/")))
        if hit and sign == "-":
            excluded = True
        elif hit:
            included = True
    return included and not excluded


def test_speed_power_and_cot_are_in_separate_views(recording):
    """Issue 19 point 11: speed, power and cost of transport (three units) get a time-series view
    each; none of the three views shows another of them."""
    quantities = ("/plots/energy/speed", "/plots/energy/power", "/plots/energy/cot")
    for q in quantities:
        assert _temporal(recording.rows, q, "Scalars:scalars"), q  # logged, so the check is not vacuous
    views = _blueprint_views(recording.path)
    series = {k: v for k, v in views.items() if v.get("class") == "TimeSeries"}
    shown = {q: [k for k, v in series.items() if _view_shows(v, q)] for q in quantities}
    for q in quantities:
        assert len(shown[q]) == 1, (q, [series[k]["name"] for k in shown[q]])
    assert len({shown[q][0] for q in quantities}) == 3, {q: series[shown[q][0]]["name"] for q in quantities}
    # the checker itself: the error views' explicit contents and the default ``$origin/**``
    assert any(_view_shows(v, "/plots/error/li/roll") for v in series.values())
    assert not _view_shows({"origin": "plots/energy", "query": ["$origin/**", "- /plots/energy/cot"]}, "/plots/energy/cot")


def test_every_logged_entity_is_in_a_view_of_the_blueprint(recording, tmp_path):
    """A recording's blueprint replaces the viewer's automatic layout, so an entity outside every
    view would not be seen: each entity that carries data lies under a view's origin (the 3-D view,
    the map grids and legend, the camera views, the time series, the transitions log)."""
    def origins_of(path):
        out = set()
        bp = RrdReader(path).blueprints()[0]
        for c in RrdReader(path).stream(store=bp):
            rb = c.to_record_batch()
            if "ViewBlueprint:space_origin" in rb.schema.names:
                out.update("/" + v.strip("/") for row in rb.column("ViewBlueprint:space_origin").to_pylist() if row for v in row)
        return out

    def data_paths(path):
        out = set()
        for c in RrdReader(path).stream():
            names = c.to_record_batch().schema.names
            if any(n.split(":")[0] not in ("AnnotationContext", "ViewCoordinates", "SeriesLines", "SeriesPoints") and ":" in n
                   for n in names):
                out.add(c.entity_path)
        return out

    from terrainstudio.testing.synthetic import make_synthetic_session

    legs = make_synthetic_session(tmp_path, "legs", n_frames=20, n_keyframes=2, robot="quadruped", grid_shape=(32, 32),
                                  n_images=2, image_size=(64, 48), lidar_points=16)
    rr.set_strict_mode(True)
    try:
        log_session(legs, tmp_path / "legs.rrd", RerunLogConfig(max_meshes=1, depth="none"))
    finally:
        rr.set_strict_mode(False)
    for path in (recording.path, tmp_path / "legs.rrd"):
        origins = origins_of(path)
        paths = {p for p in data_paths(path) - {"/"} if not p.startswith("/__")}  # rerun's own (recording properties)
        assert "/maps/labels" in paths or path != recording.path
        lost = sorted(p for p in paths if not any(p == o or p.startswith(o.rstrip("/") + "/") for o in origins))
        assert not lost, (path.name, lost, sorted(origins))


def test_progress_reaches_the_total(recording):
    assert recording.stages[-1][1] == recording.stages[-1][2]
    dones = [d for _, d, _ in recording.stages]
    assert dones == sorted(dones)


def test_without_labels_or_predictions(reader, tmp_path):
    s = log_session(reader, tmp_path / "plain.rrd", RerunLogConfig(frames=(0, 30), depth="raw", max_meshes=0))
    rows = _read_rows(tmp_path / "plain.rrd")
    assert "/log/transitions" not in rows and not any(p.startswith(("/plots/error", "/maps/predicted")) for p in rows)
    assert not s.with_predictions and s.n_meshes == 0
    cf = np.asarray(reader.camera_frames("front"))
    d = _temporal(rows, "/world/robot/front/depth", "DepthImage:buffer")
    assert [r["frame"] for r in d] == cf[cf < 30].tolist()
    m = 1
    raw = np.asarray(d[m]["DepthImage:buffer"][0], np.uint8).view(np.uint16).reshape(reader.camera("front").height, -1)
    np.testing.assert_allclose(np.where(raw == 0, np.nan, raw * 1e-3), reader.depth("front", m), atol=1e-3, equal_nan=True)


def test_load_predictions_none_without_cache(tmp_path):
    write_rerun_test_session(tmp_path, "bare", n_frames=20)
    from terrainstudio.sessions.reader import SessionReader

    assert load_predictions(SessionReader(tmp_path / "bare")) is None


def test_cli_log_rerun(data_dir, tmp_path):
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    out = tmp_path / "cli.rrd"
    res = CliRunner().invoke(app, ["log-rerun", str(data_dir / SESSION_ID), "--out", str(out), "--frames", "5:40", "--with-derived", "-q",
                                   "--map-method", TINY, "--pose-method", "li", "--max-meshes", "0"])
    assert res.exit_code == 0, res.output
    assert "3 transitions" not in res.output and "with predictions" in res.output
    all_rows = _read_rows(out)
    rows = _temporal(all_rows, "/world/robot", "Transform3D:translation")
    assert [r["frame"] for r in rows] == list(range(5, 40))
    assert f"/maps/predicted/{TINY}" in all_rows and "/maps/predicted/li" not in all_rows  # the filters
    assert "/plots/error/li/roll" in all_rows and f"/plots/error/{TINY}/roll" not in all_rows
    unknown = CliRunner().invoke(app, ["log-rerun", str(data_dir / SESSION_ID), "--out", str(out), "--with-derived", "--map-method", "nope"])
    assert unknown.exit_code != 0 and "nope" in unknown.output
    bad = CliRunner().invoke(app, ["log-rerun", str(data_dir / SESSION_ID), "--out", str(out), "--frames", "50:10"])
    assert bad.exit_code != 0 and "frames" in bad.output


# ---------------------------------------------------------------------------------------- pure parts


def test_parse_frames():
    assert parse_frames(None, 100) == (0, 100)
    assert parse_frames("10:20", 100) == (10, 20)
    assert parse_frames(":20", 100) == (0, 20)
    assert parse_frames("90:", 100) == (90, 100)
    assert parse_frames("-10:", 100) == (90, 100)
    assert parse_frames("10:500", 100) == (10, 100)
    for bad in ("20:10", "abc", "5", "1:x", "100:"):
        with pytest.raises(ValueError, match="frames"):
            parse_frames(bad, 100)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="depth"):
        RerunLogConfig(depth="jpeg")
    with pytest.raises(ValueError, match="image_every"):
        RerunLogConfig(image_every=0)
    with pytest.raises(ValueError, match="map_layers"):
        RerunLogConfig(map_layers=("elevation",))


def test_log_session_rejects_bad_arguments(reader, tmp_path):
    with pytest.raises(ValueError, match="out"):
        log_session(reader, tmp_path / "x.txt")
    with pytest.raises(ValueError, match="cameras"):
        log_session(reader, tmp_path / "x.rrd", RerunLogConfig(cameras=["nope"]))
    with pytest.raises(ValueError, match="frames"):
        log_session(reader, tmp_path / "x.rrd", RerunLogConfig(frames=(70, 10)))


def test_cost_of_transport_formula():
    P = np.array([100.0, 50.0, 10.0])
    v = np.array([1.0, 0.5, 0.01])
    cot = cost_of_transport(P, 20.0, v)
    np.testing.assert_allclose(cot[:2], [100.0 / (20.0 * G * 1.0), 50.0 / (20.0 * G * 0.5)])
    assert np.isnan(cot[2])  # below the minimum speed
    with pytest.raises(ValueError, match="mass"):
        cost_of_transport(P, 0.0, v)


def test_heightmap_mesh_matches_cell_centres():
    rng = np.random.default_rng(1)
    h = rng.normal(size=(9, 7)).astype(np.float32)
    h[2, 4] = np.nan  # on the stride-2 grid
    hm = Heightmap({"elevation": h}, 0.25, (1.0, -2.0), "base_link")
    verts, tris, known = heightmap_mesh(h, hm.resolution, hm.center, stride=2)
    ii, jj = np.meshgrid(np.arange(0, 9, 2), np.arange(0, 7, 2), indexing="ij")
    xy = hm.cell_to_world(ii.ravel(), jj.ravel())
    np.testing.assert_allclose(verts[:, :2], xy, atol=1e-6)
    z_ref = h[ii.ravel(), jj.ravel()]
    np.testing.assert_allclose(verts[known, 2], z_ref[known])
    assert (known == np.isfinite(z_ref)).all() and not known.all()
    assert np.allclose(verts[~known, 2], np.nanmin(h[::2, ::2]))
    Hs, Ws = ii.shape
    assert tris.shape == (2 * (Hs - 1) * (Ws - 1), 3) and tris.max() == Hs * Ws - 1
    # every quad is covered by two triangles sharing its diagonal, consistently wound (+z normals)
    p = verts[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert (n[:, 2] > 0).all() or (n[:, 2] < 0).all()


def test_map_picture_orientation_and_colorize_vs_loop():
    h = np.arange(12, dtype=np.float32).reshape(3, 4)
    pic = map_picture_view(h)
    for r in range(3):  # brute force: row r is cell i = H-1-r (+x up), column c is j = W-1-c (+y left)
        for c in range(4):
            assert pic[r, c] == h[2 - r, 3 - c]
    lut = colormap_lut("turbo")
    v = np.array([[np.nan, -5.0, 0.0, 0.3], [0.5, 1.0, 9.0, 0.77]], np.float32)
    out = colorize(v, 0.0, 1.0, lut)
    for (r, c), x in np.ndenumerate(v):
        want = (0, 0, 0) if np.isnan(x) else tuple(lut[int(np.round(np.clip(x, 0, 1) * 255))])
        assert tuple(out[r, c]) == want


def test_blueprint_builds_without_cameras_or_maps():
    bp = build_blueprint([], [], has_predictions=False)
    assert bp is not None


def test_failed_recording_leaves_no_file(reader, tmp_path):
    class Broken:
        """A reader whose keyframe maps cannot be read."""

        def __init__(self, inner):
            self._inner = inner

        def __getattr__(self, name):
            return getattr(self._inner, name)

        def ground_truth_heightmap(self, kf):
            if kf > 1:
                raise OSError("disk gone")
            return self._inner.ground_truth_heightmap(kf)

    with pytest.raises(OSError, match="disk gone"):
        log_session(Broken(reader), tmp_path / "broken.rrd", RerunLogConfig(frames=(0, 60)))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("robot", ["quadruped", "tracked_flippers"])
def test_synthetic_sessions_of_the_sessions_package(tmp_path, robot):
    """Sessions from ``terrainstudio.testing.synthetic`` (PNG images, lidar, other robots) log and read back."""
    from terrainstudio.sessions.reader import SessionReader
    from terrainstudio.testing.synthetic import make_synthetic_session

    path = make_synthetic_session(tmp_path, f"syn_{robot}", n_frames=40, n_keyframes=4, robot=robot, grid_shape=(64, 64), n_images=5,
                                  image_size=(64, 48), lidar_points=64)
    reader = SessionReader(path)
    out = tmp_path / "syn.rrd"
    s = log_session(reader, out, RerunLogConfig(lidar_every=2))
    rows = _read_rows(out)
    poses = np.asarray(reader.poses)
    tr = _temporal(rows, "/world/robot", "Transform3D:translation")
    assert len(tr) == reader.n_frames
    np.testing.assert_allclose([r["Transform3D:translation"][0] for r in tr], poses[:, :3], atol=1e-5)
    for cam in reader.cameras:
        rgb = _temporal(rows, f"/world/robot/{cam}/rgb", "EncodedImage:blob")
        assert [r["frame"] for r in rgb] == np.asarray(reader.camera_frames(cam)).tolist()
        assert s.images[cam] == len(rgb)
    lidar = _temporal(rows, "/world/robot/lidar", "Points3D:positions")
    lf = np.asarray(reader.lidar_frames)[::2]
    assert [r["frame"] for r in lidar] == lf.tolist()
    np.testing.assert_allclose(np.asarray(lidar[0]["Points3D:positions"]), reader.lidar_scan(int(lf[0]))[:, :3], atol=1e-6)
    assert len(_temporal(rows, "/maps/ground_truth", "EncodedImage:blob")) == len(reader.keyframe_indices)


def test_tilting_camera_transform_per_image(tmp_path):
    from terrainstudio.sessions.reader import SessionReader

    path = write_rerun_test_session(tmp_path, "tilt", n_frames=30, image_every=5, tilting_camera=True)
    reader = SessionReader(path)
    log_session(reader, tmp_path / "tilt.rrd", RerunLogConfig(max_meshes=0))
    rows = _read_rows(tmp_path / "tilt.rrd")["/world/robot/front"]
    assert not any(r.get("Transform3D:mat3x3") for r in rows if r["_static"])  # would shadow the per-image ones
    temporal = sorted((r for r in rows if not r["_static"] and r.get("Transform3D:mat3x3")), key=lambda r: r["frame"])
    cf = np.asarray(reader.camera_frames("front"))
    assert [r["frame"] for r in temporal] == cf.tolist()
    for m, r in enumerate(temporal):
        T = reader.camera_pose("front", m)
        np.testing.assert_allclose(np.asarray(r["Transform3D:mat3x3"][0]).reshape(3, 3).T, T[:3, :3], atol=1e-6)  # column-major
        np.testing.assert_allclose(r["Transform3D:translation"][0], T[:3, 3], atol=1e-6)
