"""``terrainstudio holds-dataset`` / ``export-holds`` / ``import-holds`` on a small climbing-wall session."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from terrainstudio.cli import app
from terrainstudio.labels.holds import read_class_png, write_class_png
from terrainstudio.labels.holds_coco import coco_to_masks
from terrainstudio.labels.patches import PatchSet
from terrainstudio.testing.wall import make_wall_session, wall_truth


def test_holds_cli_import_export_dataset(tmp_path):
    sess = make_wall_session(tmp_path)
    run = CliRunner().invoke
    r = run(app, ["holds-dataset", str(sess), "--out", str(tmp_path / "none.npz")])
    assert r.exit_code == 2 and "expected at least one image with a painted hold mask" in r.output
    (tmp_path / "in" / "arm").mkdir(parents=True)
    write_class_png(tmp_path / "in" / "arm" / "000001.png", wall_truth(), color=True)
    r = run(app, ["import-holds", str(sess), str(tmp_path / "in")])
    assert r.exit_code == 0, r.output
    assert "arm/1 (version 1)" in r.output
    r = run(app, ["export-holds", str(sess), "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    assert np.array_equal(read_class_png(tmp_path / "out" / "arm" / "000001.png"), wall_truth())
    coco = json.loads((tmp_path / "out" / "holds_coco.json").read_text())
    assert coco["images"][0]["tilt"] == 0.5 and coco["images"][0]["frame"] == 4
    assert np.array_equal(coco_to_masks(coco)[1], wall_truth())
    r = run(app, ["holds-dataset", str(sess), "--out", str(tmp_path / "d.npz")])
    assert r.exit_code == 0, r.output
    ps = PatchSet.load_npz(tmp_path / "d.npz")
    assert len(ps) == 266 * 9 and ps.sources == ["arm/1"]
    assert np.allclose(ps.side[0], [np.cos(0.5), np.sin(0.5), 0.5 / (np.pi / 2)])
    assert ps.labels[ps.variant == 0].any(axis=0).all()
    r = run(app, ["holds-dataset", str(sess), "--out", str(tmp_path / "t.npz"), "--source", "truth", "--variants", "1"])
    assert r.exit_code == 0 and len(PatchSet.load_npz(tmp_path / "t.npz")) == 2 * 266
    r = run(app, ["import-holds", str(sess), str(tmp_path / "nothing.png")])
    assert r.exit_code == 2 and "expected a PNG file or a folder" in r.output
