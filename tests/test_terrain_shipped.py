"""The shipped doc 001 model (models/terrain_erfnet, scripts/train_models.sh terrain_chain) on a
freshly simulated held-out run (seed 2: never trained on): the mean per-class accuracy against the
simulator's true class images, with a margin below the figure docs/TERRAIN.md reports."""

from __future__ import annotations

from pathlib import Path

import pytest

MODEL = Path(__file__).resolve().parents[1] / "models" / "terrain_erfnet"

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not (MODEL / "card.json").exists(), reason="models/terrain_erfnet not shipped")]


def test_shipped_terrain_model_on_a_held_out_run(tmp_path):
    import torch

    from terrainstudio.learn.checkpoint import MAX_CHECKPOINT_BYTES, checkpoint_size_bytes
    from terrainstudio.learn.terrain.evaluate import evaluate_terrain
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    torch.set_num_threads(1)
    assert checkpoint_size_bytes(MODEL) <= MAX_CHECKPOINT_BYTES
    p = simulate(SimConfig(world="terrain_classes", seed=2, duration_s=120.0, rate_hz=100.0, features=False,
                           keyframe_interval_s=60.0, camera_rate_hz=0.5, image_width=160, image_height=120), tmp_path).path
    res = evaluate_terrain([MODEL], [p])[0]
    print(res["mean_class_accuracy"], res["per_class_accuracy"], res["score"])
    assert res["mean_class_accuracy"] >= 0.85
    assert all(a is not None and a >= 0.6 for a in res["per_class_accuracy"].values())
    assert res["score"]["pixels"] > 0 and res["score"]["rmse"] < 1.2
