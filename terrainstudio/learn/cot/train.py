"""Online training of every Table I learner as the runs replay (doc 003 sec. III-C, learning phase).

For each training run, in time order:

1. the features of the robot's view of each RGB-D image go to the feature store with the image's
   time (:func:`~.dataset.robot_view_features`; the store lives in the data folder);
2. at the end of each stride the store is asked for the features within 0.2 m of the stride's
   position that were seen before (delayed pairing); each is paired with the stride's CoT;
3. every learner of every feature set first **predicts** the stride's CoT from those features
   (the mean of its predictions: the prequential error of the learning phase), then **learns**
   the pairs (at most ``max_pairs`` a stride, a seeded random choice). The batch learners (SVR,
   tree) refit on their reservoir every ``refit_every`` samples and once at the end.

The scales of the learners (feature means / deviations, the CoT mean / deviation and the range
of the Hoeffding tree's 10 classes) come from the training runs' stored features and CoT signals.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .features import feature_set_columns, feature_set_names
from .learners import INCREMENTAL, LEARNERS, make_learner
from .model import CotModel, save_cot_model
from .signal import cot_per_stride
from .store import FeatureStore

__all__ = ["CotTrainConfig", "train_cot", "replay_session", "STORE_FILE"]

STORE_FILE = "cot_features.sqlite"


@dataclass
class CotTrainConfig:
    """What ``terrainstudio train cot`` does (the defaults are doc 003's where it gives a value)."""

    learners: list[str] = field(default_factory=lambda: list(LEARNERS))
    feature_sets: list[tuple[str, str]] = field(default_factory=feature_set_names)
    pair_radius: float = 0.2
    n_queries: int = 150
    max_pairs: int = 10
    refit_every: int = 1000
    max_buffer: int = 1500
    store_capacity: int | None = None
    seed: int = 0


def _pairs_of(store: FeatureStore, session: str, sig, radius: float, rng, max_pairs: int, t_end: np.ndarray):
    """Per valid stride: (stride index, paired features (K, 23)) with at most max_pairs rows."""
    for s in np.flatnonzero(sig.valid()):
        X, _, _ = store.pair(sig.xyz[s, :2], radius, session=session, before_t_ns=int(t_end[s]))
        if len(X) == 0:
            continue
        if len(X) > max_pairs:
            X = X[np.sort(rng.choice(len(X), max_pairs, replace=False))]
        yield s, X


def replay_session(model: CotModel, store: FeatureStore, reader, cfg: CotTrainConfig, learn: bool = True) -> dict:
    """Replay one run through every learner: prequential predictions, then learning.

    Returns ``{key: abs errors (S',)}`` of the strides that had paired features.
    """
    sig = cot_per_stride(reader)
    t = np.asarray(reader.timestamps, np.int64)
    t_end = t[np.minimum(sig.end, len(t) - 1)]
    rng = np.random.default_rng([cfg.seed, 77])
    errors: dict = {k: [] for k in model.learners}
    cols = {k: feature_set_columns(k[1], k[2]) for k in model.learners}
    for s, X in _pairs_of(store, reader.name, sig, cfg.pair_radius, rng, cfg.max_pairs, t_end):
        y = float(sig.cot[s])
        for key, lr in model.learners.items():
            p = lr.predict(X[:, cols[key]])
            if np.isfinite(p).all():
                errors[key].append(abs(float(p.mean()) - y))
            if learn:
                lr.learn_many(X[:, cols[key]], np.full(len(X), y))
    return {k: np.asarray(v) for k, v in errors.items()}


def _fill_store(store: FeatureStore, reader, cfg: CotTrainConfig, progress=None) -> int:
    from .dataset import robot_view_features

    store.clear(reader.name)
    n = 0
    n_img = sum(len(reader.camera_frames(c)) for c in reader.cameras)
    for i, (t_ns, xyz, F) in enumerate(robot_view_features(reader, n_queries=cfg.n_queries, seed=cfg.seed)):
        store.add(reader.name, t_ns, xyz, F)
        n += len(F)
        if progress:
            progress("robot view features", i + 1, n_img)
    return n


def train_cot(sessions, out_dir, cfg: CotTrainConfig | None = None, name: str | None = None, progress=None, store_path=None) -> Path:
    """Train every (learner, feature set) online on the training runs and write the checkpoint.

    Args:
        sessions: training session folders (simulated runs of seeds >= 100 by the project's rule).
        out_dir: checkpoint folder (e.g. ``models/cot``).
        store_path: the feature store (default ``<data folder of the first run>/cot_features.sqlite``).
        progress: ``callable(stage, done, total)``.
    """
    from terrainstudio.learn.checkpoint import data_entry
    from terrainstudio.sessions import SessionReader

    cfg = cfg or CotTrainConfig()
    tic = time.perf_counter()
    readers = [SessionReader(p) for p in sessions]
    if not readers:
        raise ValueError("train cot: expected at least one training session")
    sigs = [cot_per_stride(r) for r in readers]  # fails early, naming a session without power / velocity
    for r in readers:
        if not r.cameras:
            raise ValueError(f"session {r.name}: doc 003's learning phase needs the robot's RGB-D images; this session has no camera")
    store_path = Path(store_path) if store_path else Path(readers[0].path).parent / STORE_FILE
    with FeatureStore(store_path, dim=23, capacity=cfg.store_capacity, seed=cfg.seed) as store:
        for i, r in enumerate(readers):
            if progress:
                progress(f"features {r.name}", i, len(readers))
            _fill_store(store, r, cfg, progress)
        allF = np.concatenate([store.features(r.name) for r in readers])
        y = np.concatenate([s.cot[s.valid()] for s in sigs])
        x_mean, x_std = allF.mean(0), allF.std(0)
        y_mean, y_std = float(y.mean()), float(y.std())
        y_lo, y_hi = (float(v) for v in np.percentile(y, [1, 99]))
        learners = {}
        for kind in cfg.learners:
            for fs in cfg.feature_sets:
                c = feature_set_columns(*fs)
                extra = {"y_lo": y_lo, "y_hi": y_hi} if kind == "hoeffding" else {}
                if kind not in INCREMENTAL:
                    extra = {"refit_every": cfg.refit_every, "max_buffer": cfg.max_buffer}
                learners[(kind, *fs)] = make_learner(kind, x_mean[c], x_std[c], y_mean, y_std, seed=cfg.seed, **extra)
        model = CotModel(learners)
        prequential: dict = {k: [] for k in learners}
        for i, r in enumerate(readers):
            if progress:
                progress("replay", i, len(readers))
            errs = replay_session(model, store, r, cfg)
            for k, e in errs.items():
                prequential[k].append(e)
        for lr in learners.values():
            lr.finish()
        if progress:
            progress("replay", len(readers), len(readers))
    pre = {"/".join(k): float(np.concatenate(v).mean()) if sum(len(a) for a in v) else None for k, v in prequential.items()}
    model.info = {"train_prequential_mean_abs_error": pre, "table": []}
    dt = time.perf_counter() - tic
    config = {**asdict(cfg), "robot": readers[0].robot_name, "store": str(store_path), "cot_range": [y_lo, y_hi]}
    return save_cot_model(out_dir, model, name or Path(out_dir).name, data=[data_entry(r.path, "train") for r in readers],
                          config=config, metrics={}, train_time_s=dt)
