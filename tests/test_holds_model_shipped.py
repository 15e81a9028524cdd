"""The shipped doc 004 hold checkpoints (models/holds_*) on a small freshly simulated held-out run
(seed 1 of each hold terrain, 10 s; training used seeds >= 100): Table II's shape with the margins that
the shipped models reach (docs/HOLDS.md "Shipped models"). Skipped while models/ has no hold model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
NAMES = ["holds_cnn", "holds_no_angle", "holds_i_only", "holds_d_only", "holds_svm"]
WORLDS = ["holds_wall", "holds_floor", "holds_stairs"]
SEED = 1  # an evaluation seed (0-9 are never trained on)
# Measured on this run (seed 1, 10 s per terrain: 30 images, 3,834 patches with depth) with the
# shipped models, CNN minus baseline: foot F1 +0.051 / +0.012 / +0.250 / +0.342 and balanced error
# -0.044 / -0.009 / -0.284 / -0.263 against no angle / I only / D only / SVM; hand F1 +0.401 /
# +0.075 / +0.243 / +0.211, balanced error -0.184 / -0.013 / -0.051 / -0.036. Asserted: about half
# of each (the run and the models are deterministic; the margins absorb small changes). Over three
# training seeds on the seed 0 runs the hand row against I only is NOT beyond the seed spread
# (docs/HOLDS.md), so this is the shipped checkpoint's ordering, not a general claim.
MARGINS = {  # class: {baseline: (F1 margin, balanced error margin)}
    "foot": {"holds_no_angle": (0.025, 0.02), "holds_i_only": (0.005, 0.004), "holds_d_only": (0.12, 0.14),
             "holds_svm": (0.17, 0.13)},
    "hand": {"holds_no_angle": (0.2, 0.09), "holds_i_only": (0.035, 0.006), "holds_d_only": (0.12, 0.025),
             "holds_svm": (0.1, 0.018)},
}


def _shipped() -> list[Path]:
    return [MODELS / n for n in NAMES if (MODELS / n / "card.json").is_file()]


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    from terrainstudio.sessions.simulate.run import SimConfig, simulate
    from terrainstudio.sessions.simulate.sensors import LidarConfig

    out = tmp_path_factory.mktemp("holds_heldout")
    for w in WORLDS:
        simulate(SimConfig(world=w, seed=SEED, duration_s=10.0, features=False,
                           lidar=LidarConfig(beams=91, line_rate_hz=5.0)), out)
    return out


@pytest.mark.slow
def test_shipped_hold_models_reproduce_table_ii_shape(heldout):
    if len(_shipped()) < len(NAMES):
        pytest.skip(f"models/ lacks the hold checkpoints {NAMES} (run CHAINS=holds bash scripts/train_models.sh)")
    import torch

    from terrainstudio.learn.holds.evaluate import evaluate_holds

    torch.set_num_threads(1)
    for d in _shipped():
        card = json.loads((d / "card.json").read_text())
        assert card["task"] == "holds" and all(int(x["name"].rsplit("_s", 1)[1]) >= 100 for x in card["data"])
    res = evaluate_holds(_shipped(), sorted(heldout.iterdir()))
    t = res["table_ii"]
    assert set(res["table_i"]["holds_cnn"]) == set(WORLDS)
    for c, margin in MARGINS.items():
        for base, (m_f1, m_ber) in margin.items():
            ours, other = t["holds_cnn"][c], t[base][c]
            assert ours["f1"] - other["f1"] >= m_f1, (c, base, ours["f1"], other["f1"])
            assert other["balanced_error"] - ours["balanced_error"] >= m_ber, (c, base, ours["balanced_error"], other["balanced_error"])
