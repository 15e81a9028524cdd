"""The shipped doc 003 model (models/cot): its held-out Table I, and the learned CoT ranks the
simulator's materials in their true order on the sample run's aerial scan (seed 0, never trained on)."""

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "cot"
pytestmark = pytest.mark.skipif(not (MODEL / "card.json").is_file(), reason="models/cot not trained (scripts/train_models.sh, chain cot)")


@pytest.fixture(scope="module")
def model():
    from terrainstudio.learn.cot.model import load_cot_model

    return load_cot_model(MODEL)


def test_card_holds_table1_of_held_out_runs(model):
    from terrainstudio.learn.checkpoint import check_checkpoint_size

    card = model.info["card"]
    assert check_checkpoint_size(MODEL) <= 10 * 1024 * 1024
    assert sorted(card.extra["held_out_sessions"]) == sorted(f"terrain_patches_s{s}" for s in range(10))
    assert all(int(d["path"].rsplit("_s", 1)[1]) >= 100 for d in card.data)  # trained on seeds >= 100 only
    rows = card.extra["table"]
    assert len(rows) == 4 * 24 and all(r["n"] > 1000 for r in rows)
    ivb = card.metrics["incremental_vs_batch"]
    assert ivb["best_incremental"] <= 1.2 * ivb["best_batch"]  # issue 18: incremental within 20 % of batch


def test_learned_cot_ranks_materials_in_true_order(model):
    from terrainstudio.learn.cot.dataset import MAP_PLANE
    from terrainstudio.learn.cot.features import compute_features
    from terrainstudio.sessions.simulate.aerial import read_aerial_scan
    from terrainstudio.sessions.simulate.materials import MATERIALS, material_id

    xyz, rgb, cls = read_aerial_scan(REPO / "sample_data" / "terrain_patches_aerial.laz")
    names = ["asphalt", "gravel", "grass", "dirt", "sand"]
    rng = np.random.default_rng(0)
    key = model.best()
    med = {}
    for n in names:
        idx = np.flatnonzero(cls == material_id(n))
        q = rng.choice(idx, 400, replace=False)
        F, cnt = compute_features(xyz, rgb, queries=xyz[q], plane=MAP_PLANE)
        med[n] = float(np.median(model.predict(key, F[cnt >= 5])))
    true_order = sorted(names, key=lambda n: MATERIALS[material_id(n)].cot)
    assert sorted(names, key=med.get) == true_order, (key, med)
