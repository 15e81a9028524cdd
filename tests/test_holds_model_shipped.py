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
# CNN minus baseline on F1 and baseline minus CNN on balanced error, asserted only for the (class,
# baseline, metric) comparisons that held beyond the seed-to-seed spread over three training seeds
# on the seed 0 runs (docs/HOLDS.md "Shipped models"); each margin is about half of what the shipped
# models reach on this run (deterministic; the margins absorb small changes). MEASURED_HERE: the
# shipped models on this run, for the record.
MARGINS = {  # {(class, baseline, metric): margin}; not beyond the spread, so not asserted: I only's hand F1
    ("foot", "holds_no_angle", "f1"): 0.012, ("foot", "holds_no_angle", "balanced_error"): 0.009,
    ("hand", "holds_no_angle", "f1"): 0.14, ("hand", "holds_no_angle", "balanced_error"): 0.048,
    ("foot", "holds_i_only", "f1"): 0.031, ("foot", "holds_i_only", "balanced_error"): 0.024,
    ("hand", "holds_i_only", "balanced_error"): 0.002,
    ("foot", "holds_d_only", "f1"): 0.017, ("foot", "holds_d_only", "balanced_error"): 0.014,
    ("hand", "holds_d_only", "f1"): 0.043, ("hand", "holds_d_only", "balanced_error"): 0.003,
    ("foot", "holds_svm", "f1"): 0.14, ("foot", "holds_svm", "balanced_error"): 0.12,
    ("hand", "holds_svm", "f1"): 0.09, ("hand", "holds_svm", "balanced_error"): 0.016,
}
MEASURED_HERE = {  # seed 1, 10 s per terrain: 30 images, 5,233 patches with depth (foot 33.4 %, hand 6.9 % positive)
    ("foot", "holds_no_angle"): (0.025, 0.018), ("hand", "holds_no_angle"): (0.271, 0.096),
    ("foot", "holds_i_only"): (0.062, 0.048), ("hand", "holds_i_only"): (0.014, 0.005),
    ("foot", "holds_d_only"): (0.035, 0.028), ("hand", "holds_d_only"): (0.086, 0.006),
    ("foot", "holds_svm"): (0.286, 0.241), ("hand", "holds_svm"): (0.185, 0.032),
}  # (F1, balanced error) margins of the CNN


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
    assert MARGINS, "no comparison asserted"
    for (c, base, metric), margin in MARGINS.items():
        ours, other = t["holds_cnn"][c][metric], t[base][c][metric]
        better = ours - other if metric == "f1" else other - ours
        assert better >= margin, (c, base, metric, ours, other, margin)
