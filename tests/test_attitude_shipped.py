"""The shipped doc 002 model (models/attitude) on a fixed held-out run: the bundled
sample_data/indoor_obstacles (seed 0, an evaluation seed: never trained on). Asserts what was
measured when the model was shipped (docs/ATTITUDE.md), with a margin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

MODEL = Path("models/attitude")
RUN = "sample_data/indoor_obstacles"

# measured when shipped (D = 0, 20, 40 cm; docs/ATTITUDE.md): pitch RMS GP 2.96, 2.19, 2.45 deg, PWC
# 2.80, 2.30, 2.58 deg, linear 3.40, 3.05, 3.03 deg: GP below linear by 0.63 deg on their mean, PWC by
# 0.60 deg; each asserted with half of it (and both below linear at every distance)
MARGIN_DEG = {"gp": 0.30, "pwc": 0.30}

pytestmark = pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/attitude is not shipped in this checkout")


@pytest.fixture(scope="module")
def table():
    from terrainstudio.learn.attitude.evaluate import evaluate_attitude

    return evaluate_attitude([MODEL], [RUN], shifts=(0, 2, 4), physics=False)


def test_shipped_model_loads_and_is_small():
    from terrainstudio.learn.attitude.models import AttitudeModel
    from terrainstudio.learn.checkpoint import check_checkpoint_size

    m = AttitudeModel.load(MODEL)
    assert m.methods == ["linear", "pwc", "gp"] and check_checkpoint_size(MODEL) <= 10 * 2**20
    assert (MODEL / "README.md").is_file()


def _mean_pitch(table, method: str) -> float:
    return float(np.mean([row["pitch"][f"attitude/{method}"] for row in table["rows"]]))


@pytest.mark.parametrize("method", ["gp", "pwc"])
def test_pitch_error_below_linear_with_a_margin(table, method):
    ours, lin = _mean_pitch(table, method), _mean_pitch(table, "linear")
    assert ours < lin - MARGIN_DEG[method], (method, ours, lin)
    for row in table["rows"]:  # and at every distance
        assert row["pitch"][f"attitude/{method}"] < row["pitch"]["attitude/linear"], (method, row)
