"""Issue 20 point 7: a damaged recording names its fault and the repair; `import dem --no-progress`;
`--pose-source tf` on a bag without /tf says so. Point 5 for bags: (0, 0, 0) padding counted."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from terrainstudio.cli import app
from terrainstudio.sessions.importers import ImporterError
from terrainstudio.sessions.importers.bag import BagImportConfig, import_bag
from terrainstudio.testing.synthetic_bag import write_synthetic_bag

runner = CliRunner()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("err")
    write_synthetic_bag(d / "s.bag", "ros1", duration_s=1.0, cloud_points=100, image_hz=1.0)
    return d


@pytest.mark.parametrize("frac", [0.3, 0.97])
def test_cut_ros1_bag_suggests_reindexing(small, tmp_path, frac):
    data = (small / "s.bag").read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(ImporterError, match=r"cut.bag: expected a readable ros1 recording, found a damaged ROS1 bag: its index .* missing or damaged.*rosbag reindex cut.bag"):
        import_bag(cut, tmp_path / "out")
    res = runner.invoke(app, ["import", "bag", str(cut), "--out", str(tmp_path / "out"), "--no-progress"])
    assert res.exit_code == 2 and "rosbag reindex cut.bag" in res.output and "Traceback" not in res.output


def test_cut_mcap_suggests_recovery(tmp_path):
    write_synthetic_bag(tmp_path / "m", "mcap", duration_s=1.0, cloud_points=100, image_hz=1.0)
    f = tmp_path / "m" / "m.mcap"
    b = f.read_bytes()
    f.write_bytes(b[: len(b) // 2])
    with pytest.raises(ImporterError, match=r"a truncated MCAP file: its summary / end magic is missing.*ros2 bag reindex"):
        import_bag(tmp_path / "m", tmp_path / "out")
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(b[: len(b) // 2])
    with pytest.raises(ImporterError, match=r"mcap recover bare.mcap -o recovered.mcap"):
        import_bag(bare, tmp_path / "out")


def test_pose_source_tf_without_tf_says_so(small, tmp_path):
    with pytest.raises(ImporterError, match=r"--pose-source tf: expected /tf messages \(a chain odom -> base_link\), found no /tf topic in the recording; it has odometry on /odom: use --pose-source odom"):
        import_bag(small / "s.bag", tmp_path / "out", BagImportConfig(pose_source="tf"))


def test_dem_no_progress(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "m_100cm.png"), np.full((10, 12), 50, np.uint8))
    res = runner.invoke(app, ["import", "dem", str(tmp_path / "m_100cm.png"), "--out", str(tmp_path / "s"), "--resolution", "0.1", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "raster" not in res.output and "session written" in res.output
    res = runner.invoke(app, ["import", "dem", str(tmp_path / "m_100cm.png"), "--out", str(tmp_path / "s2"), "--resolution", "0.1"])
    assert res.exit_code == 0 and "raster" in res.output  # the bar's stage


def test_bag_counts_points_at_the_origin(tmp_path):
    from terrainstudio.sessions import SessionReader

    truth = write_synthetic_bag(tmp_path / "z.bag", "ros1", duration_s=1.0, cloud_points=200, image_hz=1.0, zero_points=7)
    r = SessionReader(import_bag(tmp_path / "z.bag", tmp_path / "s"))
    counts = r.manifest["source"]["counts"]
    n = len(truth.cloud_t)
    assert counts["points_at_origin_dropped"] == 7 * n and counts["points_dropped_by_range"] >= 7 * n
    first = truth.clouds_sensor[0][:, :3]  # the published cloud, padding included
    assert len(r.lidar_scan(0)) == int((np.linalg.norm(first, axis=1) >= 0.3).sum()) == len(first) - 7 - int(((np.linalg.norm(first, axis=1) < 0.3) & np.any(first != 0, axis=1)).sum())
