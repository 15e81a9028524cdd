"""Accuracy of propagated labels on simulated runs (issue: >= 95 % of the propagated label pixels
agree with the truth class when transitions are placed at the simulator's true change times)."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.labels.propagate import PropagationConfig, propagate, transitions_at_truth
from terrainstudio.labels.transitions import frame_classes
from terrainstudio.sessions import SessionReader
from terrainstudio.testing.striped import make_striped_session


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from terrainstudio.testing.synthetic import make_synthetic_session

    d = tmp_path_factory.mktemp("acc")
    out = {"stripes": make_striped_session(d, "stripes", n_frames=400, image_every=10)}
    for robot in ("tracked_flippers", "quadruped"):
        out[robot] = make_synthetic_session(d, robot, n_frames=400, n_images=16, robot=robot, with_lidar=False,
                                            n_keyframes=2, grid_shape=(32, 32))
    return out


@pytest.mark.parametrize("name", ["stripes", "tracked_flippers", "quadruped"])
def test_pixel_accuracy_at_true_transitions(runs, name):
    reader = SessionReader(runs[name])
    tr = transitions_at_truth(reader)
    assert len(tr) >= 2  # the run crosses terrain borders
    # per-frame classes reproduce the truth exactly
    np.testing.assert_array_equal(frame_classes(tr, reader.n_frames)[reader.frame_truth_class() > 0],
                                  reader.frame_truth_class()[reader.frame_truth_class() > 0])
    res = propagate(reader, tr, PropagationConfig(), compare_truth=True, progress=False)
    acc = res.pixel_accuracy()
    labelled = sum(s.n_labelled for s in res.images)
    print(f"{name}: {acc:.4f} of {labelled} labelled pixels agree with truth ({len(res.footholds)} footholds)")
    assert labelled > 1000
    assert acc >= 0.95


def test_wrong_transitions_are_detected(runs):
    """The accuracy figure can fail: shifting every transition by 4 s drops it well below 95 %."""
    reader = SessionReader(runs["stripes"])
    from terrainstudio.labels.store import Transition

    tr = transitions_at_truth(reader)
    shifted = [tr[0]] + [Transition(t.frame + 40, 0, t.class_id) for t in tr[1:]]
    res = propagate(reader, shifted, PropagationConfig(), compare_truth=True, progress=False)
    assert res.pixel_accuracy() < 0.9


def test_map_labels_match_world_truth(runs):
    from terrainstudio.testing.synthetic import terrain_class

    reader = SessionReader(runs["tracked_flippers"])
    res = propagate(reader, transitions_at_truth(reader), PropagationConfig(), progress=False)
    hm = res.label_map
    X, Y = hm.cell_centers()
    lab = hm.layers["label"]
    m = lab > 0
    assert m.sum() > 200
    assert (lab[m] == terrain_class(X[m], Y[m])).mean() >= 0.95


SAMPLE_DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "sample_data"
SAMPLE_RUNS = sorted(p.parent.name for p in SAMPLE_DATA.glob("*/manifest.json"))


@pytest.mark.parametrize("name", SAMPLE_RUNS or [pytest.param("none", marks=pytest.mark.skip(reason="sample_data/ holds no runs yet"))])
def test_sample_data_accuracy(name):
    """Every shipped simulated run with truth: >= 95 % of the propagated label pixels agree."""
    reader = SessionReader(SAMPLE_DATA / name)
    if reader.frame_truth_class() is None or not reader.cameras:
        pytest.skip(f"{name}: no per-frame truth class or no camera")
    tr = transitions_at_truth(reader)
    res = propagate(reader, tr, PropagationConfig(), compare_truth=True, progress=False)
    if res.pixel_accuracy() is None:
        pytest.skip(f"{name}: no truth_image_class masks")
    labelled = sum(s.n_labelled for s in res.images)
    print(f"sample_data/{name}: {res.pixel_accuracy():.4f} of {labelled} labelled pixels agree "
          f"({len(tr)} transitions, {len(res.footholds)} footholds, {len(res.images)} images)")
    assert labelled > 0
    assert res.pixel_accuracy() >= 0.95
