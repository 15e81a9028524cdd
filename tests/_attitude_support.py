"""A small attitude model and a data folder for the API and browser tests of doc 002."""

from __future__ import annotations

import shutil
from contextlib import contextmanager
from pathlib import Path

SMALL_OPTS = dict(linear_features=8, pwc_features_pitch=8, pwc_features_roll=4, gp_features=6, gp_subset=120)


def make_attitude_world(root: Path) -> tuple[Path, Path]:
    """``(data_dir, models_dir)``: copies of the bundled indoor_obstacles (tracked robot) and
    terrain_patches (quadruped) runs, and a small attitude model trained on the indoor run."""
    from terrainstudio.learn.attitude.train import AttitudeTrainOptions, train_attitude

    data = root / "data"
    data.mkdir(parents=True)
    for name in ("indoor_obstacles", "terrain_patches"):
        shutil.copytree(Path("sample_data") / name, data / name, ignore=shutil.ignore_patterns("derived"))
    models = root / "models"
    train_attitude([data / "indoor_obstacles"], AttitudeTrainOptions(**SMALL_OPTS)).save(models / "attitude_small")
    return data, models


@contextmanager
def attitude_workspace(root: Path):
    """A Workspace over :func:`make_attitude_world`'s data, its model folder in TERRAINSTUDIO_MODELS."""
    import pytest

    from terrainstudio.workspace import Workspace

    data, models = make_attitude_world(root)
    mp = pytest.MonkeyPatch()
    mp.setenv("TERRAINSTUDIO_MODELS", str(models))
    ws = Workspace(data)
    try:
        yield ws, data
    finally:
        ws.close()
        mp.undo()
