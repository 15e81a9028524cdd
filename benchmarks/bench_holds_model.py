"""Benchmark of the doc 004 hold models (issue 15): hold prediction on one 640 x 480 image (266
patches: region proposal + network), the sec. IV route plan, and training throughput.

Targets (issue 15): prediction under 200 ms per image on this 2-core CPU (doc 004: about 2 s on a
4-core i7), a route plan under 1 s (doc 004: 30 s). Baseline measured in the same run: the same
network on the same patches one patch at a time (batch 1), the way an unbatched implementation runs
it. Uses the shipped ``models/holds_cnn`` when present (else an untrained network of the same
architecture) on an image of ``sample_data/climbing_wall``.

    python benchmarks/bench_holds_model.py [--threads N] [--repeat 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _model():
    from terrainstudio.learn.holds.predict import load_hold_model

    shipped = ROOT / "models" / "holds_cnn"
    if (shipped / "card.json").is_file():
        return (*load_hold_model(shipped), "models/holds_cnn")
    from types import SimpleNamespace

    from terrainstudio.learn.holds.networks import HoldNet

    torch.manual_seed(0)
    return HoldNet().eval(), SimpleNamespace(architecture={"name": "holds_cnn_v1"}), "untrained HoldNet"


CPU = {}


def _best(fn, repeat, key=None):
    """Best wall time of ``repeat`` calls (and, under ``key``, the CPU time of that call in CPU[key]:
    on a shared machine the wall time includes waiting for a core)."""
    ts, cs = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    if key:
        CPU[key] = cs[int(np.argmin(ts))]
    return min(ts), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from terrainstudio.labels.patches import PatchConfig, extract_patches, propose_regions, side_channels
    from terrainstudio.learn.holds.predict import predict_image
    from terrainstudio.learn.holds.route import plan_route
    from terrainstudio.sessions import SessionReader

    r = SessionReader(ROOT / "sample_data" / "climbing_wall")
    cam = "arm"
    m = 0
    rgb, depth, tilt = r.image(cam, m), r.depth(cam, m), float(r.camera_tilt(cam)[m])
    model, card, name = _model()
    print(f"model: {name}; torch threads {a.threads}; image {rgb.shape[1]} x {rgb.shape[0]}")
    predict_image(model, card, rgb, depth, tilt)  # warm-up
    t_pred, pred = _best(lambda: predict_image(model, card, rgb, depth, tilt), a.repeat, 'pred')

    def per_patch():
        cfg = PatchConfig()
        prop = propose_regions(depth, cfg)
        patches = extract_patches(rgb, depth, prop, cfg)
        side = torch.from_numpy(side_channels(tilt)[None])
        with torch.no_grad():
            return [model(torch.from_numpy(patches[i:i + 1]), side) for i in range(len(prop))]

    t_base, _ = _best(per_patch, max(1, a.repeat // 2), 'base')
    print(f"prediction per image (266 patches): {1000 * t_pred:.0f} ms batched; {1000 * t_base:.0f} ms one patch at a time "
          f"(baseline); ratio {t_base / t_pred:.1f}x; CPU time {1000 * CPU['pred']:.0f} / {1000 * CPU['base']:.0f} ms; "
          f"target < 200 ms: {'met' if t_pred < 0.2 else 'NOT met'}")
    import os

    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    thr = 0.5 if (pred["prob"] >= 0.5).sum() >= 4 else float(np.sort(pred["prob"].ravel())[-40])
    t_route, route = _best(lambda: plan_route(pred, depth, np.asarray(r.camera(cam).K), tilt, threshold=thr), a.repeat, 'route')
    print(f"route plan: {1000 * t_route:.0f} ms ({route['n_holds']} holds, found {route['found']}); "
          f"CPU {1000 * CPU['route']:.0f} ms; target < 1 s: {'met' if t_route < 1.0 else 'NOT met'}")
    # training throughput: optimiser steps of batch 32 on augmented patches (eq. 1 loss)
    from terrainstudio.learn.holds.losses import multitask_loss
    from terrainstudio.learn.holds.networks import HoldNet

    torch.manual_seed(0)
    net = HoldNet()
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x, s = torch.randn(32, 2, 60, 60), torch.randn(32, 3)
    lab, tg = (torch.rand(32, 2) < 0.2).float(), torch.rand(32, 4)

    def step():
        opt.zero_grad()
        loss, _ = multitask_loss(net(x, s), lab, tg)
        loss.backward()
        opt.step()

    step()
    t_step, _ = _best(step, a.repeat, 'step')
    print(f"training: {32 / t_step:.0f} patches/s (batch 32, {1000 * t_step:.0f} ms per step; CPU {1000 * CPU['step']:.0f} ms)")


if __name__ == "__main__":
    main()
