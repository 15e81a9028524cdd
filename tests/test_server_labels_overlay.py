"""The terrain-label overlay of the 3D view: the labels engineer's propagation output
(``derived/labels/label_map.npz``, ``footholds.npz``) drawn in the tab's viser scene in the class
colours of the vocabulary, draped on the shown terrain, switchable, reloaded when the files change."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from terrainstudio.labels.propagate import PropagationConfig, propagate
from terrainstudio.labels.store import Transition
from terrainstudio.sessions import SessionReader
from terrainstudio.viz.scene_data import FrameMaps
from terrainstudio.viz.scene_labels import LabelOverlay, class_color_lut, label_cells_mesh, load_label_overlay

VOCAB = [{"id": 1, "name": "asphalt", "color": "#808080"}, {"id": 3, "name": "grass", "color": "#2ca02c"},
         {"id": 5, "name": "sand", "color": "#e6c229"}]


def _rgb(hexcol: str) -> tuple[int, int, int]:
    return int(hexcol[1:3], 16), int(hexcol[3:5], 16), int(hexcol[5:7], 16)


@pytest.fixture(scope="module")
def session(small_session, copy_session):
    p = copy_session(small_session)  # the propagation below writes into derived/
    r = SessionReader(p)
    ts = np.asarray(r.timestamps)
    # grass from frame 0, sand from frame 15: propagated by the labels area's own code
    tr = [Transition(0, int(ts[0]), 3), Transition(15, int(ts[15]), 5)]
    propagate(r, tr, PropagationConfig(border_margin=0.0), out_dir=p / "derived" / "labels", progress=False)
    return p


def test_overlay_geometry_against_the_label_map():
    """A hand-made 3 x 4 grid: one quad per labelled cell on the surface, corners on the cell borders
    at the surface's z plus the lift; cells off the surface are not drawn; without surfaces every
    cell lies at the nearest foothold's z."""
    lab = np.zeros((3, 4), np.uint8)
    lab[0, 1], lab[2, 3], lab[0, 0] = 5, 5, 3
    ov = LabelOverlay(lab, 0.5, (10.0, -2.0), np.array([[10.0, -2.0, 7.0]]), np.array([3], np.uint8), "k")

    class Plane:  # z = x + 2 y, known only for x < 10
        def sample_world(self, xy):
            xy = np.asarray(xy, float)
            return np.where(xy[:, 0] < 10.0, xy[:, 0] + 2 * xy[:, 1], np.nan)

    v, f, cls, cells, draped = label_cells_mesh(ov, [Plane()], lift=0.05)
    # cell (2, 3) (x in [10.25, 10.75]) is off the plane; the rest sorted by class
    assert cells.tolist() == [[0, 0], [0, 1]] and cls.tolist() == [3, 5]
    assert v.shape == (8, 3) and f.shape == (4, 3) and draped.all()
    # cell (0, 1): x in [9.25, 9.75], y in [-2.5, -2.0]  (origin = centre - shape * res / 2)
    np.testing.assert_allclose(v[4:, :2], [[9.25, -2.5], [9.75, -2.5], [9.75, -2.0], [9.25, -2.0]])
    np.testing.assert_allclose(v[:, 2], v[:, 0] + 2 * v[:, 1] + 0.05, atol=1e-5)
    # every triangle faces up (counter-clockwise seen from +z)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    assert (np.cross(b - a, c - a)[:, 2] > 0).all()
    # a plane known only at the cell centre: the corners take the centre's z
    class Dot:
        def sample_world(self, xy):
            xy = np.asarray(xy, float)
            return np.where(np.all(np.isclose(xy, [9.5, -2.25]), axis=1), 1.0, np.nan)

    v, f, cls, cells, draped = label_cells_mesh(ov, [Dot()], lift=0.0)
    assert cells.tolist() == [[0, 1]] and not draped.any() and np.allclose(v[:, 2], 1.0)
    v, f, cls, cells, draped = label_cells_mesh(ov, [], lift=0.05)
    assert len(cells) == 3 and np.allclose(v[:, 2], 7.05)
    assert ov.class_at(np.array([[9.5, -2.2], [10.5, -1.2], [0.0, 0.0]])).tolist() == [5, 5, 0]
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


def _cells_of(handles: dict) -> dict:
    """``{class: (vertices, faces, rgb, opacity, visible)}`` of the overlay's viser meshes."""
    return {c: (np.asarray(h.vertices), np.asarray(h.faces), tuple(int(x) for x in h.color), h.opacity, h.visible)
            for c, h in handles["cells"].items()}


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
    assert set(h) == {"cells", "feet"} and set(h["cells"]) == {3, 5}
    meshes = _cells_of(h)  # what the viser client receives: one mesh per class
    fm = FrameMaps.load(r, frame)
    gt = fm.maps["ground_truth"]
    # exactly the labelled cells whose centre lies on the shown terrain are drawn
    cells = ov.labelled_cells()
    on = np.isfinite(gt.sample_world(ov.cell_center(cells[:, 0], cells[:, 1])))
    assert lab["n_drawn"] == int(on.sum()) > 0
    known_cell = {}
    for cls in (3, 5):
        v, f, rgb, op, vis = meshes[cls]
        assert rgb == _rgb(next(c["color"] for c in VOCAB if c["id"] == cls)) and op == 0.75 and vis
        mine = cells[on & (ov.label[cells[:, 0], cells[:, 1]] == cls)]
        assert len(v) == 4 * len(mine) and len(f) == 2 * len(mine)
        # a known labelled cell of this class: its quad is in this class's mesh, on its borders
        i, j = mine[len(mine) // 2]
        x, y = ov.cell_center(i, j)
        quad = v.reshape(-1, 4, 3)
        k = np.flatnonzero(np.all(np.abs(quad[:, :, :2].mean(1) - (x, y)) < 1e-4, axis=1))
        assert len(k) == 1, (cls, i, j)
        q = quad[k[0]]
        np.testing.assert_allclose(np.sort(np.unique(q[:, 0])), [x - ov.resolution / 2, x + ov.resolution / 2], atol=1e-4)
        # draped on the terrain: the corners are the ground truth's world z plus the lift
        want = gt.sample_world(q[:, :2]) + 0.03
        ok = np.isfinite(want)
        np.testing.assert_allclose(q[ok, 2], want[ok], atol=1e-4)
        # no other class draws that cell
        other = meshes[8 - cls][0].reshape(-1, 4, 3)
        assert not np.any(np.all(np.abs(other[:, :, :2].mean(1) - (x, y)) < 1e-4, axis=1))
        known_cell[cls] = (x, y)
    # the footholds are points in their class colours
    lut = class_color_lut(VOCAB)
    np.testing.assert_array_equal(np.asarray(h["feet"].colors), lut[ov.foothold_class])
    np.testing.assert_allclose(np.asarray(h["feet"].points), ov.foothold_center + [0, 0, 0.03], atol=1e-5)
    # a pick straight down on those cells reports their label
    for cls, (x, y) in known_cell.items():
        rep = ts.pick([x, y, 40.0], [0.0, 0.0, -1.0])
        assert rep is not None and rep["label"]["class_id"] == cls

    # switch the layer off, then on with another opacity: no new geometry, only node properties
    st.layers["labels"].visible = False
    s = ts.apply(st, r, robot, label_classes=VOCAB)
    assert s["labels"]["visible"] is False and not any(m[4] for m in _cells_of(h).values()) and not h["feet"].visible
    st.layers["labels"].visible = True
    st.layers["labels"].opacity = 0.4
    s = ts.apply(st, r, robot, label_classes=VOCAB)
    h2 = ts.label_handles()
    assert all(h2["cells"][c] is h["cells"][c] for c in (3, 5))
    assert s["labels"]["visible"] and all(m[3] == 0.4 and m[4] for m in _cells_of(h2).values())
    # a recoloured vocabulary recolours the cells
    vocab2 = [dict(c, color="#0000ff") if c["id"] == 3 else c for c in VOCAB]
    ts.apply(st, r, robot, label_classes=vocab2)
    m = _cells_of(ts.label_handles())
    assert m[3][2] == (0, 0, 255) and m[5][2] == _rgb("#e6c229")
    # another keyframe: the cells are draped on its terrain
    assert s["keyframe"] == 0
    st.frame = int(r.keyframe_indices[1])
    s = ts.apply(st, r, robot, label_classes=VOCAB)
    assert s["keyframe"] == 1 and ts.label_handles()["cells"][3] is not h["cells"][3]
    gt1 = FrameMaps.load(r, st.frame).maps["ground_truth"]
    for c, (v, _, _, _, _) in _cells_of(ts.label_handles()).items():
        want = gt1.sample_world(v[:, :2]) + 0.03
        ok = np.isfinite(want)
        assert ok.mean() > 0.9
        np.testing.assert_allclose(v[ok, 2], want[ok], atol=1e-4)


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
    assert set(ts.label_handles()["cells"]) == {1}
    assert tuple(int(x) for x in ts.label_handles()["cells"][1].color) == (0x80, 0x80, 0x80)
    os.remove(p / "derived" / "labels" / "label_map.npz")
    gone = ts.apply(st, r, r.robot(), label_classes=VOCAB)["labels"]
    assert gone == {"available": False} and ts.label_handles() == {}


def test_refresh_session_reapplies_the_tabs_of_that_session(session):
    """After a propagation the labels route calls ViewerManager.refresh_session: every tab of the
    session gets a new version (its worker re-applies the scene) and a 'labels' event."""
    from terrainstudio.workspace import SessionCatalogue
    from terrainstudio.server.viewer import ViewerManager

    vm = ViewerManager(SessionCatalogue(session.parent), label_classes=lambda: VOCAB)
    try:
        a = vm.set_state("tab-aaaa", {"session_id": "run", "frame": 3})
        va = a.version
        assert vm.refresh_session("run") == 1
        assert a.version == va + 1 and a.events[-1][1] == {"type": "labels", "session_id": "run"}
        assert vm.refresh_session("other") == 0
        assert vm.label_classes() == VOCAB
    finally:
        vm.stop()
