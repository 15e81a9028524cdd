"""The georeferenced feature store: delayed pairing within 0.2 m against brute force, persistence, pruning."""

import numpy as np
import pytest

from terrainstudio.learn.cot.store import FeatureStore


def test_pairing_matches_brute_force_and_survives_reopening(tmp_path):
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(430000, 430005, 2000), rng.uniform(5.5e6, 5.5e6 + 5, 2000), rng.normal(200, 0.1, 2000)])
    F = rng.normal(size=(2000, 7))
    t = np.repeat(np.arange(4, dtype=np.int64) * 10**9, 500)
    path = tmp_path / "data" / "cot_features.sqlite"
    with FeatureStore(path, dim=7) as fs:
        for k in range(4):
            fs.add("run", t[k * 500], xyz[k * 500:(k + 1) * 500], F[k * 500:(k + 1) * 500])
        assert len(fs) == 2000
    queries = xyz[rng.choice(2000, 30)][:, :2] + rng.normal(0, 0.1, (30, 2))
    with FeatureStore(path) as fs:  # reopened: dimension and rows from the file
        assert fs.dim == 7 and len(fs) == 2000
        for q in queries:
            X, ids, P = fs.pair(q, radius=0.2)
            ref = np.flatnonzero(np.hypot(xyz[:, 0] - q[0], xyz[:, 1] - q[1]) <= 0.2)
            np.testing.assert_array_equal(ids - 1, ref)
            np.testing.assert_array_equal(X, F[ref])
            np.testing.assert_array_equal(P, xyz[ref])
            Xb, idb, _ = fs.pair(q, radius=0.2, before_t_ns=2 * 10**9)  # only what was seen before t
            np.testing.assert_array_equal(idb - 1, ref[t[ref] < 2 * 10**9])
    with pytest.raises(ValueError, match="dimension 5, found dimension 7"):
        FeatureStore(path, dim=5)


def test_capacity_prunes_randomly(tmp_path):
    rng = np.random.default_rng(1)
    with FeatureStore(tmp_path / "fs.sqlite", dim=2, capacity=100, seed=3) as fs:
        pruned = [fs.add("a", 0, rng.uniform(0, 1, (60, 3)), rng.normal(size=(60, 2))) for _ in range(3)]
        assert pruned == [0, 20, 60] and len(fs) == 100
        X, ids, _ = fs.pair([0.5, 0.5], radius=2.0)
        assert len(ids) == 100 and ids.max() > 120 and ids.min() <= 60  # old and new rows both survive
        fs.clear("a")
        assert len(fs) == 0 and len(fs.pair([0.5, 0.5], 2.0)[1]) == 0
