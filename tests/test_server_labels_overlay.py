"""The terrain-label overlay of the 3D view: the labels engineer's propagation output
(``derived/labels/label_map.npz``, ``footholds.npz``) drawn in the tab's viser scene in the class
colours of the vocabulary, draped on the shown terrain, switchable, reloaded when the files change."""

from __future__ import annotations

import io
import os
import time

import numpy as np
import pytest

from terrainstudio.labels.propagate import PropagationConfig, propagate
from terrainstudio.labels.store import Transition
from terrainstudio.sessions import SessionReader
from terrainstudio.sessions.synthetic import make_synthetic_session
from terrainstudio.viz.scene_data import FrameMaps
from terrainstudio.viz.scene_labels import LabelOverlay, class_color_lut, label_cells_mesh, load_label_overlay

VOCAB = [{"id": 1, "name": "asphalt", "color": "#808080"}, {"id": 3, "name": "grass", "color": "#2ca02c"},
         {"id": 5, "name": "sand", "color": "#e6c229"}]


def _rgb(hexcol: str) -> tuple[int, int, int]:
    return int(hexcol[1:3], 16), int(hexcol[3:5], 16), int(hexcol[5:7], 16)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("labels_overlay")
    p = make_synthetic_session(d, "run", n_frames=30, n_keyframes=2, grid_shape=(64, 64), n_images=2,
                               image_size=(32, 24), lidar_points=32)
    r = SessionReader(p)
    ts = np.asarray(r.timestamps)
    # grass from frame 0, sand from frame 15: propagated by the labels area's own code
    tr = [Transition(0, int(ts[0]), 3), Transition(15, int(ts[15]), 5)]
    propagate(r, tr, PropagationConfig(border_margin=0.0), out_dir=p / "derived" / "labels", progress=False)
    return p


@pytest.fixture(scope="module")
def viser_server():
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


def _glb_mesh(glb: bytes):
    import trimesh

    sc = trimesh.load(io.BytesIO(glb), file_type="glb", process=False)
    geoms = list(sc.geometry.values()) if hasattr(sc, "geometry") else [sc]
    assert len(geoms) == 1
    m = geoms[0]
    return np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.visual.vertex_attributes["color"])


def test_overlay_geometry_against_the_label_map():
    """A hand-made 3 x 4 grid: one quad per labelled cell, corners on the cell borders, the z of
    the surface plus the lift, nearest-foothold z where no surface is known."""
    lab = np.zeros((3, 4), np.uint8)
    lab[0, 1], lab[2, 3] = 3, 5
    ov = LabelOverlay(lab, 0.5, (10.0, -2.0), np.array([[10.0, -2.0, 7.0]]), np.array([3], np.uint8), "k")

    class Plane:  # z = x + 2 y, known only for x < 10
        def sample_world(self, xy):
            xy = np.asarray(xy, float)
            return np.where(xy[:, 0] < 10.0, xy[:, 0] + 2 * xy[:, 1], np.nan)

    v, f, cls, cells, draped = label_cells_mesh(ov, [Plane()], lift=0.05)
    assert cells.tolist() == [[0, 1], [2, 3]] and cls.tolist() == [3, 5]
    assert v.shape == (8, 3) and f.shape == (4, 3)
    # cell (0, 1): x in [9.25, 9.75], y in [-2.5, -2.0]  (origin = centre - shape * res / 2)
    np.testing.assert_allclose(v[:4, :2], [[9.25, -2.5], [9.75, -2.5], [9.75, -2.0], [9.25, -2.0]])
    np.testing.assert_allclose(v[:4, 2], v[:4, 0] + 2 * v[:4, 1] + 0.05, atol=1e-5)
    # cell (2, 3): x in [10.25, 10.75] is off the plane: the foothold's z
    assert not draped[4:].any() and draped[:4].all()
    np.testing.assert_allclose(v[4:, 2], 7.05, atol=1e-6)
    # every triangle faces up (counter-clockwise seen from +z)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    assert (np.cross(b - a, c - a)[:, 2] > 0).all()
    assert ov.class_at(np.array([[9.5, -2.2], [10.5, -1.2], [0.0, 0.0]])).tolist() == [3, 5, 0]
    lut = class_color_lut(VOCAB)
    assert tuple(lut[3]) == (0x2C, 0xA0, 0x2C) and tuple(lut[7]) == (200, 200, 200)
    with pytest.raises(ValueError, match="color"):
        class_color_lut([{"id": 2, "color": "green"}])


def test_load_overlay_reads_the_propagation_files_and_caches(session, tmp_path):
    assert load_label_overlay(tmp_path) is None
    cache: dict = {}
    ov = load_label_overlay(session, cache)
    z = np.load(session / "derived" / "labels" / "label_map.npz")
    np.testing.assert_array_equal(ov.label, z["label"])
    assert ov.resolution == float(z["resolution"]) and ov.center == tuple(float(v) for v in z["center"])
    assert set(np.unique(ov.label)) == {0, 3, 5}
    assert load_label_overlay(session, cache) is ov  # unchanged files: not read again
    bad = tmp_path / "derived" / "labels"
    bad.mkdir(parents=True)
    (bad / "label_map.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="label_map.npz"):
        load_label_overlay(tmp_path)


def test_tab_scene_draws_labelled_cells_in_class_colours(session, viser_server):
    from terrainstudio.viz.scene import TabScene, ViewState

    r = SessionReader(session)
    robot = r.robot()
    ov = load_label_overlay(session)
    ts = TabScene(viser_server.scene)
    frame = 20
    st = ViewState(session_id="run", frame=frame, show_solver=False)
    s = ts.apply(st, r, robot, label_classes=VOCAB)
    lab = s["labels"]
    assert lab["available"] and lab["visible"] and lab["n_cells"] == int((ov.label > 0).sum())
    assert lab["cells_per_class"] == {"3": int((ov.label == 3).sum()), "5": int((ov.label == 5).sum())}
    assert lab["n_footholds"] == len(ov.foothold_center) > 0
    h = ts.label_handles()
    assert set(h) == {"cells", "feet"}
    v, f, col = _glb_mesh(h["cells"].glb_data)  # what the viser client receives
    assert len(v) == 4 * lab["n_cells"]
    fm = FrameMaps.load(r, frame)
    gt = fm.maps["ground_truth"]
    known_cell = {}
    for cls in (3, 5):
        # a known labelled cell of this class, under the current keyframe's ground truth
        cells = np.argwhere(ov.label == cls)
        c = ov.cell_center(cells[:, 0], cells[:, 1])
        known = np.isfinite(gt.sample_world(c))
        assert known.any()
        i, j = cells[np.flatnonzero(known)[0]]
        x, y = ov.cell_center(i, j)
        near = np.flatnonzero((np.abs(v[:, 0] - x) <= ov.resolution / 2 + 1e-4) & (np.abs(v[:, 1] - y) <= ov.resolution / 2 + 1e-4))
        # the quad of that cell (and its neighbours' touching corners) are in the class colour
        own = near[np.all(np.abs(v[near, :2] - (x, y)) > ov.resolution / 2 - 1e-3, axis=1)]
        assert len(own) >= 4
        by_quad = {}
        for k in own:
            by_quad.setdefault(k // 4, []).append(k)
        full = [q for q, ks in by_quad.items() if len(ks) == 4]
        assert full, "no quad with four corners on cell ({}, {})".format(i, j)
        ks = np.array(by_quad[full[0]])
        np.testing.assert_array_equal(col[ks, :3], np.tile(_rgb(VOCAB[[c["id"] for c in VOCAB].index(cls)]["color"]), (4, 1)))
        assert (col[ks, 3] == round(255 * 0.75)).all()  # the layer's default opacity
        # draped on the terrain: the corners are the ground truth's world z plus the lift
        want = gt.sample_world(v[ks, :2]) + 0.03
        ok = np.isfinite(want)
        np.testing.assert_allclose(v[ks[ok], 2], want[ok], atol=1e-4)
        known_cell[cls] = (x, y)
    # the footholds are points in their class colours
    lut = class_color_lut(VOCAB)
    np.testing.assert_array_equal(np.asarray(h["feet"].colors), lut[ov.foothold_class])
    np.testing.assert_allclose(np.asarray(h["feet"].points), ov.foothold_center + [0, 0, 0.03], atol=1e-5)
    # a pick straight down on those cells reports their label
    for cls, (x, y) in known_cell.items():
        rep = ts.pick([x, y, 40.0], [0.0, 0.0, -1.0])
        assert rep is not None and rep["label"]["class_id"] == cls

    # switch the layer off and on with another opacity
    st.layers["labels"].visible = False
    s = ts.apply(st, r, robot, label_classes=VOCAB)
    assert s["labels"]["visible"] is False and not h["cells"].visible and not h["feet"].visible
    st.layers["labels"].visible = True
    st.layers["labels"].opacity = 0.4
    s = ts.apply(st, r, robot, label_classes=VOCAB)
    h = ts.label_handles()
    assert s["labels"]["visible"] and h["cells"].visible and s["labels"]["opacity"] == 0.4
    _, _, col = _glb_mesh(h["cells"].glb_data)
    assert (col[:, 3] == round(255 * 0.4)).all()
    # a recoloured vocabulary recolours the cells
    vocab2 = [dict(c, color="#0000ff") if c["id"] == 3 else c for c in VOCAB]
    ts.apply(st, r, robot, label_classes=vocab2)
    v2, _, col2 = _glb_mesh(ts.label_handles()["cells"].glb_data)
    lab3 = np.repeat(np.asarray([ov.label[a, b] for a, b in ov.labelled_cells()]) == 3, 4)
    assert (col2[lab3, :3] == (0, 0, 255)).all() and (col2[~lab3, :3] == _rgb("#e6c229")).all()


def test_overlay_follows_a_new_propagation(session, viser_server, tmp_path):
    """Rewritten files (a new propagation) are picked up on the next apply; removed files clear it."""
    import shutil

    from terrainstudio.viz.scene import TabScene, ViewState

    p = tmp_path / "run"
    shutil.copytree(session, p)
    r = SessionReader(p)
    ts = TabScene(viser_server.scene)
    st = ViewState(session_id="copy", frame=5, show_solver=False)
    before = ts.apply(st, r, r.robot(), label_classes=VOCAB)["labels"]
    assert before["cells_per_class"].keys() == {"3", "5"}
    tsn = np.asarray(r.timestamps)
    time.sleep(0.01)
    propagate(r, [Transition(0, int(tsn[0]), 1)], PropagationConfig(border_margin=0.0), out_dir=p / "derived" / "labels",
              progress=False)
    after = ts.apply(st, r, r.robot(), label_classes=VOCAB)["labels"]
    assert after["cells_per_class"].keys() == {"1"}
    _, _, col = _glb_mesh(ts.label_handles()["cells"].glb_data)
    assert (col[:, :3] == (0x80, 0x80, 0x80)).all()
    os.remove(p / "derived" / "labels" / "label_map.npz")
    gone = ts.apply(st, r, r.robot(), label_classes=VOCAB)["labels"]
    assert gone == {"available": False} and ts.label_handles() == {}
