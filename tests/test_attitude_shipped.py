"""The shipped doc 002 model (models/attitude) on a fixed held-out run: the bundled
sample_data/indoor_obstacles (seed 0, an evaluation seed: never trained on). Asserts what was
measured when the model was shipped (docs/ATTITUDE.md), with a margin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

MODEL = Path("models/attitude")
RUN = "sample_data/indoor_obstacles"

# measured when shipped (D = 0, 20, 40 cm): GP 3.07, 2.89, 2.93 deg, linear 3.39, 3.18, 3.19 deg (mean
# difference 0.29 deg); asserted with half of it
MARGIN_DEG = 0.15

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


def test_gp_pitch_error_below_linear_with_a_margin(table):
    gp = np.mean([row["pitch"]["attitude/gp"] for row in table["rows"]])
    lin = np.mean([row["pitch"]["attitude/linear"] for row in table["rows"]])
    assert gp < lin - MARGIN_DEG, (gp, lin)
    for row in table["rows"]:  # and at every distance
        assert row["pitch"]["attitude/gp"] < row["pitch"]["attitude/linear"], row
