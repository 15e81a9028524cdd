"""Export round trip (export, re-import, equal) for CSV and JSON, per-frame .npy and PNG masks,
the torch Dataset, and the CLI commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from terrainstudio.labels.export import (
    export_labels,
    import_labels,
    parse_transitions_csv,
    parse_transitions_json,
    transitions_csv,
)
from terrainstudio.labels.propagate import PropagationConfig, propagate
from terrainstudio.labels.store import LabelError, LabelStore, Transition
from terrainstudio.labels.transitions import frame_classes
from terrainstudio.sessions import SessionReader
from terrainstudio.testing.striped import make_striped_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    return make_striped_session(d, "run_a", n_frames=240, image_every=24)


@pytest.fixture()
def labelled(session, tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite")
    reader = SessionReader(session)
    ts = reader.timestamps
    v = 0
    for f, k in [(0, 1), (37, 3), (38, 2), (120, 5), (200, 3)]:
        v = store.insert_transition("run_a", f, int(ts[f]), k, v).version
    return reader, store


def test_csv_json_round_trip(labelled, tmp_path):
    reader, store = labelled
    written = export_labels(reader, "run_a", store, tmp_path / "out", formats=["csv", "json", "npy"])
    before = store.transitions("run_a")
    # re-import into a fresh store: equal transitions, equal export files
    other = LabelStore(tmp_path / "other.sqlite")
    import_labels(reader, "run_a", other, written["csv"][0])
    assert other.transitions("run_a") == before
    other2 = LabelStore(tmp_path / "other2.sqlite")
    import_labels(reader, "run_a", other2, written["json"][0])
    assert other2.transitions("run_a") == before
    again = export_labels(reader, "run_a", other, tmp_path / "out2", formats=["csv", "json", "npy"])
    assert open(again["csv"][0]).read() == open(written["csv"][0]).read()
    j1, j2 = json.load(open(written["json"][0])), json.load(open(again["json"][0]))
    j1.pop("version"), j2.pop("version")
    assert j1 == j2
    np.testing.assert_array_equal(np.load(again["npy"][0]), np.load(written["npy"][0]))
    fc = np.load(written["npy"][0])
    assert fc.dtype == np.uint8 and fc.shape == (240,)
    np.testing.assert_array_equal(fc, frame_classes(before, 240))
    # import is one undoable edit
    st = other.undo("run_a", other.version("run_a"))
    assert st.transitions == []


def test_csv_columns_and_intervals(labelled):
    reader, store = labelled
    text = transitions_csv("run_a", store.transitions("run_a"), reader.timestamps, store.classes())
    rows = [r.split(",") for r in text.strip().splitlines()]
    assert rows[0][:4] == ["session", "t_start", "t_end", "class"]
    assert [r[3] for r in rows[1:]] == ["asphalt", "grass", "path", "sand", "grass"]
    # contiguous: each t_end is the next t_start; the last covers the last frame
    t = [(int(r[1]), int(r[2])) for r in rows[1:]]
    assert all(a[1] == b[0] for a, b in zip(t, t[1:]))
    assert t[-1][1] == int(reader.timestamps[-1]) + 1


def test_import_errors(labelled):
    reader, store = labelled
    ts, vocab = reader.timestamps, store.classes()
    with pytest.raises(LabelError, match="header"):
        parse_transitions_csv("a,b\n1,2\n", ts, vocab)
    with pytest.raises(LabelError, match="line 2.*class"):
        parse_transitions_csv("t_start,class\n0,lava\n", ts, vocab)
    with pytest.raises(LabelError, match="line 3.*t_start"):
        parse_transitions_csv("t_start,class\n0,grass\nsoon,sand\n", ts, vocab)
    with pytest.raises(LabelError, match="session"):
        parse_transitions_csv("session,t_start,class\nrun_b,0,grass\n", ts, vocab, session="run_a")
    with pytest.raises(LabelError, match="t_start"):
        parse_transitions_csv(f"t_start,class\n{int(ts[-1]) + 5},grass\n", ts, vocab)
    with pytest.raises(LabelError, match="same frame|two transitions"):
        parse_transitions_csv(f"t_start,class\n{int(ts[3])},grass\n{int(ts[3]) - 1},sand\n", ts, vocab)
    with pytest.raises(LabelError, match="transitions"):
        parse_transitions_json({"x": 1}, ts, vocab)
    # a time between frames starts at the next frame; class ids work too
    got = parse_transitions_csv(f"t_start,class_id\n{int(ts[10]) - 1},4\n", ts, vocab)
    assert got == [Transition(10, int(ts[10]), 4)]


def test_png_masks_and_dataset(labelled, tmp_path):
    import cv2
    import torch

    from terrainstudio.labels.dataset import TerrainLabelDataset

    reader, store = labelled
    out = tmp_path / "out"
    written = export_labels(reader, "run_a", store, out, formats=["png"], progress=False)
    res = propagate(reader, store.transitions("run_a"), PropagationConfig(), progress=False)
    files = sorted((out / "masks" / "front").glob("*.png"))
    assert len(files) == len(res.images) == 10
    for f, s in zip(files, res.images):
        m = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert m.dtype == np.uint8 and m.shape == (120, 160)
        assert int(np.count_nonzero(m)) == s.n_labelled
        assert set(np.unique(m)) <= {0, 1, 2, 3, 5}
    assert "npy" in written and (out / "label_map.npz").is_file()
    ds = TerrainLabelDataset(reader, masks_dir=out)
    assert 0 < len(ds) <= 10
    image, mask = ds[0]
    assert image.shape == (3, 120, 160) and image.dtype == torch.float32 and 0 <= image.min() and image.max() <= 1
    assert mask.shape == (120, 160) and mask.dtype == torch.int64 and (mask > 0).any()
    cam, m, _ = ds.items[0]
    np.testing.assert_array_equal(mask.numpy(), cv2.imread(str(out / "masks" / cam / f"{m:06d}.png"), cv2.IMREAD_UNCHANGED))
    np.testing.assert_allclose(image.numpy().transpose(1, 2, 0) * 255, reader.image(cam, m), atol=1e-3)
    loader = torch.utils.data.DataLoader(ds, batch_size=2)
    xb, yb = next(iter(loader))
    assert xb.shape == (2, 3, 120, 160) and yb.shape == (2, 120, 160)
    with pytest.raises(ValueError, match="masks_dir"):
        TerrainLabelDataset(reader, masks_dir=tmp_path / "nothing")


def test_cli_round_trip(session, tmp_path):
    from typer.testing import CliRunner

    from terrainstudio.cli import app

    db = tmp_path / "cli.sqlite"
    csv_in = tmp_path / "in.csv"
    ts = SessionReader(session).timestamps
    csv_in.write_text(f"session,t_start,class\nrun_a,{int(ts[0])},asphalt\nrun_a,{int(ts[100])},dirt\n")
    runner = CliRunner()
    r = runner.invoke(app, ["import-labels", str(session), str(csv_in), "--db", str(db)])
    assert r.exit_code == 0, r.output
    assert "imported 2 transitions" in r.output
    out = tmp_path / "cli_out"
    r = runner.invoke(app, ["export-labels", str(session), "--format", "csv", "--format", "npy", "--out", str(out), "--db", str(db)])
    assert r.exit_code == 0, r.output
    text = (out / "run_a_transitions.csv").read_text()
    assert ",dirt,4,100,239" in text
    r = runner.invoke(app, ["import-labels", str(session), str(out / "run_a_transitions.csv"), "--db", str(tmp_path / "b.sqlite")])
    assert r.exit_code == 0
    assert LabelStore(tmp_path / "b.sqlite").transitions("run_a") == LabelStore(db).transitions("run_a")
    r = runner.invoke(app, ["export-labels", str(session), "--format", "tiff", "--db", str(db)])
    assert r.exit_code == 2 and "format" in r.output
    r = runner.invoke(app, ["import-labels", str(session), str(tmp_path / "missing.csv"), "--db", str(db)])
    assert r.exit_code == 2
