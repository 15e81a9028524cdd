"""Training of the doc 002 attitude regressors (sec. 4.1.2).

Training samples are those of prediction distance ``D = 0`` (the ROI under the robot's footprint,
features and attitude of the same frame, doc 002 sec. 4.1.1); the models are then evaluated at
``D = 0..4`` dm (Table 5.1, ``evaluate.py``).

* validation for Alg. 1's stopping rule: time blocks of the pooled samples
  (:func:`~terrainstudio.learn.splits.split_by_time_blocks`, blocks of 40 samples, a guard gap of
  10); the chosen features are then refitted on all samples;
* linear: at most 28 features (doc 002 sec. 5.2's choice for both angles); PWC: at most 60 (pitch)
  and 15 (roll);
* GP: ARD over the whole pool of 5522 features is out of reach on a CPU (one likelihood gradient
  costs ``n^2`` per length scale), so the GP's inputs are the first ``gp_features`` features that
  Alg. 1 picked for the linear models of pitch and roll (interleaved), then for the PWC models
  (``gp_pool``; duplicates dropped), plus the two flipper angles, and it is fitted on a random
  subset of ``gp_subset`` samples (seeded, 400 by default);
  its ARD length scales then weigh these inputs (doc 002 sec. 3.3.3). With ``selection_samples``
  Alg. 1 scores the candidates on a seeded random subset of that many samples (its cost grows with
  samples x 5522 candidates per step); the chosen features are still fitted on all samples. The noise variance may not
  fall below ``gp_noise_floor`` (5 %) of the target variance: left free, the likelihood chose
  0.03 % and the GP interpolated the training runs' DEM noise (held-out pitch RMS at D = 0: 2.83 deg
  without the floor, 2.57 deg with it, on a 60 s run of seed 7).

Example:
    >>> model = train_attitude(["tmp/att/train/indoor_obstacles_s100"])    # doctest: +SKIP
    >>> model.save("models/attitude")                                         # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from .dataset import AttitudeDataConfig, AttitudeSamples, attitude_samples, world_voxels
from .features import HaarPool
from .models import ANGLES, AttitudeModel
from .regression import GPRegressor, LinearRegressor, PWCRegressor, greedy_select, rms

__all__ = ["AttitudeTrainOptions", "train_attitude", "training_samples", "fit_attitude"]


@dataclass
class AttitudeTrainOptions:
    """Settings of :func:`train_attitude` (defaults: doc 002 and the CPU budget above)."""

    linear_features: int = 28  # most Haar features Alg. 1 selects for the linear model
    pwc_features_pitch: int = 60  # ... for the piecewise-constant pitch model
    pwc_features_roll: int = 15  # ... for the piecewise-constant roll model
    patience: int = 6  # Alg. 1 stops after this many additions without a lower validation error
    eps: float = 1e-3  # ridge term of eq. 3.5 (linear; times 1 / var(y))
    pwc_eps: float = 1.0  # ridge term of eq. 3.9 (PWC; times 1 / var(y)), also in Alg. 1's scoring of its candidates
    gp_features: int = 16  # selected Haar features the GP's ARD kernel sees (plus the two flipper angles)
    gp_pool: str = "linear+pwc"  # where they come from: Alg. 1's linear picks, then its PWC picks ("linear": those only)
    gp_subset: int = 400  # training samples of the exact GP (a seeded random subset)
    gp_restarts: int = 0  # extra random restarts of the GP's hyper-parameter fit
    gp_noise_floor: float = 0.05  # lower bound of the GP's noise level, fraction of var(y)
    selection_samples: int | None = 3000  # Alg. 1 scores candidates on this many samples (None: all)
    val_fraction: float = 0.2  # share of the samples (time blocks) that validate Alg. 1
    seed: int = 0  # validation split, subsets and GP restarts
    methods: tuple[str, ...] = ("linear", "pwc", "gp")  # which regressors to fit

    def __post_init__(self) -> None:
        if self.gp_pool not in ("linear", "linear+pwc"):
            raise ValueError(f"gp_pool: expected 'linear' or 'linear+pwc', found {self.gp_pool!r}")
        bad = set(self.methods) - {"linear", "pwc", "gp"}
        if bad or not self.methods:
            raise ValueError(f"methods: expected some of linear, pwc, gp, found {list(self.methods)}")
        for k in ("linear_features", "pwc_features_pitch", "pwc_features_roll", "gp_features", "gp_subset"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k}: expected a positive number, found {getattr(self, k)}")


def training_samples(sessions, cfg: AttitudeDataConfig = AttitudeDataConfig(), progress=None) -> AttitudeSamples:
    """The ``D = 0`` samples of every session, pooled (sessions opened with ``SessionReader``)."""
    from ...sessions.reader import SessionReader

    parts = []
    for p in sessions:
        r = p if hasattr(p, "poses") else SessionReader(p)
        parts.append(attitude_samples(r, 0, cfg, vox=world_voxels(r, cfg)))
        if progress:
            progress(f"{r.name}: {len(parts[-1])} samples")
    s = AttitudeSamples.concatenate(parts)
    if len(s) < 20:
        raise ValueError(f"only {len(s)} training samples in {len(parts)} session(s): too few to train")
    return s


def fit_attitude(samples: AttitudeSamples, opts: AttitudeTrainOptions = AttitudeTrainOptions(),
                 cfg: AttitudeDataConfig = AttitudeDataConfig(), progress=None) -> AttitudeModel:
    """Feature selection and the six regressors on pooled samples."""
    from ..splits import split_by_time_blocks

    t0 = time.perf_counter()
    pool = HaarPool(cfg.roi_shape)
    X = pool.compute(samples.heights, samples.variance, samples.flippers).astype(np.float32)
    m = len(X)
    _, val_idx = split_by_time_blocks(np.arange(m), opts.val_fraction, block_len=40, gap=10, seed=opts.seed)
    val = np.zeros(m, bool)
    val[val_idx] = True
    targets = {"roll": samples.roll, "pitch": samples.pitch}
    rows = np.arange(m)  # the samples Alg. 1 scores candidates on (all, or a seeded subset)
    if opts.selection_samples and m > opts.selection_samples:
        rows = np.sort(np.random.default_rng(opts.seed + 1).choice(m, opts.selection_samples, replace=False))
    Xs, vs = X[rows], val[rows]
    regs: dict = {}
    curves: dict = {}
    order: dict = {}
    order_p: dict = {}
    for angle in ANGLES:
        y = targets[angle]
        sel, curve = greedy_select("linear", Xs, y[rows], vs, opts.linear_features, opts.patience, opts.eps)
        order[angle] = sel
        if "linear" in opts.methods:
            regs.setdefault("linear", {})[angle] = LinearRegressor(opts.eps).fit_selected(X, y, sel)
            curves[f"linear.{angle}"] = curve
        if progress:
            progress(f"linear {angle}: {len(sel)} features, val RMS {np.degrees(min(curve)):.2f} deg")
        if "pwc" in opts.methods:
            k = opts.pwc_features_pitch if angle == "pitch" else opts.pwc_features_roll
            sel_p, curve_p = greedy_select("pwc", Xs, y[rows], vs, k, opts.patience, opts.pwc_eps)
            order_p[angle] = sel_p
            regs.setdefault("pwc", {})[angle] = PWCRegressor(opts.pwc_eps).fit_selected(X, y, sel_p)
            curves[f"pwc.{angle}"] = curve_p
            if progress:
                progress(f"pwc {angle}: {len(sel_p)} features, val RMS {np.degrees(min(curve_p)):.2f} deg")
    gp_info = {}
    if "gp" in opts.methods:
        def interleave(a, b):
            return [int(v) for pair in zip(a, b) for v in pair] + [int(v) for v in list(a) + list(b)]

        inter = interleave(order["pitch"], order["roll"])
        if opts.gp_pool == "linear+pwc" and order_p:  # then the PWC's picks, when the linear ones are fewer
            inter += interleave(order_p["pitch"], order_p["roll"])
        feats: list[int] = []
        for v in inter:
            if v not in feats and v < pool.n_haar:
                feats.append(v)
        feats = feats[: opts.gp_features] + [pool.n_haar, pool.n_haar + 1]
        rng = np.random.default_rng(opts.seed)
        sub = np.sort(rng.choice(m, size=min(opts.gp_subset, m), replace=False))
        regs["gp"] = {}
        for angle in ANGLES:
            g = GPRegressor().fit_selected(X[sub], targets[angle][sub], feats, opts.gp_restarts, opts.seed, opts.gp_noise_floor)
            regs["gp"][angle] = g
            gp_info[angle] = {"log_marginal_likelihood": g.log_marginal_likelihood, "length_scales": g.length.tolist(),
                              "signal_var": g.signal_var, "noise_var": g.noise_var}
            if progress:
                progress(f"gp {angle}: {len(feats)} inputs, {len(sub)} samples, train RMS "
                         f"{np.degrees(rms(g.predict(X[sub]), targets[angle][sub])):.2f} deg")
    fit_s = time.perf_counter() - t0
    info = {"config": {"train": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(opts).items()}},
            "n_samples": int(m), "n_val": int(val.sum()), "selection_val_rms_rad": curves, "gp": gp_info, "fit_time_s": fit_s}
    # order the methods as doc 002 Table 5.1
    regs = {k: regs[k] for k in ("linear", "pwc", "gp") if k in regs}
    return AttitudeModel(cfg, regs, info)


def train_attitude(sessions, opts: AttitudeTrainOptions = AttitudeTrainOptions(), cfg: AttitudeDataConfig = AttitudeDataConfig(),
                   progress=None) -> AttitudeModel:
    """Samples of ``sessions`` (paths or readers) and :func:`fit_attitude`."""
    t0 = time.perf_counter()
    s = training_samples(sessions, cfg, progress)
    model = fit_attitude(s, opts, cfg, progress)
    model.info["train_time_s"] = time.perf_counter() - t0
    return model
