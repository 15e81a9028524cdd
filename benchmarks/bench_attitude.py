"""Attitude ahead (doc 002): features + prediction per frame, and training on a 10,000-frame run.

Prints, each with a baseline measured in the same run (ratio = baseline / ours):

* **per frame** (one ROI of 20 x 5 cells, the selected features only, from the integral images):
  linear and PWC (target < 1 ms), GP (target < 5 ms); baseline: the same features as direct sums
  over the ROI's cells (no integral image) plus the same prediction;
* the **ROI DEM** of one frame from the run's voxels (not in the issue's figure; shown for the
  whole per-frame cost);
* **training on a 10,000-frame run** (target < 60 s of CPU time; wall time in brackets): the Alg. 2
  samples of 10,000 frames (the chain's training runs, or runs simulated here, stacked until 10,000
  frames) and the fit of all six regressors with the default settings (Alg. 1 for linear and PWC
  scoring its candidates on a seeded subset of 3,000 samples, the GP on 400); baselines in the same
  run: the former defaults (the GP on 800 samples, Alg. 1 scoring on all samples) and Alg. 1 done
  literally (every candidate's model refitted from scratch at every step) for the linear model,
  timed on 200 candidates and scaled to the pool.

    OMP_NUM_THREADS=1 python benchmarks/bench_attitude.py [--runs DIR] [--frames 10000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _runs(folder: Path | None, tmp: Path) -> list[Path]:
    if folder and folder.is_dir():
        found = sorted(p for p in folder.iterdir() if (p / "manifest.json").is_file())
        if found:
            return found
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    out = []
    for s in (100, 101):
        cfg = SimConfig(world="indoor_obstacles", seed=s, duration_s=120, camera=False, features=False, keyframe_interval_s=100)
        simulate(cfg, tmp)
        out.append(tmp / f"indoor_obstacles_s{s}")
    return out


def _best(fn, n: int) -> float:
    """Fastest of ``n`` calls (wall; the least disturbed by other work on the machine)."""
    best = np.inf
    for _ in range(n):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=Path, default=REPO / "tmp/train_attitude/data/attitude/train")
    ap.add_argument("--frames", type=int, default=10_000)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    from terrainstudio.learn.attitude.dataset import AttitudeSamples, attitude_samples, roi_moments, world_voxels
    from terrainstudio.learn.attitude.features import HaarPool
    from terrainstudio.learn.attitude.regression import LinearRegressor
    from terrainstudio.learn.attitude.train import AttitudeTrainOptions, fit_attitude
    from terrainstudio.sessions.reader import SessionReader

    print(f"bench_attitude: {os.cpu_count()} CPUs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load {os.getloadavg()[0]:.1f}")
    runs = _runs(args.runs, REPO / "tmp/bench_attitude")
    readers = [SessionReader(p) for p in runs]

    # ---- training on 10,000 frames: samples (Alg. 2), then the fit
    t0, c0 = time.perf_counter(), time.process_time()
    parts, frames = [], 0
    while frames < args.frames:
        for r in readers:
            if frames >= args.frames:
                break
            s = attitude_samples(r, 0, vox=world_voxels(r))
            take = min(r.n_frames, args.frames - frames)
            parts.append(s.take(np.flatnonzero(s.frame < take)))
            frames += take
    samples = AttitudeSamples.concatenate(parts)
    t_data, c_data = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    model = fit_attitude(samples, AttitudeTrainOptions())
    t_fit, c_fit = time.perf_counter() - t0, time.process_time() - c0
    total, ctotal = t_data + t_fit, c_data + c_fit
    former = AttitudeTrainOptions(gp_subset=800, selection_samples=None)  # the defaults before
    c0 = time.process_time()
    fit_attitude(samples, former)
    c_former = time.process_time() - c0

    # baseline: Alg. 1 literally (refit each candidate's model at each step), 200 candidates, scaled
    pool = HaarPool()
    X = pool.compute(samples.heights, samples.variance, samples.flippers)
    y = samples.pitch
    n_sel = len(model.regressors["linear"]["pitch"].selected)
    cand = np.random.default_rng(0).choice(X.shape[1], 200, replace=False)
    c0 = time.process_time()
    chosen: list[int] = []
    for _ in range(3):
        errs = [np.sum((LinearRegressor().fit_selected(X, y, chosen + [int(k)]).predict(X) - y) ** 2) for k in cand]
        chosen.append(int(cand[int(np.argmin(errs))]))
    naive = (time.process_time() - c0) / (3 * 200) * X.shape[1] * max(n_sel, 1)
    d = AttitudeTrainOptions()
    print(f"training, {frames} frames ({len(samples)} samples of D = 0), default settings (GP on {d.gp_subset} samples, Alg. 1 "
          f"scoring on {d.selection_samples}), CPU time (wall): samples {c_data:.1f} s ({t_data:.1f}) + fit {c_fit:.1f} s "
          f"({t_fit:.1f}) = {ctotal:.1f} s ({total:.1f}) (target 60 s: ratio {ctotal / 60:.2f} CPU)")
    print(f"  baseline, the former defaults (GP on 800 samples, Alg. 1 scoring on all): samples {c_data:.1f} s + fit "
          f"{c_former:.1f} s = {c_data + c_former:.1f} s CPU: x{(c_data + c_former) / ctotal:.2f} the defaults' time; "
          f"the literal Alg. 1 for linear pitch alone ({n_sel} steps x {X.shape[1]} candidates) ~{naive:.0f} s CPU: "
          f"x{naive / max(c_fit, 1e-9):.1f} the default fit")

    # ---- per frame
    r = readers[0]
    vox = world_voxels(r)
    s = attitude_samples(r, 3, vox=vox)
    k = len(s) // 2
    e, v, fl = s.heights[k : k + 1], s.variance[k : k + 1], s.flippers[k : k + 1]
    t_roi = _best(lambda: roi_moments(vox, np.asarray(r.poses), s.frame[k : k + 1], [3], model.data_config), 50)
    print(f"ROI DEM of one frame ({len(vox.xyz)} voxels in the run): {t_roi * 1e3:.2f} ms")

    def direct(sel):  # the baseline: each feature's two rectangle sums over the cells
        out = np.empty(len(sel))
        for i, f in enumerate(sel):
            if f >= pool.n_haar:
                out[i] = fl[0, f - pool.n_haar]
                continue
            ch = e[0] if f < pool.n_haar // 2 else v[0]
            kind, a0, b0, h, w = pool.rects[f % (pool.n_haar // 2)]
            if kind == "pitch":
                out[i] = ch[a0 + h : a0 + 2 * h, b0 : b0 + w].sum() - ch[a0 : a0 + h, b0 : b0 + w].sum()
            else:
                out[i] = ch[a0 : a0 + h, b0 + w : b0 + 2 * w].sum() - ch[a0 : a0 + h, b0 : b0 + w].sum()
        return out[None]

    for method, target in (("linear", 1.0), ("pwc", 1.0), ("gp", 5.0)):
        regs = model.regressors[method]
        sel = np.unique(np.concatenate([regs[a].selected for a in regs]))
        col = {int(f): i for i, f in enumerate(sel)}

        def ours():
            F = pool.compute(e, v, fl, index=sel)
            return [regs[a].predict_selected(F[:, [col[int(f)] for f in regs[a].selected]]) for a in regs]

        def base():
            F = direct(sel)
            return [regs[a].predict_selected(F[:, [col[int(f)] for f in regs[a].selected]]) for a in regs]

        for a, b in zip(ours(), base()):
            assert np.allclose(a, b, atol=1e-9)
        t_o, t_b = _best(ours, 200), _best(base, 50)
        print(f"per frame, {method} (roll + pitch, {len(sel)} features): {t_o * 1e3:.3f} ms (target {target:.0f} ms: "
              f"ratio {t_o * 1e3 / target:.2f}); direct sums {t_b * 1e3:.3f} ms: x{t_b / t_o:.1f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
